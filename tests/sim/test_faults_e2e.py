"""The sim subprocess's faults, switched over its control socket, seen by the real MAVSDK."""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
from typing import Any

import pytest
from mavsdk.asyncio.plugins.offboard import PositionNedYaw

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
