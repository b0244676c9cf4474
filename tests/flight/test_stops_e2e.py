"""Every stop, end to end: Flight with the real MAVSDK against the simulated boat (issue 28).

Safety commands pre-empt a resume or a hold still entering OFFBOARD; the operator's start,
resume and hold do not act on a stale fix; SIGTERM's abort and a plain abort leave a pilot's
MISSION alone, with and without a paused mission of ours.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from companiond.boat.flight import Flight
from companiond.vehicle import VehicleError
from companiond.vehicle.px4_mission import mission_items
from tests.flight.test_e2e import _until, _wps
from tests.flight.test_failsafe_e2e import _flying, _settings
from tests.support.sim import sim_process


async def test_an_abort_pre_empts_a_resume_still_entering_offboard(tmp_path: Path) -> None:
    # Fails on e5a0e61: the abort waited behind the resume's lock (up to ~4.5 s).
    async with sim_process(seed=21) as sim, Flight(_settings(sim, tmp_path / "logs")) as flight:
        await _flying(flight)
        await flight.pause()  # station keeping, still OFFBOARD
        await asyncio.sleep(0.5)
        await flight.vehicle.hold()  # as a failsafe's HOLD would leave it
        await _until(lambda: flight.vehicle.flight_mode == "HOLD", 5, "HOLD")
        await sim.refuse_modes({"OFFBOARD"}, result="NONE")  # PX4 never answers
        resume = asyncio.create_task(flight.resume())
        await asyncio.sleep(1.5)  # streaming, then waiting for OFFBOARD
        assert not resume.done()
        await flight.abort()
        assert resume.done()
        assert resume.cancelled()
        await sim.refuse_modes(set())
        await asyncio.sleep(1.0)
        assert flight.snapshot().status.mission_state == "aborted"
        assert (await sim.status())["mode"] != "OFFBOARD"


async def test_hold_on_a_stale_fix_holds_without_entering_offboard(tmp_path: Path) -> None:
    # Fails on e5a0e61: `hold` entered OFFBOARD to keep station towards a stale position.
    async with sim_process(seed=22) as sim, Flight(_settings(sim, tmp_path / "logs")) as flight:
        await _flying(flight)
        await sim.freeze_gps(True)
        await _until(lambda: flight.snapshot().status.mission_state == "paused", 5, "the pause")
        await _until(lambda: flight.vehicle.flight_mode == "HOLD", 5, "HOLD")
        result = await flight.hold()
        assert result["station_keeping"] is False
        assert "old" in result["note"]
        await asyncio.sleep(1.5)
        assert flight.vehicle.flight_mode == "HOLD"
        with pytest.raises(VehicleError, match="cannot resume: the position is"):
            await flight.resume()
        await sim.freeze_gps(False)
        await asyncio.sleep(1.0)
        await flight.resume()  # good again: it flies on
        await asyncio.sleep(1.0)
        assert flight.snapshot().status.mission_state == "running"
        await flight.abort()


@pytest.mark.parametrize("paused_mission", [False, True])
async def test_abort_and_stop_leave_a_pilots_mission_in_mission(
    tmp_path: Path, paused_mission: bool
) -> None:
    async with sim_process(seed=23) as sim, Flight(_settings(sim, tmp_path / "logs")) as flight:
        if paused_mission:
            await _flying(flight)
            await flight.pause()
            await asyncio.sleep(0.5)
        # A ground station uploads a mission of its own and flies it.
        items = mission_items(_wps((0.0, 0.0), (0.0, 300.0)), 2.0, 3.0)
        await flight.vehicle._mav(flight.vehicle._mission.upload_mission(items))
        assert await sim.pilot_mode("MISSION")
        await _until(lambda: flight.vehicle.flight_mode == "MISSION", 5, "MISSION")
        await asyncio.sleep(0.5)
        flight.loop.set_stopping()  # what SIGTERM does first
        if paused_mission:
            await flight.abort()  # and then, with a mission of ours
        await asyncio.sleep(1.5)
        assert flight.vehicle.flight_mode == "MISSION"
        assert (await sim.status())["mode"] == "MISSION"


async def test_an_abort_after_a_failsafe_pause_says_it_was_aborted(tmp_path: Path) -> None:
    # Fails before: the state kept `interrupted: position_stale ...`, so the dashboard read
    # "aborted (position_stale ...)" for the operator's abort.
    async with sim_process(seed=24) as sim, Flight(_settings(sim, tmp_path / "logs")) as flight:
        await _flying(flight)
        await sim.freeze_gps(True)
        await _until(lambda: flight.snapshot().status.mission_state == "paused", 5, "the pause")
        assert "position" in (flight.snapshot().status.interrupted or "")
        await sim.freeze_gps(False)
        await flight.abort()
        snap = flight.snapshot()
        assert (snap.status.mission_state, snap.status.interrupted) == ("aborted", "mission.abort")
