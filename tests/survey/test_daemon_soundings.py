"""The daemon over MQTT: `mission.start` with `refly`, and the retained `soundings` topic."""

from __future__ import annotations

import asyncio
import contextlib
import json
from pathlib import Path
from typing import Any

from companiond import geo
from companiond.boat.daemon import Daemon
from companiond.boat.notify import Notifier
from companiond.config import load_settings
from tests.daemon.broker import MQTT_PROTOCOL, collector, running_broker
from tests.support.sim import sim_process

P = "companiond/e2e"
ORIGIN = geo.Origin(34.05, -81.21)  # the sim's default start


def _point(north: float, east: float) -> dict[str, float]:
    lat, lon = ORIGIN.to_geodetic(north, east)
    return {"lat": lat, "lon": lon}


async def test_refly_is_taken_and_the_soundings_summary_is_published(tmp_path: Path) -> None:
    async with sim_process(no_gusts=True, seed=3) as sim, running_broker(tmp_path) as broker:
        settings = load_settings(
            None,
            vehicle={"connection": sim.mavsdk_url, "connect_timeout_s": 15.0},
            sensors=[{"name": "sim", "port": sim.pty_path, "baudrate": 115200}],
            mqtt={"port": broker.port, "protocol": MQTT_PROTOCOL, "vehicle_id": "e2e"},
            recorder={"dir": str(tmp_path / "logs")},
            control={"mode": "off"},
            # No holiday is big enough to re-fly: the mission ends as it would without.
            survey={"publish_interval_s": 1.0, "min_holiday_m2": 1e6},
        )
        daemon = Daemon(settings, notifier=Notifier(env={}))
        task = asyncio.create_task(daemon.run())
        try:
            async with collector(broker.port, [f"{P}/#"]) as sub:
                await sub.wait_for(f"{P}/telemetry", within_s=40)  # the vehicle is up
                body = {
                    "id": "r1", "command": "mission.start", "refly": True,
                    "mission": {"waypoints": [_point(0, 0), _point(25, 0)]},
                }  # fmt: skip
                await sub.client.publish(f"{P}/cmd", json.dumps(body).encode(), qos=1)
                (result,) = await sub.wait_for(f"{P}/cmd/result", within_s=30)
                assert json.loads(result.payload)["ok"] is True

                def summary(m: Any) -> bool:
                    doc = json.loads(m.payload)
                    return bool(doc["mission"]) and doc["soundings"] > 3 and doc["covered"]

                msgs = await sub.wait_for(f"{P}/soundings", within_s=60, where=summary)
                doc = json.loads(msgs[-1].payload)
                assert doc["refly"] is True
                assert doc["depth_m"] > 1.0
                assert 0.0 < doc["covered"] <= 1.0
                await sub.wait_for(
                    f"{P}/state", within_s=60,
                    where=lambda m: json.loads(m.payload)["mission"]["state"] == "done",
                )  # fmt: skip
            # Retained: a dashboard that comes later gets the summary at once.
            async with collector(broker.port, [f"{P}/soundings"]) as late:
                (kept,) = await late.wait_for(f"{P}/soundings", within_s=10)
                assert kept.retain
                assert json.loads(kept.payload)["mission"] == doc["mission"]
            daemon.stop()
            assert await asyncio.wait_for(task, 15) == 0
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
