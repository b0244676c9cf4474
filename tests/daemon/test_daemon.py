"""The daemon end to end: `python -m companiond run` against the simulated boat and mosquitto."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import shutil
import signal
import socket
import sys
import tempfile
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import aiomqtt
import pytest

from companiond import geo
from companiond.boat.daemon import Daemon
from companiond.boat.notify import Notifier
from companiond.config import load_settings
from tests.daemon.broker import MQTT_PROTOCOL, REPO, Broker, Collector, collector
from tests.support.sim import SimProcess, sim_process

ORIGIN = (34.05, -81.21)  # the sim's default start
P = "companiond/e2e"
# A square fence ~220 m across around the start.
FENCE = [
    [ORIGIN[0] - 0.001, ORIGIN[1] - 0.0012],
    [ORIGIN[0] - 0.001, ORIGIN[1] + 0.0012],
    [ORIGIN[0] + 0.001, ORIGIN[1] + 0.0012],
    [ORIGIN[0] + 0.001, ORIGIN[1] - 0.0012],
]


def _config(path: Path, sim: SimProcess | None, broker_port: int, logs: Path, **extra: str) -> Path:
    connection = sim.mavsdk_url if sim is not None else "udpin://127.0.0.1:9"
    sensors = ""
    if sim is not None:
        sensors = f'[[sensors]]\nname = "sim"\nport = "{sim.pty_path}"\nbaudrate = 115200\n'
    sensors += extra.get("sensors", "")
    vehicle_extra = extra.get("vehicle", "")
    path.write_text(
        f"""
[vehicle]
connection = "{connection}"
{vehicle_extra}
{sensors}
[mqtt]
port = {broker_port}
protocol = "{MQTT_PROTOCOL}"
vehicle_id = "e2e"
telemetry_hz = 5
reconnect_min_s = 0.2
reconnect_max_s = 1.0

[control]
mode = "reactive"

[mission]
geofence = {json.dumps(FENCE)}

[recorder]
dir = "{logs}"
""",
        encoding="utf-8",
    )
    return path


def _point(north: float, east: float) -> dict[str, float]:
    lat, lon = geo.Origin(*ORIGIN).to_geodetic(north, east)
    return {"lat": lat, "lon": lon}


def _json(msg: aiomqtt.Message) -> Any:
    assert isinstance(msg.payload, bytes)
    return json.loads(msg.payload)


@dataclass
class NotifyListener:
    """A datagram socket standing in for systemd's notify socket."""

    path: str
    sock: socket.socket
    messages: list[str] = field(default_factory=list)

    async def collect(self) -> None:
        """Receive datagrams forever."""
        loop = asyncio.get_running_loop()
        while True:
            data = await loop.sock_recv(self.sock, 4096)
            self.messages.append(data.decode())

    def lines(self) -> list[str]:
        """Every KEY=value line received so far."""
        return [line for m in self.messages for line in m.splitlines()]


@pytest.fixture
def notify_listener() -> Iterator[NotifyListener]:
    """A bound AF_UNIX datagram socket in a short temp dir (sun_path is ~108 bytes)."""
    tmp = tempfile.mkdtemp(prefix="cdn-")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.setblocking(False)
    path = os.path.join(tmp, "notify")
    sock.bind(path)
    try:
        yield NotifyListener(path, sock)
    finally:
        sock.close()
        shutil.rmtree(tmp, ignore_errors=True)


@contextlib.asynccontextmanager
async def daemon_process(
    config: Path, env: dict[str, str]
) -> AsyncIterator[asyncio.subprocess.Process]:
    """`python -m companiond run --config FILE` as a subprocess; killed if still running at exit."""
    log = (config.parent / "daemon.log").open("wb")
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "companiond", "run", "--config", str(config),
        cwd=REPO, env={**os.environ, **env}, stdout=log, stderr=log,
    )  # fmt: skip
    log.close()
    try:
        yield proc
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()


async def _until(check: Any, within_s: float, what: str) -> None:
    try:
        async with asyncio.timeout(within_s):
            # Polling: the truth file and the subscriber's list have no event to wait on.
            while not check():  # noqa: ASYNC110
                await asyncio.sleep(0.1)
    except TimeoutError:
        raise AssertionError(f"no {what} within {within_s} s") from None


def _latest(sub: Collector, topic: str) -> Any:
    msgs = sub.on(topic)
    return _json(msgs[-1]) if msgs else None


async def _command(sub: Collector, body: dict[str, Any]) -> dict[str, Any]:
    before = len(sub.on(f"{P}/cmd/result"))
    await sub.client.publish(f"{P}/cmd", json.dumps(body).encode(), qos=1)
    results = await sub.wait_for(f"{P}/cmd/result", count=before + 1, within_s=30)
    result: dict[str, Any] = _json(results[before])
    assert result["id"] == body["id"]
    return result


async def test_mission_over_mqtt_survives_a_broker_restart_and_abort_holds(
    broker: Broker, tmp_path: Path, notify_listener: NotifyListener
) -> None:
    async with sim_process(no_gusts=True, seed=3) as sim:
        config = _config(tmp_path / "c.toml", sim, broker.port, tmp_path / "logs")
        env = {"NOTIFY_SOCKET": notify_listener.path, "WATCHDOG_USEC": "2000000"}
        listen = asyncio.create_task(notify_listener.collect())
        try:
            async with daemon_process(config, env) as proc:
                await _mission_with_broker_restart(broker, sim, proc)
            lines = notify_listener.lines()
            ready, stopping = lines.index("READY=1"), lines.index("STOPPING=1")
            assert ready < stopping
            # ~2 Hz (WATCHDOG_USEC / 4) from the control loop's tick while flying.
            assert lines[ready:stopping].count("WATCHDOG=1") >= 10
            assert any(line.startswith("STATUS=flying") for line in lines)
        finally:
            listen.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await listen


async def _mission_with_broker_restart(
    broker: Broker, sim: SimProcess, proc: asyncio.subprocess.Process
) -> None:
    async with collector(broker.port, [f"{P}/#"]) as sub:
        await sub.wait_for(f"{P}/telemetry", within_s=40)

        # Refused missions move nothing.
        outside = await _command(sub, {
            "id": "far", "command": "mission.start",
            "mission": {"waypoints": [_point(0, 0), _point(500, 0)]},
        })  # fmt: skip
        assert outside["error"]["code"] == "outside_geofence"
        bad_lat = await _command(sub, {
            "id": "lat91", "command": "mission.start",
            "mission": {"waypoints": [_point(0, 0), {"lat": 91.0, "lon": ORIGIN[1]}]},
        })  # fmt: skip
        assert bad_lat["error"]["code"] == "invalid_params"
        await asyncio.sleep(0.5)
        tel = _latest(sub, f"{P}/telemetry")
        assert tel["armed"] is False
        assert tel["flight_mode"] != "OFFBOARD"

        # Two 25 m legs: north, then east.
        ok = await _command(sub, {
            "id": "m1", "command": "mission.start",
            "mission": {"waypoints": [_point(0, 0), _point(25, 0), _point(25, 25)],
                        "speed_m_s": 3.0},
        })  # fmt: skip
        assert ok["ok"] is True, ok
        assert ok["legs"] == 2
        await _until(
            lambda: (_latest(sub, f"{P}/telemetry") or {}).get("flight_mode") == "OFFBOARD",
            10,
            "OFFBOARD",
        )

        # The broker dies mid-mission and comes back on the same port.
        await broker.kill()
        before = sim.last_truth()
        assert before is not None
        await asyncio.sleep(3.0)
        during = sim.last_truth()
        assert during is not None
        assert during["mode"] == "OFFBOARD"  # the loop flew on without MQTT
        assert during["sim_t"] > before["sim_t"]
        assert (during["n"], during["e"]) != (before["n"], before["e"])
        await broker.start()

    # A fresh subscriber: the restarted broker lost everything retained.
    async with collector(broker.port, [f"{P}/#"]) as sub:
        status = await sub.wait_for(f"{P}/status", within_s=20)
        assert status[-1].payload == b"online"
        state = await sub.wait_for(f"{P}/state", within_s=10)
        assert _json(state[-1])["mission"]["command_id"] == "m1"
        await _until(lambda: (_latest(sub, f"{P}/telemetry") or {}).get("leg") == 1, 30, "leg 1")
        tel = _latest(sub, f"{P}/telemetry")
        assert tel["mission_state"] == "running"
        assert tel["xte_m"] is not None
        assert tel["setpoint"] is not None

        aborted = await _command(sub, {"id": "a1", "command": "mission.abort"})
        assert aborted["ok"] is True
        await _until(lambda: (sim.last_truth() or {}).get("mode") == "HOLD", 5, "HOLD")
        await sub.wait_for(
            f"{P}/state",
            within_s=5,
            where=lambda m: _json(m)["mission"]["state"] == "aborted",
        )
        again = await _command(sub, {"id": "a2", "command": "mission.abort"})
        assert again["error"]["code"] == "no_mission"

        proc.send_signal(signal.SIGTERM)
        assert await asyncio.wait_for(proc.wait(), 10) == 0


async def test_sigterm_mid_mission_holds_says_offline_and_exits_0(
    broker: Broker, tmp_path: Path
) -> None:
    async with sim_process(no_gusts=True, seed=4) as sim:
        # An instrument that is not plugged in must not keep the boat from flying.
        missing = '[[sensors]]\nname = "gone"\nport = "/dev/ttyUSB-companiond-missing"\n'
        config = _config(tmp_path / "c.toml", sim, broker.port, tmp_path / "logs", sensors=missing)
        async with (
            daemon_process(config, {}) as proc,
            collector(broker.port, [f"{P}/#"]) as sub,
        ):
            await sub.wait_for(f"{P}/telemetry", within_s=40)
            # As QGroundControl saves it: NAV_WAYPOINTs, a speed change, a final RTL.
            items = [
                {"type": "SimpleItem", "command": 16,
                 "params": [0, 0, 0, None, p["lat"], p["lon"], 0]}
                for p in (_point(0, 0), _point(60, 0))
            ]  # fmt: skip
            items.insert(
                1, {"type": "SimpleItem", "command": 178, "params": [1, 3, -1, 0, 0, 0, 0]}
            )
            items.append({"type": "SimpleItem", "command": 20, "params": [0] * 7})
            plan = {"fileType": "Plan", "version": 1, "groundStation": "QGroundControl",
                    "mission": {"version": 2, "items": items}}  # fmt: skip
            ok = await _command(sub, {
                "id": "m1", "command": "mission.start", "mission": {"plan": plan},
            })  # fmt: skip
            assert ok["ok"] is True, ok
            assert ok["waypoints"] == 2
            assert len(ok["notes"]) == 1  # the RTL; the DO_CHANGE_SPEED sets leg 0
            assert ok["leg_speeds_m_s"] == [3.0]
            await _until(lambda: (sim.last_truth() or {}).get("mode") == "OFFBOARD", 10, "OFF")
            health = _json(sub.on(f"{P}/state")[-1])["health"]
            assert health["sensors"]["gone"] == "disconnected"
            loop = asyncio.get_running_loop()
            t0 = loop.time()
            proc.send_signal(signal.SIGTERM)
            assert await asyncio.wait_for(proc.wait(), 10) == 0
            assert loop.time() - t0 < 5.0
            statuses = await sub.wait_for(f"{P}/status", count=2, within_s=5)
            assert statuses[-1].payload == b"offline"
            await _until(lambda: (sim.last_truth() or {}).get("mode") == "HOLD", 3, "HOLD")
            last_state = _json(sub.on(f"{P}/state")[-1])
            assert last_state["mission"]["state"] == "aborted"
        # The recorder was flushed: its log holds the flight.
        logs = list((tmp_path / "logs").rglob("*.jsonl"))
        assert logs, "no recorder log"
        assert sum(p.stat().st_size for p in logs) > 1000


async def test_without_an_autopilot_mqtt_still_answers_and_retries(
    broker: Broker, tmp_path: Path
) -> None:
    config = _config(
        tmp_path / "c.toml", None, broker.port, tmp_path / "logs",
        vehicle="connect_timeout_s = 0.5",
    )  # fmt: skip
    settings = load_settings(config)
    daemon = Daemon(settings, notifier=Notifier(env={}))
    task = asyncio.create_task(daemon.run())
    try:
        async with collector(broker.port, [f"{P}/#"]) as sub:
            await sub.wait_for(
                f"{P}/state",
                within_s=20,
                where=lambda m: "autopilot unavailable" in _json(m)["health"]["status"],
            )
            refused = await _command(sub, {
                "id": "s", "command": "mission.start",
                "mission": {"waypoints": [_point(0, 0), _point(20, 0)]},
            })  # fmt: skip
            assert refused["error"]["code"] == "vehicle_unavailable"
            assert "autopilot" in refused["error"]["message"]
            pong = await _command(sub, {"id": "p", "command": "ping"})
            assert pong["ok"] is True
            daemon.stop()
            assert await asyncio.wait_for(task, 10) == 0
            statuses = await sub.wait_for(f"{P}/status", count=2, within_s=5)
            assert statuses[-1].payload == b"offline"
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


def test_run_with_a_bad_config_says_what_is_wrong(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from companiond.cli import main

    bad = tmp_path / "bad.toml"
    bad.write_text('[mqtt]\nport = "eighty"\ntelemetry_hz = -1\n')
    assert main(["run", "--config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "mqtt.port" in err
    assert "mqtt.telemetry_hz" in err
    assert main(["run", "--config", str(tmp_path / "missing.toml")]) == 2
    assert "no such file" in capsys.readouterr().err


async def test_abort_preempts_a_start_and_hold_force_and_failsafe_state_over_mqtt(
    broker: Broker, tmp_path: Path
) -> None:
    async with sim_process(no_gusts=True, seed=9) as sim:
        config = _config(tmp_path / "c.toml", sim, broker.port, tmp_path / "logs")
        async with (
            daemon_process(config, {}) as proc,
            collector(broker.port, [f"{P}/#"]) as sub,
        ):
            await sub.wait_for(f"{P}/telemetry", within_s=40)
            line = {"waypoints": [_point(0, 0), _point(90, 0)], "speed_m_s": 3.0}

            # PX4 never answers OFFBOARD: the start hangs in its confirmation; an abort sent
            # behind it is not queued behind it, it pre-empts it.
            await sim.refuse_modes({"OFFBOARD"}, result="NONE")
            start = {"id": "slow", "command": "mission.start", "mission": line}
            await sub.client.publish(f"{P}/cmd", json.dumps(start).encode(), qos=1)
            await asyncio.sleep(1.5)
            stop = {"id": "stop", "command": "mission.abort"}
            await sub.client.publish(f"{P}/cmd", json.dumps(stop).encode(), qos=1)
            results = await sub.wait_for(f"{P}/cmd/result", count=2, within_s=10)
            by_id = {_json(m)["id"]: _json(m) for m in results}
            assert by_id["stop"]["ok"] is True, by_id
            assert by_id["slow"]["error"]["code"] == "preempted", by_id
            await sim.refuse_modes(set())
            await asyncio.sleep(1.0)
            assert (await sim.status())["mode"] != "OFFBOARD"

            # A pilot has the boat: a start needs `force`.
            assert await sim.pilot_mode("MANUAL")
            await asyncio.sleep(1.0)
            refused = await _command(sub, {"id": "m1", "command": "mission.start", "mission": line})
            assert refused["error"]["code"] == "pilot_in_control", refused
            forced = await _command(
                sub, {"id": "m2", "command": "mission.start", "mission": line, "force": True}
            )
            assert forced["ok"] is True, forced
            await asyncio.sleep(3.0)

            # `hold` keeps station where the boat is; the state says so.
            held = await _command(sub, {"id": "h1", "command": "hold"})
            assert held["ok"] is True, held
            assert held["station_keeping"] is True
            state = await sub.wait_for(
                f"{P}/state",
                within_s=5,
                where=lambda m: (_json(m).get("failsafe") or {}).get("keeping") is not None,
            )
            last = _json(state[-1])
            assert last["mission"]["state"] == "paused"
            assert last["failsafe"]["keeping"]["reason"] == "hold command"
            assert (await sim.status())["mode"] == "OFFBOARD"
            busy = await _command(sub, {"id": "m3", "command": "mission.start", "mission": line})
            assert busy["error"]["code"] == "busy"
            resumed = await _command(sub, {"id": "r1", "command": "mission.resume"})
            assert resumed["ok"] is True, resumed
            tel = await sub.wait_for(
                f"{P}/telemetry",
                within_s=5,
                where=lambda m: _json(m).get("mission_state") == "running",
            )
            assert _json(tel[-1])["failsafe"] is None
            bad = await _command(sub, {"id": "h2", "command": "hold", "force": "yes"})
            assert bad["error"]["code"] == "invalid_params"

            # PX4's own failsafe (no setpoints reach it: COM_OF_LOSS_T, HOLD) says so in a
            # STATUSTEXT, which reaches the retained state (health.autopilot_messages).
            def said_failsafe(m: Any) -> bool:
                health = _json(m).get("health") or {}
                texts = [t["text"] for t in health.get("autopilot_messages") or []]
                return "Failsafe activated" in texts

            await sim.set_link_directions(downlink=True, uplink=False)
            said = await sub.wait_for(f"{P}/state", within_s=8, where=said_failsafe)
            await sim.set_link_directions(downlink=True, uplink=True)
            texts = _json(said[-1])["health"]["autopilot_messages"]
            assert [t["severity"] for t in texts if t["text"] == "Failsafe activated"] == [
                "critical"
            ], texts
            proc.send_signal(signal.SIGTERM)
            assert await asyncio.wait_for(proc.wait(), 10) == 0
        await asyncio.sleep(1.2)
        assert (sim.last_truth() or {}).get("mode") == "HOLD"
