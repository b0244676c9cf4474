"""What the simulated boat costs: CPU seconds per simulated second at 50 Hz.

Runs, in this one process and for the same wall-clock time each:
  1. an empty asyncio loop ticking at 50 Hz with the sim's absolute deadlines (the baseline);
  2. the whole sim (physics, autopilot, MAVLink telemetry to a loopback port nobody reads,
     NMEA on its pty with nobody reading, the truth log to /dev/null);
and prints both CPU costs and their ratio, plus the cost of one bare physics step.

    python bench/sim_cost.py [seconds]
"""

from __future__ import annotations

import asyncio
import socket
import sys
import time
from collections.abc import Coroutine
from pathlib import Path
from typing import Any, TypeVar

from companiond.sim.physics import Actuation, HullParams, HullState, step
from companiond.sim.runner import SimBoat, SimOptions

RATE_HZ = 50.0
T = TypeVar("T")


async def empty_loop(seconds: float) -> None:
    loop = asyncio.get_running_loop()
    dt = 1.0 / RATE_HZ
    start = loop.time()
    for k in range(1, round(seconds * RATE_HZ) + 1):
        delay = start + k * dt - loop.time()
        if delay > 0:
            await asyncio.sleep(delay)


async def sim(seconds: float) -> tuple[int, int]:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        options = SimOptions(
            mavlink=f"udpout:127.0.0.1:{port}",
            rate_hz=RATE_HZ,
            wind_m_s=7.0,
            wind_from_deg=45.0,
            current_m_s=0.5,
            current_to_deg=90.0,
            truth=Path("/dev/null"),
        )
        async with SimBoat(options) as boat:
            await asyncio.sleep(seconds)
            return boat.steps, boat.overruns


def cpu_of(coro: Coroutine[Any, Any, T]) -> tuple[float, float, T]:
    """(CPU seconds, wall seconds, result) of running `coro` to completion."""
    c0, w0 = time.process_time(), time.monotonic()
    result = asyncio.run(coro)
    return time.process_time() - c0, time.monotonic() - w0, result


def physics_step_us(n: int = 20_000) -> float:
    p, s, cmd = HullParams(), HullState(u=3.0, thrust=117.0), Actuation(117.0, 0.1)
    t0 = time.perf_counter()
    for _ in range(n):
        s = step(p, s, cmd, 0.02, current=(0.0, 0.5), wind=(-5.0, -5.0))
    return (time.perf_counter() - t0) / n * 1e6


def main() -> None:
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 10.0
    base_cpu, _, _ = cpu_of(empty_loop(seconds))
    sim_cpu, wall, (steps, overruns) = cpu_of(sim(seconds))
    sim_seconds = steps / RATE_HZ
    base = base_cpu / seconds
    cost = sim_cpu / sim_seconds
    print(f"run: {seconds:.0f} s wall each, {RATE_HZ:.0f} Hz")
    print(f"empty asyncio loop : {base * 1000:7.2f} ms CPU per second")
    print(f"simulated boat     : {cost * 1000:7.2f} ms CPU per simulated second")
    print(f"ratio sim / empty  : {cost / base:7.1f} x   ({cost * 100:.2f} % of one core)")
    print(f"steps {steps} in {wall:.1f} s wall, overruns {overruns}")
    print(f"bare physics step  : {physics_step_us():7.1f} µs (RK4, wind + current)")


if __name__ == "__main__":
    main()
