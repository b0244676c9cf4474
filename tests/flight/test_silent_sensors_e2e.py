"""Sensors that stop, end to end: the sim's sounder or battery report goes silent mid-leg
while everything else talks on (issue 28, point 7), with the real MAVSDK and Flight.

docs/failsafe.md: `sounder_silent` (min_depth_m set) holds after `depth_delay_s`;
`battery_silent` (battery_reserve set) asks for `battery_action` (RTL, which the sim refuses:
a HOLD) once the report has stopped for 10 s. A mission paused by either never resumes by
itself.
"""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

from companiond.boat.flight import Flight
from tests.flight.test_e2e import _truth_mode_after, _until
from tests.flight.test_failsafe_e2e import _flying, _settings
from tests.support.sim import sim_process


async def test_a_sounder_that_stops_holds_while_min_depth_is_set(tmp_path: Path) -> None:
    async with sim_process(seed=41) as sim:
        settings = _settings(sim, tmp_path / "logs", failsafe={"min_depth_m": 1.5})
        async with Flight(settings) as flight:
            await _flying(flight)
            assert flight.snapshot().failsafe_dict()["action"] == "continue"
            silenced_at = time.time()
            await sim.silence(sounder=True)
            await _until(lambda: flight.snapshot().status.mission_state == "paused", 8, "the pause")
            assert (flight.snapshot().status.interrupted or "").startswith("sounder_silent")
            await _until(lambda: flight.vehicle.flight_mode == "HOLD", 5, "HOLD")
            await _until(
                lambda: _truth_mode_after(sim, silenced_at, "HOLD") is not None, 3, "HOLD (truth)"
            )
            # Still silent: the state says why, though the daemon commands nothing now.
            await asyncio.sleep(1.0)
            fs = flight.snapshot().failsafe_dict()
            assert fs["action"] == "hold", fs
            assert fs["reason"].startswith("sounder_silent: no depth from the sounder"), fs
            await sim.silence(sounder=False)
            await _until(
                lambda: flight.snapshot().failsafe_dict()["action"] == "continue", 8, "the clear"
            )
            await asyncio.sleep(1.0)
            assert flight.snapshot().status.mission_state == "paused"  # a person resumes it
            assert flight.vehicle.flight_mode == "HOLD"
            await flight.resume()
            await asyncio.sleep(1.0)
            assert flight.snapshot().status.mission_state == "running"
            await flight.abort()


async def test_a_silent_sounder_is_no_condition_without_min_depth(tmp_path: Path) -> None:
    async with sim_process(seed=42) as sim, Flight(_settings(sim, tmp_path / "logs")) as flight:
        await _flying(flight)
        await sim.silence(sounder=True)
        await asyncio.sleep(3.0)
        snap = flight.snapshot()
        assert snap.status.mission_state == "running"
        assert snap.failsafe_dict()["action"] == "continue"
        await flight.abort()


async def test_a_battery_report_that_stops_asks_for_rtl_and_holds(tmp_path: Path) -> None:
    async with sim_process(seed=43) as sim:
        settings = _settings(sim, tmp_path / "logs", failsafe={"battery_delay_s": 1.0})
        async with Flight(settings) as flight:
            await _flying(flight)
            assert flight.snapshot().vehicle.battery_remaining is not None  # type: ignore[union-attr]
            silenced_at = time.time()
            await sim.silence(battery=True)
            # 10 s without a report, then battery_delay_s; the sim has no RTL: a HOLD.
            await _until(
                lambda: flight.snapshot().status.mission_state == "paused", 16, "the pause"
            )
            assert time.time() - silenced_at > 10.0
            assert (flight.snapshot().status.interrupted or "").startswith("battery_silent")
            await _until(lambda: flight.vehicle.flight_mode == "HOLD", 8, "HOLD")
            await _until(
                lambda: _truth_mode_after(sim, silenced_at, "HOLD") is not None, 3, "HOLD (truth)"
            )
            await sim.silence(battery=False)
