"""The sim subprocess's faults, switched over its control socket, seen by the real MAVSDK."""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
from typing import Any

import pytest
from mavsdk.asyncio.plugins.action import ActionError, ActionResult
from mavsdk.asyncio.plugins.geofence import (
    Circle,
    FenceType,
    GeofenceAsync,
    GeofenceData,
    Point,
    Polygon,
)
from mavsdk.asyncio.plugins.offboard import OffboardError, OffboardResult, PositionNedYaw

from companiond import geo
from companiond.sim.process import SimControlError, SimProcess
from tests.sim.mav import FlightMode, Session, session
from tests.support.sim import sim_process


async def raw_request(sim: SimProcess, line: bytes) -> dict[str, Any]:
    """Send one raw line on a fresh control connection; the reply."""
    assert sim.control_path is not None
    reader, writer = await asyncio.open_unix_connection(str(sim.control_path))
    try:
        writer.write(line)
        await writer.drain()
        reply = json.loads(await asyncio.wait_for(reader.readline(), 5.0))
        assert isinstance(reply, dict)
        return reply
    finally:
        writer.close()


async def offboard_to(s: Session, n: float, e: float) -> None:
    """Arm and start offboard toward (n, e)."""
    await s.wait_healthy()
    await s.action.arm()
    await s.offboard.set_position_ned(PositionNedYaw(n, e, 0.0, 0.0))
    await s.offboard.start()
    await s.wait_mode(FlightMode.OFFBOARD, 3.0)


async def test_control_channel_refuses_bad_requests_and_the_sim_lives_on() -> None:
    async with sim_process(seed=2) as sim:
        bad = {
            b"this is not json\n": "not JSON",
            b"[1, 2]\n": "JSON object",
            b'{"op": "explode"}\n': "unknown op",
            b'{"op": 7}\n': "unknown op",
            b'{"op": "freeze_gps"}\n': "missing argument 'frozen'",
            b'{"op": "freeze_gps", "frozen": "yes"}\n': "expected bool",
            b'{"op": "set_battery", "percent": NaN}\n': "expected number",
            b'{"op": "set_battery", "percent": 150}\n': "[0, 100]",
            b'{"op": "silence", "sounder": 1}\n': "expected bool?",
            b'{"op": "gcs_mission", "waypoints": "here"}\n': "expected [[lat, lon], ...]",
            b'{"op": "gcs_mission", "waypoints": [[91, 0]]}\n': "lat/lon",
            b'{"op": "gcs_mission", "waypoints": []}\n': "at least one waypoint",
            b'{"op": "refuse_modes", "modes": "HOLD"}\n': "expected strings",
            b'{"op": "pilot_mode", "mode": "ACRO"}\n': "ACRO",
            b'{"op": "reset_origin", "lat": 95, "lon": 0}\n': "lat/lon",
        }
        for line, why in bad.items():
            reply = await raw_request(sim, line)
            assert reply["ok"] is False, (line, reply)
            assert why in reply["error"], (line, reply)
        reply = await raw_request(sim, b'{"op": "status", "id": 12}\n')
        assert reply["ok"]
        assert reply["id"] == 12
        assert reply["result"]["mode"] == "HOLD"
        reply = await raw_request(
            sim, b'{"op": "set_depth", "depth_m": "' + b"x" * 70_000 + b'"}\n'
        )
        assert reply == {"ok": False, "error": "request line too long"}
        with pytest.raises(SimControlError, match="battery"):
            await sim.set_battery(math.nan)
        with pytest.raises(SimControlError, match="ACRO"):
            await sim.pilot_mode("ACRO")
        with pytest.raises(SimControlError, match="downlink"):
            await sim.set_link_directions("off", True)  # type: ignore[arg-type]
        status = await sim.status()  # the same connection still works after refusals
        assert status["link"] == {"downlink": True, "uplink": True}
        assert status["fence"]["items"] == 0
        assert status["battery_pct"] == 100.0
        # SIGUSR1 (for humans) and the control socket agree on the link.
        os.kill(sim.pid, signal.SIGUSR1)
        await asyncio.sleep(0.2)
        assert (await sim.status())["link"] == {"downlink": False, "uplink": False}
        await sim.set_link(True)
        assert (await sim.status())["link"] == {"downlink": True, "uplink": True}
        assert sim.process.returncode is None
        assert "control request refused" in sim.stderr_text()


async def test_uplink_cut_is_seen_by_mavsdk_as_px4_falling_to_hold() -> None:
    async with sim_process(seed=3) as sim, session(sim.mavsdk_url) as s:
        await offboard_to(s, 40.0, 0.0)
        await sim.set_link_directions(downlink=True, uplink=False)
        # Telemetry keeps coming; the setpoints do not reach PX4: COM_OF_LOSS_T (1 s).
        await s.wait_mode(FlightMode.HOLD, 3.0)
        status = await sim.status()
        assert status["mode"] == "HOLD"
        assert status["setpoint_age_s"] > 1.0
        await sim.set_link(True)
        await s.offboard.set_position_ned(PositionNedYaw(40.0, 0.0, 0.0, 0.0))
        await asyncio.sleep(0.2)  # the stream again, then the switch (PX4 wants both)
        await s.offboard.start()
        await s.wait_mode(FlightMode.OFFBOARD, 3.0)


async def test_downlink_cut_leaves_px4_in_offboard_while_mavsdk_hears_nothing() -> None:
    async with sim_process(seed=4) as sim, session(sim.mavsdk_url) as s:
        await offboard_to(s, 40.0, 0.0)
        await sim.set_link_directions(downlink=False, uplink=True)

        async def next_position() -> None:
            async for _ in s.telemetry.subscribe_position():
                return

        await asyncio.sleep(0.3)
        with pytest.raises(TimeoutError):
            await asyncio.wait_for(next_position(), 1.5)
        status = await sim.status()  # MAVSDK's 20 Hz setpoints still arrive
        assert status["mode"] == "OFFBOARD"
        assert status["setpoint_age_s"] < 0.5
        await sim.set_link_directions(downlink=True, uplink=True)
        await asyncio.wait_for(next_position(), 3.0)
        assert await s.flight_mode() == FlightMode.OFFBOARD


async def test_frozen_unhealthy_gps_reaches_mavsdk_health_and_position() -> None:
    async with (
        sim_process(seed=5, current=1.0, uniform_current=True) as sim,
        session(sim.mavsdk_url) as s,
    ):
        await s.wait_healthy()
        await asyncio.sleep(1.0)
        await sim.freeze_gps(True, healthy=False)
        await sim.freeze_gps(True, healthy=False)  # idempotent

        async def unhealthy() -> None:
            async for h in s.telemetry.subscribe_health():
                if not h.is_global_position_ok:
                    return

        await asyncio.wait_for(unhealthy(), 3.0)
        first = await s.position_ned()
        await asyncio.sleep(1.0)
        assert await s.position_ned() == first  # stuck
        status = await sim.status()
        assert status["position"][0] > first[0] + 0.5  # the boat drifts on
        assert status["gps"]["frozen"]
        assert not status["gps"]["healthy"]
        await sim.freeze_gps(False)
        await s.wait_healthy(3.0)
        assert (await s.position_ned())[0] > first[0] + 0.5


async def test_refused_hold_is_an_error_for_mavsdk_offboard_stop_and_action_hold() -> None:
    async with sim_process(seed=6) as sim, session(sim.mavsdk_url) as s:
        await offboard_to(s, 30.0, 0.0)
        await sim.refuse_modes({"HOLD"})
        with pytest.raises(OffboardError) as stop:
            await s.offboard.stop()
        print("offboard.stop refused:", stop.value.result.name)
        assert stop.value.result == OffboardResult.COMMAND_DENIED
        with pytest.raises(ActionError) as hold:
            await s.action.hold()
        print("action.hold refused:", hold.value.result.name)
        assert hold.value.result == ActionResult.COMMAND_DENIED
        assert (await sim.status())["mode"] == "OFFBOARD"
        await sim.refuse_modes({"HOLD"}, "NONE")  # no ack at all: MAVSDK times out
        with pytest.raises(ActionError) as hold:
            await s.action.hold()
        assert hold.value.result == ActionResult.TIMEOUT
        await sim.refuse_modes(set())
        await s.action.hold()
        await s.wait_mode(FlightMode.HOLD, 3.0)
        await sim.refuse_arm(True)
        await s.action.disarm()
        with pytest.raises(ActionError):
            await s.action.arm()
        await sim.refuse_arm(False)
        await s.action.arm()
        refused = (await sim.status())["refused"]
        assert refused["ARM"] == 1
        assert refused["HOLD"] >= 4  # 2 answered, and MAVSDK re-sent the unanswered one


async def test_origin_reset_is_seen_by_mavsdk_origin_home_and_local_position() -> None:
    async with sim_process(seed=7, gps_sigma=0.0) as sim, session(sim.mavsdk_url) as s:
        await s.wait_healthy()
        before = await s.telemetry.get_gps_global_origin()
        assert math.isclose(before.latitude_deg, 34.05, abs_tol=1e-7)
        lat, lon = geo.Origin(34.05, -81.21).to_geodetic(0.0, 40.0)  # 40 m east
        await sim.reset_origin(lat, lon)
        after = await s.telemetry.get_gps_global_origin()
        assert math.isclose(after.latitude_deg, lat, abs_tol=1e-7)
        assert math.isclose(after.longitude_deg, lon, abs_tol=1e-7)
        await asyncio.sleep(0.3)
        n, e = await s.position_ned()
        assert math.isclose(e, -40.0, abs_tol=0.3)  # the boat, 40 m west of the new origin
        assert math.isclose(n, 0.0, abs_tol=0.3)

        async def home() -> Any:
            async for h in s.telemetry.subscribe_home():
                if math.isclose(h.longitude_deg, lon, abs_tol=1e-7):
                    return h
            return None

        assert await asyncio.wait_for(home(), 3.0) is not None
        assert (await sim.status())["origin"] == [lat, lon]


async def test_shallow_patch_option_shows_in_the_truth_log_depth() -> None:
    lat, lon = geo.Origin(34.05, -81.21).to_geodetic(0.0, 0.0)
    async with sim_process(seed=8, shallow=(lat, lon, 15.0, 1.1)) as sim:
        await asyncio.sleep(1.3)
        truth = sim.last_truth()
        assert truth is not None
        assert truth["depth"] == 1.1
        await sim.set_depth(3.3)
        assert (await sim.status())["depth_m"] == 3.3
        await asyncio.sleep(1.2)
        assert sim.truth()[-1]["depth"] == 3.3
        await sim.set_depth(None)
        assert (await sim.status())["depth_m"] == 1.1


async def test_mavsdk_geofence_upload_download_breach_hold_and_clear() -> None:
    o = geo.Origin(34.05, -81.21)

    def point(n: float, e: float) -> Point:
        lat, lon = o.to_geodetic(n, e)
        return Point(lat, lon)

    square = Polygon([point(-8, -8), point(-8, 8), point(8, 8), point(8, -8)], FenceType.INCLUSION)
    rock = Circle(point(-4.0, -4.0), 2.0, FenceType.EXCLUSION)  # off the boat's way
    async with (
        sim_process(seed=9, gps_sigma=0.0, fence_action="hold") as sim,
        session(sim.mavsdk_url) as s,
    ):
        fence = GeofenceAsync(s.system)
        await fence.upload_geofence(GeofenceData([square], [rock]))
        status = await sim.status()
        assert status["fence"] == {"items": 5, "action": "hold", "breached": False, "breaches": 0}
        back = await fence.download_geofence()
        assert len(back.polygons) == 1
        assert len(back.polygons[0].points) == 4
        assert back.polygons[0].fence_type == FenceType.INCLUSION
        assert len(back.circles) == 1
        assert math.isclose(back.circles[0].radius, 2.0)
        assert back.circles[0].fence_type == FenceType.EXCLUSION

        async def hold_text() -> str:
            async for t in s.telemetry.subscribe_status_text():
                if t.text.startswith("Geofence"):
                    return str(t.text)
            return ""

        text = asyncio.create_task(hold_text())
        await offboard_to(s, 0.0, 25.0)  # out of the square at 8 m east
        await s.wait_mode(FlightMode.HOLD, 12.0)
        assert await asyncio.wait_for(text, 2.0) == "Geofence violated: Hold"
        status = await sim.status()
        assert status["fence"]["breached"]
        assert status["fence"]["breaches"] == 1
        print(f"fence breach: HOLD at {status['position'][1]:.1f} m east (edge at 8 m)")
        # HOLD stops the jet at the edge; the boat glides on a little, outside.
        assert 7.5 < status["position"][1] < 20.0
        await fence.clear_geofence()
        status = await sim.status()
        assert status["fence"]["items"] == 0
        assert not status["fence"]["breached"]


async def test_rc_takeover_and_switch_back_seen_by_mavsdk_and_the_battery() -> None:
    async with sim_process(seed=10) as sim, session(sim.mavsdk_url) as s:
        await offboard_to(s, 30.0, 0.0)
        assert await sim.pilot_mode("POSCTL")
        await s.wait_mode(FlightMode.POSCTL, 2.0)
        # MAVSDK still streams its last setpoint (for ~3 s): the switch back is taken.
        assert await sim.pilot_mode("OFFBOARD")
        await s.wait_mode(FlightMode.OFFBOARD, 2.0)
        assert await sim.pilot_mode("MANUAL")
        await s.wait_mode(FlightMode.MANUAL, 2.0)
        await s.offboard.stop()  # ends MAVSDK's stream (the pilot is flying)
        await asyncio.sleep(0.7)
        assert not await sim.pilot_mode("OFFBOARD")  # nothing streams: PX4 says no
        assert (await sim.status())["mode"] == "HOLD"  # offboard.stop asked for HOLD
        await sim.set_battery(23.0)

        async def battery() -> float:
            async for b in s.telemetry.subscribe_battery():
                if round(b.remaining_percent) == 23:
                    return float(b.remaining_percent)
            return math.nan

        assert await asyncio.wait_for(battery(), 3.0) == 23.0
