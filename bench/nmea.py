"""NMEA reader benchmarks: parse throughput, and the readers' CPU share on live ptys.

    python bench/nmea.py [--seconds 10]

1. Sentences per second through `parse_sentence` (checksum, split, convert, build the reading)
   and through `LineFramer` + `parse_sentence`, against a bare `str.split(",")` loop over
   the same lines in the same run (the floor any Python parser pays), and against pynmeagps
   (the maintained library, for the record of why it is not on the hot path).
2. CPU share of the readers: a `SensorHub` on 3 pseudo-terminals, each fed 50 lines/s by a
   separate writer process, for `--seconds` (best of 3 runs), as process CPU time over wall
   time, minus an idle asyncio loop of the same duration measured in the same run.

Targets: >= 20 000 sentences/s; <= 1 % of one core for the readers, <= 20 µs of CPU per line
in all (the readers' whole process CPU over the lines read).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
import time
import tty
from collections.abc import Callable

from pynmeagps import NMEAReader

from companiond.config import SensorConfig
from companiond.sensors.hub import SensorHub
from companiond.sensors.nmea import LineFramer, parse_sentence, with_checksum
from companiond.sensors.source import READ_BATCH_S

LINES: list[bytes] = [
    with_checksum(b).encode()
    for b in (
        "WIMWV,214.8,R,10.1,N,A",
        "WIMWV,032.5,T,7.35,M,A",
        "VWVBW,2.51,-0.32,A,2.60,-0.10,A",
        "VWVHW,,T,,M,5.12,N,9.48,K",
        "SDDPT,4.5,0.3",
        "SDDBT,14.8,f,4.5,M,2.5,F",
    )
] * 2000


def _rate(fn: Callable[[], None], n: int, repeats: int = 5) -> float:
    """Best items/s over a few repeats (the least disturbed by the rest of the machine)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return n / best


def bench_parse() -> None:
    """Print throughput figures and ratios against the str.split baseline."""
    lines = LINES
    texts = [ln.decode() for ln in lines]
    n = len(lines)

    def split_only() -> None:
        for s in texts:
            s.split(",")

    def ours() -> None:
        for ln in lines:
            parse_sentence(ln, 0.0, "bench")

    stream = b"".join(ln + b"\r\n" for ln in lines)

    def framed() -> None:
        f = LineFramer()
        for i in range(0, len(stream), 64):  # 64-byte reads, lines split across them
            for ln in f.feed(stream[i : i + 64]):
                parse_sentence(ln, 0.0, "bench")

    def library() -> None:
        for ln in lines:
            NMEAReader.parse(ln)

    base = _rate(split_only, n)
    r_ours = _rate(ours, n)
    r_framed = _rate(framed, n)
    r_lib = _rate(library, n, repeats=2)
    print(f"str.split baseline        {base:12,.0f} lines/s")
    print(f"parse_sentence            {r_ours:12,.0f} sentences/s  ({r_ours / base:.3f}× split)")
    print(
        f"LineFramer + parse        {r_framed:12,.0f} sentences/s  ({r_framed / base:.3f}× split)"
    )
    print(f"pynmeagps NMEAReader.parse{r_lib:12,.0f} sentences/s  ({r_lib / base:.3f}× split)")
    verdict = "OK" if r_framed >= 20_000 else "BELOW TARGET"
    print(f"target >= 20,000 sentences/s: {verdict}")


def _writer(fds: list[int], rate_hz: float, seconds: float) -> None:
    """Child process: write one MWV to each pty every 1/rate_hz s (an instrument's cadence)."""
    line = (with_checksum("WIMWV,214.8,R,10.1,N,A") + "\r\n").encode()
    period = 1.0 / rate_hz
    t_next = time.monotonic()
    end = t_next + seconds
    while t_next < end:
        for fd in fds:
            os.write(fd, line)
        t_next += period
        time.sleep(max(0.0, t_next - time.monotonic()))


async def _idle(seconds: float) -> float:
    t0 = time.process_time()
    await asyncio.sleep(seconds)
    return time.process_time() - t0


async def _readers(seconds: float, ports: int, rate_hz: float) -> tuple[float, int]:
    ptys = [os.openpty() for _ in range(ports)]
    for master, _ in ptys:
        tty.setraw(master)
    sensors = [
        SensorConfig(name=f"port{i}", port=os.ttyname(slave)) for i, (_, slave) in enumerate(ptys)
    ]
    try:
        async with SensorHub(sensors) as hub:
            # Polls a counter snapshot: the hub has no "all open" event, nor needs one.
            while not all(c.connected for c in hub.counters().values()):  # noqa: ASYNC110
                await asyncio.sleep(0.01)
            masters = [m for m, _ in ptys]
            child = await asyncio.create_subprocess_exec(
                sys.executable,
                __file__,
                "--writer",
                ",".join(map(str, masters)),
                "--rate",
                str(rate_hz),
                "--seconds",
                str(seconds),
                pass_fds=masters,
            )
            t0 = time.process_time()
            await asyncio.sleep(seconds)
            cpu = time.process_time() - t0
            await child.wait()
            await asyncio.sleep(0.2)
            parsed = sum(c.parsed for c in hub.counters().values())
    finally:
        for master, slave in ptys:
            os.close(master)
            os.close(slave)
    return cpu, parsed


def _own_code_us_per_line() -> float:
    """Microseconds of companiond's own work per line: frame, parse, count, hub ingest."""
    hub = SensorHub([SensorConfig(name="p", port="/dev/null")])
    hub.add_listener(lambda _r: None)
    on_data = hub._sources["p"]._on_data
    line = (with_checksum("WIMWV,214.8,R,10.1,N,A") + "\r\n").encode()
    n = 20_000

    def run() -> None:
        for _ in range(n):
            on_data(line)

    return 1e6 / _rate(run, n)


def bench_cpu(seconds: float, ports: int = 3, rate_hz: float = 50.0, repeats: int = 3) -> None:
    """Print the readers' CPU share against an idle loop of the same duration."""
    idle = asyncio.run(_idle(seconds))
    # Best of a few runs, as for throughput: the one least disturbed by other processes.
    runs = [asyncio.run(_readers(seconds, ports, rate_hz)) for _ in range(repeats)]
    busy, parsed = min(runs)
    all_runs = ", ".join(f"{cpu / seconds * 100:.3f}" for cpu, _ in runs)
    print(f"reader runs               {all_runs} % of one core (best is used)")
    expected = int(ports * rate_hz * seconds)
    share = (busy - idle) / seconds * 100.0
    own = _own_code_us_per_line()
    per_line = (busy - idle) / max(parsed, 1) * 1e6
    print(f"idle asyncio loop         {idle / seconds * 100:8.3f} % of one core over {seconds:g} s")
    print(
        f"readers {ports}×{rate_hz:g} lines/s     {busy / seconds * 100:8.3f} % of one core"
        f" ({parsed} of ~{expected} readings)"
    )
    ratio = busy / idle if idle > 0 else float("inf")
    print(f"readers minus idle        {share:8.3f} % of one core  ({ratio:.1f}× idle)")
    print(
        f"per line                  {per_line:8.1f} µs in all, of which {own:.1f} µs companiond's"
        " own (frame, parse, count, ingest); the rest is the reader's wakeup each tick"
        f" ({READ_BATCH_S:g} s: one for all ports) and the event loop around it"
    )
    print(f"target <= 1 % of one core: {'OK' if share <= 1.0 else 'ABOVE TARGET'}")
    print(f"target <= 20 µs per line: {'OK' if per_line <= 20.0 else 'ABOVE TARGET'}")


def main() -> None:
    """Run both benchmarks (or, with --writer, be the pty writer child)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rate", type=float, default=50.0, help=argparse.SUPPRESS)
    ap.add_argument("--writer", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.writer:
        _writer([int(x) for x in args.writer.split(",")], args.rate, args.seconds)
        return
    bench_parse()
    bench_cpu(args.seconds)


if __name__ == "__main__":
    main()
