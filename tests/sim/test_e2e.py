"""End-to-end: the real MAVSDK 4.x native binding flies the sim subprocess over loopback."""

from __future__ import annotations

import asyncio
import math
import time

from mavsdk.asyncio.plugins.offboard import PositionNedYaw

from tests.sim.mav import FlightMode, session
from tests.support.sim import sim_process


async def test_connect_health_arm_offboard_reaches_target_then_hold_on_loss() -> None:
    async with sim_process(seed=1) as sim:
        async with session(sim.mavsdk_url) as s:
            health = await s.wait_healthy()
            assert health.is_global_position_ok
            assert health.is_home_position_ok
            assert health.is_armable
            origin = await s.telemetry.get_gps_global_origin()
            assert math.isclose(origin.latitude_deg, 34.05, abs_tol=1e-6)
            await s.action.arm()
            await s.offboard.set_position_ned(PositionNedYaw(50.0, 0.0, 0.0, 0.0))
            await s.offboard.start()
            await s.wait_mode(FlightMode.OFFBOARD, 3.0)
            await s.wait_near((50.0, 0.0), 2.0, 35.0)
            # Settle, then check the true position (not only the noisy estimate).
            await asyncio.sleep(3.0)
            truth = sim.last_truth()
            assert truth is not None
            assert truth["mode"] == "OFFBOARD"
            assert truth["armed"]
            assert math.dist((truth["n"], truth["e"]), (50.0, 0.0)) < 2.0
        # Destroying MAVSDK ends its 20 Hz setpoint stream: COM_OF_LOSS_T must bite.
        stopped = time.time()
        await asyncio.sleep(3.0)
        after = [r for r in sim.truth() if r["t"] > stopped]
        hold = next(r for r in after if r["mode"] == "HOLD")
        assert hold["t"] - stopped < 1.5, sim.stderr_text()
        assert math.dist((after[-1]["n"], after[-1]["e"]), (50.0, 0.0)) < 2.5
