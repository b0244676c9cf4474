"""Faults on the MQTT side, with a real mosquitto: a table of what happened and how fast.

    python bench/faults.py [--flood-seconds 10]

Each fault is injected into a running MqttLink (served by the fake Flight of the tests: no
boat here; the vehicle, instrument, disk and clock faults of issue 15 are not in this
table yet). Columns: how many times it was injected, whether the link came back without a
restart, the slowest time from the end of the fault to connected again, and how many
commands sent around it got no result.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.daemon.broker import Broker, collector, running_broker  # noqa: E402
from tests.daemon.conftest import serve  # noqa: E402

P = "companiond/t1"


@dataclass
class Row:
    """One line of the table."""

    fault: str
    injected: int
    recovered: bool
    recover_s: float
    unanswered: int


async def _outage(broker: Broker, outage_s: float, times: int) -> Row:
    worst = 0.0
    unanswered = 0
    async with serve(broker.port, reconnect_min_s=0.2, reconnect_max_s=5.0) as served:
        for i in range(times):
            await broker.kill()
            await asyncio.sleep(outage_s)
            await broker.start()
            back = time.monotonic()
            try:
                async with asyncio.timeout(30):
                    while not served.link.connected:  # noqa: ASYNC110
                        await asyncio.sleep(0.01)
            except TimeoutError:
                return Row(f"broker down {outage_s:g} s", i + 1, False, float("inf"), 0)
            worst = max(worst, time.monotonic() - back)
            async with collector(broker.port, [f"{P}/cmd/result"]) as sub:
                await sub.client.publish(
                    f"{P}/cmd", json.dumps({"id": f"o{i}", "command": "ping"}).encode(), qos=1
                )
                try:
                    await sub.wait_for(f"{P}/cmd/result", within_s=10)
                except TimeoutError:
                    unanswered += 1
    return Row(f"broker down {outage_s:g} s", times, True, worst, unanswered)


async def _flood(broker: Broker, seconds: float) -> Row:
    async with serve(broker.port) as served:
        flood = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "tests.daemon.flooder", str(broker.port), P, "1000",
            str(seconds), cwd=REPO, stdout=asyncio.subprocess.PIPE,
        )  # fmt: skip
        out, _ = await flood.communicate()
        report = json.loads(out)
        ok = served.link.connected and report["twice_or_more"] == 0
    return Row(f"command flood 1000/s x {seconds:g} s", report["sent"], ok, 0.0, report["none"])


async def main(flood_s: float) -> int:
    """Inject each fault and print the table; 0 when every fault recovered, nothing lost."""
    rows: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="companiond-faults-") as d:
        async with running_broker(Path(d)) as broker:
            print("broker outages ...", flush=True)
            rows.append(await _outage(broker, 1.0, 3))
            rows.append(await _outage(broker, 10.0, 1))
            print("command flood ...", flush=True)
            rows.append(await _flood(broker, flood_s))
    print()
    print(f"{'fault':34}{'injected':>9}{'recovered':>11}{'recover s':>11}{'unanswered':>12}")
    for r in rows:
        print(
            f"{r.fault:34}{r.injected:9d}{'yes' if r.recovered else 'NO':>11}"
            f"{r.recover_s:11.2f}{r.unanswered:12d}"
        )
    ok = all(r.recovered and r.unanswered == 0 for r in rows)
    print("all recovered, nothing unanswered" if ok else "FAULTS NOT HANDLED")
    return 0 if ok else 1


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--flood-seconds", type=float, default=10.0)
    sys.exit(asyncio.run(main(parser.parse_args().flood_seconds)))
