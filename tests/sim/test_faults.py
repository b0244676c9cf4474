"""The sim's live faults, in-process, seen from a pymavlink ground station."""

from __future__ import annotations

import asyncio
import math
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from companiond import geo
from companiond.sim.autopilot import Mode, Result
from companiond.sim.runner import SimBoat, SimOptions, build_world
from companiond.sim.world import World
from tests.sim.gcs import Gcs, sim_and_gcs
from tests.sim.test_nmea import parse, read_lines
from tests.support.net import free_udp_port

ARM = mavlink2.MAV_CMD_COMPONENT_ARM_DISARM
SET_MODE = mavlink2.MAV_CMD_DO_SET_MODE
GPS_BIT = mavlink2.MAV_SYS_STATUS_SENSOR_GPS
ORIGIN = geo.Origin(34.05, -81.21)


def kinds(msgs: list[Any]) -> set[str]:
    return {m.get_type() for m in msgs}


async def stream_setpoints(gcs: Gcs, n: float, e: float, seconds: float) -> None:
    """Send a local position setpoint at 10 Hz for `seconds`."""
    for _ in range(round(seconds * 10)):
        gcs.setpoint_local(n, e)
        await asyncio.sleep(0.1)


async def test_downlink_cut_silences_the_vehicle_but_commands_still_arrive() -> None:
    async with sim_and_gcs() as (boat, gcs):
        boat.set_link_directions(downlink=False, uplink=True)
        assert not boat.link_up
        await gcs.drain(0.1)
        assert await gcs.drain(1.0) == []  # no heartbeat, no telemetry, no ack
        gcs.command_long(ARM, 1.0)
        await asyncio.sleep(0.2)
        assert boat.truth().armed  # ...but the command got through
        assert boat.mavlink is not None
        assert boat.mavlink.radio.dropped_out >= 1
        boat.set_link_directions(True, True)
        assert boat.link_up
        hb = await gcs.recv("HEARTBEAT")
        assert hb is not None
        assert hb.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED


async def test_uplink_cut_keeps_telemetry_but_loses_commands_and_setpoints() -> None:
    async with sim_and_gcs() as (boat, gcs):
        boat.set_link_directions(downlink=True, uplink=False)
        boat.set_link_directions(downlink=True, uplink=False)  # idempotent
        got = kinds(await gcs.drain(1.0))
        assert {"HEARTBEAT", "GLOBAL_POSITION_INT", "SYS_STATUS"} <= got
        gcs.command_long(ARM, 1.0)
        assert await gcs.recv("COMMAND_ACK", timeout_s=0.5) is None
        assert not boat.truth().armed
        assert boat.mavlink is not None
        assert boat.mavlink.radio.dropped_in >= 1
        assert boat.status()["link"] == {"downlink": True, "uplink": False}
        boat.set_link(True)
        ack = await gcs.command(ARM, 1.0)
        assert ack.result == mavlink2.MAV_RESULT_ACCEPTED


async def test_frozen_gps_repeats_the_position_while_the_boat_drifts_on() -> None:
    async with sim_and_gcs(current_m_s=1.0, uniform_current=True, gps_sigma_m=0.0) as (
        boat,
        gcs,
    ):
        await asyncio.sleep(1.0)  # let the current get the boat going
        boat.freeze_gps(True)
        await gcs.drain(0.15)
        msgs = await gcs.drain(1.5)
        fixes = [m for m in msgs if m.get_type() == "GLOBAL_POSITION_INT"]
        local = [m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"]
        raw = [m for m in msgs if m.get_type() == "GPS_RAW_INT"]
        assert len(fixes) >= 10
        assert len(local) >= 10
        assert len(raw) >= 5
        assert len({(m.lat, m.lon, m.vx, m.vy) for m in fixes}) == 1  # ...all the same
        assert len({(m.x, m.y, m.vx) for m in local}) == 1
        assert len({(m.lat, m.lon) for m in raw}) == 1
        assert fixes[-1].time_boot_ms > fixes[0].time_boot_ms  # time goes on
        assert fixes[0].vx > 50  # the velocity held is the one at the freeze (~1 m/s north)
        status = await gcs.recv("SYS_STATUS")
        assert status.onboard_control_sensors_health & GPS_BIT  # healthy=True: still OK
        frozen_n = boat.status()["gps"]["frozen_at"][0]
        assert boat.truth().n > frozen_n + 1.0  # the boat itself went on
        # Unhealthy: the GPS health bit drops and GPS_RAW_INT shows no fix.
        boat.freeze_gps(True, healthy=False)
        await gcs.drain(0.05)  # what was sent before
        status = await gcs.recv("SYS_STATUS")
        assert status.onboard_control_sensors_present & GPS_BIT
        assert not status.onboard_control_sensors_health & GPS_BIT
        assert (await gcs.recv("GPS_RAW_INT")).fix_type == 1
        boat.freeze_gps(False)
        await gcs.drain(0.05)
        status = await gcs.recv("SYS_STATUS")
        assert status.onboard_control_sensors_health & GPS_BIT
        await gcs.drain(0.1)
        live = [m for m in await gcs.drain(0.6) if m.get_type() == "LOCAL_POSITION_NED"]
        assert live[-1].x > live[0].x + 0.2  # moving again
        assert math.isclose(live[-1].x, boat.truth().n, abs_tol=0.5)
        assert not boat.status()["gps"]["frozen"]


async def test_pilot_switches_modes_and_offboard_needs_a_setpoint_stream() -> None:
    async with sim_and_gcs() as (boat, gcs):
        assert boat.pilot_mode("POSCTL")
        hb = await gcs.recv("HEARTBEAT", custom_mode=3 << 16)
        assert hb is not None
        assert hb.base_mode & mavlink2.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        assert not boat.pilot_mode("OFFBOARD")  # nothing streaming
        assert not boat.pilot_mode("MISSION")  # no mission
        assert boat.truth().mode == "POSCTL"
        with pytest.raises(ValueError, match="ACRO"):
            boat.pilot_mode("ACRO")
        await gcs.command(ARM, 1.0)
        stream = asyncio.create_task(stream_setpoints(gcs, 20.0, 0.0, 2.0))
        await asyncio.sleep(0.5)
        assert boat.pilot_mode("OFFBOARD")
        assert boat.pilot_mode("OFFBOARD")  # idempotent
        await stream
        assert boat.truth().mode == "OFFBOARD"
        assert boat.truth().n > 0.5  # flying to the setpoint
        assert boat.pilot_mode("MANUAL")
        await asyncio.sleep(2.0)
        assert boat.truth().thrust <= 5.0  # nobody on the sticks: the jet spools down
        # A GCS can ask for POSCTL too (PX4 main mode 3).
        ack = await gcs.command(SET_MODE, 129.0, 3.0, 0.0)
        assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
        assert boat.truth().mode == "POSCTL"


async def test_refused_modes_and_arming_are_answered_as_asked_until_cleared() -> None:
    async with sim_and_gcs() as (boat, gcs):
        boat.refuse_modes({"HOLD", "MISSION"})
        boat.pilot_mode("MANUAL")
        ack = await gcs.command(SET_MODE, 129.0, 4.0, 3.0)  # HOLD
        assert ack.result == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
        ack = await gcs.command(mavlink2.MAV_CMD_MISSION_START)
        assert ack.result == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
        ack = await gcs.command(SET_MODE, 129.0, 3.0, 0.0)  # POSCTL is not refused
        assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
        boat.refuse_modes({"HOLD"}, "DENIED")
        assert (await gcs.command(SET_MODE, 129.0, 4.0, 3.0)).result == mavlink2.MAV_RESULT_DENIED
        boat.refuse_modes({"HOLD"}, "NONE")
        gcs.command_long(SET_MODE, 129.0, 4.0, 3.0)
        assert await gcs.recv("COMMAND_ACK", timeout_s=0.6) is None  # no ack at all
        assert boat.truth().mode == "POSCTL"
        status = boat.status()
        assert status["refused_modes"] == ["HOLD"]
        assert status["refusal_result"] == "NONE"
        assert status["refused"]["HOLD"] == 3
        with pytest.raises(ValueError, match="LOITER"):
            boat.refuse_modes({"LOITER"})
        with pytest.raises(ValueError, match="MAYBE"):
            boat.refuse_modes({"HOLD"}, "MAYBE")
        boat.refuse_modes(set())
        assert (await gcs.command(SET_MODE, 129.0, 4.0, 3.0)).result == mavlink2.MAV_RESULT_ACCEPTED
        assert boat.truth().mode == "HOLD"
        boat.refuse_arm(True)
        ack = await gcs.command(ARM, 1.0)
        assert ack.result == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
        assert not boat.truth().armed
        boat.refuse_arm(False)
        assert (await gcs.command(ARM, 1.0)).result == mavlink2.MAV_RESULT_ACCEPTED


async def test_a_slow_arm_is_acknowledged_late_and_a_disarm_meanwhile_cancels_it() -> None:
    async with sim_and_gcs() as (boat, gcs):
        boat.slow_arm(0.5)
        t0 = asyncio.get_running_loop().time()
        ack = await gcs.command(ARM, 1.0)
        assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
        assert asyncio.get_running_loop().time() - t0 >= 0.4
        assert boat.truth().armed
        assert (await gcs.command(ARM, 0.0)).result == mavlink2.MAV_RESULT_ACCEPTED
        gcs.command_long(ARM, 1.0)  # no answer yet: the checks are running
        await asyncio.sleep(0.1)
        assert boat.status()["arming"] is True
        assert (await gcs.command(ARM, 0.0)).result == mavlink2.MAV_RESULT_ACCEPTED
        await asyncio.sleep(0.7)
        assert not boat.truth().armed
        assert boat.status()["arming"] is False
        with pytest.raises(ValueError, match="arm delay"):
            boat.slow_arm(float("nan"))


async def test_origin_reset_moves_origin_home_and_the_local_frame_not_the_boat() -> None:
    async with sim_and_gcs(gps_sigma_m=0.0) as (boat, gcs):
        lat, lon = ORIGIN.to_geodetic(30.0, 0.0)  # a new origin 30 m north of the boat
        boat.reset_origin(lat, lon)
        ilat, ilon = round(lat * 1e7), round(lon * 1e7)
        assert await gcs.recv("GPS_GLOBAL_ORIGIN", latitude=ilat, longitude=ilon) is not None
        home = await gcs.recv("HOME_POSITION", latitude=ilat, longitude=ilon)
        assert home is not None
        assert math.isclose(home.x, 0.0, abs_tol=0.01)
        await gcs.drain(0.05)
        local = await gcs.recv("LOCAL_POSITION_NED")
        assert math.isclose(local.x, -30.0, abs_tol=0.1)  # the boat, seen from the new origin
        fix = await gcs.recv("GLOBAL_POSITION_INT")
        assert math.dist(ORIGIN.to_ned(fix.lat / 1e7, fix.lon / 1e7), (0.0, 0.0)) < 0.1
        assert abs(boat.truth().n) < 0.1  # the boat did not move
        assert boat.status()["origin"] == [lat, lon]
        # A local setpoint at (0, 0) is now 30 m north: the boat drives there.
        await gcs.command(ARM, 1.0)
        stream = asyncio.create_task(stream_setpoints(gcs, 0.0, 0.0, 3.0))
        await asyncio.sleep(0.3)
        assert (await gcs.command(SET_MODE, 129.0, 6.0, 0.0)).result == 0
        await stream
        assert boat.truth().n > 1.0
        with pytest.raises(ValueError, match="lat/lon"):
            boat.reset_origin(91.0, 0.0)


async def test_battery_is_set_live_and_drains_at_the_option_rate() -> None:
    async with sim_and_gcs(battery_drain_pct_per_min=60.0) as (boat, gcs):
        boat.set_battery(42.0)
        await gcs.drain(0.05)
        assert (await gcs.recv("SYS_STATUS")).battery_remaining in (41, 42)
        assert (await gcs.recv("BATTERY_STATUS")).battery_remaining in (40, 41, 42)
        await asyncio.sleep(2.0)
        assert 38.5 < boat.status()["battery_pct"] < 40.5  # 1 %/s
        boat.set_battery(0.0)
        await gcs.drain(0.05)
        assert (await gcs.recv("SYS_STATUS")).battery_remaining == 0
        for bad in (-1.0, 101.0, math.nan):
            with pytest.raises(ValueError, match="battery"):
                boat.set_battery(bad)
    with pytest.raises(ValueError, match="battery_drain"):
        SimOptions(battery_drain_pct_per_min=-1.0)


async def test_depth_override_and_a_shallow_patch_reach_the_sounder_and_the_truth() -> None:
    lat, lon = ORIGIN.to_geodetic(5.0, 5.0)
    options = SimOptions(
        mavlink=f"udpout:127.0.0.1:{free_udp_port()}", shallow=((lat, lon, 20.0, 1.2),)
    )
    async with SimBoat(options) as boat:
        assert math.isclose(boat.truth().depth, 1.2)  # the boat starts on the patch
        assert boat.world.bathymetry.depth(100.0, 100.0) > 1.2
        boat.set_depth(0.7)
        assert boat.truth().depth == 0.7
        assert boat.world.bathymetry.depth(500.0, -300.0) == 0.7  # everywhere
        lines = await read_lines(boat.pty_path, 2.5)
        dpt = [parse(line) for _, line in lines if b"DPT" in line]
        assert dpt, lines
        assert all(abs(m.depth + m.offset - 0.7) < 0.25 for m in dpt)
        boat.set_depth(None)
        assert math.isclose(boat.truth().depth, 1.2)
        with pytest.raises(ValueError, match="depth"):
            boat.set_depth(-3.0)
    with pytest.raises(ValueError, match="radius"):
        SimOptions(shallow=((lat, lon, 0.0, 1.0),))
    with pytest.raises(ValueError, match="lat/lon"):
        SimOptions(shallow=((95.0, lon, 10.0, 1.0),))


async def test_a_silenced_battery_report_stops_and_comes_back() -> None:
    async with sim_and_gcs() as (boat, gcs):
        boat.set_battery(42.0)
        boat.silence(battery=True)
        await gcs.drain(0.05)
        msgs = await gcs.drain(2.5)
        assert "BATTERY_STATUS" not in kinds(msgs)
        assert {"HEARTBEAT", "SYS_STATUS"} <= kinds(msgs)  # the rest goes on
        assert all(m.battery_remaining == -1 for m in msgs if m.get_type() == "SYS_STATUS")
        assert boat.status()["silenced"] == {"sounder": False, "battery": True}
        boat.silence(battery=False)
        assert (await gcs.recv("BATTERY_STATUS")).battery_remaining == 42


async def test_a_silenced_sounder_stops_its_sentences_alone() -> None:
    async with SimBoat(SimOptions(mavlink=f"udpout:127.0.0.1:{free_udp_port()}")) as boat:
        boat.silence(sounder=True)
        lines = await read_lines(boat.pty_path, 2.5)
        talkers = {line[1:6] for _, line in lines}
        assert not {b"SDDPT", b"SDDBT"} & talkers, talkers
        assert {b"WIMWV", b"VWVBW"} <= talkers  # the other instruments talk on
        boat.silence(sounder=False)
        lines = await read_lines(boat.pty_path, 2.5)
        assert any(b"DPT" in line for _, line in lines)


def test_the_fault_methods_need_a_running_sim() -> None:
    boat = SimBoat(SimOptions(mavlink=f"udpout:127.0.0.1:{free_udp_port()}"))
    with pytest.raises(RuntimeError, match="not running"):
        boat.freeze_gps(True)


def armed_in_current() -> World:
    """A headless world (faster than real time), armed in HOLD, 0.5 m/s of current east."""
    world = build_world(
        SimOptions(current_m_s=0.5, current_to_deg=90.0, uniform_current=True, gusts=False)
    )
    world.advance(0.02)
    assert world.autopilot.arm(True) == Result.ACCEPTED
    return world


def test_hold_stops_the_jet_and_the_current_carries_the_boat() -> None:
    world = armed_in_current()
    dt = 0.02
    ap = world.autopilot
    assert ap.mode is Mode.HOLD
    start = world.truth()
    max_thrust = 0.0
    for _ in range(round(120.0 / dt)):
        world.advance(dt)
        max_thrust = max(max_thrust, abs(world.state.thrust))
    end = world.truth()
    drift = math.dist((start.n, start.e), (end.n, end.e))
    print(f"HOLD drift in 0.5 m/s current over 120 s: {drift:.1f} m (east {end.e - start.e:.1f})")
    assert max_thrust == 0.0
    assert 57.0 < drift < 61.0
    assert end.e - start.e > 57.0


def test_hold_after_offboard_spools_down_then_drifts() -> None:
    world = armed_in_current()
    dt = 0.02
    ap = world.autopilot
    for _ in range(round(10.0 / dt)):  # offboard toward a point 40 m north, 10 s
        ap.set_position_target(40.0, 0.0, None, world.t)
        if ap.mode is not Mode.OFFBOARD:
            assert ap.set_mode(Mode.OFFBOARD, world.t) == Result.ACCEPTED
        world.advance(dt)
    assert ap.set_mode(Mode.HOLD, world.t) == Result.ACCEPTED
    for _ in range(round(10.0 / dt)):
        world.advance(dt)
    assert abs(world.state.thrust) < 1.0
    a = world.truth()
    for _ in range(round(20.0 / dt)):
        world.advance(dt)
    b = world.truth()
    # The jet is off: the current sets the boat east at its speed, and its own way (through
    # the water, north-west: it drove at the point with its bow into the current) only
    # decays, taking a little of the 10 m back.
    assert 7.5 < b.e - a.e < 11.0
    assert math.hypot(b.u, b.v) < math.hypot(a.u, a.v) < 1.0
