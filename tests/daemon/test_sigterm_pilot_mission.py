"""SIGTERM to the daemon process while a pilot flies PX4's MISSION (issue 28, Must-show):
`python -m companiond run` against the simulated boat and mosquitto; a ground station on
another link (the sim's `gcs_mission`) uploads a mission of its own, the pilot flips to
MISSION, and SIGTERM (a `systemctl restart`) must leave the boat in MISSION, with and without
a paused mission of ours.
"""

from __future__ import annotations

import asyncio
import signal
import time
from pathlib import Path

import pytest

from tests.daemon.broker import Broker, collector
from tests.daemon.test_daemon import (
    P,
    _command,
    _config,
    _json,
    _latest,
    _point,
    _until,
    daemon_process,
)
from tests.support.sim import sim_process


@pytest.mark.parametrize("paused_mission", [False, True])
async def test_sigterm_leaves_a_pilots_mission_in_mission(
    broker: Broker, tmp_path: Path, paused_mission: bool
) -> None:
    async with sim_process(no_gusts=True, seed=61 + paused_mission) as sim:
        config = _config(tmp_path / "c.toml", sim, broker.port, tmp_path / "logs")
        async with (
            daemon_process(config, {}) as proc,
            collector(broker.port, [f"{P}/#"]) as sub,
        ):
            await sub.wait_for(f"{P}/telemetry", within_s=40)
            if paused_mission:
                ok = await _command(sub, {
                    "id": "m1", "command": "mission.start",
                    "mission": {"waypoints": [_point(0, 0), _point(60, 0)], "speed_m_s": 2.0},
                })  # fmt: skip
                assert ok["ok"] is True, ok
                await _until(lambda: (sim.last_truth() or {}).get("mode") == "OFFBOARD", 10, "OFF")
                assert (await _command(sub, {"id": "p1", "command": "mission.pause"}))["ok"]
                await sub.wait_for(
                    f"{P}/state",
                    within_s=5,
                    where=lambda m: _json(m)["mission"]["state"] == "paused",
                )
            # The ground station's own mission, 80 m east; the pilot flips to MISSION.
            far = _point(0, 80)
            assert await sim.gcs_mission([(far["lat"], far["lon"])], arm=True) == 1
            assert await sim.pilot_mode("MISSION")
            await _until(
                lambda: (_latest(sub, f"{P}/telemetry") or {}).get("flight_mode") == "MISSION",
                5,
                "the daemon seeing MISSION",
            )
            await asyncio.sleep(1.0)
            t0 = time.time()
            proc.send_signal(signal.SIGTERM)
            assert await asyncio.wait_for(proc.wait(), 10) == 0
            await asyncio.sleep(1.5)  # a late HOLD would show by now
        after = [r["mode"] for r in sim.truth() if r["t"] >= t0]
        status = await sim.status()
    assert after, "no truth after the SIGTERM"
    assert set(after) == {"MISSION"}, sorted(set(after))
    assert status["mode"] == "MISSION"
    assert status["armed"] is True
    log = (tmp_path / "daemon.log").read_text(errors="replace")
    assert ": commanding HOLD" not in log, log[-2000:]  # the executor never sent one
