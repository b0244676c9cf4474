"""The daemon under nominal load: CPU share and telemetry latency, in one run.

    python bench/daemon.py [--seconds 20] [--parts] [--py-spy DIR]

Starts mosquitto on a free loopback port, the simulated boat (`companiond sim`), two more
pseudo-terminal instruments (depth sounders at 10 Hz each, so three ports in all), and
`companiond run` as a subprocess with a 10 Hz control loop and 5 Hz telemetry. Then:

0. a bare MAVSDK client (the baseline): a process of its own that connects to the same
   simulated boat as the daemon does (MAVSDK native, ground-station component), asks for
   position and velocity at 10 Hz and receives position, velocity and heading (what the
   control loop needs of the vehicle) through MAVSDK's asyncio iterators, for `--seconds`;
   nothing else: no commands, no setpoints, no MQTT, no instruments.
1. idle: the daemon process with everything live but no mission, for `--seconds`; CPU
   seconds per wall second from /proc/PID/stat (all threads: MAVSDK's native threads
   included), split into the event loop's thread and the others. MAVSDK 4.x is native:
   there is no mavsdk_server process, its threads are the daemon's own.
2. flying: a long mission in `reactive` mode for `--seconds`; the same figures, and the
   ratios against idle and against the bare client.
3. telemetry latency while flying: from the vehicle sample the message describes (the
   moment MAVSDK handed the daemon that position, on the wall clock: telemetry's `t`) to
   its arrival at a subscriber on the same machine.

`--parts` runs the daemon under `bench/loop_parts.py` and prints its event loop's CPU by
part (task or callback: % of one core, µs per call, calls per second), idle and flying; it
adds about 1 µs per callback. `--py-spy DIR` records py-spy samples of each phase (py-spy
must be installed next to the interpreter). Shared machines differ run to run: compare the
ratios, which are measured in the same run.

Targets: flying CPU <= 5 % of one core and <= 4x the bare client; latency p99 <= 100 ms.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import aiomqtt

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from companiond import geo  # noqa: E402
from companiond.sensors.nmea import with_checksum  # noqa: E402
from tests.daemon.broker import running_broker  # noqa: E402
from tests.support.sim import sim_process  # noqa: E402

PREFIX = "companiond/bench"
CLK_TCK = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process (all its threads), in seconds."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


async def depth_sounder(fd: int, talker: str) -> None:
    """Write DPT and DBT at 10 Hz to a pty master, as a depth sounder would."""
    while True:
        for body in (f"{talker}DPT,4.5,0.3", f"{talker}DBT,14.8,f,4.5,M,2.5,F"):
            with contextlib.suppress(BlockingIOError):
                os.write(fd, with_checksum(body).encode())
        await asyncio.sleep(0.1)


def _pty() -> tuple[int, str]:
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    path = os.ttyname(slave)
    return master, path


def thread_cpu(pid: int) -> dict[int, tuple[str, float, int]]:
    """Each thread of `pid`: tid -> (name, CPU seconds, wakeups so far).

    Wakeups are voluntary context switches (the thread slept and was woken): on these VMs
    each costs about 0.1 ms of CPU whatever it wakes for, so they explain most of the CPU.
    """
    out: dict[int, tuple[str, float, int]] = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        with contextlib.suppress(OSError, ValueError):
            name, rest = (task / "stat").read_text().split("(", 1)[1].rsplit(")", 1)
            f = rest.split()
            status = (task / "status").read_text()
            woke = int(status.split("voluntary_ctxt_switches:", 1)[1].split()[0])
            out[int(task.name)] = (name, (int(f[11]) + int(f[12])) / CLK_TCK, woke)
    return out


THREADS: dict[str, list[tuple[str, float, float]]] = {}


def thread_rows(
    pid: int,
    th0: dict[int, tuple[str, float, int]],
    th1: dict[int, tuple[str, float, int]],
    dt: float,
) -> list[tuple[str, float, float]]:
    """(thread name, % of one core, wakeups/s) over a phase, threads of one name summed."""
    acc: dict[str, list[float]] = {}
    for tid, (name, cpu, woke) in th1.items():
        _, cpu0, woke0 = th0.get(tid, (name, 0.0, 0))
        key = f"{name} (main)" if tid == pid else f"{name} {tid}"
        a = acc.setdefault(key, [0.0, 0.0])
        a[0] += (cpu - cpu0) / dt * 100
        a[1] += (woke - woke0) / dt
    return sorted(((k, c, w) for k, (c, w) in acc.items()), key=lambda r: -r[1])


def print_threads() -> None:
    """Each phase's threads: % of one core and wakeups per second."""
    print()
    print("threads by phase: % of one core / wakeups per second (voluntary context switches)")
    for label, rows in THREADS.items():
        total_w = sum(w for _, _, w in rows)
        print(f"  {label}: {total_w:.0f} wakeups/s in all")
        for name, cpu, woke in rows:
            if cpu >= 0.01 or woke >= 0.5:
                print(f"    {name[:30]:30}{cpu:8.2f} %{woke:8.1f} /s")


PROFILE_DIR: Path | None = None
PARTS_FILE: Path | None = None
PARTS: dict[str, tuple[dict[str, Any], dict[str, Any], float]] = {}


async def loop_parts(pid: int) -> dict[str, Any] | None:
    """The daemon's cumulative loop accounting (bench/loop_parts.py), or None without it."""
    if PARTS_FILE is None:
        return None
    PARTS_FILE.unlink(missing_ok=True)
    os.kill(pid, signal.SIGUSR1)
    for _ in range(100):
        await asyncio.sleep(0.01)
        with contextlib.suppress(OSError, ValueError):
            data: dict[str, Any] = json.loads(PARTS_FILE.read_text())
            return data
    raise RuntimeError("the daemon did not write its loop accounting")


def print_parts() -> None:
    """The event loop's CPU by part, idle and flying, as % of one core and µs per call."""
    rows: dict[str, dict[str, tuple[float, float, float]]] = {}
    totals: dict[str, float] = {}
    for label, (a, b, dt) in PARTS.items():
        pa, pb = a["parts"], b["parts"]
        inside = 0.0
        for key, (cpu, calls) in pb.items():
            c0, n0 = pa.get(key, (0.0, 0))
            d_cpu, d_n = cpu - c0, calls - n0
            if d_n:
                if not key.startswith("fn "):  # timed functions run inside the callbacks
                    inside += d_cpu
                rows.setdefault(key, {})[label] = (d_cpu / dt * 100, d_cpu / d_n * 1e6, d_n / dt)
        thread = b["main_thread_cpu_s"] - a["main_thread_cpu_s"]
        rows.setdefault("event loop itself (epoll, timers)", {})[label] = (
            (thread - inside) / dt * 100, float("nan"), float("nan"),
        )  # fmt: skip
        totals[label] = thread / dt * 100
    print()
    print("the daemon's event-loop thread by part (bench/loop_parts.py accounting)")
    head = "".join(f"{lb + ' %':>10}{'µs/call':>9}{'/s':>7}" for lb in PARTS)
    print(f"{'part':46}{head}")
    order = sorted(rows, key=lambda k: -max(v[0] for v in rows[k].values()))
    for key in order:
        cells = ""
        for lb in PARTS:
            pct, us, rate = rows[key].get(lb, (0.0, float("nan"), 0.0))
            cells += f"{pct:10.3f}{us:9.0f}{rate:7.1f}"
        if max(v[0] for v in rows[key].values()) >= 0.01:
            print(f"{key[:46]:46}{cells}")
    print(f"{'main thread in all':46}" + "".join(f"{totals[lb]:10.3f}{'':16}" for lb in PARTS))


@dataclass(frozen=True)
class Share:
    """CPU seconds per wall second of a process: in all, its main thread, the others."""

    total: float
    main: float  # the thread that runs the event loop (and Python's MAVSDK callbacks' hops)
    others: float  # MAVSDK's native threads, executor threads, the vehicle watchdog


async def measure(pid: int, seconds: float, label: str = "") -> Share:
    """CPU shares of `pid` over `seconds` (with `--parts`, also its loop by part)."""
    spy = None
    if PROFILE_DIR is not None and label:
        spy = await asyncio.create_subprocess_exec(
            str(Path(sys.executable).with_name("py-spy")), "record", "--pid", str(pid),
            "--duration", str(int(seconds)), "--rate", "1000", "--nonblocking",
            "--format", "raw", "-o", str(PROFILE_DIR / f"{label}.txt"),
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
    th0 = thread_cpu(pid)
    parts0 = await loop_parts(pid) if label in ("idle", "flying") else None
    c0, t0 = cpu_seconds(pid), time.monotonic()
    await asyncio.sleep(seconds)
    dt = time.monotonic() - t0
    if parts0 is not None:
        parts1 = await loop_parts(pid)
        assert parts1 is not None
        PARTS[label] = (parts0, parts1, dt)
    total = (cpu_seconds(pid) - c0) / dt
    th1 = thread_cpu(pid)
    main = (th1[pid][1] - th0[pid][1]) / dt if pid in th0 and pid in th1 else float("nan")
    if label:
        THREADS[label] = thread_rows(pid, th0, th1, dt)
    if spy is not None:
        await spy.wait()
    return Share(total, main, total - main)


BARE_CLIENT = """
import asyncio, sys
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

async def main() -> None:
    mav = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    await mav.add_any_connection(sys.argv[1])
    system = await mav.first_autopilot(timeout_s=60)
    assert system is not None, "no autopilot"
    t = TelemetryAsync(system)
    await t.set_rate_position(10.0)
    await t.set_rate_velocity_ned(10.0)
    print("connected", flush=True)
    n = [0]

    async def drain(stream) -> None:
        async for _ in stream:
            n[0] += 1

    await asyncio.gather(
        drain(t.subscribe_position()), drain(t.subscribe_velocity_ned()),
        drain(t.subscribe_heading()),
    )

asyncio.run(main())
"""


async def bare_client(url: str, seconds: float) -> Share:
    """CPU share of a bare MAVSDK client on the same simulated boat, over `seconds`."""
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-c", BARE_CLIENT, url, stdout=asyncio.subprocess.PIPE
    )
    try:
        assert proc.stdout is not None
        line = await asyncio.wait_for(proc.stdout.readline(), 90)
        if b"connected" not in line:
            raise RuntimeError("the bare MAVSDK client did not connect")
        await asyncio.sleep(2.0)  # let start-up work settle, as for the daemon
        return await measure(proc.pid, seconds, "bare")
    finally:
        proc.terminate()
        await proc.wait()


def _pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q / 100 * (len(ordered) - 1)))]


async def main(seconds: float) -> int:
    """Run the benchmark and print the table; 0 when both targets are met."""
    workdir = Path(tempfile.mkdtemp(prefix="companiond-bench-"))
    extra = [_pty(), _pty()]
    try:
        async with running_broker(workdir) as broker, sim_process(no_gusts=True, wind=5.0) as sim:
            port = broker.port
            print(f"bare MAVSDK client for {seconds:.0f} s ...", flush=True)
            bare = await bare_client(sim.mavsdk_url, seconds)
            sensors = [("sim", sim.pty_path), ("depth1", extra[0][1]), ("depth2", extra[1][1])]
            config = workdir / "bench.toml"
            config.write_text(
                f'[vehicle]\nconnection = "{sim.mavsdk_url}"\n\n'
                + "".join(
                    f'[[sensors]]\nname = "{n}"\nport = "{p}"\nbaudrate = 115200\n\n'
                    for n, p in sensors
                )
                + f'[mqtt]\nport = {port}\nvehicle_id = "bench"\ntelemetry_hz = 5\n\n'
                '[control]\nmode = "reactive"\nrate_hz = 10\n\n'
                f'[recorder]\ndir = "{workdir / "logs"}"\n'
            )
            feeders = [
                asyncio.create_task(depth_sounder(fd, t))
                for (fd, _), t in zip(extra, ("SD", "YD"), strict=True)
            ]
            profiler = (
                [str(REPO / "bench" / "loop_parts.py"), str(PARTS_FILE)] if PARTS_FILE else []
            )
            log = (workdir / "daemon.log").open("wb")
            daemon = await asyncio.create_subprocess_exec(
                sys.executable, *profiler, "-m", "companiond", "run", "--config", str(config),
                cwd=REPO, stdout=log, stderr=log,
            )  # fmt: skip
            latencies: list[float] = []
            flying = asyncio.Event()
            try:
                async with aiomqtt.Client("127.0.0.1", port) as client:
                    await client.subscribe(f"{PREFIX}/#", qos=1)
                    first: dict[str, float] = {}
                    started = asyncio.Event()

                    async def collect() -> None:
                        async for msg in client.messages:
                            now = time.time()
                            if not msg.topic.matches(f"{PREFIX}/telemetry"):
                                continue
                            assert isinstance(msg.payload, bytes)
                            body = json.loads(msg.payload)
                            first.setdefault("lat", body["lat"])
                            first.setdefault("lon", body["lon"])
                            started.set()
                            if flying.is_set():
                                latencies.append(now - body["t"])

                    reader = asyncio.create_task(collect())
                    print("waiting for the daemon ...", flush=True)
                    await asyncio.wait_for(started.wait(), 60)
                    await asyncio.sleep(2.0)  # let start-up work settle
                    print(f"idle for {seconds:.0f} s ...", flush=True)
                    idle = await measure(daemon.pid, seconds, "idle")

                    origin = geo.Origin(first["lat"], first["lon"])
                    far = origin.to_geodetic(seconds * 3.0 + 200.0, 0.0)
                    await client.publish(
                        f"{PREFIX}/cmd",
                        json.dumps({
                            "id": "bench", "command": "mission.start",
                            "mission": {"waypoints": [first, {"lat": far[0], "lon": far[1]}],
                                        "speed_m_s": 3.0},
                        }).encode(),
                        qos=1,
                    )  # fmt: skip
                    await asyncio.sleep(4.0)  # arm, OFFBOARD, up to speed
                    flying.set()
                    print(f"flying for {seconds:.0f} s ...", flush=True)
                    busy = await measure(daemon.pid, seconds, "flying")
                    flying.clear()
                    reader.cancel()
                    with contextlib.suppress(asyncio.CancelledError):
                        await reader
            finally:
                for f in feeders:
                    f.cancel()
                daemon.terminate()
                await daemon.wait()
                log.close()
    finally:
        for fd, _ in extra:
            os.close(fd)
        shutil.rmtree(workdir, ignore_errors=True)

    if not latencies:
        print("no telemetry while flying: see the daemon log")
        return 1
    ms = [x * 1000 for x in latencies]
    p99 = _pct(ms, 99)
    rate = len(ms) / seconds
    nan = float("nan")
    print()
    print("daemon at nominal load: 10 Hz loop, 5 Hz telemetry, 3 instrument ports; CPU as")
    print("process CPU seconds per wall second (/proc, all threads), % of one core")
    print(f"{'':40}{'in all':>9}{'loop thr':>9}{'others':>9}{'target':>10}")
    for name, sh, target in (
        ("bare MAVSDK client (baseline)", bare, ""),
        ("daemon idle", idle, ""),
        ("daemon flying", busy, "<= 5.00"),
    ):
        cells = f"{sh.total * 100:9.2f}{sh.main * 100:9.2f}{sh.others * 100:9.2f}"
        print(f"{'CPU ' + name + ', %':40}{cells}{target:>10}")
    ratio = busy.total / bare.total if bare.total else nan
    print(f"{'idle / bare client':40}{idle.total / bare.total if bare.total else nan:9.2f}")
    print(f"{'flying / idle':40}{busy.total / idle.total if idle.total else nan:9.2f}")
    print(f"{'flying / bare client':40}{ratio:9.2f}{'':18}{'<= 4.00':>10}")
    print(f"{'telemetry rate, Hz':40}{rate:9.2f}{'':18}{'5':>10}")
    print(f"{'latency p50, ms':40}{statistics.median(ms):9.1f}")
    print(f"{'latency p99, ms':40}{p99:9.1f}{'':18}{'<= 100':>10}")
    print(f"{'latency max, ms':40}{max(ms):9.1f}")
    print_threads()
    if PARTS:
        print_parts()
    ok = busy.total <= 0.05 and ratio <= 4.0 and p99 <= 100.0
    print("targets met" if ok else "TARGETS MISSED")
    return 0 if ok else 1


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="length of each phase")
    parser.add_argument(
        "--parts", action="store_true", help="account the daemon's event loop by part"
    )
    parser.add_argument("--py-spy", type=Path, help="record py-spy profiles into this directory")
    args = parser.parse_args()
    if args.parts:
        PARTS_FILE = Path(tempfile.mkdtemp(prefix="companiond-parts-")) / "parts.json"
    if args.py_spy is not None:
        args.py_spy.mkdir(parents=True, exist_ok=True)
        PROFILE_DIR = args.py_spy
    try:
        code = asyncio.run(main(args.seconds))
    finally:
        if PARTS_FILE is not None:
            shutil.rmtree(PARTS_FILE.parent, ignore_errors=True)
    sys.exit(code)
