"""Vehicle-link benchmark: what a setpoint costs, and how fast a stalled loop ends in HOLD.

Against the simulated boat (a `companiond sim` subprocess on loopback), through the real
MAVSDK 4.x binding:
  * `send_setpoint` latency (p50/p99) in local NED with a speed, against the bare cost of
    the event-loop → executor round trip every MAVSDK asyncio call pays (the baseline,
    measured in the same run), as a ratio;
  * the watchdog: the event loop is blocked with `time.sleep` right after a kick, and the
    time from the kick to the first HOLD in the sim's ground truth is read, against the
    configured limit (1/rate + margin) and the 1.5 s the issue allows.

Run:  .venv/bin/python bench/vehicle.py [--samples N] [--stalls N]
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from companiond.config import VehicleConfig
from companiond.sim.process import SimProcess, sim_process
from companiond.vehicle import Vehicle


def pct(values: list[float], q: float) -> float:
    """The q-quantile (0..1) of the values, nearest rank."""
    s = sorted(values)
    return s[min(len(s) - 1, round(q * (len(s) - 1)))]


async def executor_baseline(n: int) -> list[float]:
    """Seconds per bare run_in_executor round trip."""
    loop = asyncio.get_running_loop()
    out = []
    for _ in range(n):
        t = time.perf_counter()
        await loop.run_in_executor(None, lambda: None)
        out.append(time.perf_counter() - t)
    return out


async def setpoint_latency(v: Vehicle, n: int) -> list[float]:
    """Seconds per send_setpoint (local NED + velocity), while idling in HOLD."""
    assert v.origin is not None
    target = v.origin.to_geodetic(30.0, 10.0)
    out = []
    for _ in range(n):
        t = time.perf_counter()
        await v.send_setpoint(*target, 2.0)
        out.append(time.perf_counter() - t)
    return out


async def stall_to_hold(v: Vehicle, sim: SimProcess) -> float:
    """Seconds from the last kick before a blocked event loop to HOLD in the sim's truth."""
    assert v.origin is not None
    target = v.origin.to_geodetic(200.0, 0.0)
    await v.send_setpoint(*target, 2.0)
    await v.start_offboard()
    for _ in range(10):
        v.kick()
        await v.send_setpoint(*target, 2.0)
        await asyncio.sleep(0.1)
    v.kick()
    kicked = time.time()
    time.sleep(2.0)  # the stalled control loop  # noqa: ASYNC251
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        recs = [r for r in sim.truth() if float(r["t"]) >= kicked]
        holds = [float(r["t"]) for r in recs if r["mode"] == "HOLD"]
        if holds:
            return holds[0] - kicked
        await asyncio.sleep(0.2)
    raise RuntimeError("the sim never reported HOLD after the stall")


async def main() -> int:
    """Run the benchmark and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=500, help="setpoints to time")
    ap.add_argument("--stalls", type=int, default=3, help="stalled-loop trials")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    logging.getLogger("companiond.vehicle").setLevel(logging.CRITICAL)  # trips are expected
    async with sim_process() as sim, Vehicle(VehicleConfig(connection=sim.mavsdk_url)) as v:
        await v.wait_healthy()
        await v.arm()
        base = await executor_baseline(args.samples)
        sends = await setpoint_latency(v, args.samples)
        stalls = []
        for _ in range(args.stalls):
            stalls.append(await stall_to_hold(v, sim))
            await asyncio.sleep(1.0)
        limit = v.watchdog_timeout_s
    b50, b99 = pct(base, 0.5), pct(base, 0.99)
    s50, s99 = pct(sends, 0.5), pct(sends, 0.99)
    print(f"executor round trip (baseline)  p50 {b50 * 1e6:7.0f} us  p99 {b99 * 1e6:7.0f} us")
    print(f"send_setpoint (NED + speed)     p50 {s50 * 1e6:7.0f} us  p99 {s99 * 1e6:7.0f} us")
    print(f"  ratio to baseline             p50 {s50 / b50:7.2f}x    p99 {s99 / b99:7.2f}x")
    print(
        f"stalled loop: last kick -> HOLD in the sim: mean {statistics.fmean(stalls):.2f} s, "
        f"max {max(stalls):.2f} s (watchdog limit {limit:.2f} s; "
        f"max/limit {max(stalls) / limit:.2f}; allowed 1.5 s after the limit)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(asyncio.run(main()))
