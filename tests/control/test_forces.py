"""The force estimate: vector triangles by hand, filtering, gating, staleness, partial VHW."""

from __future__ import annotations

import json
import math
import random

import pytest
from hypothesis import given
from hypothesis import strategies as st

from companiond import geo
from companiond.control.forces import (
    ForceEstimate,
    ForceEstimator,
    ForceParams,
    true_wind,
    water_current,
)
from companiond.sensors.readings import WaterSpeed, Wind

EAST = math.pi / 2
R2 = math.sqrt(0.5)


def wind(angle_deg: float, speed: float, t: float, ref: str = "R") -> Wind:
    return Wind(math.radians(angle_deg), speed, ref, t, "test")  # type: ignore[arg-type]


def vbw(fwd: float, stbd: float, t: float) -> WaterSpeed:
    return WaterSpeed(fwd, stbd, t, "test", "VBW")


def vhw(fwd: float, t: float) -> WaterSpeed:
    return WaterSpeed(fwd, None, t, "test", "VHW")


# -- vector triangles, computed by hand ------------------------------------------------


def test_true_wind_by_hand_boat_east_wind_off_starboard_bow() -> None:
    # Boat heads east (090°) at 3 m/s. Apparent wind 5 m/s from 45° off the starboard bow,
    # i.e. from 135° (south-east). The apparent air motion is towards 315°:
    # (5 cos 315°, 5 sin 315°) = (+3.5355, -3.5355). Adding the boat's own motion (0, +3):
    # true air motion = (3.5355, -0.5355): 3.576 m/s towards 351.4°, so FROM 171.4°.
    n, e = true_wind(wind(45, 5, 0), 0.0, 3.0, EAST)
    assert n == pytest.approx(5 * R2)
    assert e == pytest.approx(3.0 - 5 * R2)
    assert math.hypot(n, e) == pytest.approx(3.5758, abs=1e-4)
    assert geo.wind_from_deg(n, e) == pytest.approx(171.39, abs=0.01)


def test_true_wind_head_on_is_boat_speed_less() -> None:
    # Apparent 7 m/s dead ahead on a boat doing 3 m/s north: a 4 m/s true wind from the north.
    n, e = true_wind(wind(0, 7, 0), 3.0, 0.0, 0.0)
    assert (n, e) == pytest.approx((-4.0, 0.0))
    assert geo.wind_from_deg(n, e) == pytest.approx(0.0, abs=1e-9)


def test_true_reference_ignores_boat_velocity() -> None:
    # MWV T: 4 m/s from the starboard beam of a boat heading north: wind from the east,
    # air moving west, whatever the boat's speed.
    n, e = true_wind(wind(90, 4, 0, "T"), 2.0, 1.0, 0.0)
    assert (n, e) == pytest.approx((0.0, -4.0), abs=1e-12)


def test_current_vbw_by_hand_with_transverse() -> None:
    # Heading north, over the ground (2.0 N, 0.5 E). Through the water 2.0 forward and
    # 0.3 to PORT (transverse -0.3): water-relative (2.0, -0.3). Current = (0.0, 0.8) east.
    (cn, ce), partial = water_current(vbw(2.0, -0.3, 0), 2.0, 0.5, 0.0)
    assert not partial
    assert (cn, ce) == pytest.approx((0.0, 0.8))


def test_current_vbw_by_hand_heading_east() -> None:
    # Heading east, over the ground (0, 3). Through the water 3 forward, 0.2 to starboard
    # (south): water-relative (-0.2, 3). The water itself moves north at 0.2.
    (cn, ce), _ = water_current(vbw(3.0, 0.2, 0), 0.0, 3.0, EAST)
    assert (cn, ce) == pytest.approx((0.2, 0.0), abs=1e-12)


def test_current_vhw_is_along_hull_only() -> None:
    # Heading north, over the ground (2.5, 0.4), 2.0 through the water along the hull:
    # along-hull current 0.5 north; the 0.4 east is not observable with one paddle wheel.
    (cn, ce), partial = water_current(vhw(2.0, 0), 2.5, 0.4, 0.0)
    assert partial
    assert (cn, ce) == pytest.approx((0.5, 0.0))


finite = st.floats(-8, 8, allow_nan=False)


@given(finite, finite, finite, finite, st.floats(-7, 7))
def test_true_wind_inverts_the_apparent_wind(
    tn: float, te: float, vn: float, ve: float, heading: float
) -> None:
    # Build the apparent reading a vane would see, then recover the true wind from it.
    fwd, stbd = geo.ned_to_body(tn - vn, te - ve, heading)
    speed = math.hypot(fwd, stbd)
    angle = math.atan2(-stbd, -fwd)  # where the apparent wind comes FROM
    reading = Wind(angle, speed, "R", 0.0, "p")
    assert true_wind(reading, vn, ve, heading) == pytest.approx((tn, te), abs=1e-9)


@given(finite, finite, finite, finite, st.floats(-7, 7))
def test_current_inverts_the_water_speed(
    cn: float, ce: float, vn: float, ve: float, heading: float
) -> None:
    fwd, stbd = geo.ned_to_body(vn - cn, ve - ce, heading)
    (n, e), _ = water_current(vbw(fwd, stbd, 0.0), vn, ve, heading)
    assert (n, e) == pytest.approx((cn, ce), abs=1e-9)


# -- the estimator ---------------------------------------------------------------------


def feed_true_wind(
    est: ForceEstimator,
    n: float,
    e: float,
    t: float,
    noise: float = 0.0,
    rng: random.Random | None = None,
) -> bool:
    # A stationary boat heading north: the apparent wind is the true wind.
    rng = rng or random.Random(0)
    wn, we = n + rng.gauss(0, noise), e + rng.gauss(0, noise)
    speed = math.hypot(wn, we)
    angle = math.atan2(-we, -wn)
    return est.update_wind(Wind(angle, speed, "R", t, "p"), 0.0, 0.0, 0.0)


def test_nothing_yet_is_absent_with_reason() -> None:
    f = ForceEstimator().estimate(0.0)
    assert not f.wind_valid
    assert not f.current_valid
    assert f.wind_n is None
    assert f.current_n is None
    assert f.wind_speed_m_s is None
    assert f.reason is not None
    assert "no wind reading yet" in f.reason
    assert "no water-speed reading yet" in f.reason


def test_filter_converges_with_noise_and_irregular_sampling() -> None:
    rng = random.Random(42)
    est = ForceEstimator(ForceParams(tau_s=5.0))
    t = 0.0
    while t < 60.0:
        feed_true_wind(est, 4.0, -3.0, t, noise=0.8, rng=rng)
        t += rng.uniform(0.05, 0.6)
    f = est.estimate(t)
    assert f.wind_valid
    assert f.wind_n is not None
    assert f.wind_e is not None
    assert f.wind_sigma_m_s is not None
    err = math.hypot(f.wind_n - 4.0, f.wind_e + 3.0)
    assert err < 0.5
    # The reported sigma is a plausible per-axis 1-sigma of the estimate: sample noise 0.8
    # over sqrt(n_eff) with n_eff ≈ 2 tau / mean dt ≈ 30.
    assert 0.05 < f.wind_sigma_m_s < 0.4


@pytest.mark.parametrize("dts", [(0.1, 0.1), (0.05, 0.5)])
def test_step_response_follows_the_time_constant(dts: tuple[float, float]) -> None:
    # A 1 m/s step (inside the gate) after a long steady run: after one tau the estimate has
    # moved 1 - 1/e of the way, whatever the (irregular) sampling.
    rng = random.Random(1)
    params = ForceParams(tau_s=4.0, wind_tau_s=4.0, wind_sigma_floor_m_s=1.0)
    est = ForceEstimator(params)
    t = 0.0
    while t < 60.0:
        feed_true_wind(est, 5.0, 0.0, t)
        t += rng.uniform(*dts)
    t0 = t
    while t <= t0 + params.tau_s:
        assert feed_true_wind(est, 6.0, 0.0, t)
        last = t
        t += rng.uniform(*dts)
    f = est.estimate(last)
    assert f.wind_n is not None
    expected = 1 - math.exp(-(last - t0) / params.tau_s)
    assert f.wind_n - 5.0 == pytest.approx(expected, abs=0.06)


def test_outliers_are_rejected() -> None:
    rng = random.Random(3)
    est = ForceEstimator()
    t = 0.0
    for _ in range(100):
        feed_true_wind(est, 3.0, 3.0, t, noise=0.3, rng=rng)
        t += 0.2
    before = est.estimate(t)
    # A single garbled 40 m/s gust reading amid normal ones.
    assert not feed_true_wind(est, -30.0, 25.0, t)
    after = est.estimate(t)
    assert after.wind_n == before.wind_n
    assert after.wind_e == before.wind_e
    assert est.rejected_counts["wind"] == 1
    # Normal readings keep flowing in afterwards.
    assert feed_true_wind(est, 3.1, 2.9, t + 0.2)


def test_a_real_change_is_not_rejected_forever() -> None:
    params = ForceParams(reinit_after=5)
    est = ForceEstimator(params)
    t = 0.0
    for _ in range(50):
        feed_true_wind(est, 2.0, 0.0, t)
        t += 0.2
    accepted = []
    for _ in range(12):
        accepted.append(feed_true_wind(est, -8.0, 4.0, t))
        t += 0.2
    # The first few are gated, then the filter restarts and follows the new wind.
    assert accepted[:4] == [False] * 4
    assert all(accepted[4:])
    f = est.estimate(t)
    assert f.wind_n == pytest.approx(-8.0)
    assert f.wind_e == pytest.approx(4.0)


def test_stale_wind_is_absent_with_reason_never_zero() -> None:
    est = ForceEstimator(ForceParams(max_age_s=3.0))
    for i in range(20):
        feed_true_wind(est, 2.0, 1.0, i * 0.5)
    assert est.estimate(9.5 + 2.9).wind_valid
    f = est.estimate(9.5 + 3.5)
    assert not f.wind_valid
    assert f.wind_n is None
    assert f.wind_e is None
    assert f.wind_from_deg is None
    assert f.reason is not None
    assert "wind instrument silent" in f.reason
    # Coming back, it restarts and settles on min_samples readings before it counts.
    feed_true_wind(est, 5.0, 1.0, 20.0)
    f = est.estimate(20.0)
    assert not f.wind_valid
    assert f.reason is not None
    assert "wind estimate settling (1 of 3 readings)" in f.reason
    feed_true_wind(est, 5.0, 1.0, 20.5)
    feed_true_wind(est, 5.0, 1.0, 21.0)
    f = est.estimate(21.0)
    assert f.wind_valid
    # The restart forgot the old 2 m/s north entirely.
    assert f.wind_n == pytest.approx(5.0)


def test_non_finite_readings_are_refused_with_reason() -> None:
    est = ForceEstimator()
    assert not est.update_wind(Wind(math.nan, 3.0, "R", 0.0, "p"), 0, 0, 0)
    assert not est.update_wind(Wind(0.3, 3.0, "R", 0.0, "p"), math.nan, 0, 0)
    assert not est.update_water(vbw(math.inf, 0.0, 0.0), 0, 0, 0)
    assert not est.update_water(vbw(2.0, 0.0, 0.0), 0, 0, math.nan)
    assert not est.update_water(vbw(2.0, 0.0, 0.0), 1e300, 0, 0.0)
    assert not est.update_wind(Wind(0.3, 3.0, "R", 0.0, "p"), 0, -1e300, 0)
    f = est.estimate(0.5)
    assert not f.wind_valid
    assert not f.current_valid
    assert f.reason is not None
    assert "vehicle velocity or heading unknown" in f.reason


def test_vhw_gives_a_partial_current_and_vbw_wins_when_fresh() -> None:
    est = ForceEstimator(ForceParams(max_age_s=2.0))
    for i in range(10):
        est.update_water(vhw(2.0, i * 0.5), 2.5, 0.4, 0.0)
    f = est.estimate(4.5)
    assert f.current_valid
    assert f.current_partial
    assert (f.current_n, f.current_e) == pytest.approx((0.5, 0.0))
    assert f.current_to_deg == pytest.approx(0.0)
    for i in range(10, 14):
        est.update_water(vbw(2.0, -0.3, i * 0.5), 2.0, 0.5, 0.0)
    f = est.estimate(6.5)
    assert f.current_valid
    assert not f.current_partial
    assert (f.current_n, f.current_e) == pytest.approx((0.0, 0.8))
    # VBW falls silent, VHW keeps going: back to partial rather than absent.
    for i in range(14, 24):
        est.update_water(vhw(2.0, i * 0.5), 2.5, 0.4, 0.0)
    f = est.estimate(11.5)
    assert f.current_valid
    assert f.current_partial


def test_as_dict_is_json_and_round_trips() -> None:
    est = ForceEstimator()
    for i in range(10):
        feed_true_wind(est, 3.0, -1.0, i * 0.1)
    f = est.estimate(1.0)
    d = json.loads(json.dumps(f.as_dict()))
    assert d["wind_from_deg"] == pytest.approx(f.wind_from_deg)
    assert d["current_n"] is None
    assert d["current_valid"] is False
    assert ForceEstimate.from_dict(d) == f


def test_params_are_validated() -> None:
    with pytest.raises(ValueError, match="tau_s"):
        ForceParams(tau_s=0.0)
    with pytest.raises(ValueError, match="max_age_s"):
        ForceParams(max_age_s=math.nan)


def test_the_reported_sigma_is_calibrated() -> None:
    # Over many independent noisy runs, the estimate's error divided by its reported sigma
    # (per axis) should have a standard deviation near 1.
    rng = random.Random(11)
    z: list[float] = []
    for _ in range(200):
        est = ForceEstimator(ForceParams(tau_s=3.0))
        t = 0.0
        while t < 20.0:
            feed_true_wind(est, 5.0, 2.0, t, noise=0.6, rng=rng)
            t += rng.uniform(0.1, 0.4)
        f = est.estimate(t)
        assert f.wind_n is not None
        assert f.wind_sigma_m_s is not None
        z.append((f.wind_n - 5.0) / f.wind_sigma_m_s)
    spread = math.sqrt(sum(v * v for v in z) / len(z))
    assert 0.7 < spread < 1.4


# Huge finite values included: a velocity of 1e308 must not overflow the filter.
any_float = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([1e308, -1e308, 1e200])
)
reading_st = st.tuples(
    st.sampled_from(["R", "T", "N", "VBW", "VHW"]),
    any_float,
    any_float,
    st.floats(0.0, 2.0),
    st.tuples(any_float, any_float, any_float),
)


@given(st.lists(reading_st, max_size=60))
def test_any_input_gives_a_consistent_estimate_and_never_raises(
    seq: list[tuple[str, float, float, float, tuple[float, float, float]]],
) -> None:
    est = ForceEstimator()
    t = 0.0
    for kind, x, y, dt, (vn, ve, h) in seq:
        t += dt
        if kind in ("R", "T", "N"):
            est.update_wind(Wind(x, y, kind, t, "p"), vn, ve, h)  # type: ignore[arg-type]
        else:
            est.update_water(WaterSpeed(x, y if kind == "VBW" else None, t, "p"), vn, ve, h)
        f = est.estimate(t)
        values = (f.wind_n, f.wind_e, f.wind_sigma_m_s)
        assert all((v is not None) == f.wind_valid for v in values)
        assert all(v is None or math.isfinite(v) for v in values)
        cvalues = (f.current_n, f.current_e, f.current_sigma_m_s)
        assert all((v is not None) == f.current_valid for v in cvalues)
        assert all(v is None or math.isfinite(v) for v in cvalues)
        assert (f.reason is None) == (f.wind_valid and f.current_valid)


# -- true wind where only true wind is given --------------------------------------------


def test_true_wind_over_ground_is_taken_as_given() -> None:
    # VWT 90° off the port bow (270° relative), 5 m/s, heading north: air from the west.
    est = ForceEstimator(ForceParams(true_wind_reference="ground"))
    for t in (0.0, 0.5, 1.0):
        assert est.update_wind(Wind(math.radians(270), 5.0, "T", t, "p", "VWT"), 3.0, 1.0, 0.0)
    f = est.estimate(1.0)
    assert f.wind_valid
    assert f.wind_source == "true over ground"
    assert (f.wind_n, f.wind_e) == pytest.approx((0.0, 5.0))


def test_true_wind_over_water_is_referred_to_the_ground_with_the_water_speed() -> None:
    # Heading north, 3 m/s through the water, a 1 m/s current to the east: over ground (3, 1).
    # Air from the west at 5 m/s over ground is 4 m/s over the water, which is what a
    # paddle-wheel instrument reports: VWT 90° L, 4 m/s. Referred back: (0, 5) again.
    est = ForceEstimator()  # the default reference is the water
    assert est.params.true_wind_reference == "water"
    v = (3.0, 1.0, 0.0)
    for t in (0.0, 0.5, 1.0):
        est.update_water(vbw(3.0, 0.0, t), *v)
        assert est.update_wind(Wind(math.radians(270), 4.0, "T", t, "p", "VWT"), *v)
    f = est.estimate(1.0)
    assert f.wind_source == "true over water"
    assert (f.wind_n, f.wind_e) == pytest.approx((0.0, 5.0))


def test_true_wind_over_water_without_a_water_speed_is_refused_with_the_reason() -> None:
    est = ForceEstimator()
    for t in (0.0, 0.5, 1.0):
        assert not est.update_wind(Wind(1.0, 4.0, "T", t, "p", "MWV"), 3.0, 1.0, 0.0)
    f = est.estimate(1.0)
    assert not f.wind_valid
    assert f.reason is not None
    assert "true_wind_reference" in f.reason
    assert "VBW/VHW" in f.reason


def test_mwd_direction_from_north_needs_no_heading_over_ground() -> None:
    est = ForceEstimator(ForceParams(true_wind_reference="ground"))
    for t in (0.0, 0.5, 1.0):
        # From 270° (west) at 5 m/s: the air moves east; heading and velocity unknown.
        assert est.update_wind(
            Wind(math.radians(270), 5.0, "N", t, "p", "MWD"), math.nan, math.nan, math.nan
        )
    f = est.estimate(1.0)
    assert (f.wind_n, f.wind_e) == pytest.approx((0.0, 5.0))
    assert f.wind_from_deg == pytest.approx(270.0)


def test_apparent_wind_wins_over_true_wind_while_it_comes_in() -> None:
    est = ForceEstimator(ForceParams(true_wind_reference="ground"))
    v = (0.0, 0.0, 0.0)
    for t in (0.0, 0.5, 1.0):
        assert est.update_wind(wind(0, 4.0, t), *v)  # from the north, boat at rest
        assert not est.update_wind(Wind(math.pi, 9.0, "T", t, "p", "MWV"), *v)
    f = est.estimate(1.0)
    assert f.wind_source == "apparent"
    assert (f.wind_n, f.wind_e) == pytest.approx((-4.0, 0.0))
    # Once the apparent wind has been silent past max_age_s, true wind is used.
    later = [5.0 + 0.5 * i for i in range(4)]
    for t in later:
        assert est.update_wind(Wind(math.pi, 9.0, "T", t, "p", "MWV"), *v)
    assert est.estimate(later[-1]).wind_source == "true over ground"


def test_true_wind_reference_must_be_water_or_ground() -> None:
    with pytest.raises(ValueError, match="water' or 'ground"):
        ForceParams(true_wind_reference="air")  # type: ignore[arg-type]
