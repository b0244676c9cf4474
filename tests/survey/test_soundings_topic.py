"""The retained `soundings` topic on a real broker: published when it changes, kept retained."""

from __future__ import annotations

import asyncio
import contextlib
import json
from pathlib import Path
from typing import Any

from companiond.config import MqttConfig
from companiond.mqtt.client import MqttLink
from companiond.mqtt.periodic import Periodic
from tests.daemon.broker import collector, running_broker
from tests.daemon.fakes import FakeFlight

P = "companiond/t1"


async def test_soundings_summary_is_retained_and_sent_on_change(tmp_path: Path) -> None:
    doc: dict[str, Any] = {"soundings": 1, "covered": 0.1}
    async with running_broker(tmp_path) as broker:
        cfg = MqttConfig(host="127.0.0.1", port=broker.port, vehicle_id="t1",
                         reconnect_min_s=0.1, reconnect_max_s=0.5)  # fmt: skip
        flight = FakeFlight()
        link = MqttLink(cfg, flight, flight)
        pub = Periodic("soundings", lambda: dict(doc), 0.1)
        link.periodic.append(pub)
        task = asyncio.create_task(link.run())
        try:
            async with collector(broker.port, [f"{P}/soundings"]) as sub:
                first = await sub.wait_for(f"{P}/soundings")
                assert json.loads(first[0].payload) == {"soundings": 1, "covered": 0.1}
                await asyncio.sleep(0.5)
                assert len(sub.on(f"{P}/soundings")) == 1  # unchanged: not sent again
                doc["soundings"] = 2
                msgs = await sub.wait_for(f"{P}/soundings", count=2)
                assert json.loads(msgs[-1].payload)["soundings"] == 2
            # A subscriber that comes later gets the retained summary at once.
            async with collector(broker.port, [f"{P}/soundings"]) as late:
                (msg,) = await late.wait_for(f"{P}/soundings")
                assert msg.retain
                assert json.loads(msg.payload)["soundings"] == 2
        finally:
            await link.stop()
            with contextlib.suppress(asyncio.CancelledError, TimeoutError):
                async with asyncio.timeout(5):
                    await task
            task.cancel()
