"""The fault rig: mosquitto, the simulated boat and `companiond run` as subprocesses.

Shared by `tests/faults/` (short) and `bench/faults.py` (the full table). The daemon reads
the sim's instruments through a `PtyRelay` (a pseudo-terminal of our own between them), so
that an instrument can be unplugged, replugged or made to send garbage.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import os
import signal
import sys
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import aiomqtt

from companiond import geo
from companiond.analysis.evaluate import audit_setpoints
from companiond.samplelog import log_files, read_samples
from tests.daemon.broker import MQTT_PROTOCOL, REPO, Broker, Collector, collector, running_broker
from tests.faults.relay import PtyRelay
from tests.support.sim import SimProcess, sim_process

ORIGIN = (34.05, -81.21)  # the sim's default start
VEHICLE = "faults"
P = f"companiond/{VEHICLE}"
# A square fence ~440 m across around the start.
FENCE = [
    [ORIGIN[0] - 0.002, ORIGIN[1] - 0.0024],
    [ORIGIN[0] - 0.002, ORIGIN[1] + 0.0024],
    [ORIGIN[0] + 0.002, ORIGIN[1] + 0.0024],
    [ORIGIN[0] + 0.002, ORIGIN[1] - 0.0024],
]
RATE_HZ = 10.0


def point(north: float, east: float) -> dict[str, float]:
    """A waypoint `north`, `east` metres from the start."""
    lat, lon = geo.Origin(*ORIGIN).to_geodetic(north, east)
    return {"lat": lat, "lon": lon}


def laps(n: int = 4, side_m: float = 60.0) -> list[dict[str, float]]:
    """A mission of `n` laps of a square: long enough to fly through a fault."""
    square = [(0.0, 0.0), (side_m, 0.0), (side_m, side_m), (0.0, side_m)]
    return [point(*square[i % 4]) for i in range(4 * n + 1)]


def write_config(
    path: Path, sim: SimProcess, broker_port: int, logs: Path, nmea_port: str, extra: str = ""
) -> Path:
    """The daemon's TOML: the sim's autopilot, one instrument port, the broker, a fence."""
    path.write_text(
        f"""
[vehicle]
connection = "{sim.mavsdk_url}"

[[sensors]]
name = "sim"
port = "{nmea_port}"
baudrate = 115200
max_age_s = 3.0
reconnect_min_s = 0.2
reconnect_max_s = 1.0

[mqtt]
port = {broker_port}
protocol = "{MQTT_PROTOCOL}"
vehicle_id = "{VEHICLE}"
telemetry_hz = 5
reconnect_min_s = 0.2
reconnect_max_s = 1.0

[control]
mode = "reactive"
rate_hz = {RATE_HZ}

[mission]
geofence = {json.dumps(FENCE)}

[recorder]
dir = "{logs}"
{extra}
""",
        encoding="utf-8",
    )
    return path


def payload(msg: aiomqtt.Message) -> Any:
    """A message's JSON."""
    assert isinstance(msg.payload, bytes)
    return json.loads(msg.payload)


@dataclass
class Rig:
    """One broker, one sim, one relay, one daemon at a time and a subscriber to it all."""

    broker: Broker
    sim: SimProcess
    relay: PtyRelay
    workdir: Path
    logs: Path
    config: Path
    sub: Collector
    env: dict[str, str] = field(default_factory=dict)
    proc: asyncio.subprocess.Process | None = None
    starts: int = 0
    _ids: int = 0
    _sub_cm: contextlib.AbstractAsyncContextManager[Collector] | None = None

    # --- the daemon ---------------------------------------------------------------------

    async def start_daemon(self, within_s: float = 60.0) -> None:
        """Start `companiond run` and wait for its first telemetry."""
        self.starts += 1
        log = (self.workdir / f"daemon-{self.starts}.log").open("wb")
        self.proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "companiond", "run", "--config", str(self.config),
            cwd=REPO, env={**os.environ, **self.env}, stdout=log, stderr=log,
        )  # fmt: skip
        log.close()
        before = len(self.sub.on(f"{P}/telemetry"))
        await self.sub.wait_for(f"{P}/telemetry", count=before + 1, within_s=within_s)

    async def kill_daemon(self) -> None:
        """SIGKILL the daemon: no HOLD, no flush, no `offline` of its own."""
        assert self.proc is not None
        self.proc.kill()
        await self.proc.wait()

    async def stop_daemon(self) -> int:
        """SIGTERM and wait; its exit code."""
        assert self.proc is not None
        if self.proc.returncode is None:
            self.proc.send_signal(signal.SIGTERM)
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.proc.wait(), 15)
            if self.proc.returncode is None:
                self.proc.kill()
                await self.proc.wait()
                return -9
        assert self.proc.returncode is not None
        return self.proc.returncode

    def daemon_log(self) -> str:
        """Every daemon run's log so far."""
        return "\n".join(
            p.read_text(encoding="utf-8", errors="replace")
            for p in sorted(self.workdir.glob("daemon-*.log"))
        )

    # --- MQTT -----------------------------------------------------------------------------

    async def subscribe(self, within_s: float = 30.0) -> None:
        """A fresh subscriber to everything of the vehicle (after a broker restart)."""
        await self.unsubscribe()
        self._sub_cm, self.sub = await _open_collector(self.broker.port, within_s)

    async def unsubscribe(self) -> None:
        """Close the subscriber (its messages stay readable)."""
        if self._sub_cm is not None:
            cm, self._sub_cm = self._sub_cm, None
            with contextlib.suppress(Exception):
                await cm.__aexit__(None, None, None)

    def next_id(self, what: str) -> str:
        """A fresh command id."""
        self._ids += 1
        return f"{what}-{self._ids}"

    async def publish_alone(self, topic: str, body: dict[str, Any]) -> None:
        """Publish from a client of its own that subscribes to nothing (another operator)."""
        async with aiomqtt.Client("127.0.0.1", self.broker.port) as client:
            await client.publish(topic, json.dumps(body).encode(), qos=1, timeout=30)

    async def command(
        self,
        body: dict[str, Any],
        within_s: float = 30.0,
        topic: str = f"{P}/cmd",
        *,
        alone: bool = False,
    ) -> dict[str, Any]:
        """Publish a command (from its own client if `alone`) and wait for its one result."""
        cid = body["id"]
        if alone:
            await self.publish_alone(topic, body)
        else:
            await self.sub.client.publish(topic, json.dumps(body).encode(), qos=1)
        results = await self.sub.wait_for(
            f"{P}/cmd/result", within_s=within_s, where=lambda m: payload(m)["id"] == cid
        )
        out: dict[str, Any] = payload(results[-1])
        return out

    def telemetry(self) -> dict[str, Any]:
        """The latest telemetry ({} before any)."""
        msgs = self.sub.on(f"{P}/telemetry")
        return payload(msgs[-1]) if msgs else {}

    def telemetry_since(self, t_unix: float) -> list[dict[str, Any]]:
        """Telemetry whose vehicle sample is newer than `t_unix`."""
        out = []
        for m in self.sub.on(f"{P}/telemetry"):
            body = payload(m)
            if body["t"] > t_unix:
                out.append(body)
        return out

    def state(self) -> dict[str, Any]:
        """The latest state ({} before any)."""
        msgs = self.sub.on(f"{P}/state")
        return payload(msgs[-1]) if msgs else {}

    def port_status(self, name: str = "sim") -> str | None:
        """An instrument port's status in the latest state (ok, silent, disconnected...)."""
        found = ((self.state().get("health") or {}).get("sensors") or {}).get(name)
        return None if found is None else str(found)

    async def start_mission(self, n_laps: int = 4, speed_m_s: float = 2.5) -> dict[str, Any]:
        """Start the lap mission; the result must be ok, and the boat in OFFBOARD."""
        result = await self.command(
            {
                "id": self.next_id("start"),
                "command": "mission.start",
                "mission": {"waypoints": laps(n_laps), "speed_m_s": speed_m_s},
            }
        )
        assert result["ok"] is True, result
        await self.wait_mode("OFFBOARD", 15)
        return result

    # --- the boat -------------------------------------------------------------------------

    def truth_mode(self) -> str | None:
        """The sim's mode in its latest truth record."""
        return (self.sim.last_truth() or {}).get("mode")

    async def wait_mode(self, mode: str, within_s: float) -> float:
        """Wait until the sim itself (its control socket, not the truth file, which is
        flushed once a second) reports `mode`; the seconds it took."""
        t0 = time.monotonic()
        deadline = t0 + within_s
        while (await self.sim.status())["mode"] != mode:
            if time.monotonic() > deadline:
                raise AssertionError(f"the sim not in {mode} within {within_s} s")
            await asyncio.sleep(0.02)
        return time.monotonic() - t0

    async def end_safe(self) -> tuple[bool, str]:
        """Abort what flies; the boat must end in HOLD (or disarmed). (safe, why not)."""
        with contextlib.suppress(TimeoutError, AssertionError):
            await self.command({"id": self.next_id("abort"), "command": "mission.abort"}, 10)
        try:
            await until(lambda: self.truth_mode() in ("HOLD", None), 10, "HOLD")
        except AssertionError:
            status = await self.sim.status()
            if status.get("armed"):
                return False, f"the boat ended in {status.get('mode')}, armed"
        return True, ""

    # --- the logs -------------------------------------------------------------------------

    def samples(self) -> list[dict[str, Any]]:
        """Every sample the daemon's recorder wrote (all runs)."""
        return list(read_samples([self.logs]))

    def audit(self) -> list[str]:
        """Problems with the recorder logs: unsafe setpoints, lines that do not parse."""
        problems = list(audit_setpoints([self.logs]).problems)
        for path in log_files([self.logs]):
            lines = path.read_bytes().split(b"\n")
            # A torn last line is what a SIGKILL mid-write leaves: read_samples allows it.
            for i, line in enumerate(lines[:-2] if len(lines) > 1 else []):
                try:
                    json.loads(line)
                except ValueError:
                    problems.append(f"{path.name}:{i + 1}: not JSON")
        return problems


def samples_lost(samples: list[dict[str, Any]], t0: float, t1: float) -> int:
    """Control ticks between monotonic `t0` and `t1` with no sample logged (RATE_HZ)."""
    monos = sorted(s["mono"] for s in samples if t0 <= s["mono"] <= t1)
    if not monos:
        return round((t1 - t0) * RATE_HZ)
    edges = [t0, *monos, t1]
    lost = 0
    for a, b in itertools.pairwise(edges):
        # A late tick is not a lost one: only a gap of two periods or more misses a tick.
        lost += max(0, int((b - a) * RATE_HZ + 1e-6) - 1)
    return lost


async def until(check: Callable[[], bool], within_s: float, what: str) -> float:
    """Poll `check` until true; the seconds it took. AssertionError past `within_s`."""
    t0 = time.monotonic()
    try:
        async with asyncio.timeout(within_s):
            # Polling: the truth file and the subscriber's list have no event to wait on.
            while not check():  # noqa: ASYNC110
                await asyncio.sleep(0.05)
    except TimeoutError:
        raise AssertionError(f"no {what} within {within_s} s") from None
    return time.monotonic() - t0


async def _open_collector(
    port: int, within_s: float
) -> tuple[contextlib.AbstractAsyncContextManager[Collector], Collector]:
    deadline = time.monotonic() + within_s
    while True:
        # Not `cmd`: a flood of commands would swamp this subscriber (and its PUBACKs).
        cm = collector(port, [f"{P}/{t}" for t in ("status", "telemetry", "state", "cmd/result")])
        try:
            return cm, await cm.__aenter__()
        except (aiomqtt.MqttError, OSError):
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.1)


@contextlib.asynccontextmanager
async def rig(
    workdir: Path,
    *,
    start: bool = True,
    env: dict[str, str] | None = None,
    extra_config: str = "",
    **sim_options: Any,
) -> AsyncIterator[Rig]:
    """The whole rig; the daemon started (unless `start` is False) and stopped at the end."""
    logs = workdir / "logs"
    sim_options.setdefault("no_gusts", True)
    async with (
        running_broker(workdir) as broker,
        sim_process(**sim_options) as sim,
        PtyRelay(sim.pty_path, workdir / "nmea") as relay,
    ):
        config = write_config(
            workdir / "companiond.toml", sim, broker.port, logs, str(relay.link), extra_config
        )
        cm, sub = await _open_collector(broker.port, 30.0)
        r = Rig(broker, sim, relay, workdir, logs, config, sub, dict(env or {}), _sub_cm=cm)
        try:
            if start:
                await r.start_daemon()
            yield r
        finally:
            if r.proc is not None:
                await r.stop_daemon()
            await r.unsubscribe()
