"""The shore supervisor under a fleet's telemetry: loss, latency and CPU, in one run.

    python bench/fleet.py [--boats 200] [--rate 5] [--seconds 30] [--runs 1] [--quick]
                          [--layers] [--shared]

Starts mosquitto on a free loopback port and one process of synthetic boats: `--boats`
MQTT connections, each publishing a retained `status` and `state` and then telemetry at
`--rate` Hz (a telemetry-sized JSON with its send time and a sequence number). Then, each in
a process of its own, for `--seconds`:

0. `baseline`: a bare aiomqtt subscriber to `companiond/+/telemetry` (MQTT 5) that parses
   each message and takes its latency and sequence number, nothing else;
1. `link`: the same on the supervisor's telemetry connection alone
   (`companiond.fleet.telemetry.TelemetryLink`: paho, MQTT 3.1.1, read in batches on a
   thread);
2. `supervisor` (`companiond.fleet.supervisor.Supervisor`) with an assignment of one
   piece per boat: it follows every boat's status, state and telemetry (on its telemetry
   connection), runs its 2 Hz tick (progress, limits, separation of all pairs, the view)
   and sends each boat its `mission.start` (which nobody answers: it is sent again after
   `fleet.answer_s`);
3. with `--shared`, `sup-shared`: the supervisor with its telemetry on its MQTT 5
   connection (`fleet.telemetry_connection = false`, as with an account and no telemetry
   account; the supervisor before session 10);
4. with `--layers`, what each layer of the receive path costs: `paho5` and `paho311`, bare
   paho subscribers on MQTT 5 and 3.1.1 read as aiomqtt reads (one packet an asyncio
   wake-up, `loop.add_reader`). baseline - paho5: aiomqtt's `Message`, queue and task a
   message; paho5 - paho311: MQTT 5 `Properties` a PUBLISH; paho311 - link: one wake-up a
   packet; supervisor - link: the supervisor's own work.

For each: messages lost (by sequence number), latency p50/p99 (send to handling, on one
clock), and CPU as a share of one core (the process's own, all its threads, from /proc).
For the supervisor also its tick's parts, ms of the main thread's CPU a tick
(`time.thread_time` round each: reading the telemetry into the model, dispatch with the
held starts, parking, separation, the view), which other processes' load disturbs less.
The ratios are against the baseline and the link measured in the same run. Targets: the
supervisor <= 20 % of a core, loss 0, p99 <= 100 ms.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import aiomqtt

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.daemon.broker import EMBEDDED, running_broker  # noqa: E402

ORIGIN = (34.05, -81.21)


def cpu_seconds() -> float:
    """This process's CPU time (all threads), s."""
    t = os.times()
    return t.user + t.system


def vid(i: int) -> str:
    """The id of synthetic boat i."""
    return f"sb{i:03d}"


# -- the synthetic boats --------------------------------------------------------------------


async def publish(port: int, boats: int, rate: float) -> None:
    """Every boat: status and state (retained), then telemetry at `rate` Hz, forever."""
    from companiond import geo

    o = geo.Origin(*ORIGIN)

    async def boat(i: int) -> None:
        p = f"companiond/{vid(i)}"
        will = aiomqtt.Will(f"{p}/status", b"offline", qos=1, retain=True)
        async with aiomqtt.Client(
            "127.0.0.1", port, identifier=f"bench-{vid(i)}", will=will,
            protocol=aiomqtt.ProtocolVersion.V5, max_queued_outgoing_messages=1000,
        ) as c:  # fmt: skip
            await c.publish(f"{p}/status", b"online", qos=1, retain=True)
            state = {"mission": {"state": "idle"}, "failsafe": {}, "health": {}}
            await c.publish(f"{p}/state", json.dumps(state).encode(), qos=1, retain=True)
            await asyncio.sleep((i % 50) / 50 / rate)  # spread the boats over the period
            seq = 0
            period = 1.0 / rate
            nxt = time.monotonic()
            while True:
                lat, lon = o.to_geodetic(20.0 * (i // 20), 20.0 * (i % 20) + 0.1 * seq % 10)
                tel = {"t": time.time(), "seq": seq, "lat": lat, "lon": lon, "heading_deg": 90.0,
                       "sog_m_s": 0.0, "cog_deg": 90.0, "armed": False, "flight_mode": "HOLD",
                       "control_mode": "reactive", "leg": None, "xte_m": None,
                       "failsafe": None, "mission_state": "idle",
                       "wind": {"speed_m_s": 4.1, "from_deg": 45.0},
                       "current": {"speed_m_s": 0.4, "to_deg": 90.0}}  # fmt: skip
                await c.publish(f"{p}/telemetry", json.dumps(tel).encode(), qos=0)
                seq += 1
                nxt += period
                await asyncio.sleep(max(0.0, nxt - time.monotonic()))

    await asyncio.gather(*(boat(i) for i in range(boats)))


# -- the measured subscribers ---------------------------------------------------------------


class Meter:
    """Telemetry as it is handled: when, and the payload (read after the window, so that
    measuring costs both subscribers one clock read and one append a message)."""

    def __init__(self) -> None:
        self.got: list[tuple[float, str, bytes]] = []
        self.on = False

    def take(self, boat: str, payload: bytes) -> None:
        """One telemetry message, handled now."""
        if self.on:
            self.got.append((time.time(), boat, payload))

    def result(self, cpu_s: float, wall_s: float) -> dict[str, Any]:
        """The figures."""
        lat: list[float] = []
        seqs: dict[str, list[int]] = {}
        for t, boat, payload in self.got:
            d = json.loads(payload)
            lat.append(t - d["t"])
            seqs.setdefault(boat, []).append(d["seq"])
        got = sum(len(s) for s in seqs.values())
        # A boat's expected count: from its first to its last number seen in the window.
        expected = sum(max(s) - min(s) + 1 for s in seqs.values() if s)
        lat.sort()

        def q(p: float) -> float:
            return lat[min(len(lat) - 1, int(p * len(lat)))] * 1000 if lat else math.nan

        return {"received": got, "lost": expected - got, "boats": len(seqs),
                "p50_ms": q(0.5), "p99_ms": q(0.99), "max_ms": q(1.0) if lat else math.nan,
                "cpu_share": cpu_s / wall_s}  # fmt: skip


async def baseline(port: int, seconds: float) -> dict[str, Any]:
    """A bare aiomqtt subscriber."""
    m = Meter()
    async with aiomqtt.Client("127.0.0.1", port, protocol=aiomqtt.ProtocolVersion.V5) as c:
        await c.subscribe("companiond/+/telemetry", qos=0)

        async def read() -> None:
            async for msg in c.messages:
                assert isinstance(msg.payload, bytes)
                json.loads(msg.payload)  # what a subscriber does with it, at the least
                m.take(msg.topic.value, msg.payload)

        task = asyncio.create_task(read())
        await asyncio.sleep(2.0)  # settled
        m.on = True
        c0, t0 = cpu_seconds(), time.monotonic()
        await asyncio.sleep(seconds)
        m.on = False
        c1, t1 = cpu_seconds(), time.monotonic()
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
    return m.result(c1 - c0, t1 - t0)


async def _window(m: Meter, seconds: float) -> tuple[float, float]:
    """Settle, then measure for `seconds`: CPU and wall time of the window."""
    await asyncio.sleep(2.0)
    m.on = True
    c0, t0 = cpu_seconds(), time.monotonic()
    await asyncio.sleep(seconds)
    m.on = False
    return cpu_seconds() - c0, time.monotonic() - t0


async def bare_link(port: int, seconds: float) -> dict[str, Any]:
    """A bare subscriber on the supervisor's telemetry connection (`TelemetryLink`)."""
    from companiond.config import MqttConfig
    from companiond.fleet.telemetry import TelemetryLink

    m = Meter()

    def take(topic: str, payload: bytes) -> None:
        json.loads(payload)
        m.take(topic, payload)

    link = TelemetryLink(
        MqttConfig(port=port), client_id="bench-link", username=None, password=None, take=take
    )
    link.follow(["companiond/+/telemetry"])
    await link.start()
    try:
        return m.result(*await _window(m, seconds))
    finally:
        await link.stop()


async def bare_paho(port: int, seconds: float, *, v5: bool) -> dict[str, Any]:
    """A bare paho subscriber read as aiomqtt reads it: one packet an asyncio wake-up."""
    from paho.mqtt import client as paho
    from paho.mqtt.enums import CallbackAPIVersion

    m = Meter()
    loop = asyncio.get_running_loop()
    proto = paho.MQTTv5 if v5 else paho.MQTTv311
    c = paho.Client(CallbackAPIVersion.VERSION2, client_id=f"bench-paho{proto}", protocol=proto)

    def on_message(_c: paho.Client, _u: Any, msg: paho.MQTTMessage) -> None:
        json.loads(msg.payload)
        m.take(msg.topic, bytes(msg.payload))

    def on_open(cl: paho.Client, _u: Any, sock: Any) -> None:
        loop.add_reader(sock, cl.loop_read)

    def on_close(_cl: paho.Client, _u: Any, sock: Any) -> None:
        loop.remove_reader(sock)

    def on_write(cl: paho.Client, _u: Any, sock: Any) -> None:
        loop.add_writer(sock, cl.loop_write)

    def on_unwrite(_cl: paho.Client, _u: Any, sock: Any) -> None:
        loop.remove_writer(sock)

    up = asyncio.Event()
    c.on_message = on_message
    c.on_connect = lambda *_a: up.set()
    c.on_socket_open, c.on_socket_close = on_open, on_close
    c.on_socket_register_write, c.on_socket_unregister_write = on_write, on_unwrite
    c.connect("127.0.0.1", port)

    async def misc() -> None:
        # paho's keepalive wants a call about once a second: nothing to wait on.
        while c.loop_misc() == paho.MQTT_ERR_SUCCESS:  # noqa: ASYNC110
            await asyncio.sleep(1.0)

    task = asyncio.create_task(misc())
    await up.wait()
    c.subscribe("companiond/+/telemetry", 0)
    try:
        return m.result(*await _window(m, seconds))
    finally:
        c.disconnect()
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


async def supervise(
    port: int, boats: int, seconds: float, run: int, *, shared: bool = False
) -> dict[str, Any]:
    """The supervisor following every boat."""
    from companiond import geo
    from companiond.config import FleetConfig, MqttConfig
    from companiond.fleet.model import PlannedPiece, assign
    from companiond.fleet.supervisor import Supervisor

    o = geo.Origin(*ORIGIN)
    pieces = []
    for i in range(boats):
        n, e = 20.0 * (i // 20), 20.0 * (i % 20)
        pieces.append(PlannedPiece([o.to_geodetic(n, e), o.to_geodetic(n + 15.0, e)], [i]))
    # A survey of its own each run: the run before left its claim and assignment retained.
    a = assign(
        f"bench{run}{'s' * shared}",
        ORIGIN,
        3.0,
        [vid(i) for i in range(boats)],
        pieces,
        run="b",
    )
    m, folded = Meter(), Meter()
    # The tick's parts on the main thread (`time.thread_time`, in the window): what ran
    # while a part awaited is counted in it too (the reader's few messages).
    parts: dict[str, float] = dict.fromkeys(PARTS, 0.0)
    ticks = [0]

    def part(name: str, t0: float) -> None:
        if m.on:
            parts[name] += time.thread_time() - t0

    class Measured(Supervisor):
        def _take_telemetry(self, bid: str, payload: bytes) -> None:
            super()._take_telemetry(bid, payload)
            m.take(bid, payload)

        def _on_telemetry(self, bid: str, payload: bytes) -> None:
            super()._on_telemetry(bid, payload)
            folded.take(bid, payload)

        def fold_telemetry(self) -> None:
            t0 = time.thread_time()
            super().fold_telemetry()
            part("fold", t0)

        async def _dispatch(self, client: aiomqtt.Client, now: float) -> None:
            t0 = time.thread_time()
            await super()._dispatch(client, now)
            part("dispatch", t0)

        async def _park(self, client: aiomqtt.Client, now: float) -> None:
            t0 = time.thread_time()
            await super()._park(client, now)
            part("park", t0)

        async def _separate(self, client: aiomqtt.Client) -> None:
            t0 = time.thread_time()
            await super()._separate(client)
            part("separate", t0)

        def render(self) -> str:
            t0 = time.thread_time()
            out = super().render()
            part("render", t0)
            ticks[0] += m.on  # the view is drawn once a tick
            return out

    sup = Measured(
        a, MqttConfig(port=port), FleetConfig(discover_s=3.0, telemetry_connection=not shared),
        say=lambda _m: None, view=lambda _block: None, freeze_gc=True,  # as `fleet run`
    )  # fmt: skip
    task = asyncio.create_task(sup.run())
    await asyncio.sleep(8.0)  # settled: connected, discovered, dispatched
    m.on = folded.on = True
    c0, t0 = cpu_seconds(), time.monotonic()
    main0 = time.thread_time()
    await asyncio.sleep(seconds)
    m.on = folded.on = False
    c1, t1 = cpu_seconds(), time.monotonic()
    main1 = time.thread_time()
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task
    out = m.result(c1 - c0, t1 - t0)
    # Read into the model at the tick: the latest of each boat's messages since the last.
    f = folded.result(c1 - c0, t1 - t0)
    out.update(read=f["received"], read_p50_ms=f["p50_ms"], read_p99_ms=f["p99_ms"])
    out["following"] = sum(1 for lv in sup.live.values() if lv.tel_mono is not None)
    n = max(ticks[0], 1)
    out["ticks"] = ticks[0]
    out["tick_ms"] = {k: 1000 * v / n for k, v in parts.items()}
    out["main_share"] = (main1 - main0) / (t1 - t0)  # the main thread's (the tick, reading)
    return out


ROLES = ("baseline", "paho5", "paho311", "link", "supervisor", "sup-shared")
PARTS = ("fold", "dispatch", "park", "separate", "render")


async def _role(args: argparse.Namespace) -> None:
    r = args.role
    if r == "publish":
        await publish(args.port, args.boats, args.rate)
        return
    if r == "baseline":
        out = await baseline(args.port, args.seconds)
    elif r in ("paho5", "paho311"):
        out = await bare_paho(args.port, args.seconds, v5=r == "paho5")
    elif r == "link":
        out = await bare_link(args.port, args.seconds)
    else:
        out = await supervise(
            args.port, args.boats, args.seconds, args.run, shared=r != "supervisor"
        )
    print(json.dumps(out))


async def _main(args: argparse.Namespace) -> int:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    rows: list[tuple[int, str, float, dict[str, Any]]] = []  # run, role, load, figures
    with tempfile.TemporaryDirectory(prefix="bench-fleet-") as tmp:
        async with running_broker(Path(tmp)) as broker:
            port = broker.port
            common = ["--port", str(port), "--boats", str(args.boats), "--rate", str(args.rate),
                      "--seconds", str(args.seconds)]  # fmt: skip
            pub = await asyncio.create_subprocess_exec(
                sys.executable, __file__, "--role", "publish", *common, env=env
            )
            try:
                await asyncio.sleep(3.0 + args.boats / 100)
                roles = [r for r in ROLES if r in ("baseline", "link", "supervisor")
                         or (args.layers and r.startswith("paho"))
                         or (args.shared and r == "sup-shared")]  # fmt: skip
                for run in range(1, args.runs + 1):
                    for role in roles:
                        load = os.getloadavg()[0]
                        proc = await asyncio.create_subprocess_exec(
                            sys.executable, __file__, "--role", role, "--run", str(run), *common,
                            env=env,
                            stdout=subprocess.PIPE,
                        )  # fmt: skip
                        out, _ = await proc.communicate()
                        rows.append((run, role, load, json.loads(out.decode().splitlines()[-1])))
            finally:
                pub.terminate()
                await pub.wait()
    print(f"{args.boats} boats x {args.rate:g} Hz through one mosquitto, {args.seconds:g} s each, "
          f"{os.cpu_count()} cores")  # fmt: skip
    print(f"{'run':<4}{'':<11}{'load':>5}{'received':>9}{'lost':>6}{'p50 ms':>8}{'p99 ms':>8}"
          f"{'max ms':>8}{'CPU':>7}{'read':>7}{'age p50':>8}{'p99':>6}")  # fmt: skip
    for run, name, load, r in rows:
        read = (f"{r['read']:>7}{r['read_p50_ms']:>8.0f}{r['read_p99_ms']:>6.0f}"
                if "read" in r else "")  # fmt: skip
        cpu = 100 * r["cpu_share"]
        print(f"{run:<4}{name:<11}{load:>5.1f}{r['received']:>9}{r['lost']:>6}{r['p50_ms']:>8.1f}"
              f"{r['p99_ms']:>8.1f}{r['max_ms']:>8.1f}{cpu:>6.1f}%{read}")  # fmt: skip
    print(
        "received: handled as it arrives (the bare subscribers: parsed; the supervisor: kept as\n"
        "the boat's latest); read: read into the supervisor's model at its tick (the latest of\n"
        "each boat's since the tick before); latency and age: from the boat's send.\n"
        "baseline: aiomqtt, MQTT 5; link: the supervisor's telemetry connection alone (paho,\n"
        "MQTT 3.1.1, batches on a thread); paho5, paho311: bare paho, one packet a wake-up;\n"
        "sup-shared: the supervisor with its telemetry on its MQTT 5 connection"
    )

    def ok(r: dict[str, Any]) -> bool:
        return bool(r["lost"] == 0 and r["p99_ms"] <= 100 and r["cpu_share"] <= 0.20)

    met = 0
    for run in range(1, args.runs + 1):
        got = {n: r for k, n, _, r in rows if k == run}
        base, link = got["baseline"], got["link"]
        for name in ("paho5", "paho311", "link", "supervisor", "sup-shared"):
            if name not in got:
                continue
            r = got[name]
            cpu_x = r["cpu_share"] / max(base["cpu_share"], 1e-9)
            p99_x = r["p99_ms"] / max(base["p99_ms"], 1e-9)
            line = f"run {run}: {name:<10} / baseline: CPU x{cpu_x:.2f}, p99 x{p99_x:.2f}"
            if name.startswith("sup"):
                line += (f"; / link: CPU x{r['cpu_share'] / max(link['cpu_share'], 1e-9):.2f}; "
                         f"following {r['following']} boats; targets (CPU <= 20 % of a core, "
                         f"loss 0, p99 <= 100 ms): {'met' if ok(r) else 'NOT met'}")  # fmt: skip
            print(line)
            if "tick_ms" in r:
                split = ", ".join(f"{k} {v:.1f}" for k, v in r["tick_ms"].items())
                print(f"run {run}: {name:<10} per tick (ms of the main thread's CPU, "
                      f"{r['ticks']} ticks): {sum(r['tick_ms'].values()):.1f} = {split}; "
                      f"main thread {100 * r['main_share']:.1f} % of a core")  # fmt: skip
        met += ok(got["supervisor"])
    print(f"targets met by the supervisor in {met} of {args.runs} run(s)")
    return 0


def main() -> int:
    """Parse the options and run."""
    if EMBEDDED:
        sys.exit("bench/fleet.py needs mosquitto (the supervisor speaks MQTT 5)")
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--boats", type=int, default=200)
    p.add_argument("--rate", type=float, default=5.0, help="telemetry per boat, Hz")
    p.add_argument("--seconds", type=float, default=30.0, help="each measurement")
    p.add_argument("--runs", type=int, default=1, help="baseline and supervisor, this many times")
    p.add_argument("--quick", action="store_true", help="50 boats, 10 s")
    p.add_argument("--layers", action="store_true", help="also bare paho on MQTT 5 and 3.1.1")
    p.add_argument("--shared", action="store_true", help="also the supervisor, telemetry shared")
    p.add_argument("--role", choices=("publish", *ROLES), help=argparse.SUPPRESS)
    p.add_argument("--port", type=int, help=argparse.SUPPRESS)
    p.add_argument("--run", type=int, default=1, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.role is not None:
        asyncio.run(_role(args))
        return 0
    if args.quick:
        args.boats, args.seconds = 50, 10.0
    return asyncio.run(_main(args))


if __name__ == "__main__":
    sys.exit(main())
