"""How fast the failsafe acts: per fault, the time from the fault to the action, and to safe.

Each fault is made to happen in a fresh simulated boat (its control socket) while Flight
flies a 400 m line with the real MAVSDK. Three times are taken on the wall clock:
- fault → action: the policy's decision (the loop's `failsafe` or `interrupted` event);
- fault → safe: the boat in the safe state on the sim's ground truth (HOLD, or station
  kept, or, for a pilot's takeover, the daemon's last setpoint);
- the baseline, measured in the same run: PX4's own offboard-loss failsafe (an uplink cut:
  `COM_OF_LOSS_T` = 1 s in the simulated autopilot), against which each time is a ratio.

    .venv/bin/python bench/failsafe.py [--only NAME ...] [--repeat N]

These are the project's own simulated boat and autopilot: the PX4 side of each time (mode
switch latency, COM_OF_LOSS_T) is the sim's, not a real Pixhawk's.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import random
import statistics
import sys
import tempfile
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companiond.boat.flight import Flight
from companiond.config import Settings, load_settings
from companiond.geo import Origin
from companiond.sim.process import SimProcess, sim_process
from companiond.vehicle import VehicleError

ORIGIN = Origin(34.05, -81.21)
# The fault lands this much (at most, drawn from the seed) after 3 s of flight: the start
# returns on the heartbeat that shows OFFBOARD, so without it every fault lands at the same
# phase of the sim's 2 Hz heartbeat, and a mode change (a pilot's) shows ~0 s or ~0.5 s later
# by a race of milliseconds.
JITTER_S = 0.5


@dataclass(frozen=True)
class Fault:
    """One fault: how to cause it, and what counts as safe."""

    name: str
    inject: Callable[[SimProcess, Flight], Awaitable[Any]]
    safe: str  # "hold", "keep" or "quiet" (the daemon stops sending)
    settings: dict[str, Any]
    setup: Callable[[Flight], None] | None = None  # before the mission starts
    watch_s: float = 8.0  # how long after the fault to look


async def _abort_refused(sim: SimProcess, flight: Flight) -> None:
    await sim.refuse_modes({"HOLD"})
    with contextlib.suppress(VehicleError):
        await flight.abort()


async def _stall(_sim: SimProcess, flight: Flight) -> None:
    def block() -> None:
        if not getattr(block, "done", False):
            block.done = True  # type: ignore[attr-defined]
            time.sleep(2.5)  # the event loop itself hangs

    flight.on_tick(block)


FSYNC_S = 0.3  # an fsync on a Pi's SD card


def _slow_store(flight: Flight) -> None:
    """Every write of the mission state takes FSYNC_S, wherever it runs."""
    store = flight.store
    save = store.save

    def slow(record: dict[str, Any]) -> None:
        time.sleep(FSYNC_S)
        save(record)

    store.save = slow  # type: ignore[method-assign]


async def _silent_operator(_sim: SimProcess, flight: Flight) -> None:
    """The operator's last word is now; nothing follows (the limit is 3 s)."""
    flight.note_operator()


FAULTS = [
    Fault("uplink cut (baseline: PX4's own)", lambda s, f: s.set_link_directions(True, False),
          "hold", {}),
    Fault("GPS frozen", lambda s, f: s.freeze_gps(True), "hold", {}),
    Fault("GPS frozen, 300 ms fsync", lambda s, f: s.freeze_gps(True), "hold", {},
          _slow_store),
    Fault("GPS unhealthy", lambda s, f: s.freeze_gps(True, healthy=False), "hold", {}),
    Fault("downlink cut", lambda s, f: s.set_link_directions(False, True), "hold", {}),
    Fault("link cut both ways", lambda s, f: s.set_link(False), "hold", {}),
    Fault("pilot takes MANUAL", lambda s, f: s.pilot_mode("MANUAL"), "quiet", {}),
    Fault("HOLD refused (abort)", _abort_refused, "hold", {}),
    Fault("shallow water", lambda s, f: s.set_depth(0.8), "hold",
          {"failsafe": {"min_depth_m": 1.5}}),
    Fault(
        "battery low (RTL refused)",
        lambda s, f: s.set_battery(10.0),
        "hold",
        {"failsafe": {"battery_delay_s": 1.0}},
    ),
    Fault(
        "operator silent (3 s)",
        _silent_operator,
        "keep",
        {"failsafe": {"operator_timeout_s": 3.0}},
    ),
    Fault("control loop stalls 2.5 s", _stall, "hold", {}),
    Fault("sounder stops", lambda s, f: s.silence(sounder=True), "hold",
          {"failsafe": {"min_depth_m": 1.5}}),
    # battery_silent: 10 s without a report, then battery_delay_s; RTL refused: HOLD.
    Fault("battery report stops", lambda s, f: s.silence(battery=True), "hold",
          {"failsafe": {"battery_delay_s": 1.0}}, watch_s=14.0),
]  # fmt: skip


def _settings(sim: SimProcess, logs: Path, extra: dict[str, Any]) -> Settings:
    base: dict[str, Any] = {
        "vehicle": {"connection": sim.mavsdk_url, "connect_timeout_s": 15.0},
        "sensors": [{"name": "sim", "port": sim.pty_path, "baudrate": 38400}],
        "recorder": {"dir": str(logs)},
        "control": {"mode": "off"},
        "mqtt": {"enabled": False},
        "mission": {"state_file": str(logs / "state.json")},
    }
    for key, value in extra.items():
        base[key] = {**base.get(key, {}), **value}
    return load_settings(None, **base)


def _first_mode(sim: SimProcess, after: float, modes: set[str]) -> float | None:
    for rec in sim.truth():
        if rec["t"] >= after and rec["mode"] in modes:
            return float(rec["t"])
    return None


async def _run(fault: Fault, seed: int) -> tuple[float | None, float | None]:
    with tempfile.TemporaryDirectory(prefix="bench-failsafe-") as tmp:
        async with (
            sim_process(seed=seed) as sim,
            Flight(_settings(sim, Path(tmp), fault.settings)) as flight,
        ):
            acted: list[float] = []
            flight.on_event(
                lambda k, _t: (
                    acted.append(time.time()) if k in ("failsafe", "interrupted") else None
                )
            )
            if fault.setup is not None:
                fault.setup(flight)
            wps = [ORIGIN.to_geodetic(n, 0.0) for n in (0.0, 400.0)]
            await flight.start_mission(flight.build_mission(wps))
            await asyncio.sleep(3.0 + random.Random(seed).uniform(0.0, JITTER_S))
            t0 = time.time()
            await fault.inject(sim, flight)
            await asyncio.sleep(fault.watch_s)
            last_sp = flight.vehicle.last_setpoint
            keep = flight.snapshot().status.keeping
            await sim.set_link(True)
            await asyncio.sleep(1.2)
            action = (acted[0] - t0) if acted and acted[0] >= t0 else None
            if fault.safe == "hold":
                at = _first_mode(sim, t0, {"HOLD", "RTL"})
                safe = None if at is None else at - t0
            elif fault.safe == "keep":
                safe = action if keep is not None else None
            elif last_sp is not None:  # quiet: the daemon's last setpoint, on the wall clock
                sent = time.time() - (time.monotonic() - last_sp.t)
                safe = max(0.0, sent - t0)
            else:
                safe = None
            return action, safe


def _fmt(v: float | None) -> str:
    return "   —  " if v is None else f"{v:6.2f}"


async def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--only", nargs="*", help="faults whose name contains one of these words")
    ap.add_argument("--repeat", type=int, default=1, help="runs per fault (median shown)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.ERROR, format="%(levelname)s %(name)s: %(message)s")
    faults = [f for f in FAULTS if not args.only or any(w in f.name for w in args.only)]
    if not any(f.name.startswith("uplink") for f in faults):
        faults.insert(0, FAULTS[0])  # the baseline is always measured
    rows: list[tuple[str, float | None, float | None]] = []
    for i, fault in enumerate(faults):
        actions, safes = [], []
        for k in range(args.repeat):
            a, s = await _run(fault, seed=100 + 10 * i + k)
            if a is not None:
                actions.append(a)
            if s is not None:
                safes.append(s)
            print(f"  {fault.name}: action {_fmt(a)} s, safe {_fmt(s)} s", flush=True)
        rows.append(
            (
                fault.name,
                statistics.median(actions) if actions else None,
                statistics.median(safes) if safes else None,
            )
        )
    base = rows[0][2]
    print()
    print(f"{'fault':<34} {'→ action s':>10} {'→ safe s':>9} {'safe / PX4 own':>14}")
    for name, a, s in rows:
        ratio = "" if (s is None or not base) else f"{s / base:13.2f}×"
        print(f"{name:<34} {_fmt(a):>10} {_fmt(s):>9} {ratio:>14}")
    print("(safe: HOLD or RTL on the sim's truth; for the operator, station kept; for the pilot,")
    print(
        " the daemon's last setpoint. The baseline is PX4's own COM_OF_LOSS_T after an uplink cut.)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(asyncio.run(main(sys.argv[1:])))
