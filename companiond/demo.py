"""`companiond demo`: the whole system on one laptop, with no water and no Pixhawk.

It starts a mosquitto broker on a free loopback port (when mosquitto is installed), the
simulated boat as its own process (wind 7 m/s from 45°, current 0.5 m/s, gusts), and the
daemon with a configuration wired to both. Then it does what an operator on shore would:
it sends `mission.start` over MQTT with a small survey, follows the telemetry, and when the
mission ends it stops the daemon (HOLD, `offline`), scores the sim's ground truth against
the plan and draws the track. Everything it wrote is in the output folder.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import shutil
import socket
import time
from collections.abc import AsyncIterator, Coroutine
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from companiond import geo
from companiond.aio import stop_task
from companiond.config import ControlMode, SensorConfig, Settings, load_settings
from companiond.sim.process import sim_process

log = logging.getLogger(__name__)

DEFAULT_ORIGIN = (34.0500, -81.2100)  # the sim's default start, Lake Murray, SC
BROKER_START_S = 10.0
READY_TIMEOUT_S = 60.0
T = TypeVar("T")


@dataclass(frozen=True, slots=True)
class DemoOptions:
    """What the demo flies, and in which weather."""

    out: Path
    mode: ControlMode = "reactive"
    lines: int = 4
    line_m: float = 120.0
    spacing_m: float = 20.0
    speed_m_s: float = 3.0
    wind: float = 7.0
    wind_from: float = 45.0
    current: float = 0.5
    current_to: float = 90.0
    seed: int = 1
    broker: bool = True
    timeout_s: float = 900.0


def survey_lines(
    origin: tuple[float, float], lines: int, line_m: float, spacing_m: float
) -> list[tuple[float, float]]:
    """A boustrophedon of `lines` north-south lines, starting 10 m north of the origin."""
    if lines < 1 or not (line_m > 0 and spacing_m > 0):
        raise ValueError("a survey needs at least one line of positive length and spacing")
    o = geo.Origin(*origin)
    points: list[tuple[float, float]] = []
    for i in range(lines):
        e = i * spacing_m
        ends = [(10.0, e), (10.0 + line_m, e)]
        if i % 2:
            ends.reverse()
        points += [o.to_geodetic(n, e_) for n, e_ in ends]
    return points


def _free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def find_mosquitto() -> str | None:
    """The mosquitto binary, on PATH or where Debian puts it."""
    found = shutil.which("mosquitto")
    if found:
        return found
    debian = Path("/usr/sbin/mosquitto")
    return str(debian) if debian.exists() else None


@contextlib.asynccontextmanager
async def local_broker(workdir: Path) -> AsyncIterator[int | None]:
    """A throw-away mosquitto on 127.0.0.1 (anonymous, no persistence); yields its port."""
    binary = find_mosquitto()
    if binary is None:
        log.warning("mosquitto is not installed: the demo runs without MQTT")
        yield None
        return
    port = _free_tcp_port()
    conf = workdir / "mosquitto.conf"
    conf.write_text(
        f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\n"
        f"log_dest file {workdir / 'mosquitto.log'}\n",
        encoding="utf-8",
    )
    proc = await asyncio.create_subprocess_exec(
        binary, "-c", str(conf), stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.PIPE
    )
    try:
        deadline = time.monotonic() + BROKER_START_S
        while True:
            if proc.returncode is not None:
                err = b"" if proc.stderr is None else await proc.stderr.read()
                raise RuntimeError(f"mosquitto exited at start: {err.decode(errors='replace')}")
            try:
                _, writer = await asyncio.open_connection("127.0.0.1", port)
            except OSError:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"mosquitto did not listen on 127.0.0.1:{port}") from None
                await asyncio.sleep(0.05)
                continue
            writer.close()
            await writer.wait_closed()
            break
        yield port
    finally:
        if proc.returncode is None:
            proc.terminate()
            try:
                await asyncio.wait_for(proc.wait(), 5.0)
            except TimeoutError:
                proc.kill()
                await proc.wait()


def demo_settings(opts: DemoOptions, mavsdk_url: str, pty: str, mqtt_port: int | None) -> Settings:
    """The daemon's configuration for the demo: the sim's link and instruments, the broker."""
    return load_settings(
        None,
        vehicle={"connection": mavsdk_url},
        sensors=[SensorConfig(name="weathershield", port=pty, baudrate=4800).model_dump()],
        mqtt={
            "enabled": mqtt_port is not None,
            "port": mqtt_port or 1883,
            "vehicle_id": "demo",
            "telemetry_hz": 2.0,
        },
        control={"mode": opts.mode, "cruise_speed_m_s": opts.speed_m_s},
        recorder={"dir": str(opts.out / "logs")},
    )


def _fmt(v: Any, spec: str = ".1f") -> str:
    return "-" if v is None else format(v, spec)


def _progress_line(tel: dict[str, Any], legs: int) -> str:
    leg = tel.get("leg")
    wind = tel.get("wind") or {}
    cur = tel.get("current") or {}
    return (
        f"leg {'-' if leg is None else leg + 1}/{legs}  xte {_fmt(tel.get('xte_m'), '+.2f')} m  "
        f"sog {_fmt(tel.get('sog_m_s'))} m/s  mode {tel.get('flight_mode')}/"
        f"{tel.get('control_mode')}  wind {_fmt(wind.get('speed_m_s'))} m/s from "
        f"{_fmt(wind.get('from_deg'), '.0f')}°  current {_fmt(cur.get('speed_m_s'), '.2f')} m/s "
        f"to {_fmt(cur.get('to_deg'), '.0f')}°"
    )


async def _operate_over_mqtt(
    port: int, prefix: str, mission: dict[str, Any], opts: DemoOptions, legs: int
) -> str:
    """Start the mission as a shore operator would, print progress; return its end state."""
    import aiomqtt

    async with aiomqtt.Client("127.0.0.1", port, identifier="companiond-demo-operator") as c:
        await c.subscribe(f"{prefix}/#", qos=1)
        command = {"id": "demo-1", "command": "mission.start", "mission": mission}
        await c.publish(f"{prefix}/cmd", json.dumps(command), qos=1)
        print(f"operator: mission.start sent on {prefix}/cmd", flush=True)
        last_print = 0.0
        started = False
        async with asyncio.timeout(opts.timeout_s):
            async for msg in c.messages:
                topic = str(msg.topic)
                body = msg.payload if isinstance(msg.payload, bytes) else b""
                if topic.endswith("/cmd/result"):
                    result = json.loads(body)
                    print(f"operator: result {json.dumps(result)}", flush=True)
                    if result.get("id") == "demo-1" and not result.get("ok"):
                        return "refused"
                    started = started or bool(result.get("ok"))
                elif topic.endswith("/telemetry") and time.monotonic() - last_print > 5.0:
                    last_print = time.monotonic()
                    print(_progress_line(json.loads(body), legs), flush=True)
                elif topic.endswith("/state") and started:
                    state = json.loads(body).get("mission", {}).get("state")
                    if state in ("done", "aborted"):
                        return str(state)
    return "unknown"


async def _operate_directly(daemon: Any, mission: dict[str, Any], opts: DemoOptions) -> str:
    """Without a broker: hand the same command to the daemon's command handler."""
    from companiond.messages import parse_command

    cmd = parse_command(
        json.dumps({"id": "demo-1", "command": "mission.start", "mission": mission}).encode()
    )
    result = await daemon.adapter.handle(cmd)
    print(f"operator: result {result.model_dump_json()}", flush=True)
    if not result.ok:
        return "refused"
    async with asyncio.timeout(opts.timeout_s):
        while True:
            await asyncio.sleep(1.0)
            state = daemon.adapter.state().mission.state
            if state in ("done", "aborted"):
                return str(state)


async def _wait_ready(daemon: Any) -> None:
    """The daemon's vehicle is up and, with a broker, its command subscription too."""
    async with asyncio.timeout(READY_TIMEOUT_S):
        await daemon.wait_ready()
        if daemon.link is not None:
            await daemon.link.wait_connected()


async def unless_daemon_ends(
    run_task: asyncio.Task[int], work: Coroutine[Any, Any, T], when: str
) -> T:
    """Run `work`, but give up with a clear error if the daemon stops first."""
    task = asyncio.ensure_future(work)
    try:
        await asyncio.wait({task, run_task}, return_when=asyncio.FIRST_COMPLETED)
        if not task.done():
            raise RuntimeError(f"the daemon stopped {when} (see its log above)")
        return task.result()
    finally:
        if not task.done():
            await stop_task(task)


async def run_demo(opts: DemoOptions) -> int:
    """Fly one survey in the simulated boat through the whole daemon; 0 when it completes."""
    from companiond.daemon import Daemon
    from companiond.evaluate import run_command

    opts.out.mkdir(parents=True, exist_ok=True)
    truth = opts.out / "truth.jsonl"
    waypoints = survey_lines(DEFAULT_ORIGIN, opts.lines, opts.line_m, opts.spacing_m)
    legs = len(waypoints) - 1
    mission = {
        "waypoints": [{"lat": lat, "lon": lon} for lat, lon in waypoints],
        "speed_m_s": opts.speed_m_s,
        "control": opts.mode,
    }
    (opts.out / "mission.json").write_text(json.dumps(mission, indent=2), encoding="utf-8")
    print(f"demo: output in {opts.out}", flush=True)
    broker = local_broker(opts.out) if opts.broker else contextlib.nullcontext(None)
    async with (
        broker as mqtt_port,
        sim_process(
            wind=opts.wind,
            wind_from=opts.wind_from,
            current=opts.current,
            current_to=opts.current_to,
            seed=opts.seed,
            origin=DEFAULT_ORIGIN,
            truth=truth,
        ) as sim,
    ):
        print(
            f"demo: simulated boat on {sim.mavsdk_url}, instruments on {sim.pty_path}; "
            f"wind {opts.wind:g} m/s from {opts.wind_from:g}°, current {opts.current:g} m/s "
            f"to {opts.current_to:g}°",
            flush=True,
        )
        if mqtt_port is not None:
            print(
                f"demo: MQTT broker on 127.0.0.1:{mqtt_port}; watch it with "
                f"`mosquitto_sub -p {mqtt_port} -t 'companiond/demo/#' -v`",
                flush=True,
            )
        settings = demo_settings(opts, sim.mavsdk_url, sim.pty_path, mqtt_port)
        daemon = Daemon(settings)
        run_task = asyncio.create_task(daemon.run(), name="daemon")
        try:
            await unless_daemon_ends(run_task, _wait_ready(daemon), "before it was ready")
            print(f"demo: daemon ready; flying {legs} legs in control mode {opts.mode}", flush=True)
            if mqtt_port is not None:
                operate = _operate_over_mqtt(mqtt_port, settings.mqtt.prefix, mission, opts, legs)
            else:
                operate = _operate_directly(daemon, mission, opts)
            end = await unless_daemon_ends(run_task, operate, "during the mission")
        finally:
            daemon.stop()
            code = await run_task
        print(f"demo: mission {end}; daemon exited {code}", flush=True)
    if end != "done":
        return 1
    return run_command([opts.out / "logs"], truth=truth, plot=opts.out / "track.png", skip_m=10.0)


def default_out_dir() -> Path:
    """`out/demo-<UTC time>` under the working directory."""
    return Path("out") / time.strftime("demo-%Y%m%d-%H%M%S", time.gmtime())
