"""The sim's autopilot reads offboard setpoints as PX4 main's rover does (sim/autopilot.py)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from companiond import geo
from companiond.sim.autopilot import AutopilotParams, Mode, Result
from companiond.sim.runner import SimOptions, build_world
from companiond.sim.world import World
from tests.sim.gcs import sim_and_gcs

DT = 0.02


def world_in(current: float = 0.0, **params: Any) -> World:
    """A headless world armed in HOLD, in a uniform current to the east, no wind."""
    w = build_world(
        SimOptions(current_m_s=current, current_to_deg=90.0, uniform_current=True, gusts=False)
    )
    w.autopilot.params = replace(w.autopilot.params, **params)
    w.advance(DT)
    assert w.autopilot.arm(True) is Result.ACCEPTED
    return w


def fly(w: World, seconds: float, send: Callable[[World], object]) -> None:
    """Stream a setpoint (a callable of the world) at the step rate, in OFFBOARD."""
    for _ in range(round(seconds / DT)):
        send(w)
        if w.autopilot.mode is not Mode.OFFBOARD:
            assert w.autopilot.set_mode(Mode.OFFBOARD, w.t) is Result.ACCEPTED
        w.advance(DT)


@pytest.mark.parametrize("speed", [0.8, 1.5, 3.0])
def test_a_velocity_setpoint_is_flown_as_speed_over_ground_with_the_bow_along_it(
    speed: float,
) -> None:
    # Across a 0.5 m/s current: PX4 holds the bow on atan2(ve, vn) and |ground velocity|
    # at |v| (the course over ground is the daemon's to correct).
    w = world_in(current=0.5)
    vn, ve = speed, 0.0
    fly(w, 40.0, lambda w: w.autopilot.set_velocity_target(vn, ve, w.t))
    tr = w.truth()
    assert math.hypot(tr.vn, tr.ve) == pytest.approx(speed, rel=0.05)
    assert abs(geo.wrap_pi(tr.heading)) < math.radians(5.0)


def test_the_speed_sent_with_a_position_is_ignored_and_do_change_speed_too() -> None:
    w = world_in()
    ap = w.autopilot
    fly(w, 5.0, lambda w: ap.set_position_target(400.0, 0.0, 1.0, w.t))
    assert ap.change_speed(1.0) is Result.ACCEPTED  # the navigator's: AUTO modes only
    fly(w, 30.0, lambda w: ap.set_position_target(400.0, 0.0, 1.0, w.t))
    assert w.truth().u == pytest.approx(ap.params.cruise_speed, abs=0.15)
    assert ap.speed_ignored > 0


def test_the_old_reading_flies_the_speed_sent_with_a_position() -> None:
    w = world_in(offboard_contract="feed_forward")
    fly(w, 30.0, lambda w: w.autopilot.set_position_target(400.0, 0.0, 1.0, w.t))
    assert w.truth().u == pytest.approx(1.0, abs=0.15)


def test_a_position_target_slows_only_to_arrive() -> None:
    w = world_in()
    speeds: list[tuple[float, float]] = []

    def send(w: World) -> None:
        w.autopilot.set_position_target(60.0, 0.0, None, w.t)
        speeds.append((60.0 - w.truth().n, w.truth().u))

    fly(w, 45.0, send)
    far = [u for d, u in speeds if 15.0 < d < 30.0]
    near = [u for d, u in speeds if 0.0 < d < 2.0]
    assert min(far) > 2.8  # at RO_SPEED_LIM until the braking curve
    assert max(near) < 1.5
    assert math.dist((w.truth().n, w.truth().e), (60.0, 0.0)) < 2.0


def test_a_zero_velocity_idles_and_the_current_carries_the_boat() -> None:
    w = world_in(current=0.5)
    fly(w, 10.0, lambda w: w.autopilot.set_velocity_target(0.0, 0.0, w.t))
    a = w.truth()
    fly(w, 10.0, lambda w: w.autopilot.set_velocity_target(0.0, 0.0, w.t))
    b = w.truth()
    assert abs(b.thrust) < 1.0
    assert b.e - a.e == pytest.approx(5.0, abs=0.5)


def test_yaw_setpoints_turn_a_differential_rover_and_idle_an_ackermann_one() -> None:
    target = math.radians(90.0)
    diff = world_in(drive="differential")
    fly(diff, 20.0, lambda w: w.autopilot.set_attitude_target(target, None, w.t))
    assert abs(geo.wrap_pi(diff.truth().heading - target)) < math.radians(25.0)
    assert math.hypot(diff.truth().n, diff.truth().e) < 8.0  # turned (one jet: it creeps)
    rate = world_in(drive="differential")
    fly(rate, 2.0, lambda w: w.autopilot.set_attitude_target(None, 0.3, w.t))
    assert rate.truth().r > 0.05  # turning the way asked (one jet: not at 0.3 rad/s)
    acker = world_in()
    fly(acker, 10.0, lambda w: w.autopilot.set_attitude_target(target, None, w.t))
    assert acker.autopilot.mode is Mode.OFFBOARD  # the stream is alive, nothing is flown
    assert abs(geo.wrap_pi(acker.truth().heading)) < math.radians(2.0)
    assert not acker.autopilot.set_attitude_target(math.nan, None, acker.t)


def test_losing_the_position_estimate_is_px4s_failsafe_out_of_offboard() -> None:
    w = world_in()
    ap = w.autopilot
    fly(w, 2.0, lambda w: ap.set_velocity_target(1.0, 0.0, w.t))
    ap.lose_position(True)
    assert ap.mode is Mode.ALTCTL
    assert ap.set_mode(Mode.OFFBOARD, w.t) is Result.DENIED
    ap.lose_position(False)
    assert ap.set_mode(Mode.OFFBOARD, w.t) is Result.ACCEPTED


def test_unknown_contract_or_drive_is_refused() -> None:
    with pytest.raises(ValueError, match="offboard_contract"):
        AutopilotParams(offboard_contract="ardupilot")
    with pytest.raises(ValueError, match="drive"):
        SimOptions(drive="tank")


async def test_gps_raw_int_loses_its_fix_the_ekf_dead_reckons_then_px4_fails_safe() -> None:
    async with sim_and_gcs() as (boat, gcs):
        boat.world.autopilot.params = replace(boat.world.autopilot.params, dead_reckon_s=1.0)
        good = await gcs.recv("GPS_RAW_INT")
        assert good.fix_type == 3
        assert good.satellites_visible > 0
        assert good.h_acc > 0
        ap = boat.world.autopilot
        assert ap.arm(True) is Result.ACCEPTED
        ap.set_velocity_target(1.0, 0.0, boat.world.t)
        assert ap.set_mode(Mode.OFFBOARD, boat.world.t) is Result.ACCEPTED
        boat.set_gnss(0)  # PX4's `sensor_gps_sim stop`
        lost = await gcs.recv("GPS_RAW_INT", fix_type=0)
        assert lost is not None
        assert lost.satellites_visible == 0
        # Dead reckoning: the position goes on changing, although there is no fix.
        p1 = await gcs.recv("GLOBAL_POSITION_INT")
        for _ in range(5):
            p2 = await gcs.recv("GLOBAL_POSITION_INT")
        assert (p1.lat, p1.lon) != (p2.lat, p2.lon)
        hb = await gcs.recv("HEARTBEAT", custom_mode=Mode.ALTCTL.value, timeout_s=4.0)
        assert hb is not None  # PX4's failsafe, not a pilot
        status = await gcs.recv("SYS_STATUS")
        assert not status.onboard_control_sensors_health & mavlink2.MAV_SYS_STATUS_SENSOR_GPS
        boat.set_gnss(3, eph_m=4.0)
        back = await gcs.recv("GPS_RAW_INT", fix_type=3)
        assert back.h_acc == 4000
        with pytest.raises(ValueError, match="fix_type"):
            boat.set_gnss(9)
