"""A real QGroundControl survey plan flown end to end: MQTT `mission.start` -> daemon -> sim."""

from __future__ import annotations

import json
import math
from pathlib import Path

from companiond import geo
from companiond.plans import read_plan
from tests.daemon.broker import MQTT_PROTOCOL, Broker, collector
from tests.daemon.test_daemon import P, _command, _json, _until, daemon_process
from tests.support.sim import sim_process

SURVEY = Path(__file__).resolve().parents[1] / "data" / "plans" / "mavsdk-px4-survey.plan"


def _config(path: Path, mavsdk_url: str, pty: str, broker_port: int, logs: Path) -> Path:
    path.write_text(
        f"""
[vehicle]
connection = "{mavsdk_url}"

[[sensors]]
name = "sim"
port = "{pty}"
baudrate = 115200

[mqtt]
port = {broker_port}
protocol = "{MQTT_PROTOCOL}"
vehicle_id = "e2e"
telemetry_hz = 5

[control]
mode = "reactive"

[recorder]
dir = "{logs}"
""",
        encoding="utf-8",
    )
    return path


async def test_a_qgc_survey_plan_flies_its_lanes_end_to_end(broker: Broker, tmp_path: Path) -> None:
    plan = json.loads(SURVEY.read_text())
    lanes = read_plan(plan).waypoints
    assert len(lanes) == 8
    # The boat starts on the first lane, heading along it (west), as if launched there.
    async with sim_process(no_gusts=True, seed=7, origin=lanes[0], heading=270.0) as sim:
        config = _config(tmp_path / "c.toml", sim.mavsdk_url, sim.pty_path, broker.port, tmp_path)
        async with daemon_process(config, {}), collector(broker.port, [f"{P}/#"]) as sub:
            await sub.wait_for(f"{P}/telemetry", within_s=40)
            ok = await _command(sub, {
                "id": "survey", "command": "mission.start",
                "mission": {"plan": plan, "speed_m_s": 4.0},
            })  # fmt: skip
            assert ok["ok"] is True, ok
            assert (ok["waypoints"], ok["legs"]) == (8, 7)
            # SET_CAMERA_MODE and the four camera-trigger distances are skipped, and said so.
            assert len(ok["notes"]) == 5
            await sub.wait_for(
                f"{P}/state",
                within_s=180,
                where=lambda m: _json(m)["mission"]["state"] in ("done", "aborted"),
            )
            state = _json(sub.on(f"{P}/state")[-1])
            assert state["mission"]["state"] == "done", state
            # The instrument counters are visible: types not read by name in the state,
            # the counts in the telemetry.
            assert state["health"]["sensor_unknown_types"] == {"sim": []}
            tel = _json(sub.on(f"{P}/telemetry")[-1])
            # The wheel's learnt scale: the sim's wheels are right, and the turns showed it.
            wheel = tel["effect_model"]["wheel_scale"]["sim"]
            assert wheel["updates"] > 0
            assert abs(wheel["estimate"] - 1.0) < 0.05
            assert state["health"]["wheel_scale"]["sim"]["factor"] == round(wheel["factor"], 2)
            counts = tel["sensors"]["sim"]
            assert counts["parsed"] > 0
            assert counts["lines"] >= counts["parsed"] + counts["unknown_sentence"]
            # The end of the mission keeps station there (in OFFBOARD) before any HOLD.
            await sub.wait_for(
                f"{P}/state",
                within_s=5,
                where=lambda m: (_json(m).get("failsafe") or {}).get("keeping") is not None,
            )
        # The daemon stopped: HOLD.
        await _until(lambda: (sim.last_truth() or {}).get("mode") == "HOLD", 10, "HOLD")
        track = [(r["lat"], r["lon"]) for r in sim.truth()]
    # The boat went by every lane end QGroundControl computed (the acceptance radius is 3 m;
    # a turn may cut a corner by a little more).
    assert track
    origin = geo.Origin(*lanes[0])
    points = [origin.to_ned(lat, lon) for lat, lon in track]
    for i, (lat, lon) in enumerate(lanes):
        n, e = origin.to_ned(lat, lon)
        closest = min(math.hypot(pn - n, pe - e) for pn, pe in points)
        assert closest < 6.0, f"lane point {i} missed by {closest:.1f} m"
