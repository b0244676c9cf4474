"""What the daemon's periodic parts cost, in-process: µs per call, against the old way.

    python bench/cpu_parts.py

No simulator, no broker: each part timed on its own, hot (best of a few repeats), next to
the way it was done before the CPU budget work, measured in the same run:

- `Origin.to_geodetic` / `to_ned` (plain math) against pymap3d's scalar call (the control
  loop converts a few times a tick, the vehicle link at 10 Hz);
- `ControlLoop.status(stats=False)` (what telemetry and the state now take) against
  `status()` with the percentiles over a full statistics window;
- the instrument path per line: a 10-line batch (one read a tick) against a line per read,
  for the part that is companiond's own (frame, parse, count, ingest);
- the adaptive effect model's description (a matrix inverse) once a second for the snapshots
  against once per snapshot;
- `SensorHub.port_status` (each port's liveness) against a full counter snapshot per port;
- the vehicle watchdog's thread, armed and kicked at 10 Hz for a few seconds: sleeping to its
  deadline against the 50 Hz poll it had, as CPU and wakeups of that thread
  (/proc/self/task/TID/schedstat); on these machines the wakeups are the cost.

The event loop's share by part on the real daemon is `bench/daemon.py --parts`.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pymap3d

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from companiond.boat.flight import MODEL_INFO_S
from companiond.config import SensorConfig
from companiond.control.adaptive import AdaptiveEffectModel
from companiond.control.effect import DefaultEffectModel
from companiond.control.loop import STATS_WINDOW, ControlLoop
from companiond.geo import Origin
from companiond.sensors.hub import SensorHub
from companiond.sensors.nmea import with_checksum
from companiond.vehicle.watchdog import Watchdog
from tests.flight.fakes import FakeTime, FakeVehicle


def us_per_call(fn: Callable[[], object], n: int, repeats: int = 5) -> float:
    """Best µs per call over a few repeats (the least disturbed by the rest of the machine)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.thread_time()
        for _ in range(n):
            fn()
        best = min(best, time.thread_time() - t0)
    return best / n * 1e6


def thread_cost(tid: int, run: Callable[[], None]) -> tuple[float, float]:
    """CPU µs and wakeups per second of thread `tid` while `run()` runs."""

    def sample() -> tuple[float, int]:
        ns = int(Path(f"/proc/self/task/{tid}/schedstat").read_text().split()[0])
        status = Path(f"/proc/self/task/{tid}/status").read_text()
        woke = int(status.split("voluntary_ctxt_switches:", 1)[1].split()[0])
        return ns / 1e3, woke

    (us0, w0), t0 = sample(), time.monotonic()
    run()
    (us1, w1), dt = sample(), time.monotonic() - t0
    return (us1 - us0) / dt, (w1 - w0) / dt


def watchdog_costs(seconds: float = 3.0) -> tuple[tuple[float, float], tuple[float, float]]:
    """(µs/s, wakeups/s) of the watchdog thread: now, and with the old 50 Hz poll."""

    def kick_for(wd: Watchdog) -> None:
        wd.arm()
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            time.sleep(0.1)  # the control loop's 10 Hz
            wd.kick()
        wd.disarm()

    wd = Watchdog(0.6, lambda _late: True)
    wd.start()
    assert wd._thread.native_id is not None
    now = thread_cost(wd._thread.native_id, lambda: kick_for(wd))
    wd.close()

    old_wd = Watchdog(0.6, lambda _late: True)
    stop = threading.Event()

    def old_poll() -> None:  # the loop it had: check every 20 ms
        while not stop.wait(0.02):
            old_wd.due(time.monotonic())

    thread = threading.Thread(target=old_poll, daemon=True)
    thread.start()
    assert thread.native_id is not None
    old = thread_cost(thread.native_id, lambda: kick_for(old_wd))
    stop.set()
    thread.join()
    return now, old


def row(part: str, ours: float, old: float, per_s: float) -> None:
    """One line: µs now and before, the ratio, and % of one core at the nominal rate."""
    print(
        f"{part:44}{ours:10.1f}{old:10.1f}{old / ours:9.1f}x"
        f"{per_s:8.0f}{ours * per_s / 1e4:9.3f}{old * per_s / 1e4:9.3f}"
    )


def main() -> None:
    """Print the table."""
    print(
        f"{'part':44}{'µs now':>10}{'µs old':>10}{'old/now':>10}{'/s':>8}{'% now':>9}{'% old':>9}"
    )
    o = Origin(47.3769, 8.5417, 408.0)
    row(
        "Origin.to_geodetic vs pymap3d.ned2geodetic",
        us_per_call(lambda: o.to_geodetic(120.0, -40.0), 5000),
        us_per_call(lambda: pymap3d.ned2geodetic(120.0, -40.0, 0.0, o.lat, o.lon, o.alt), 500),
        20,
    )
    row(
        "Origin.to_ned vs pymap3d.geodetic2ned",
        us_per_call(lambda: o.to_ned(47.3779, 8.5427), 5000),
        us_per_call(
            lambda: pymap3d.geodetic2ned(47.3779, 8.5427, o.alt, o.lat, o.lon, o.alt), 2000
        ),
        40,
    )

    ft = FakeTime()
    loop = ControlLoop(FakeVehicle(ft), rate_hz=10.0, clock=ft.clock, sleep=ft.sleep)
    for i in range(STATS_WINDOW):  # a full window, as after ten minutes of flying
        loop._stats.periods.append(i * 1e-6)
        loop._stats.lateness.append(i * 1e-6)
        loop._stats.latency.append(i * 1e-6)
    row(
        "ControlLoop.status(stats=False) vs status()",
        us_per_call(lambda: loop.status(stats=False), 2000),
        us_per_call(loop.status, 100),
        6,  # telemetry 5 Hz, the state's poll 1 Hz
    )

    hub = SensorHub([SensorConfig(name="p", port="/dev/null")])
    hub.add_listener(lambda _r: None)
    on_data = hub._sources["p"]._on_data
    line = (with_checksum("WIMWV,214.8,R,10.1,N,A") + "\r\n").encode()
    batch = line * 10
    row(
        "instrument line, 10 a read vs one a read",
        us_per_call(lambda: on_data(batch), 2000) / 10,
        us_per_call(lambda: on_data(line), 20000),
        150,  # 3 ports at 50 lines/s, as bench/nmea.py
    )
    model = AdaptiveEffectModel(DefaultEffectModel())
    describe_us = us_per_call(model.describe, 2000)
    row(
        "effect model description, per snapshot",
        describe_us * MODEL_INFO_S / 6,  # once a second, shared by ~6 snapshots
        describe_us,  # taken for each snapshot
        6,
    )
    hub3 = SensorHub([SensorConfig(name=f"p{i}", port="/dev/null") for i in range(3)])
    row(
        "SensorHub.port_status vs a counter snapshot",
        us_per_call(hub3.port_status, 5000),
        us_per_call(lambda: {n: s.counters() for n, s in hub3._sources.items()}, 5000),
        6,  # telemetry 5 Hz, the state 1 Hz (3 ports)
    )
    print(
        "(µs of companiond's own code per call, hot; % of one core at the rate in /s. The\n"
        " wakeup each read used to cost, the larger part, is in bench/nmea.py's per-line figure.)"
    )
    (now_us, now_w), (old_us, old_w) = watchdog_costs()
    print()
    print(
        f"{'watchdog thread, armed, kicked at 10 Hz':44}{'µs/s':>10}{'wakeups/s':>11}{'% core':>9}"
    )
    print(f"{'  sleeps to its deadline (now)':44}{now_us:10.0f}{now_w:11.1f}{now_us / 1e4:9.3f}")
    print(f"{'  polls at 50 Hz (old)':44}{old_us:10.0f}{old_w:11.1f}{old_us / 1e4:9.3f}")


if __name__ == "__main__":
    main()
