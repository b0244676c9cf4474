"""Guidance geometry: the plain carrot, the upstream shift, the clamp, speed, leg ends."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from companiond import geo
from companiond.control.guidance import (
    GuidanceParams,
    GuidanceResult,
    SlipIntegrator,
    along_route,
    carrot,
    plain_carrot,
)

# The geometry in its plainest form: a fixed 10 m lookahead, speed through the water.
P = GuidanceParams(
    lookahead_m=10.0,
    max_offset_m=15.0,
    min_speed_m_s=0.5,
    max_speed_m_s=5.0,
    speed_over_ground=False,
    autopilot_decel_m_s2=0.0,
)
A, B = (0.0, 0.0), (100.0, 0.0)  # a leg due north


def test_zero_drift_gives_the_plain_carrot() -> None:
    r = carrot(A, B, (30.0, 2.0), (0.0, 0.0), 3.0, P)
    assert (r.target_n, r.target_e) == pytest.approx((40.0, 0.0))
    assert (r.offset_n, r.offset_e) == (0.0, 0.0)
    assert not r.offset_clamped
    assert r.speed_m_s == pytest.approx(3.0)
    assert r.along_m == pytest.approx(30.0)
    assert r.xte_m == pytest.approx(2.0)  # east of a northbound leg is to the right
    assert r == plain_carrot(A, B, (30.0, 2.0), 3.0, P)


def test_pure_cross_drift_shifts_upstream_by_drift_times_time_to_reach() -> None:
    # 0.5 m/s pushing east (right of the leg). Reaching the carrot 10 m ahead at 3 m/s takes
    # 10/3 s, over which the drift moves the boat 0.5 × 10/3 = 1.667 m east: the carrot
    # moves that far west, and the speed through the water grows to hypot(3, 0.5).
    r = carrot(A, B, (30.0, 0.0), (0.0, 0.5), 3.0, P)
    assert r.offset_n == pytest.approx(0.0, abs=1e-12)
    assert r.offset_e == pytest.approx(-0.5 * 10.0 / 3.0)
    assert (r.target_n, r.target_e) == pytest.approx((40.0, -5.0 / 3.0))
    assert r.speed_m_s == pytest.approx(math.hypot(3.0, 0.5))
    assert not r.offset_clamped


def test_cross_drift_on_a_diagonal_leg() -> None:
    # Leg to the north-east; a drift to its left (north-west) gives a shift to its right.
    a, b = (0.0, 0.0), (100.0, 100.0)
    d = 0.6
    drift = (d * math.sqrt(0.5), -d * math.sqrt(0.5))
    r = carrot(a, b, (20.0, 20.0), drift, 2.0, P)
    shift = d * 10.0 / 2.0
    assert math.hypot(r.offset_n, r.offset_e) == pytest.approx(shift)
    # The shifted carrot lies to the right of the leg, against the leftward drift.
    xte, _ = geo.cross_track(a, b, (r.target_n, r.target_e))
    assert xte == pytest.approx(shift)


def test_the_offset_clamp_holds() -> None:
    r = carrot(A, B, (30.0, 0.0), (0.0, 4.5), 3.0, P)
    assert r.offset_clamped
    assert r.offset_e == pytest.approx(-P.max_offset_m)
    # A cross drift faster than the boat: still clamped, still finite.
    r = carrot(A, B, (30.0, 0.0), (0.0, -9.0), 3.0, P)
    assert r.offset_clamped
    assert r.offset_e == pytest.approx(P.max_offset_m)
    assert r.speed_m_s == P.max_speed_m_s


@pytest.mark.parametrize(
    ("along_drift", "speed", "clamped"),
    [
        (-0.5, 3.5, False),  # head current: go faster through the water
        (1.0, 2.0, False),  # following current: slower
        (-3.0, 5.0, True),  # strong head current: capped at max
        (2.8, 0.5, True),  # strong following current: floored at min
    ],
)
def test_speed_keeps_speed_made_good_at_cruise(
    along_drift: float, speed: float, clamped: bool
) -> None:
    r = carrot(A, B, (30.0, 0.0), (along_drift, 0.0), 3.0, P)
    assert r.speed_m_s == pytest.approx(speed)
    assert r.speed_clamped is clamped
    # Along-track drift goes into speed, not into a shift.
    assert (r.offset_n, r.offset_e) == pytest.approx((0.0, 0.0))


def test_the_final_leg_lands_on_b() -> None:
    r = carrot(A, B, (95.0, 1.0), (0.0, 0.0), 3.0, P)
    assert (r.target_n, r.target_e) == pytest.approx(B)
    assert r.lookahead_m == pytest.approx(5.0)
    # Past B the carrot stays on B.
    r = carrot(A, B, (103.0, 0.0), (0.0, 0.0), 3.0, P)
    assert (r.target_n, r.target_e) == pytest.approx(B)
    # With a cross drift the shift shrinks with the lookahead, to nothing at B itself.
    r = carrot(A, B, (100.0, 0.0), (0.0, 0.5), 3.0, P)
    assert (r.target_n, r.target_e) == pytest.approx(B)


def test_an_intermediate_leg_keeps_the_carrot_ahead() -> None:
    r = carrot(A, B, (95.0, 0.0), (0.0, 0.0), 3.0, P, final_leg=False)
    assert (r.target_n, r.target_e) == pytest.approx((105.0, 0.0))
    assert r.lookahead_m == pytest.approx(10.0)


def _arc(radius: float, step_deg: float, turn_deg: float) -> list[tuple[float, float]]:
    """A left-hand arc drawn as chords, as the planner draws its turns, from (0, 0) heading
    north, centred at (0, -radius)."""
    n = round(turn_deg / step_deg)
    return [
        (
            radius * math.sin(math.radians(k * step_deg)),
            radius * (math.cos(math.radians(k * step_deg)) - 1.0),
        )
        for k in range(n + 1)
    ]


def test_past_b_the_carrot_follows_a_planned_arc_not_a_chords_extension() -> None:
    # Found in the demo: on a 6 m arc drawn as 20° chords, a 6 m lookahead along a chord's
    # extension lies about L²/2R = 3 m outside the arc, and the boat flew a metre or two out.
    r = 6.0
    arc = _arc(r, 20.0, 180.0)
    centre = (0.0, -r)
    a, b = arc[0], arc[1]
    near_b = (a[0] + 0.9 * (b[0] - a[0]), a[1] + 0.9 * (b[1] - a[1]))
    p = replace(P, lookahead_m=6.0)
    old = carrot(a, b, near_b, (0.0, 0.0), 3.0, replace(p, path_max_turn_deg=0.0), final_leg=False)
    new = carrot(a, b, near_b, (0.0, 0.0), 3.0, p, final_leg=False, beyond=arc[2:])

    def off_arc(res: GuidanceResult) -> float:
        return math.dist((res.target_n, res.target_e), centre) - r

    assert off_arc(old) > 2.0  # outside the arc, as the demo flew
    assert abs(off_arc(new)) < 0.1  # on the arc (within a chord's sagitta)
    # A cross drift shifts it across the chord to it, not across the leg it left.
    drifted = carrot(a, b, near_b, (0.5, 0.0), 3.0, p, final_leg=False, beyond=arc[2:])
    chord_n, chord_e = new.target_n - near_b[0], new.target_e - near_b[1]
    shift_n, shift_e = drifted.target_n - new.target_n, drifted.target_e - new.target_e
    along = (shift_n * chord_n + shift_e * chord_e) / math.hypot(chord_n, chord_e)
    assert abs(along) < 1e-6  # the shift is square to the chord
    assert math.hypot(shift_n, shift_e) > 0.5


def test_on_a_curve_the_lookahead_shrinks_to_the_sagitta_and_no_further() -> None:
    # Found flying planned surveys at the daemon's 10 m lookahead: on 6 m arcs pure pursuit
    # cut inside by about L²/8R (2.2 m max on the demo's quick pond). The lookahead now
    # shrinks until the route bows off the chord to the carrot by at most path_sag_m.
    r = 6.0
    arc = _arc(r, 20.0, 180.0)
    a, b = arc[0], arc[1]
    near_a = (a[0] + 0.1 * (b[0] - a[0]), a[1] + 0.1 * (b[1] - a[1]))
    p = replace(P, lookahead_m=10.0, path_sag_m=0.5, min_lookahead_m=2.0)

    def sagitta(res: GuidanceResult) -> float:
        chord = math.dist(near_a, (res.target_n, res.target_e))
        # On a circle a chord of length c bows by R - sqrt(R² - c²/4).
        return r - math.sqrt(r * r - chord * chord / 4.0)

    plain = carrot(
        a, b, near_a, (0.0, 0.0), 3.0, replace(p, path_sag_m=0.0), final_leg=False, beyond=arc[2:]
    )
    curved = carrot(a, b, near_a, (0.0, 0.0), 3.0, p, final_leg=False, beyond=arc[2:])

    def chord(arc_m: float) -> float:  # the reported lookahead is the chord to the carrot
        return 2.0 * r * math.sin(arc_m / (2.0 * r))

    assert plain.lookahead_m == pytest.approx(chord(10.0), abs=0.1)  # the whole 10 m
    assert sagitta(plain) > 1.5
    assert curved.lookahead_m < plain.lookahead_m
    assert 0.35 < sagitta(curved) <= 0.5 + 0.05  # just inside the bound, not far below it
    # Never below the floor, however tight the curve.
    floored = carrot(
        a,
        b,
        near_a,
        (0.0, 0.0),
        3.0,
        replace(p, min_lookahead_m=8.0),
        final_leg=False,
        beyond=arc[2:],
    )
    assert floored.lookahead_m == pytest.approx(chord(8.0), abs=0.1)
    # A straight route past B keeps the whole lookahead.
    straight = carrot(A, B, (95.0, 0.0), (0.0, 0.0), 3.0, p, final_leg=False, beyond=[(200.0, 0.0)])
    assert straight.lookahead_m == pytest.approx(10.0)


def test_the_steering_floors_the_curve_lookahead_at_the_turning_radius() -> None:
    from companiond.control.steering import CURVE_LOOKAHEAD_RADII, Steering

    steer = Steering(
        mode="reactive",
        guidance=replace(P, min_lookahead_m=4.0),
        reactive=None,
        predictive=None,
        turn_radius_m=6.0,
        turn_lag_s=1.5,
        emit=lambda kind, text: None,
    )
    assert steer._curve_params().min_lookahead_m == pytest.approx(CURVE_LOOKAHEAD_RADII * 6.0)
    steer.turn_radius_m = 2.0  # a tighter-turning hull: the configured floor holds
    assert steer._curve_params().min_lookahead_m == pytest.approx(4.0)


def test_past_b_the_carrot_does_not_wrap_round_a_corner() -> None:
    # A survey corner (90°) is anticipated by `turning_early`: the carrot runs on along the
    # leg's extension as before, whatever comes after B.
    r1 = carrot(A, B, (95.0, 0.0), (0.0, 0.5), 3.0, P, final_leg=False)
    r2 = carrot(A, B, (95.0, 0.0), (0.0, 0.5), 3.0, P, final_leg=False, beyond=[(100.0, 50.0)])
    assert (r2.target_n, r2.target_e) == pytest.approx((r1.target_n, r1.target_e))


def test_along_route_walks_gentle_turns_and_stops_at_a_corner_or_the_end() -> None:
    north = (1.0, 0.0)
    limit = math.radians(30.0)
    # Straight on: 3 m along the next leg, then 2 m further on a 10° bend.
    bend = (3.0 + 4.0 * math.cos(math.radians(10)), 4.0 * math.sin(math.radians(10)))
    pt = along_route((0.0, 0.0), north, 5.0, [(3.0, 0.0), bend], limit)
    assert pt == pytest.approx(
        (3.0 + 2.0 * math.cos(math.radians(10)), 2.0 * math.sin(math.radians(10)))
    )
    # A 90° corner after 1 m: on along the last line walked.
    assert along_route((0.0, 0.0), north, 5.0, [(1.0, 0.0), (1.0, 9.0)], limit) == pytest.approx(
        (5.0, 0.0)
    )
    # The route ends after 2 m: on along its last line; repeated points are skipped.
    assert along_route((0.0, 0.0), north, 5.0, [(0.0, 0.0), (2.0, 0.0)], limit) == pytest.approx(
        (5.0, 0.0)
    )
    assert along_route((0.0, 0.0), north, 5.0, [], limit) == pytest.approx((5.0, 0.0))


def test_behind_a_aims_at_the_line_ahead_of_a() -> None:
    r = carrot(A, B, (-20.0, 5.0), (0.0, 0.0), 3.0, P)
    assert (r.target_n, r.target_e) == pytest.approx((10.0, 0.0))
    assert r.along_m == pytest.approx(-20.0)


@pytest.mark.parametrize(
    "bad",
    [
        {"pos": (math.nan, 0.0)},
        {"drift": (0.0, math.inf)},
        {"a": (math.nan, 0.0)},
        {"cruise": math.nan},
        {"cruise": 0.0},
        {"b": (0.0, 0.0)},  # zero-length leg
    ],
)
def test_bad_input_raises(bad: dict[str, object]) -> None:
    args: dict[str, object] = {
        "a": A,
        "b": B,
        "pos": (1.0, 1.0),
        "drift": (0.1, 0.1),
        "cruise": 3.0,
    } | bad
    with pytest.raises(ValueError):
        carrot(
            args["a"],  # type: ignore[arg-type]
            args["b"],  # type: ignore[arg-type]
            args["pos"],  # type: ignore[arg-type]
            args["drift"],  # type: ignore[arg-type]
            args["cruise"],  # type: ignore[arg-type]
            P,
        )


def test_params_are_validated() -> None:
    with pytest.raises(ValueError, match="lookahead_m"):
        GuidanceParams(lookahead_m=0.0)
    with pytest.raises(ValueError, match="min_speed_m_s"):
        GuidanceParams(min_speed_m_s=6.0, max_speed_m_s=5.0)
    with pytest.raises(ValueError, match="max_offset_m"):
        GuidanceParams(max_offset_m=math.nan)
    with pytest.raises(ValueError, match="corner_settle_m"):
        GuidanceParams(corner_settle_m=-1.0)
    with pytest.raises(ValueError, match="corner_decel_m_s2"):
        GuidanceParams(corner_decel_m_s2=math.inf)


coord = st.floats(-500, 500, allow_nan=False)
small = st.floats(-1.5, 1.5, allow_nan=False)


@given(coord, coord, coord, coord, coord, small, small, st.floats(1.0, 4.0), st.booleans())
def test_the_commanded_velocity_cancels_the_drift(
    an: float,
    ae: float,
    bn: float,
    be: float,
    s: float,
    dn: float,
    de: float,
    cruise: float,
    over_ground: bool,
) -> None:
    # A boat on the line heading straight for the carrot at the commanded speed, plus the
    # drift, makes good `cruise` along the leg and nothing across (unless clamped), whichever
    # speed the autopilot holds.
    length = math.hypot(bn - an, be - ae)
    assume(length > 20.0)
    frac = (abs(s) % length) / length * 0.5
    pos = (an + (bn - an) * frac, ae + (be - ae) * frac)
    params = replace(P, speed_over_ground=over_ground)
    r = carrot((an, ae), (bn, be), pos, (dn, de), cruise, params)
    assume(not r.offset_clamped and not r.speed_clamped)
    to_n, to_e = r.target_n - pos[0], r.target_e - pos[1]
    dist = math.hypot(to_n, to_e)
    hn, he = to_n / dist, to_e / dist
    # Speed through the water along the heading: the command itself, or what makes the
    # ground velocity's norm equal the command (PX4's rover speed loop).
    dh = dn * hn + de * he
    w = (
        -dh + math.sqrt(dh * dh - (dn * dn + de * de) + r.speed_m_s**2)
        if over_ground
        else (r.speed_m_s)
    )
    vn = w * hn + dn
    ve = w * he + de
    un, ue = (bn - an) / length, (be - ae) / length
    assert vn * un + ve * ue == pytest.approx(cruise, abs=1e-6)
    assert -vn * ue + ve * un == pytest.approx(0.0, abs=1e-6)


@given(coord, coord, coord, coord, st.floats(-2000, 2000), st.floats(-2000, 2000), small, small)
def test_results_are_finite_and_bounded(
    an: float, ae: float, bn: float, be: float, pn: float, pe: float, dn: float, de: float
) -> None:
    assume(math.hypot(bn - an, be - ae) > 1.0)
    r = carrot((an, ae), (bn, be), (pn, pe), (dn * 5, de * 5), 3.0, P, slip_m=dn * 3)
    assert all(math.isfinite(v) for v in (r.target_n, r.target_e, r.speed_m_s))
    assert math.hypot(r.offset_n, r.offset_e) <= P.max_offset_m + 1e-9
    assert P.min_speed_m_s <= r.speed_m_s <= P.max_speed_m_s
    xte, along = geo.cross_track((an, ae), (bn, be), (pn, pe))
    assert r.xte_m == pytest.approx(xte)
    assert r.along_m == pytest.approx(along)


# -- closed loop on a kinematic pure-pursuit boat ---------------------------------------


def fly(
    true_drift: tuple[float, float],
    predicted: tuple[float, float],
    params: GuidanceParams,
    *,
    seconds: float = 120.0,
    slip: bool = False,
) -> list[float]:
    """A point boat that goes straight for the carrot at the commanded speed, plus drift."""
    a, b = (0.0, 0.0), (10_000.0, 0.0)
    n, e = 0.0, 0.0
    dt = 0.1
    integ = SlipIntegrator(params)
    xtes: list[float] = []
    for _ in range(int(seconds / dt)):
        r: GuidanceResult = carrot(a, b, (n, e), predicted, 3.0, params, slip_m=integ.slip_m)
        if slip:
            integ.update(r.xte_m, dt)
        to_n, to_e = r.target_n - n, r.target_e - e
        dist = math.hypot(to_n, to_e)
        n += (r.speed_m_s * to_n / dist + true_drift[0]) * dt
        e += (r.speed_m_s * to_e / dist + true_drift[1]) * dt
        xtes.append(r.xte_m)
    return xtes


def test_without_feed_forward_the_lookahead_settles_off_the_line() -> None:
    # The textbook residual of a lookahead controller: about L·v_c/U.
    params = replace(P, slip_enabled=False)
    xtes = fly((0.0, 0.5), (0.0, 0.0), params)
    assert xtes[-1] == pytest.approx(10.0 * 0.5 / 3.0, rel=0.05)


def test_feed_forward_cancels_the_steady_offset() -> None:
    params = replace(P, slip_enabled=False)
    xtes = fly((0.0, 0.5), (0.0, 0.5), params)
    assert max(abs(x) for x in xtes) < 1e-6


def test_slip_takes_out_model_error_and_stays_bounded() -> None:
    params = replace(P, slip_enabled=True)
    # The model predicts 0.3 m/s of a real 0.5 m/s: feed-forward alone leaves ~0.67 m.
    without = fly((0.0, 0.5), (0.0, 0.3), replace(P, slip_enabled=False))
    assert without[-1] == pytest.approx(10.0 * 0.2 / 3.0, rel=0.05)
    with_slip = fly((0.0, 0.5), (0.0, 0.3), params, seconds=240.0, slip=True)
    assert abs(with_slip[-1]) < 0.05
    # Overshoot stays small: the integrator is slow and damped.
    assert min(with_slip) > -0.2


def test_slip_integrator_is_clamped_frozen_far_off_and_resettable() -> None:
    params = GuidanceParams(slip_gain_per_s=0.1, slip_max_m=2.0, slip_radius_m=5.0)
    integ = SlipIntegrator(params)
    assert integ.update(1.0, 1.0) == pytest.approx(0.1)
    for _ in range(100):
        integ.update(4.0, 1.0)
    assert integ.slip_m == pytest.approx(2.0)
    integ.reset()
    assert integ.slip_m == 0.0
    # Far off the line (a turn, a run-in) it does not integrate.
    assert integ.update(8.0, 1.0) == 0.0
    assert integ.update(math.nan, 0.1) == 0.0
    assert integ.update(-2.0, 0.5) == pytest.approx(-0.1)
    off = SlipIntegrator(GuidanceParams(slip_enabled=False))
    assert off.update(3.0, 1.0) == 0.0


def test_disabled_slip_is_ignored_by_carrot() -> None:
    r = carrot(A, B, (30.0, 0.0), (0.0, 0.0), 3.0, GuidanceParams(slip_enabled=False), slip_m=2)
    assert r.offset_e == 0.0
    r = carrot(A, B, (30.0, 0.0), (0.0, 0.0), 3.0, GuidanceParams(slip_enabled=True), slip_m=2)
    assert r.offset_e == pytest.approx(-2.0)
    assert r.slip_m == 2.0


# -- the autopilot's speed semantics and braking ----------------------------------------

G = replace(P, speed_over_ground=True)


def test_over_ground_speed_ignores_along_drift() -> None:
    # PX4's rover speed loop holds the ground speed, so it absorbs a head or following
    # current itself: the command stays at cruise.
    for d_along in (-1.0, 0.5):
        r = carrot(A, B, (30.0, 0.0), (d_along, 0.0), 3.0, G)
        assert r.speed_m_s == pytest.approx(3.0)
        assert (r.offset_n, r.offset_e) == pytest.approx((0.0, 0.0))


def test_over_ground_speed_and_shift_in_a_cross_and_head_drift() -> None:
    # Drift (-0.5 along, +0.6 across) on a 3 m/s leg: through the water (3.5 along, -0.6
    # across); heading tangent 0.6/3.5; PX4's rover holds the ground velocity's norm, and
    # on the line that is the cruise itself.
    r = carrot(A, B, (30.0, 0.0), (-0.5, 0.6), 3.0, G)
    assert r.offset_e == pytest.approx(-10.0 * 0.6 / 3.5)
    assert r.speed_m_s == pytest.approx(3.0)
    # The ground velocity of a boat on that heading whose ground speed is the command,
    # with the drift... is the drift-free motion along the leg at cruise.
    hn, he = 10.0, r.offset_e
    norm = math.hypot(hn, he)
    hn, he = hn / norm, he / norm
    # Water velocity w along the heading with |w·h + d| = speed.
    d = (-0.5, 0.6)
    dh = d[0] * hn + d[1] * he
    w_mag = -dh + math.sqrt(dh * dh - (d[0] ** 2 + d[1] ** 2) + r.speed_m_s**2)
    vn, ve = w_mag * hn + d[0], w_mag * he + d[1]
    assert (vn, ve) == pytest.approx((3.0, 0.0), abs=1e-9)


def test_the_target_stays_beyond_the_braking_distance_on_the_same_bearing() -> None:
    params = replace(G, lookahead_m=10.0, autopilot_decel_m_s2=0.4, brake_margin_m=1.5)
    plain = carrot(A, B, (30.0, 1.0), (0.0, 0.5), 3.0, replace(params, autopilot_decel_m_s2=0))
    r = carrot(A, B, (30.0, 1.0), (0.0, 0.5), 3.0, params)
    # V² / (2 × 0.4) + 1.5 (12.45 m at 2.96 m/s): the autopilot's ramp allows V from there.
    dist = math.hypot(r.target_n - 30.0, r.target_e - 1.0)
    assert dist == pytest.approx(r.speed_m_s**2 / 0.8 + 1.5)
    assert dist > 12.0
    assert math.sqrt(2 * 0.4 * (dist - 0.5)) >= r.speed_m_s
    # The same bearing as the 10 m guidance carrot, so the same heading and the same shift.
    bearing = math.atan2(r.target_e - 1.0, r.target_n - 30.0)
    assert bearing == pytest.approx(math.atan2(plain.target_e - 1.0, plain.target_n - 30.0))
    assert (r.offset_n, r.offset_e) == (plain.offset_n, plain.offset_e)
    assert r.lookahead_m == pytest.approx(10.0)
    # A slow leg needs no more than the lookahead.
    slow = carrot(A, B, (30.0, 0.0), (0.0, 0.0), 1.0, params)
    assert slow.target_n == pytest.approx(40.0)
    # Within braking distance of the end of the final leg, the boat is sent to B to stop.
    r = carrot(A, B, (90.0, 0.0), (0.0, 0.0), 3.0, params)
    assert (r.target_n, r.target_e) == pytest.approx(B)
    # On an intermediate leg it keeps going past B instead.
    r = carrot(A, B, (95.0, 0.0), (0.0, 0.0), 3.0, params, final_leg=False)
    assert r.target_n == pytest.approx(95.0 + 12.75)


def test_braking_to_the_end_of_the_final_leg_the_crab_is_taken_at_the_braking_speed() -> None:
    params = GuidanceParams()  # the autopilot brakes at 0.4 m/s²
    drift = (0.0, 0.5)  # across the leg, to the right
    # Mid-leg, at cruise: 10 m ahead, 10 × 0.5 / 3 to the left.
    mid = carrot(A, B, (50.0, 0.0), drift, 3.0, params)
    assert mid.offset_e == pytest.approx(-10.0 * 0.5 / 3.0)
    # 5 m from B the autopilot is down to sqrt(2 × 0.4 × 5) = 2 m/s: 5 × 0.5 / 2.
    end = carrot(A, B, (95.0, 0.0), drift, 3.0, params)
    assert end.offset_e == pytest.approx(-5.0 * 0.5 / 2.0)
    # Not on a leg the boat runs through, nor with the braking not planned.
    through = carrot(A, B, (95.0, 0.0), drift, 3.0, params, final_leg=False)
    assert through.offset_e == pytest.approx(-10.0 * 0.5 / 3.0)
    unplanned = carrot(A, B, (95.0, 0.0), drift, 3.0, replace(params, autopilot_decel_m_s2=0.0))
    assert unplanned.offset_e == pytest.approx(-5.0 * 0.5 / 3.0)
    # At B itself the speed floor holds the geometry finite.
    assert math.isfinite(carrot(A, B, (100.0, 0.0), drift, 3.0, params).target_e)


def test_turn_anticipation_starts_the_turn_a_tangent_and_a_lag_before_the_corner() -> None:
    from companiond.control.guidance import OUTWARD_LEAD_GAIN, turn_lead_m, turning_early

    # A 90° turn at 3 m/s, radius 6 m, lag 1.5 s: 6·tan(45°) + 3·1.5 = 10.5 m before B.
    assert turn_lead_m(
        A, B, (100.0, 100.0), speed_m_s=3.0, turn_radius_m=6.0, turn_lag_s=1.5
    ) == pytest.approx(10.5)
    assert turning_early(
        A, B, (100.0, 100.0), 90.0, speed_m_s=3.0, turn_radius_m=6.0, turn_lag_s=1.5
    )
    assert not turning_early(
        A, B, (100.0, 100.0), 89.0, speed_m_s=3.0, turn_radius_m=6.0, turn_lag_s=1.5
    )
    # Straight on: only the lag.
    assert turn_lead_m(
        A, B, (200.0, 0.0), speed_m_s=3.0, turn_radius_m=6.0, turn_lag_s=1.5
    ) == pytest.approx(4.5)
    # A hairpin is capped at the 120° tangent; short legs cap it at half their length.
    hairpin = turn_lead_m(A, B, (0.0, 1.0), speed_m_s=3.0, turn_radius_m=6.0, turn_lag_s=1.5)
    assert hairpin == pytest.approx(6.0 * math.tan(math.radians(60)) + 4.5)
    assert turn_lead_m(
        A, B, (100.0, 8.0), speed_m_s=3.0, turn_radius_m=6.0, turn_lag_s=1.5
    ) == pytest.approx(4.0)
    # In a drift the heading turns from one crab to the other, and a drift that follows the
    # new leg lengthens the lag's part. 1 m/s east onto an eastward leg: crabbed 19.47° into
    # it on the northward leg, none after, so 109.47°; the lag flies at 3 + 1 m/s.
    east = turn_lead_m(
        A, B, (100.0, 100.0), speed_m_s=3.0, turn_radius_m=6.0, turn_lag_s=1.5, drift=(0.0, 1.0)
    )
    assert east == pytest.approx(6.0 * math.tan(math.radians(109.47 / 2)) + 4.0 * 1.5, abs=1e-3)
    # The same drift against the new leg: 70.53° of heading and the still-water lag.
    west = turn_lead_m(
        A, B, (100.0, 100.0), speed_m_s=3.0, turn_radius_m=6.0, turn_lag_s=1.5, drift=(0.0, -1.0)
    )
    assert west == pytest.approx(6.0 * math.tan(math.radians(70.53 / 2)) + 3.0 * 1.5, abs=1e-3)
    # A drift across the new leg toward the outside of the turn (north, for this right turn
    # onto an eastward leg) carries the boat outward for the turn's Δψ·R/U seconds, so the
    # turn starts OUTWARD_LEAD_GAIN of that drift earlier; an inward one (south) does not
    # shorten the lead. Both turn the heading by the crab on the new leg, 19.47°.
    north = turn_lead_m(
        A, B, (100.0, 100.0), speed_m_s=3.0, turn_radius_m=6.0, turn_lag_s=1.5, drift=(1.0, 0.0)
    )
    turn = math.radians(109.47)
    assert north == pytest.approx(
        6.0 * math.tan(turn / 2) + 4.5 + OUTWARD_LEAD_GAIN * 1.0 * turn * 6.0 / 3.0, abs=1e-3
    )
    assert OUTWARD_LEAD_GAIN > 0
    south = turn_lead_m(
        A, B, (100.0, 100.0), speed_m_s=3.0, turn_radius_m=6.0, turn_lag_s=1.5, drift=(-1.0, 0.0)
    )
    assert south == pytest.approx(6.0 * math.tan(math.radians(70.53 / 2)) + 4.5, abs=1e-3)
    # A broken drift estimate is no drift.
    assert turn_lead_m(
        A,
        B,
        (100.0, 100.0),
        speed_m_s=3.0,
        turn_radius_m=6.0,
        turn_lag_s=1.5,
        drift=(math.nan, 1.0),
    ) == pytest.approx(10.5)
    # No next leg, or anticipation off: never early.
    assert not turning_early(A, B, None, 99.0, speed_m_s=3.0, turn_radius_m=6.0, turn_lag_s=1.5)
    assert not turning_early(
        A, B, (100.0, 100.0), 99.0, speed_m_s=3.0, turn_radius_m=0.0, turn_lag_s=1.5
    )


def test_a_corner_too_sharp_for_its_legs_is_taken_slower_and_braked_for() -> None:
    from companiond.control.guidance import approach_speed_m_s, corner_speed_m_s

    def corner(next_b: tuple[float, float], radius: float = 6.0) -> float:
        return corner_speed_m_s(
            A, B, next_b, speed_m_s=3.0, turn_radius_m=radius, min_speed_m_s=1.0
        )

    assert corner((100.0, 100.0)) == pytest.approx(3.0)  # room enough: cruise
    # 90° onto an 8 m leg: 4 m of room for an arc of 6·tan(45°) = 6 m at 3 m/s: 2 m/s.
    assert corner((100.0, 8.0)) == pytest.approx(2.0)
    # A hairpin onto 8 m: the 120° tangent, 4 / (2·tan 60°) m/s; onto 2 m: the floor.
    assert corner((92.0, 0.0)) == pytest.approx(4.0 / (2.0 * math.tan(math.radians(60))))
    assert corner((98.0, 2.0)) == pytest.approx(1.0)
    assert corner((100.0, 8.0), radius=0.0) == 3.0  # anticipation off: cruise
    # A planned arc of 10° steps at the hull's radius is flown at cruise (within the hair by
    # which its chords fall short of its tangents).
    chord = 2 * 6.0 * math.sin(math.radians(5))
    step = (B[0] + chord * math.cos(math.radians(10)), B[1] + chord * math.sin(math.radians(10)))
    assert corner_speed_m_s(
        (B[0] - chord, B[1]), B, step, speed_m_s=3.0, turn_radius_m=6.0, min_speed_m_s=1.0
    ) == pytest.approx(3.0, rel=0.01)
    # Braking at 0.5 m/s² from 3 to 1 m/s takes 8 m: cruise before that, the corner at it.
    assert approach_speed_m_s(20.0, 1.0, 3.0, 0.5) == 3.0
    assert approach_speed_m_s(4.0, 1.0, 3.0, 0.5) == pytest.approx(math.sqrt(5.0))
    assert approach_speed_m_s(-2.0, 1.0, 3.0, 0.5) == 1.0
    assert approach_speed_m_s(0.0, 1.0, 3.0, 0.0) == 3.0  # no braking planned: cruise


def test_steering_slows_before_a_run_of_short_sharp_legs_and_speeds_up_after() -> None:
    from companiond import geo
    from companiond.control.mission import Mission
    from companiond.control.steering import Steering

    o = geo.Origin(34.05, -81.21)
    # 60 m north, then a hairpin through two 4 m legs (a survey's tight transit), 60 m back.
    ned = [(0.0, 0.0), (60.0, 0.0), (62.0, 3.0), (60.0, 6.0), (0.0, 6.0)]
    m = Mission.from_waypoints(
        [o.to_geodetic(n, e) for n, e in ned], speed_m_s=3.0, max_waypoints=10, origin=o
    )
    m.start()
    steer = Steering(
        mode="reactive",
        guidance=GuidanceParams(),
        reactive=None,
        predictive=None,
        turn_radius_m=6.0,
        turn_lag_s=1.5,
        emit=lambda kind, text: None,
    )

    def speed_at(n: float, e: float) -> float:
        return steer.speed_for(m, m.update(n, e))

    assert speed_at(10.0, 0.0) == 3.0  # far from the turn: cruise
    earlier = speed_at(53.0, 0.0)
    near = speed_at(56.0, 0.0)
    assert 1.0 <= near < 2.5  # braking for the corners ahead
    assert near < earlier < 3.0
    m.advance_leg()
    m.advance_leg()
    m.advance_leg()
    assert speed_at(58.0, 6.0) < 2.5  # just out of the turn: still slow
    assert speed_at(30.0, 6.0) == 3.0  # halfway down the lane: cruise again
    # Anticipation off (radius 0): no corner is known, the mission's speed throughout.
    steer.turn_radius_m = 0.0
    assert speed_at(58.0, 6.0) == 3.0


def test_the_turn_speed_is_the_yaw_rate_limits_for_the_bows_turn_and_lookahead() -> None:
    from companiond.control.guidance import heading_turn_rad, outward_drift_m_s, turn_speed_m_s

    def v(turn_deg: float, rate: float = 0.5, lookahead: float = 10.0) -> float:
        return turn_speed_m_s(
            math.radians(turn_deg),
            cruise_m_s=3.0,
            lookahead_m=lookahead,
            yaw_rate_max_rad_s=rate,
            min_speed_m_s=1.0,
        )

    # r_max·L / (2 sin Δψ): a 45° turn at 0.5 rad/s and 10 m fits at 3.5 m/s: cruise.
    assert v(45.0) == 3.0
    assert v(45.0, rate=0.3) == pytest.approx(0.3 * 10.0 / (2 * math.sin(math.radians(45))))
    assert v(90.0, rate=0.3) == pytest.approx(1.5)
    assert v(150.0, rate=0.3) == pytest.approx(1.5)  # past 90° the pursuit angle is 90°
    assert v(90.0, rate=0.3, lookahead=5.0) == 1.0  # the floor
    assert v(0.0) == 3.0
    assert v(90.0, rate=0.0) == 3.0  # no limit known: cruise
    # The bow's turn is crab to crab: a 90° corner from a head current into a cross one.
    east = (100.0, 100.0)
    assert heading_turn_rad(A, B, east, speed_m_s=3.0) == pytest.approx(math.pi / 2)
    crabbed = heading_turn_rad(A, B, east, speed_m_s=3.0, drift=(0.0, 0.0))
    assert crabbed == pytest.approx(math.pi / 2)
    # Current setting north along the new east leg's left side: outward for a right turn.
    assert outward_drift_m_s(A, B, east, (1.0, 0.0)) == pytest.approx(1.0)
    assert outward_drift_m_s(A, B, east, (-1.0, 0.0)) == pytest.approx(-1.0)
    # Outward the bow turns further than the track (109.5°), inward less (70.5°).
    crab = math.asin(1.0 / 3.0)
    assert heading_turn_rad(A, B, east, speed_m_s=3.0, drift=(1.0, 0.0)) == pytest.approx(
        math.pi / 2 + crab
    )
    assert heading_turn_rad(A, B, east, speed_m_s=3.0, drift=(-1.0, 0.0)) == pytest.approx(
        math.pi / 2 - crab
    )


def test_steering_slows_into_a_corner_the_yaw_rate_limit_needs_unless_drift_sets_outward() -> None:
    from companiond import geo
    from companiond.control.mission import Mission
    from companiond.control.steering import Steering

    o = geo.Origin(34.05, -81.21)
    ned = [(0.0, 0.0), (100.0, 0.0), (100.0, 100.0)]  # north, then a right turn of 90° east
    m = Mission.from_waypoints(
        [o.to_geodetic(n, e) for n, e in ned], speed_m_s=3.0, max_waypoints=10, origin=o
    )
    m.start()
    steer = Steering(
        mode="reactive",
        guidance=GuidanceParams(turn_speed=True),
        reactive=None,
        predictive=None,
        turn_radius_m=10.0,  # 0.3 rad/s at 3 m/s
        turn_lag_s=1.5,
        emit=lambda kind, text: None,
    )

    def speed_at(n: float, e: float) -> float:
        return steer.speed_for(m, m.update(n, e))

    assert speed_at(20.0, 0.0) == 3.0  # far from the corner
    braking = speed_at(85.0, 0.0)
    assert 1.5 < braking < 3.0  # braking on the straight
    assert speed_at(90.0, 0.0) == pytest.approx(1.5)  # at the corner's speed before its turn
    steer.yaw_rate_max_rad_s = 0.6  # the limit read from the vehicle wins over R's
    assert speed_at(90.0, 0.0) == 3.0
    steer.yaw_rate_max_rad_s = None
    steer.drift = (1.0, 0.0)  # setting north: outward across the east leg
    assert speed_at(90.0, 0.0) == 3.0
    steer.drift = (-1.0, 0.0)  # inward: the bow turns 70.5° (crab to crab), so a little less
    bow = math.radians(90.0 - math.degrees(math.asin(1.0 / 3.0)))
    assert speed_at(90.0, 0.0) == pytest.approx(3.0 / (2 * math.sin(bow)))
    steer.drift = None
    m.advance_leg()
    assert speed_at(100.0, 4.0) == pytest.approx(1.5)  # still coming out of its turn
    assert speed_at(100.0, 30.0) == 3.0
    # Off by default: the corner at cruise.
    steer.guidance = GuidanceParams()
    m2 = Mission.from_waypoints(
        [o.to_geodetic(n, e) for n, e in ned], speed_m_s=3.0, max_waypoints=10, origin=o
    )
    m2.start()
    assert steer.speed_for(m2, m2.update(90.0, 0.0)) == 3.0
