"""A planned pond survey flown by the simulated boat in a cross current, scored on the truth.

Real time: the sim boat flies the same ~1 km plan twice at once, control off and reactive,
for about seven minutes of wall time. Marked ``sim_flight``, and opt-in: it runs only with
``COMPANIOND_SIM_FLIGHT=1`` (``COMPANIOND_SIM_FLIGHT=1 pytest -m sim_flight``), because on a
machine loaded well past its cores the control loop stalls for seconds, the link drops and
the mission cannot finish in time (seen at load 13 on 2 cores; it passes on an idle one).
"""

from __future__ import annotations

import asyncio
import os
from pathlib import Path
from typing import Any

import pytest
from shapely.geometry import box

from companiond.analysis.evaluate import (
    missions_from_records,
    read_truth,
    swept_coverage,
    truth_track,
)
from companiond.boat.flight import Flight
from companiond.config import Settings, load_settings
from companiond.control.mission import MissionState
from companiond.coverage.export import boat_lat_lon
from companiond.coverage.plan import plan_lake
from companiond.samplelog import read_records
from tests.coverage.shapes import ORIGIN, to_lon_lat
from tests.support.sim import SimProcess, sim_process

POND = box(-40, -10, 40, 90)  # 0.8 ha around the sim's start, local (east, north) m
SPACING, SWATH, SPEED = 10.0, 12.0, 4.5  # a 12 m swath flown with 2 m overlap
SIM = {"current": 0.5, "current_to": 90.0, "uniform_current": True, "no_gusts": True, "seed": 11}


def _settings(sim: SimProcess, logs: Path, mode: str, **control: Any) -> Settings:
    return load_settings(
        None,
        vehicle={"connection": sim.mavsdk_url, "connect_timeout_s": 15.0},
        sensors=[{"name": "sim", "port": sim.pty_path, "baudrate": 38400}],
        recorder={"dir": str(logs)},
        control={"mode": mode, **control},
        mqtt={"enabled": False},
    )


async def _fly(mode: str, waypoints: list[tuple[float, float]], tmp: Path, **control: Any) -> float:
    name = mode + "".join(f"-{k}-{v}" for k, v in control.items())
    truth, logs = tmp / f"truth-{name}.jsonl", tmp / f"logs-{name}"
    async with sim_process(truth=truth, **SIM) as sim:
        async with Flight(_settings(sim, logs, mode, **control)) as flight:
            for _ in range(150):  # start once the instruments give a current estimate
                force = flight.snapshot().force
                if force is not None and force.current_valid:
                    break
                await asyncio.sleep(0.1)
            await flight.start_mission(flight.build_mission(waypoints, speed_m_s=SPEED))
            state = await flight.wait_mission_end(or_interrupted=True, timeout_s=400)
            for _ in range(3):
                if state is not MissionState.PAUSED:
                    break
                # A loaded CI machine can stall the loop past the watchdog: the boat holds
                # and the mission pauses, as on the water; the operator resumes it.
                await flight.resume()
                state = await flight.wait_mission_end(or_interrupted=True, timeout_s=400)
            assert state is MissionState.DONE
        await asyncio.sleep(1.2)  # the truth log flushes about once a second
    (mission,) = missions_from_records(read_records([logs]))
    track = truth_track(mission, read_truth(truth))
    swept, _ = swept_coverage([(track, mission.origin)], to_lon_lat(POND), SWATH)
    return swept


@pytest.mark.sim_flight
@pytest.mark.skipif(
    os.environ.get("COMPANIOND_SIM_FLIGHT") != "1",
    reason="a seven-minute real-time flight: set COMPANIOND_SIM_FLIGHT=1 to fly it",
)
@pytest.mark.timeout(600)
async def test_reactive_sweeps_the_pond_in_a_cross_current_and_beats_control_off(
    tmp_path: Path,
) -> None:
    """Control off here is the paper's baseline, `[control] off_follows_line = false`: the
    leg's end, no loop, as PX4 flies a waypoint alone. Since session 8 control off follows the
    line by default (the plain carrot less the crab measured), which is most of what reactive
    adds in a uniform current: in one run it swept 97.8 % against reactive's 98.9 %, too
    thin a margin for one real-time run to judge. Against the baseline: 92.6 % and 99.0 %, and
    92.5 % and 98.9 % in a second run."""
    plan = plan_lake(
        to_lon_lat(POND), spacing=SPACING, margin=1.0, angle=0.0,
        starts=[(ORIGIN.lat, ORIGIN.lon)], speed=SPEED, swath=SWATH,
    )  # fmt: skip
    assert plan.coverage >= 0.995  # the plan itself sweeps it all
    waypoints = boat_lat_lon(plan, 0)
    off, reactive = await asyncio.gather(
        _fly("off", waypoints, tmp_path, off_follows_line=False),
        _fly("reactive", waypoints, tmp_path),
    )
    print(
        f"swept: off (the leg's end) {100 * off:.1f}%, reactive {100 * reactive:.1f}% of the pond"
    )
    assert reactive >= 0.97
    assert reactive >= off + 0.03
