"""The hull, environment and autopilot as pure functions: numbers in, numbers out."""

from __future__ import annotations

import itertools
import math

import pytest

from companiond import geo
from companiond.sim.autopilot import (
    Autopilot,
    AutopilotParams,
    MissionItem,
    Mode,
    Nav,
    Result,
    pure_pursuit_aim,
)
from companiond.sim.environment import Bathymetry, CurrentField, Wind
from companiond.sim.physics import (
    Actuation,
    HullParams,
    HullState,
    ground_velocity,
    steady_thrust,
    step,
    wind_force,
)
from companiond.sim.runner import SimOptions, build_world
from companiond.sim.world import World

DT = 0.02
HULL = HullParams()


def run(
    s: HullState,
    cmd: Actuation,
    seconds: float,
    current: tuple[float, float] = (0.0, 0.0),
    wind: tuple[float, float] = (0.0, 0.0),
) -> HullState:
    for _ in range(round(seconds / DT)):
        s = step(HULL, s, cmd, DT, current=current, wind=wind)
    return s


@pytest.mark.parametrize("speed", [1.0, 3.0, 4.0])
def test_straight_line_steady_speed_matches_the_thrust_map(speed: float) -> None:
    s = run(HullState(), Actuation(steady_thrust(HULL, speed), 0.0), 90.0)
    assert s.u == pytest.approx(speed, rel=0.01)
    assert abs(s.v) < 1e-9
    assert abs(s.r) < 1e-9
    assert s.e == pytest.approx(0.0, abs=1e-6)


def test_top_speed_is_limited_by_max_thrust() -> None:
    s = run(HullState(), Actuation(10_000.0, 0.0), 90.0)
    assert s.u == pytest.approx(4.7, abs=0.1)
    assert s.thrust == pytest.approx(HULL.thrust_max)


def test_engine_off_drifts_with_the_current() -> None:
    current = geo.current_vector(0.5, 120.0)
    s = run(HullState(u=2.0, psi=0.3), Actuation(), 120.0, current=current)
    vn, ve = ground_velocity(s, current)
    assert vn == pytest.approx(current[0], abs=0.02)
    assert ve == pytest.approx(current[1], abs=0.02)
    # At rest in the water from the start, it moves with the water; only the still air's
    # drag on the windage (it sees the drift as a 0.5 m/s head wind) holds it back a little.
    s1 = run(HullState(), Actuation(), 10.0, current=current)
    assert s1.n == pytest.approx(current[0] * 10.0, abs=0.05)
    assert s1.e == pytest.approx(current[1] * 10.0, abs=0.05)


def test_turn_rate_is_limited_even_at_full_lock_and_full_thrust() -> None:
    s = run(
        HullState(u=4.5, thrust=HULL.thrust_max), Actuation(HULL.thrust_max, HULL.steer_max), 30
    )
    assert s.r > 0.2  # positive nozzle yaws the bow to starboard
    assert s.r < math.radians(60.0)


def test_nozzle_slew_and_thrust_lag_are_limited() -> None:
    s = step(HULL, HullState(), Actuation(HULL.thrust_max, HULL.steer_max), DT)
    assert s.steer == pytest.approx(HULL.steer_rate_max * DT)
    assert 0.0 < s.thrust < 0.1 * HULL.thrust_max


def test_non_finite_commands_never_move_the_boat() -> None:
    s = run(HullState(), Actuation(math.nan, math.inf), 5.0)
    assert (s.n, s.e, s.u, s.v, s.r) == (0.0, 0.0, 0.0, 0.0, 0.0)


def test_head_wind_only_pushes_back_and_beam_wind_pushes_downwind() -> None:
    x, y, n = wind_force(HULL, 0.0, 0.0, 0.0, geo.wind_vector(7.0, 0.0))
    assert x < 0.0
    assert y == pytest.approx(0.0, abs=1e-9)
    assert n == pytest.approx(0.0, abs=1e-9)
    # Wind from starboard (east, heading north) pushes to port.
    _, y, _ = wind_force(HULL, 0.0, 0.0, 0.0, geo.wind_vector(7.0, 90.0))
    assert y < 0.0
    # Quadratic in the apparent wind.
    _, y2, _ = wind_force(HULL, 0.0, 0.0, 0.0, geo.wind_vector(14.0, 90.0))
    assert y2 == pytest.approx(4.0 * y)


def heading_hold(s: HullState, psi: float) -> float:
    err = geo.wrap_pi(psi - s.psi)
    return max(-HULL.steer_max, min(HULL.steer_max, 2.0 * err - 1.0 * s.r))


def test_leeway_in_a_beam_wind_is_a_few_tenths_of_a_metre_per_second() -> None:
    s = HullState(u=3.0, thrust=steady_thrust(HULL, 3.0))
    wind = geo.wind_vector(7.0, 90.0)  # from starboard when heading north
    for _ in range(round(60.0 / DT)):
        cmd = Actuation(steady_thrust(HULL, 3.0), heading_hold(s, 0.0))
        s = step(HULL, s, cmd, DT, wind=wind)
    assert -0.5 < s.v < -0.1  # sliding to port, downwind
    assert s.u == pytest.approx(3.0, abs=0.3)


def test_current_field_varies_within_its_amplitude_and_can_be_uniform() -> None:
    field = CurrentField(0.5, 90.0, seed=3)
    speeds = [
        math.hypot(*field.at(n, e, t))
        for n in range(-300, 301, 50)
        for e in range(-300, 301, 50)
        for t in (0.0, 600.0)
    ]
    assert min(speeds) >= 0.5 * 0.85 - 1e-9
    assert max(speeds) <= 0.5 * 1.15 + 1e-9
    assert max(speeds) - min(speeds) > 0.02  # it does vary
    assert field.at(0.0, 0.0, 0.0) != field.at(0.0, 0.0, 900.0)  # and changes in time
    flat = CurrentField(0.5, 90.0, uniform=True, seed=3)
    assert flat.at(123.0, -45.0, 77.0) == pytest.approx(geo.current_vector(0.5, 90.0))


def test_gusts_are_seeded_and_can_be_switched_off() -> None:
    a, b = Wind(7.0, 45.0, seed=1), Wind(7.0, 45.0, seed=1)
    steady = Wind(7.0, 45.0, gusts=False, seed=1)
    speeds = []
    for _ in range(2000):
        for w in (a, b, steady):
            w.advance(DT)
        assert a.vector() == b.vector()
        speeds.append(math.hypot(*a.vector()))
    assert steady.vector() == pytest.approx(geo.wind_vector(7.0, 45.0))
    assert max(speeds) - min(speeds) > 0.5


def test_bathymetry_is_smooth_and_positive() -> None:
    bed = Bathymetry(seed=2)
    depths = [bed.depth(n, 0.0) for n in range(0, 500)]
    assert min(depths) >= bed.min_m
    assert max(abs(a - b) for a, b in itertools.pairwise(depths)) < 0.3


def test_px4_custom_mode_encoding() -> None:
    assert Mode.OFFBOARD.value == 0x00060000
    assert Mode.HOLD.value == 0x03040000
    assert Mode.MISSION.value == 0x04040000
    assert Mode.MANUAL.value == 0x00010000
    assert Mode.from_px4(4, 3) is Mode.HOLD
    assert Mode.from_px4(4, 4) is Mode.MISSION
    assert Mode.from_px4(4, 5) is None  # RTL is not flown


def test_pure_pursuit_aims_ahead_on_the_line_and_at_the_end() -> None:
    a, b = (0.0, 0.0), (100.0, 0.0)
    assert pure_pursuit_aim(a, b, (10.0, 0.0), 5.0) == pytest.approx((15.0, 0.0))
    assert pure_pursuit_aim(a, b, (10.0, 3.0), 5.0) == pytest.approx((15.0, 0.0))
    assert pure_pursuit_aim(a, b, (97.0, 0.0), 5.0) == b


def nav() -> Nav:
    return Nav(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def test_offboard_needs_a_fresh_setpoint_and_falls_to_hold_after_com_of_loss_t() -> None:
    ap = Autopilot()
    ap.update(0.0, nav(), DT)
    assert ap.arm(True) is Result.ACCEPTED
    assert ap.set_mode(Mode.OFFBOARD, 0.0) is Result.TEMPORARILY_REJECTED
    assert ap.set_position_target(10.0, 0.0, None, 1.0)
    assert ap.set_mode(Mode.OFFBOARD, 1.6) is Result.TEMPORARILY_REJECTED  # 0.6 s old
    assert ap.set_position_target(10.0, 0.0, None, 2.0)
    assert ap.set_mode(Mode.OFFBOARD, 2.2) is Result.ACCEPTED
    modes = []
    for t in (2.9, 3.05):
        ap.update(t, nav(), DT)
        modes.append(ap.mode)
    assert modes == [Mode.OFFBOARD, Mode.HOLD]


def test_nan_setpoints_are_refused_and_never_drive() -> None:
    ap = Autopilot()
    ap.update(0.0, nav(), DT)
    ap.arm(True)
    assert not ap.set_position_target(math.nan, 0.0, None, 0.0)
    assert not ap.set_position_target(10.0, 0.0, math.inf, 0.0)
    assert not ap.set_velocity_target(math.nan, 1.0, 0.0)
    assert ap.set_mode(Mode.OFFBOARD, 0.1) is Result.TEMPORARILY_REJECTED
    assert ap.update(0.1, nav(), DT) == Actuation()


def test_hold_and_disarmed_mean_engine_off() -> None:
    ap = Autopilot()
    ap.update(0.0, nav(), DT)
    ap.set_position_target(50.0, 0.0, None, 0.0)
    assert ap.set_mode(Mode.OFFBOARD, 0.0) is Result.ACCEPTED
    assert ap.update(0.02, nav(), DT) == Actuation()  # disarmed
    ap.arm(True)
    assert ap.update(0.04, nav(), DT).thrust > 0.0
    ap.set_mode(Mode.HOLD, 0.05)
    assert ap.update(0.06, nav(), DT) == Actuation()


def closed_loop(
    ap: Autopilot,
    seconds: float,
    target: tuple[float, float],
    speed: float | None = None,
    current: tuple[float, float] = (0.0, 0.0),
) -> list[HullState]:
    """Fly offboard to `target`, streaming the setpoint as MAVSDK does."""
    s, t, out = HullState(), 0.0, []
    ap.update(0.0, nav(), DT)
    ap.arm(True)
    ap.set_position_target(*target, speed, 0.0)
    assert ap.set_mode(Mode.OFFBOARD, 0.0) is Result.ACCEPTED
    for _ in range(round(seconds / DT)):
        vn, ve = ground_velocity(s, current)
        ap.set_position_target(*target, speed, t)
        s = step(HULL, s, ap.update(t, Nav(s.n, s.e, vn, ve, s.psi, s.r), DT), DT, current=current)
        t += DT
        out.append(s)
    return out


@pytest.mark.parametrize("target", [(50.0, 0.0), (0.0, 50.0), (-40.0, -30.0)])
def test_offboard_position_control_arrives_and_stays_without_orbiting(
    target: tuple[float, float],
) -> None:
    ap = Autopilot()
    states = closed_loop(ap, 70.0, target)
    tail = states[-round(10.0 / DT) :]
    assert max(math.dist((s.n, s.e), target) for s in tail) < 2.0
    assert max(math.hypot(s.u, s.v) for s in tail) < 0.3  # stopped, not circling
    assert max(s.u for s in states) < 3.3  # cruise 3 m/s


def test_a_position_target_is_driven_at_cruise_whatever_speed_comes_with_it() -> None:
    # PX4 main's rover: the speed sent with a position is ignored (and counted here).
    ap = Autopilot(params=AutopilotParams())
    states = closed_loop(ap, 40.0, (500.0, 0.0), 2.0)
    assert states[-1].u == pytest.approx(3.0, abs=0.15)
    assert ap.speed_ignored > 0
    states = closed_loop(Autopilot(), 40.0, (500.0, 0.0))
    assert states[-1].u == pytest.approx(3.0, abs=0.15)
    # The old reading, for comparison only, flies it.
    old = Autopilot(params=AutopilotParams(offboard_contract="feed_forward"))
    states = closed_loop(old, 40.0, (500.0, 0.0), 2.0)
    assert states[-1].u == pytest.approx(2.0, abs=0.15)
    assert old.speed_ignored == 0


def mission_world(current: float = 0.0, seed: int = 1) -> World:
    w = build_world(SimOptions(current_m_s=current, current_to_deg=90.0, seed=seed))
    w.advance(DT)
    return w


def item(seq: int, command: int, n: float = 0.0, e: float = 0.0, p2: float = 0.0) -> MissionItem:
    return MissionItem(seq, 6, command, 0.0, p2, 0.0, 0.0, 0, 0, 0.0, n=n, e=e)


def test_mission_honours_do_change_speed_reports_progress_and_holds_at_the_end() -> None:
    w = mission_world()
    ap = w.autopilot
    ap.set_mission([item(0, 178, p2=2.0), item(1, 16, 80.0, 0.0), item(2, 16, 80.0, 40.0)])
    ap.arm(True)
    assert ap.start_mission(w.t) is Result.ACCEPTED
    speeds, events = [], []
    while ap.mode is Mode.MISSION and w.t < 150.0:
        w.advance(DT)
        events += ap.events
        ap.events.clear()
        if 30.0 < w.state.n < 60.0 and abs(w.state.e) < 1.0:
            speeds.append(w.state.u)
    assert ap.mode is Mode.HOLD
    assert ap.mission_finished
    assert sum(speeds) / len(speeds) == pytest.approx(2.0, abs=0.15)
    assert [seq for kind, seq in events if kind == "reached"] == [1, 2]
    # Inside the 2 m acceptance radius by its own (noisy, ~0.3 m) estimate.
    assert math.dist((w.state.n, w.state.e), (80.0, 40.0)) < 3.0


def test_mission_baseline_holds_the_lookahead_offset_in_a_cross_current() -> None:
    # A lookahead follower with no current compensation settles about L·v_c/U off the line.
    w = mission_world(current=0.5, seed=2)
    ap = w.autopilot
    ap.set_mission([item(0, 16, 150.0, 0.0)])
    ap.arm(True)
    ap.start_mission(w.t)
    offsets = []
    while ap.mode is Mode.MISSION and w.t < 100.0:
        w.advance(DT)
        xte, along = geo.cross_track((0.0, 0.0), (150.0, 0.0), (w.state.n, w.state.e))
        if 40.0 < along < 130.0:
            offsets.append(xte)
    mean = sum(offsets) / len(offsets)
    # L = 3 m at 3 m/s: 3 × 0.5 / 3 = 0.5 m, downstream (right); the GPS random walk the
    # autopilot follows moves the mean by a few tenths.
    assert 0.2 < mean < 1.0
    assert max(abs(x) for x in offsets) < 1.5
