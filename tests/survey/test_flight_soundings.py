"""The daemon's Flight, real MAVSDK and the simulated boat: every depth reading is logged."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from shapely.geometry import Point

from companiond.boat.flight import Flight
from companiond.config import Settings, load_settings
from companiond.geo import Origin
from companiond.samplelog import read_records
from companiond.survey.soundings import load
from tests.support.sim import SimProcess, sim_process

SIM_ORIGIN = Origin(34.05, -81.21)


def _settings(sim: SimProcess, tmp_path: Path, **extra: Any) -> Settings:
    """The daemon on the sim, control off, no MQTT, logs under `tmp_path`."""
    return load_settings(
        None,
        vehicle={"connection": sim.mavsdk_url, "connect_timeout_s": 15.0},
        sensors=[{"name": "sim", "port": sim.pty_path, "baudrate": 38400}],
        recorder={"dir": str(tmp_path / "logs")},
        control={"mode": "off"},
        mqtt={"enabled": False},
        **extra,
    )


async def test_a_flown_mission_logs_its_soundings_and_sweeps_its_corridor(tmp_path: Path) -> None:
    async with sim_process(seed=3) as sim:
        settings = _settings(sim, tmp_path, survey={"publish_interval_s": 1.0})
        async with Flight(settings) as flight:
            wps = [SIM_ORIGIN.to_geodetic(n, e) for n, e in ((0, 0), (30, 0), (30, 10))]
            await flight.start_mission(flight.build_mission(wps), refly=False)
            await flight.wait_mission_end(timeout_s=90)
            summary = await flight.survey.update()
            assert flight.recorder is not None
    assert summary["mission"] is not None
    assert summary["soundings"] >= 10
    assert summary["covered"] is not None
    assert summary["covered"] > 0.0
    assert summary["depth_m"] is not None
    assert summary["depth_m"] > 1.0
    recs = list(read_records([tmp_path / "logs"]))
    sounding = [r for r in recs if r.get("type") == "sounding"]
    # The sim's sounder sends DPT and DBT for each ping: both are kept in the log.
    assert {r["sentence"] for r in sounding} == {"DPT", "DBT"}
    s = load([tmp_path / "logs"])  # one per ping, georeferenced on the flown track
    assert len(s) == sum(r["sentence"] == "DPT" for r in sounding)
    assert s.accepted.sum() >= 5


async def test_the_refly_is_planned_inside_the_missions_fence(tmp_path: Path) -> None:
    # Without it the re-fly planned on a corridor that reached the shore (session 9).
    fence = [SIM_ORIGIN.to_geodetic(n, e) for n, e in ((-20, -20), (-20, 40), (60, 40), (60, -20))]
    async with sim_process(seed=3) as sim:
        settings = _settings(sim, tmp_path, mission={"geofence": fence})
        async with Flight(settings) as flight:
            wps = [SIM_ORIGIN.to_geodetic(n, e) for n, e in ((0, 0), (30, 0), (30, 10))]
            mission = flight.build_mission(wps)
            await flight.start_mission(mission, refly=True)
            water = flight.survey.water
            await flight.abort()
    assert water is not None
    assert water.area == pytest.approx(80.0 * 60.0, rel=0.01)
    for n, e, inside in ((0, 0, True), (55, 35, True), (65, 0, False), (0, -25, False)):
        mn, me = mission.origin.to_ned(*SIM_ORIGIN.to_geodetic(n, e))
        assert water.contains(Point(me, mn)) is inside, (n, e)
