"""Station-keeping: the pure carrot, then the simulated hull holding a point in a current.

The hull test steps the simulated boat in-process (its physics and its PX4-like autopilot,
no MAVLink) at 50 Hz with a 10 Hz station-keeping setpoint, as the control loop sends it,
and the drift estimated from simulated paddle wheels by the real force estimator. Two boats
in the same 0.5 m/s current for two minutes: one in PX4 HOLD, one keeping station.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from companiond import geo
from companiond.config import AutopilotConfig
from companiond.control.effect import DefaultEffectModel
from companiond.control.forces import ForceEstimator
from companiond.control.stationkeep import (
    REST_IN_M,
    REST_OUT_M,
    STEM_MIN_M_S,
    KeepParams,
    StationKeeper,
    keep_station,
)
from companiond.control.velocity import velocity_toward
from companiond.fleet.separation import KEEP_MARGIN_M
from companiond.sensors.readings import WaterSpeed
from companiond.sim.autopilot import Mode
from companiond.sim.environment import Bathymetry, CurrentField
from companiond.sim.environment import Wind as WindField
from companiond.sim.physics import HullState
from companiond.sim.world import GpsNoise, World

DT = 0.02
P = KeepParams()


def test_on_the_point_in_a_current_the_bow_stems_it_at_zero_ground_speed() -> None:
    # The current sets north at 0.5 m/s: the hull must face south (into it).
    r = keep_station((0.0, 0.0), (0.5, 0.0), (0.0, 0.0), 0.1, P)
    assert r.error_m == 0.0
    assert r.speed_m_s == pytest.approx(0.0)
    assert r.target_n == pytest.approx(-P.lead_m)
    assert r.target_e == pytest.approx(0.0, abs=1e-9)


def test_off_the_point_it_asks_for_ground_speed_back_toward_it() -> None:
    # 5 m north of the point (downstream), current north: head south, make way south.
    r = keep_station((5.0, 0.0), (0.5, 0.0), (0.0, 0.0), 0.1, P)
    assert r.target_n < 5.0
    assert r.speed_m_s == pytest.approx(P.gain_per_s * 5.0, rel=1e-6)
    # Far away the pull is capped.
    far = keep_station((500.0, 0.0), (0.5, 0.0), (0.0, 0.0), 0.1, P)
    assert far.speed_m_s == pytest.approx(P.max_speed_m_s)


def test_pushed_past_the_point_it_never_asks_for_negative_speed() -> None:
    # Upstream of the point with no current: the boat turns round rather than back up.
    r = keep_station((-10.0, 0.0), None, (0.0, 0.0), 0.1, P)
    assert r.speed_m_s >= 0.0
    assert r.target_n > -10.0  # it aims back north, toward the point


def test_the_integral_is_bounded_and_learns_an_unknown_drift() -> None:
    integral = (0.0, 0.0)
    for _ in range(100_000):
        integral = keep_station((50.0, 0.0), None, integral, 0.1, P).integral
    assert math.hypot(*integral) <= P.i_max_m_s * math.sqrt(2) + 1e-9
    assert integral[0] < 0.0  # it pushes south, back toward the point


def test_a_keeper_under_way_comes_to_rest_first_then_holds_where_it_stopped() -> None:
    k = StationKeeper(P)
    # At 3 m/s heading north in a current setting east: stem the current, ask for nothing.
    first = k.update((0.0, 0.0), 3.0, 0.0, (0.0, 0.5), 0.1)
    assert not k.settled
    assert first.speed_m_s == 0.0
    assert first.target_e < 0.0  # the bow turns west, into the current
    for i in range(25):  # slow for 2.5 s, 12 m further on, bow west into the current
        k.update((12.0, 0.1 * i), 0.1, -math.pi / 2, (0.0, 0.5), 0.1)
    assert k.settled
    assert k.point[0] == pytest.approx(12.0)
    held = k.update((14.0, 0.0), 0.1, -math.pi / 2, (0.0, 0.5), 0.1)
    assert held.error_m == pytest.approx(math.dist((14.0, 0.0), k.point))
    assert held.target_n < 14.0  # back toward the point


def test_a_boat_slow_mid_turn_is_not_at_rest_until_its_bow_stems_the_drift() -> None:
    k = StationKeeper(P)
    # Swinging round into a current setting east: slow for 3 s, the bow still 30° short of
    # west (the moment the velocity reverses in the turn), then stemming it for 2 s.
    for i in range(30):
        k.update((0.0, -0.01 * i), 0.1, math.radians(240.0), (0.0, 0.5), 0.1)
    assert not k.settled
    for _ in range(21):
        k.update((0.0, -1.0), 0.1, math.radians(265.0), (0.0, 0.5), 0.1)
    assert k.settled
    assert k.point == (0.0, -1.0)
    # Without a drift estimate there is nothing to face: slow is at rest.
    k = StationKeeper(P)
    for _ in range(21):
        k.update((0.0, 0.0), 0.1, math.radians(240.0), None, 0.1)
    assert k.settled


def test_on_its_point_a_noise_level_drift_is_not_stemmed_and_the_bow_is_left_alone() -> None:
    k = StationKeeper(P)
    noise = (0.08, -0.06)  # 0.1 m/s of "current" on still water: the wheels' noise
    # Coming to rest: the bow stays straight on (north), not turned into the noise.
    first = k.update((0.0, 0.0), 1.2, 0.0, noise, 0.1)
    assert first.target_n == pytest.approx(P.lead_m)
    assert first.target_e == pytest.approx(0.0)
    for _ in range(21):
        k.update((2.0, 0.0), 0.1, 0.0, noise, 0.1)
    assert k.settled
    assert k.point == (2.0, 0.0)
    # Slid a metre and a half past it, bow north: no swing round, nothing asked.
    near = k.update((3.5, 0.0), 0.0, 0.0, noise, 0.1)
    assert near.speed_m_s == 0.0
    assert (near.target_n, near.target_e) == pytest.approx((3.5 + P.lead_m, 0.0))
    assert near.error_m == pytest.approx(1.5)
    # Beyond REST_OUT_M it is pulled back, until within REST_IN_M.
    out = k.update((2.0 + REST_OUT_M + 0.5, 0.0), 0.0, 0.0, noise, 0.1)
    assert out.target_n < 2.0 + REST_OUT_M + 0.5  # back south, toward the point
    assert out.speed_m_s > 0.0
    back = k.update((2.0 + REST_IN_M + 0.2, 0.0), 0.0, math.pi, noise, 0.1)
    assert back.speed_m_s > 0.0  # still pulled (hysteresis)
    held = k.update((2.0 + REST_IN_M - 0.2, 0.0), 0.0, math.pi, noise, 0.1)
    assert held.speed_m_s == 0.0
    # A real current (above STEM_MIN_M_S) is stemmed on the point as before.
    stem = k.update((2.0, 0.0), 0.0, math.pi, (0.0, 2 * STEM_MIN_M_S), 0.1)
    assert stem.target_e < 0.0  # the bow west, into a current setting east


def test_a_keeper_that_never_slows_settles_after_its_time_limit() -> None:
    k = StationKeeper(P)
    for i in range(400):
        k.update((0.0, 0.05 * i), 1.0, 0.0, None, 0.1)
    assert k.settled
    assert k.elapsed_s >= 30.0


def test_non_finite_input_is_refused() -> None:
    with pytest.raises(ValueError, match="non-finite"):
        keep_station((math.nan, 0.0), None, (0.0, 0.0), 0.1, P)
    with pytest.raises(ValueError, match="non-finite"):
        keep_station((0.0, 0.0), (math.inf, 0.0), (0.0, 0.0), 0.1, P)
    with pytest.raises(ValueError, match="positive"):
        KeepParams(gain_per_s=0.0)
    with pytest.raises(ValueError, match="non-finite"):
        StationKeeper(P).update((0.0, 0.0), math.nan, 0.0, None, 0.1)


def _armed(
    current_to_deg: float, wind: WindField, psi: float, target: tuple[float, float, float]
) -> World:
    """The simulated boat in 0.5 m/s of uniform current, armed, with an offboard target."""
    world = World(
        origin=geo.Origin(47.0, 8.0),
        current=CurrentField(0.5, current_to_deg, uniform=True),
        wind=wind,
        bathymetry=Bathymetry(),
        gps=GpsNoise(seed=4),
        state=HullState(psi=psi),
    )
    world.advance(DT)
    world.autopilot.arm(True)
    world.autopilot.set_position_target(target[0], target[1], None, world.t)
    return world


def _drift_for(mode: str, seconds: float = 120.0) -> tuple[float, float, float]:
    """In 0.5 m/s current: (max distance from the kept point once settled, the time it took
    to settle, the final distance from where it began), over `seconds`."""
    world = _armed(70.0, WindField(5.0, 200.0, gusts=True, seed=2), 0.3, (0.0, 0.0, 0.0))
    ap = world.autopilot
    if mode == "keep":
        assert ap.set_mode(Mode.OFFBOARD, world.t).name == "ACCEPTED"
    else:
        ap.set_mode(Mode.HOLD, world.t)
    est = ForceEstimator()
    model = DefaultEffectModel()
    rng = np.random.default_rng(5)
    keeper = StationKeeper(P)
    worst = 0.0
    settled_at = math.nan
    for step in range(int(seconds / DT)):
        nav = world.nav
        if step % 25 == 0:  # VBW at 2 Hz: the paddle wheels, with noise
            s = world.state
            reading = WaterSpeed(
                s.u + rng.normal(0, 0.03), s.v + rng.normal(0, 0.03), world.t, "sim"
            )
            est.update_water(reading, nav.vn, nav.ve, nav.psi)
        if mode == "keep" and step % 5 == 0:
            force = est.estimate(world.t)
            drift = model.predict(force, 0.0) if force.current_valid else None
            r = keeper.update((nav.n, nav.e), math.hypot(nav.vn, nav.ve), nav.psi, drift, 0.1)
            # As the daemon sends it: a velocity (PX4 would drive a position at cruise).
            v = velocity_toward((nav.n, nav.e), (r.target_n, r.target_e), r.speed_m_s, nav.psi)
            ap.set_velocity_target(*v, world.t)
            if keeper.settled and math.isnan(settled_at):
                settled_at = world.t
        world.advance(DT)
        if mode != "keep" or keeper.settled:
            s = world.state
            worst = max(worst, math.dist((s.n, s.e), keeper.point))
    return worst, settled_at, math.hypot(world.state.n, world.state.e)


def test_keeping_station_holds_a_point_where_hold_drifts_away() -> None:
    hold_max, _, hold_final = _drift_for("hold")
    keep_max, settle_s, keep_final = _drift_for("keep", seconds=150.0)
    # HOLD stops the jet: the current takes the boat (0.5 m/s for 2 min is 60 m).
    assert hold_final > 50.0, hold_final
    # Keeping station against the estimated drift: it comes to rest facing the current
    # within seconds, then stays within 5 m of that point for the two minutes after.
    assert settle_s < 30.0, settle_s
    assert keep_max < 5.0, keep_max
    assert keep_final < 10.0, keep_final  # and near where it began
    assert keep_max < 0.1 * hold_max


def _pause_under_way(run_steps: int) -> tuple[float, float]:
    """A boat at 3 m/s north in 0.5 m/s setting east keeps station from `run_steps` into
    its run: (when it settled, its worst distance from the point over the last 20 s of 41)."""
    world = _armed(90.0, WindField(0.0, 0.0), 0.0, (300.0, 0.0, 3.0))
    ap = world.autopilot
    assert ap.set_mode(Mode.OFFBOARD, world.t).name == "ACCEPTED"
    for step in range(run_steps):
        if step % 5 == 0:
            ap.set_position_target(300.0, 0.0, 3.0, world.t)
        world.advance(DT)
    keeper = StationKeeper(P)
    settled_at = math.nan
    worst = 0.0
    for step in range(int(41.2 / DT)):
        nav = world.nav
        if step % 5 == 0:
            r = keeper.update((nav.n, nav.e), math.hypot(nav.vn, nav.ve), nav.psi, (0.0, 0.5), 0.1)
            # As the daemon sends it: a velocity (PX4 would drive a position at cruise).
            v = velocity_toward((nav.n, nav.e), (r.target_n, r.target_e), r.speed_m_s, nav.psi)
            ap.set_velocity_target(*v, world.t)
            if keeper.settled and math.isnan(settled_at):
                settled_at = step * DT
        world.advance(DT)
        if step * DT >= 21.2:
            worst = max(worst, math.dist((world.state.n, world.state.e), keeper.point))
    return settled_at, worst


def test_a_pause_under_way_never_takes_its_point_mid_turn() -> None:
    # The e2e pause (tests/flight/test_failsafe_e2e.py), headless, at 21 moments 0.1 s apart:
    # before the bow counted, 3 of them took the point as the boat swung through a slow
    # moment (settled at 7.4 s), crept 3 m upstream of it and circled, 6.7 m off.
    runs = [_pause_under_way(400 + 5 * i) for i in range(21)]
    worst = max(w for _, w in runs)
    assert worst < 5.0, runs
    assert all(8.0 < s < 30.0 for s, _ in runs), runs


def _paused_after_its_start(seed: int, run_s: float = 1.2) -> tuple[float, float, float]:
    """Still water, no wind, the sim's paddle-wheel noise (0.05 m/s): a boat starts from
    rest at 3 m/s and is paused `run_s` later, under way at ~1.2 m/s, accelerating. (Its
    speed then, how far it came to rest from where it was paused, its worst distance from
    its point once settled.)"""
    world = World(
        origin=geo.Origin(47.0, 8.0),
        current=CurrentField(0.0, 0.0, uniform=True),
        wind=WindField(0.0, 0.0),
        bathymetry=Bathymetry(),
        gps=GpsNoise(seed=seed),
        state=HullState(psi=0.0),
    )
    world.advance(DT)
    ap = world.autopilot
    ap.arm(True)
    ap.set_velocity_target(0.02, 0.0, world.t)
    assert ap.set_mode(Mode.OFFBOARD, world.t).name == "ACCEPTED"
    est = ForceEstimator()
    model = DefaultEffectModel()
    rng = np.random.default_rng(seed)

    def steps(seconds: float, send: Callable[[], object]) -> Iterator[None]:
        for step in range(int(seconds / DT)):
            if step % 25 == 0:  # VBW at 2 Hz, with the sim's noise
                s, nav = world.state, world.nav
                reading = WaterSpeed(
                    s.u + rng.normal(0, 0.05), s.v + rng.normal(0, 0.05), world.t, "sim"
                )
                est.update_water(reading, nav.vn, nav.ve, nav.psi)
            if step % 5 == 0:
                send()
            world.advance(DT)
            yield

    # At rest for 20 s (the estimate settles on noise), then the start.
    for _ in steps(20.0, lambda: ap.set_velocity_target(0.02, 0.0, world.t)):
        pass
    for _ in steps(run_s, lambda: ap.set_velocity_target(3.0, 0.0, world.t)):
        pass
    paused = (world.state.n, world.state.e)
    v0 = math.hypot(world.nav.vn, world.nav.ve)
    keeper = StationKeeper(P)

    def keep() -> None:
        nav = world.nav
        force = est.estimate(world.t)
        drift = model.predict(force, 0.0) if force.current_valid else None
        r = keeper.update((nav.n, nav.e), math.hypot(nav.vn, nav.ve), nav.psi, drift, 0.1)
        v = velocity_toward((nav.n, nav.e), (r.target_n, r.target_e), r.speed_m_s, nav.psi)
        ap.set_velocity_target(*v, world.t)

    worst = 0.0
    for _ in steps(60.0, keep):
        if keeper.settled:
            worst = max(worst, math.dist((world.state.n, world.state.e), keeper.point))
    assert keeper.settled
    return v0, math.dist(paused, keeper.point), worst


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_a_boat_paused_right_after_its_start_holds_within_the_separation_rules_margin(
    seed: int,
) -> None:
    # The quick pond (tests/fleet/test_flight.py): a boat paused just after its start
    # wandered ~1 m/s, 4 m onto the other boat's loop. Its noise-level drift estimate was
    # stemmed (the bow swung off its line while under way: 8-14 m on, curving) and, on its
    # point, each swing of the bow towards a point a metre behind it was a burst of thrust:
    # it circled, 5.7-7.1 m off its point here, 6.4-9.9 m with the daemon on the sim.
    v0, rest, worst = _paused_after_its_start(seed)
    assert 1.0 < v0 < 1.5, v0
    # It comes to rest straight on, within the stop the fleet's rule predicts for it...
    assert rest < v0**2 / (2 * AutopilotConfig().decel_m_s2) + AutopilotConfig().brake_margin_m
    # ... and stays within the margin that rule allows a boat keeping station (0.8-0.9 m).
    assert worst < KEEP_MARGIN_M / 2, worst
