"""The sim's MAVLink protocol, checked message by message with a pymavlink ground station."""

from __future__ import annotations

import asyncio
import math
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from companiond import geo
from tests.sim.gcs import Gcs, sim_and_gcs

ACCEPTED = mavlink2.MAV_RESULT_ACCEPTED
OFFBOARD = (129.0, 6.0, 0.0)  # base mode (custom + armed), main, sub: as MAVSDK sends it


async def test_heartbeat_identifies_a_px4_boat_in_hold() -> None:
    async with sim_and_gcs() as (_, gcs):
        hb = await gcs.recv("HEARTBEAT")
        assert hb.get_srcSystem() == 1
        assert hb.get_srcComponent() == 1
        assert hb.type == mavlink2.MAV_TYPE_SURFACE_BOAT
        assert hb.autopilot == mavlink2.MAV_AUTOPILOT_PX4
        assert hb.base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert not hb.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        assert hb.custom_mode == 4 << 16 | 3 << 24
        assert hb.get_msgbuf()[0] == 0xFD  # MAVLink 2
        status = await gcs.recv("SYS_STATUS")
        gps = mavlink2.MAV_SYS_STATUS_SENSOR_GPS
        assert status.onboard_control_sensors_present & gps
        assert status.onboard_control_sensors_health & gps


async def test_unknown_command_gets_unsupported_and_arm_gets_accepted() -> None:
    async with sim_and_gcs() as (boat, gcs):
        ack = await gcs.command(31010)  # MAV_CMD_USER_1
        assert ack.result == mavlink2.MAV_RESULT_UNSUPPORTED
        assert ack.target_system == 255
        ack = await gcs.command(mavlink2.MAV_CMD_NAV_TAKEOFF)
        assert ack.result == mavlink2.MAV_RESULT_UNSUPPORTED
        ack = await gcs.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        assert ack.result == ACCEPTED
        assert boat.truth().armed
        hb = await gcs.recv("HEARTBEAT")
        assert hb.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        ack = await gcs.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, math.nan)
        assert ack.result == mavlink2.MAV_RESULT_DENIED
        # A mode PX4 has but the sim does not fly (RTL).
        ack = await gcs.command(mavlink2.MAV_CMD_DO_SET_MODE, 1.0, 4.0, 5.0)
        assert ack.result == mavlink2.MAV_RESULT_UNSUPPORTED
        # An integer parameter that is NaN is refused, and still acknowledged.
        for command in (
            mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
            mavlink2.MAV_CMD_REQUEST_MESSAGE,
            mavlink2.MAV_CMD_DO_SET_MISSION_CURRENT,
        ):
            ack = await gcs.command(command, math.nan, 1e5)
            assert ack.result == mavlink2.MAV_RESULT_DENIED


async def test_offboard_refused_without_setpoints_and_nan_setpoints_never_move_it() -> None:
    async with sim_and_gcs() as (boat, gcs):
        assert (await gcs.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)).result == ACCEPTED
        ack = await gcs.command(mavlink2.MAV_CMD_DO_SET_MODE, *OFFBOARD)
        assert ack.result == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
        for _ in range(10):
            gcs.setpoint_local(math.nan, 20.0)
            gcs.setpoint_local(20.0, 0.0, frame=mavlink2.MAV_FRAME_BODY_NED)
            await asyncio.sleep(0.05)
        ack = await gcs.command(mavlink2.MAV_CMD_DO_SET_MODE, *OFFBOARD)
        assert ack.result == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
        assert boat.mavlink is not None
        assert boat.mavlink.rejected >= 20
        truth = boat.truth()
        assert truth.mode == "HOLD"
        assert math.hypot(truth.n, truth.e) < 0.01
        assert truth.thrust == 0.0


async def test_offboard_drives_toward_a_setpoint_and_holds_when_they_stop() -> None:
    async with sim_and_gcs() as (boat, gcs):
        await gcs.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        gcs.setpoint_local(0.0, 30.0)
        assert (await gcs.command(mavlink2.MAV_CMD_DO_SET_MODE, *OFFBOARD)).result == ACCEPTED
        for _ in range(40):  # 2 s at 20 Hz
            gcs.setpoint_local(0.0, 30.0)
            await asyncio.sleep(0.05)
        assert boat.truth().mode == "OFFBOARD"
        assert boat.truth().thrust > 0.0
        # Setpoints stop: HOLD after COM_OF_LOSS_T (1 s), and the engine stops.
        await asyncio.sleep(1.3)
        assert boat.truth().mode == "HOLD"
        await asyncio.sleep(1.5)  # the impeller spins down (0.4 s lag)
        assert boat.truth().thrust < 5.0


async def test_velocity_setpoint_sets_the_speed() -> None:
    async with sim_and_gcs(gps_sigma_m=0.0) as (boat, gcs):
        await gcs.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        velocity_only = 0b110111000111  # ignore position, acceleration, yaw
        gcs.setpoint_local(0.0, 0.0, type_mask=velocity_only, vx=1.5)
        assert (await gcs.command(mavlink2.MAV_CMD_DO_SET_MODE, *OFFBOARD)).result == ACCEPTED
        for _ in range(120):  # 6 s
            gcs.setpoint_local(0.0, 0.0, type_mask=velocity_only, vx=1.5)
            await asyncio.sleep(0.05)
        assert abs(boat.truth().u - 1.5) < 0.2


async def test_requested_messages_and_intervals() -> None:
    async with sim_and_gcs(origin=(47.5, 8.5)) as (_, gcs):
        ack = await gcs.command(
            mavlink2.MAV_CMD_REQUEST_MESSAGE, mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN
        )
        assert ack.result == ACCEPTED
        origin = await gcs.recv("GPS_GLOBAL_ORIGIN")
        assert (origin.latitude, origin.longitude) == (475000000, 85000000)
        ack = await gcs.command(
            mavlink2.MAV_CMD_REQUEST_MESSAGE, mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION
        )
        assert ack.result == ACCEPTED
        version = await gcs.recv("AUTOPILOT_VERSION")
        assert version.capabilities & mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_INT
        ack = await gcs.command(mavlink2.MAV_CMD_REQUEST_MESSAGE, 12345.0)
        assert ack.result == mavlink2.MAV_RESULT_UNSUPPORTED
        # Turn ATTITUDE off, then to 20 Hz.
        attitude = mavlink2.MAVLINK_MSG_ID_ATTITUDE
        ack = await gcs.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, attitude, -1.0)
        assert ack.result == ACCEPTED
        await gcs.drain(0.3)
        assert not [m for m in await gcs.drain(1.0) if m.get_type() == "ATTITUDE"]
        await gcs.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, attitude, 50_000.0)
        got = [m for m in await gcs.drain(1.0) if m.get_type() == "ATTITUDE"]
        assert len(got) >= 12  # ~20 in a second; generous for a loaded machine


async def test_link_loss_silences_both_directions() -> None:
    async with sim_and_gcs() as (boat, gcs):
        boat.set_link(False)
        await gcs.drain(0.1)
        assert await gcs.drain(1.0) == []
        gcs.command_long(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        await asyncio.sleep(0.2)
        assert not boat.truth().armed
        boat.set_link(True)
        assert await gcs.recv("HEARTBEAT") is not None


async def upload(gcs: Gcs, items: list[tuple[int, int, float, float, float]]) -> Any:
    """Upload (frame, command, param2, lat, lon) items by the MISSION_INT protocol."""
    gcs.mav.mission_count_send(1, 1, len(items), 0)
    for _ in items:
        req = await gcs.recv("MISSION_REQUEST_INT")
        assert req is not None
        frame, command, p2, lat, lon = items[req.seq]
        gcs.mav.mission_item_int_send(
            1, 1, req.seq, frame, command, 0, 1, 0.0, p2, 0.0, 0.0, round(lat * 1e7),
            round(lon * 1e7), 0.0, 0,
        )  # fmt: skip
    return await gcs.recv("MISSION_ACK")


async def test_mission_upload_refuses_bad_coordinates_and_runs_a_good_one() -> None:
    async with sim_and_gcs(gps_sigma_m=0.0) as (boat, gcs):
        o = geo.Origin(34.05, -81.21)
        bad = [(6, 16, 0.0, 95.0, -81.21)]
        ack = await upload(gcs, bad)
        assert ack.type == mavlink2.MAV_MISSION_INVALID_PARAM5_X
        assert boat.world.autopilot.mission == []
        ack = await gcs.command(mavlink2.MAV_CMD_MISSION_START)
        assert ack.result == mavlink2.MAV_RESULT_DENIED  # nothing to fly
        good = [(2, 178, 2.5, 0.0, 0.0), (6, 16, 0.0, *o.to_geodetic(12.0, 0.0))]
        ack = await upload(gcs, good)
        assert ack.type == mavlink2.MAV_MISSION_ACCEPTED
        mission = boat.world.autopilot.mission
        assert [it.command for it in mission] == [178, 16]
        assert math.isclose(mission[1].n, 12.0, abs_tol=0.05)
        # Download it back.
        gcs.mav.mission_request_list_send(1, 1, 0)
        count = await gcs.recv("MISSION_COUNT")
        assert count.count == 2
        gcs.mav.mission_request_int_send(1, 1, 1, 0)
        item = await gcs.recv("MISSION_ITEM_INT")
        assert item.command == 16
        # Arm and fly it: MISSION_ITEM_REACHED for the waypoint, then HOLD.
        await gcs.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        ack = await gcs.command(mavlink2.MAV_CMD_DO_SET_MODE, 129.0, 4.0, 4.0)
        assert ack.result == ACCEPTED
        reached = await gcs.recv("MISSION_ITEM_REACHED", timeout_s=25.0, seq=1)
        assert reached is not None
        await asyncio.sleep(0.1)
        assert boat.truth().mode == "HOLD"
        current = await gcs.recv("MISSION_CURRENT")
        assert current.mission_state == mavlink2.MISSION_STATE_COMPLETE
        # Clear all.
        gcs.mav.mission_clear_all_send(1, 1, 0)
        ack = await gcs.recv("MISSION_ACK")
        assert ack.type == mavlink2.MAV_MISSION_ACCEPTED
        assert boat.world.autopilot.mission == []


async def test_reposition_drives_there_in_hold() -> None:
    async with sim_and_gcs(gps_sigma_m=0.0) as (boat, gcs):
        lat, lon = geo.Origin(34.05, -81.21).to_geodetic(10.0, 3.0)
        await gcs.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        gcs.mav.command_int_send(
            1, 1, mavlink2.MAV_FRAME_GLOBAL_INT, mavlink2.MAV_CMD_DO_REPOSITION, 0, 0,
            -1.0, 0.0, 0.0, math.nan, round(lat * 1e7), round(lon * 1e7), 0.0,
        )  # fmt: skip
        ack = await gcs.recv("COMMAND_ACK", command=mavlink2.MAV_CMD_DO_REPOSITION)
        assert ack.result == ACCEPTED
        await asyncio.sleep(3.0)
        truth = boat.truth()
        assert truth.mode == "HOLD"
        assert math.dist((truth.n, truth.e), (10.0, 3.0)) < math.hypot(10.0, 3.0) - 1.0
        assert truth.thrust > 0.0
