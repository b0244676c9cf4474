"""Tracking benchmark: the paper's test pattern flown end to end through MAVSDK in the sim.

Every mode flies the same plan in its own simulated boat (`companiond sim` subprocess, its own
loopback port), with the same seed and forces, through the real daemon code (`Flight`: the
vehicle link on MAVSDK, the instruments over the sim's pty, the force estimate, the control
loop at 10 Hz and the recorder) — or, for the autopilot baselines, the PX4-like MISSION mode
of the sim uploaded through MAVSDK's MissionRaw.

The pattern: an octagon of straight legs (120 m; 50 m with --quick) whose headings step by
45° relative to the predominant force, at 3 m/s. The forces: wind 7 m/s from 45° with gusts,
and a 0.5 m/s current setting to 225° (downwind, so wind and current push the same way);
the current varies in space and time as the sim makes it. Scores use the sim's ground truth
(GPS noise is not tracking error), assign legs by the mission's own rule (acceptance radius
or passing the end) for every mode alike, and skip the first 10 m after each turn. Every
mode flies a 20 m run-in along the first leg's line first, unscored (RUN_IN_M).

Modes:
  (a) mission    the autopilot alone: PX4-like MISSION line following (baseline)
  (b) off        plain offboard waypoints: point-to-point to each leg's end (baseline)
  (c) reactive   carrot + feed-forward from the live estimate, default effect model
  (d) trained    as (c), with an effect model trained on (b)'s recorder log
  (f) floor      the autopilot alone in calm water: the floor navigation noise sets
  (e) predictive as (c), with a force map trained on (b)'s log (same forces, earlier run)
Where the current changes along the legs (``~``: the sim's steady field, ±60 % of speed and
±45° of set over 32-120 m, frozen in time, as a river's bends are):
  (s) survey~    reactive, recorded: the earlier survey of that water, along the same
                 lines (as repeated monitoring surveys are; plain waypoints in that field
                 yaw too much to train on: most samples are refused as turning)
  (g) reactive~  as (c), in that field
  (h) predictive~ as (e), with a force map trained on (s)'s log
The hard-weather case (--hard, issue 12): a 1.0 m/s current that varies across the water
(±30 % of speed, ±20° of set), 10 m/s wind with 50 % gusts (GUST_NOTE), beside the paper's, in the
same run, and a second calm-water floor flown by reactive itself:
  (r) reactive-calm  reactive in calm water: the floor of the daemon's own guidance
  (A) mission!   (B) off!   (C) reactive!   (D) trained! (on (B)'s log)   as (a)-(d)
Ratios are printed against both floors, (f) and (r); issue 12's targets use (r), reactive
itself in calm water (its figures, 1.24-1.30x and 2.1x "the calm floor", read that way).
That floor is mostly the GNSS estimate's own error (0.3 m, correlated over 20 s), which the
boat flies on and the truth scores: a hard-weather error on top of it shows in the ratio.

With miscalibrated instruments (paddle wheels reading 15 % high on both axes, the
anemometer mounted 8° off; `--case miscal` flies c,m,k,n):
  (m) miscal     as (c), instruments miscalibrated, the config as shipped (no calibration)
  (k) star       control off, the calibration star (`companiond plan calibration`'s legs,
                 100 m; 160 m without --quick) in that same miscalibrated sim, recorded
  (n) calibrated as (m), with the [calibration] that `companiond calibrate` found on (k)

Run:  .venv/bin/python bench/tracking.py [--quick] [--seed N] [--jobs N]
                 [--guidance lookahead_m=12 --guidance slip_gain_per_s=0.05 ...]
                 [--modes b,c,e,s,g,h]   (predictive mode's runs; the default flies a-f
                                          without (e))
                 [--case miscal]          (= --modes c,m,k,n: the instruments' case)
Phase 1 runs (a), (b), (c), (f), (s), (g) concurrently (--jobs limits it); phase 2 trains
on (b)'s log and runs (d) and (e), trains a map on (s)'s log and runs (h), and calibrates
on (k)'s log and runs (n). It prints progress, one table, the ratios and the issue-6
targets (and issue 11's for e, h; issue 12's for m, n).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import itertools
import json
import logging
import math
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))  # for tests.support.sim, the sim launcher the tests use

from companiond.analysis.evaluate import Evaluation, Track, read_truth, sequential_track  # noqa: E402
from companiond.geo import Origin  # noqa: E402

SELF = str(Path(__file__).resolve())
ORIGIN = Origin(34.05, -81.21)  # the sim's default start point and local origin
SPEED_M_S = 3.0
ACCEPTANCE_M = 3.0
SKIP_M = 10.0
WIND = {"wind": 7.0, "wind_from": 45.0}
CURRENT = {"current": 0.5, "current_to": 225.0}
FORCE_BEARING_DEG = 225.0  # where the predominant force pushes
SETTLE_S = 6.0  # every mode waits as long after connecting, so the estimate is warm
# A run-in line before the first scored leg, as surveys fly: during the settle the boat
# idles and drifts (in hard weather ~7 m along and 1.5 m off), and without it the first
# leg scored the recovery from that drift, not the line following.
RUN_IN_M = 20.0
MODES: dict[str, str] = {
    "a": "mission",
    "b": "off",
    "c": "reactive",
    "d": "trained",
    "f": "floor",
    "e": "predictive",
    "s": "survey~",
    "g": "reactive~",
    "h": "predictive~",
    "r": "reactive-calm",
    "A": "mission!",
    "B": "off!",
    "C": "reactive!",
    "D": "trained!",
    "m": "miscal",
    "k": "star",
    "n": "calibrated",
}
HARD_MODES = ("r", "A", "B", "C", "D")
# The hard weather: twice the paper's current, varying across the water, and a gusty gale.
# GUST_NOTE: "50 % gusts" read as a forecaster reads it, a gust factor of 1.5 (gusts to
# 15 m/s on a 10 m/s mean), which with the usual peak factor of about 2.5 is a turbulence
# intensity of 0.2: the sim's `gust`, a standard deviation, is 0.2. Until session 5 it was
# 0.5, a standard deviation of 5 m/s, whose 3-sigma gusts reach 25 m/s (storm force 10):
# on some seeds the simulated hull then lies at full nozzle lock and cannot hold heading,
# which no setpoint fixes (bench/hull.py --weather storm still flies it).
GUST_STD = 0.2
HARD = {
    "wind": 10.0,
    "wind_from": 45.0,
    "gust": GUST_STD,
    "current": 1.0,
    "current_to": 225.0,
    "current_variation": 0.3,
    "current_turn": 20.0,
}
# The miscalibrated instruments of (m), (k), (n): `companiond sim` options.
MISCAL = {"wheel_long_scale": 1.15, "wheel_trans_scale": 1.15, "wind_angle_offset": 8.0}
STAR_LEG_M = {True: 100.0, False: 160.0}  # by --quick
# The along-leg varying current of (s), (g), (h): the sim's own field, made strong and steady.
VARYING = {
    "current_variation": 0.6,
    "current_turn": 45.0,
    "current_scale": 0.4,
    "steady_current": True,
}


def star(leg_m: float) -> list[tuple[float, float]]:
    """The calibration star's points (N, E) around the origin, as `plan calibration` draws it."""
    from companiond.coverage.calibration import calibration_route

    route, _ = calibration_route(leg_m, WIND["wind_from"])
    return [(float(n), float(e)) for e, n in route.xy]


def plan(leg_m: float, legs: int = 8) -> list[tuple[float, float]]:
    """The origin, the run-in's end, then the octagon (N, E); leg k heads FORCE + 45°·k."""
    h0 = math.radians(FORCE_BEARING_DEG)
    pts = [(0.0, 0.0), (RUN_IN_M * math.cos(h0), RUN_IN_M * math.sin(h0))]
    for k in range(legs):
        h = math.radians(FORCE_BEARING_DEG + 45.0 * k)
        n, e = pts[-1]
        pts.append((n + leg_m * math.cos(h), e + leg_m * math.sin(h)))
    return pts


# -- worker side: one mode in one process -----------------------------------------------


def _say(**msg: Any) -> None:
    print(json.dumps(msg), flush=True)


async def _worker(job: dict[str, Any]) -> dict[str, Any]:
    from tests.support.sim import sim_process

    out = Path(job["out"])
    await asyncio.to_thread(out.mkdir, parents=True, exist_ok=True)
    truth = out / "truth.jsonl"
    wps = [ORIGIN.to_geodetic(n, e) for n, e in job["plan"]]
    async with sim_process(truth=truth, **job["sim"]) as sim:
        if job["kind"] == "mission":
            t0, t1, state, stats = await _fly_mission(sim.mavsdk_url, wps, job)
        else:
            t0, t1, state, stats = await _fly_offboard(sim.mavsdk_url, sim.pty_path, wps, out, job)
        await asyncio.sleep(1.5)  # the truth log flushes about once a second
    return {"t0": t0, "t1": t1, "state": state, "truth": str(truth), "loop": stats}


async def _fly_mission(
    url: str, wps: list[tuple[float, float]], job: dict[str, Any]
) -> tuple[float, float, str, dict[str, Any] | None]:
    from companiond.config import VehicleConfig
    from companiond.vehicle import Vehicle

    async with Vehicle(VehicleConfig(connection=url, connect_timeout_s=20.0)) as v:
        await v.wait_healthy()
        await asyncio.sleep(SETTLE_S)
        await v.arm()
        t0 = time.time()
        await v.start_mission_mode(wps, SPEED_M_S, acceptance_radius_m=ACCEPTANCE_M)
        deadline = time.monotonic() + job["timeout_s"]
        state = "timeout"
        while time.monotonic() < deadline:
            await asyncio.sleep(0.5)
            if await v.mission_finished():
                state = "done"
                break
        t1 = time.time()
        await v.hold()
    return t0, t1, state, None


async def _fly_offboard(
    url: str, pty: str, wps: list[tuple[float, float]], out: Path, job: dict[str, Any]
) -> tuple[float, float, str, dict[str, Any] | None]:
    from companiond.boat.flight import Flight, guidance_params
    from companiond.config import load_settings

    control: dict[str, Any] = {"mode": job["control"]}
    extra: dict[str, Any] = {}
    if job.get("calibration"):
        extra["calibration"] = job["calibration"]
    if job.get("model"):
        control["effect_model"] = job["model"]
    if job.get("forcemap"):
        control["forcemap"] = job["forcemap"]
    settings = load_settings(
        None,
        vehicle={"connection": url, "connect_timeout_s": 20.0},
        sensors=[{"name": "sim", "port": pty, "baudrate": 38400}],
        recorder={"dir": str(out / "logs")},
        control=control,
        mqtt={"enabled": False},
        **extra,
    )
    flight = Flight(
        settings,
        guidance=guidance_params(settings, **job.get("guidance", {})),
        **job.get("loop", {}),
    )
    legs = len(wps) - 1
    flight.on_event(
        lambda kind, text: _say(progress=text, legs=legs) if kind == "mission" else None
    )
    async with flight:
        await flight.vehicle.wait_healthy()
        await asyncio.sleep(SETTLE_S)
        flight.loop.reset_stats()
        mission = flight.build_mission(wps, speed_m_s=SPEED_M_S)
        t0 = time.time()
        await flight.start_mission(mission)
        try:
            end = await flight.wait_mission_end(or_interrupted=True, timeout_s=job["timeout_s"])
            state = str(end)
        except TimeoutError:
            state = "timeout"
        t1 = time.time()
        snap = flight.snapshot()
        if not mission.finished:
            await flight.abort()
    assert snap.status.stats is not None  # snapshot() takes the loop statistics by default
    stats = snap.status.stats.as_dict()
    stats["fallback_reason"] = snap.status.fallback_reason
    stats["effect_model"] = snap.effect_model
    stats["note"] = snap.status.note
    return t0, t1, state, stats


# -- parent side -------------------------------------------------------------------------


@dataclass
class Run:
    """One mode's outcome."""

    key: str
    name: str
    result: dict[str, Any] | None = None
    evaluation: Evaluation | None = None
    error: str | None = None


def score_points(
    pts: list[tuple[float, float]], points: list[tuple[float, float, float]]
) -> Evaluation:
    """Cross-track figures of (t, n, e) truth points on `plan`'s legs; the run-in is not scored."""
    legs = list(itertools.pairwise(pts))
    track = sequential_track(legs, points, acceptance_radius_m=ACCEPTANCE_M)
    scored = Track(legs={k: ab for k, ab in track.legs.items() if k > 0}, mission=track.mission)
    for t, n, e, k in zip(track.t, track.n, track.e, track.leg, strict=True):
        if k > 0:
            a, b = track.legs[k]
            scored.add(t, n, e, leg=k, a=a, b=b)
    return scored.evaluate(skip_m=SKIP_M, threshold_m=1.0)


def score(result: dict[str, Any], pts: list[tuple[float, float]]) -> Evaluation:
    """Cross-track figures of one run, from its truth, by the common rule."""
    rows = [r for r in read_truth(result["truth"]) if result["t0"] <= float(r["t"]) <= result["t1"]]
    pos = [(float(r["t"]), *ORIGIN.to_ned(float(r["lat"]), float(r["lon"]))) for r in rows]
    return score_points(pts, pos)


async def run_worker(run: Run, job: dict[str, Any], sem: asyncio.Semaphore) -> None:
    """Run one mode in a subprocess, relaying its progress."""
    async with sem:
        started = time.monotonic()
        print(f"  ({run.key}) {run.name}: starting", flush=True)
        proc = await asyncio.create_subprocess_exec(
            sys.executable,
            SELF,
            "--worker",
            json.dumps(job),
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.PIPE,
        )
        assert proc.stdout is not None
        assert proc.stderr is not None
        err_task = asyncio.create_task(proc.stderr.read())
        async for raw in proc.stdout:
            with contextlib.suppress(json.JSONDecodeError):
                msg = json.loads(raw)
                if "progress" in msg:
                    el = time.monotonic() - started
                    print(f"  ({run.key}) {run.name}: {msg['progress']} [{el:.0f} s]", flush=True)
                elif "result" in msg:
                    run.result = msg["result"]
                elif "error" in msg:
                    run.error = msg["error"]
        await proc.wait()
        stderr = (await err_task).decode(errors="replace")
        if run.result is None and run.error is None:
            run.error = f"worker exited {proc.returncode}: {stderr[-1500:]}"
        el = time.monotonic() - started
        print(f"  ({run.key}) {run.name}: finished in {el:.0f} s", flush=True)


def overrides(pairs: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for kv in pairs:
        k, v = kv.split("=", 1)
        if v.lower() in ("true", "false"):
            out[k] = v.lower() == "true"
        else:
            try:
                out[k] = float(v)
            except ValueError:
                out[k] = v  # a name, e.g. offboard_contract=feed_forward

    return out


def _fmt(v: float | None, spec: str = ".2f") -> str:
    return "-" if v is None or not math.isfinite(v) else format(v, spec)


def _cut(x: float, base: float) -> float | None:
    return None if not (math.isfinite(x) and math.isfinite(base) and base > 0) else 1 - x / base


def report(runs: dict[str, Run], issue6: bool = True) -> bool:
    """Print the table, the ratios and the targets; True when every target holds."""
    print()
    head = (
        f"{'mode':<14} {'max m':>7} {'mean m':>7} {'p95 m':>7} {'>1 m':>6} {'path m':>7} "
        f"{'max/b':>6} {'max/a':>6} {'max/f':>6} {'mean/b':>7} {'jit p99':>8}"
    )
    print(head)
    print("-" * len(head))
    ev = {k: r.evaluation for k, r in runs.items()}

    def mx(k: str) -> float:
        e = ev.get(k)
        return e.overall.max_abs_xte_m if e is not None else math.nan

    def mean(k: str) -> float:
        e = ev.get(k)
        return e.overall.mean_abs_xte_m if e is not None else math.nan

    for k, r in runs.items():
        label = f"({k}) {r.name}"
        e = r.evaluation
        if e is None:
            print(f"{label:<14} failed: {r.error or (r.result or {}).get('state')}")
            continue
        o = e.overall
        loop = (r.result or {}).get("loop") or {}
        jit = loop.get("period_error_p99_frac")
        print(
            f"{label:<14} {_fmt(o.max_abs_xte_m):>7} {_fmt(o.mean_abs_xte_m):>7} "
            f"{_fmt(o.p95_abs_xte_m):>7} {_fmt(100 * o.frac_over, '.1f'):>5}% "
            f"{_fmt(o.path_m, '.0f'):>7} {_fmt(o.max_abs_xte_m / mx('b')):>6} "
            f"{_fmt(o.max_abs_xte_m / mx('a')):>6} {_fmt(o.max_abs_xte_m / mx('f')):>6} "
            f"{_fmt(o.mean_abs_xte_m / mean('b')):>7} "
            f"{(_fmt(100 * jit, '.1f') + '%') if jit is not None else '-':>8}"
        )
    print()
    for k in ("c", "d"):
        rk = runs.get(k)
        loop = ((rk.result if rk else None) or {}).get("loop") or {}
        if loop:
            print(
                f"({k}) loop: p50 period error {_fmt(1000 * (loop['period_error_p50_s'] or 0))} "
                f"ms, p99 {_fmt(1000 * (loop['period_error_p99_s'] or 0))} ms, missed "
                f"{loop['missed_ticks']}, latency p50/p99 "
                f"{_fmt(1000 * (loop['latency_p50_s'] or 0), '.0f')}/"
                f"{_fmt(1000 * (loop['latency_p99_s'] or 0), '.0f')} ms, model "
                f"{loop.get('effect_model', {}).get('name')}"
            )
    for k in ("b", "c", "d"):
        loop = ((runs[k].result or {}).get("loop") or {}) if k in runs else {}
        jit = loop.get("period_error_p99_frac")
        if jit is not None:
            print(f"({k}) loop p99 period error {100 * jit:.1f}% of the period (target <= 5%)")
    ok = True
    if not issue6:
        return ok
    print("\ntargets (issue 6), same seed, same run:")
    for k in ("c", "d"):
        e = ev.get(k)
        if e is None:
            continue
        checks = [
            ("max cut vs (b) >= 80%", _cut(mx(k), mx("b")), 0.80, True),
            ("max cut vs (a) >= 40%", _cut(mx(k), mx("a")), 0.40, True),
            ("path > 1 m <= 2%", e.overall.frac_over, 0.02, False),
            ("max <= 1.25 x floor (f)", mx(k) / mx("f") if mx("f") > 0 else None, 1.25, False),
        ]
        loop = ((runs[k].result or {}).get("loop")) or {}
        checks.append(
            ("loop p99 period error <= 5%", loop.get("period_error_p99_frac"), 0.05, False)
        )
        for name, value, target, at_least in checks:
            good = value is not None and (value >= target if at_least else value <= target)
            ok &= good
            shown = (
                "-" if value is None else f"{100 * value:.1f}%" if "%" in name else f"{value:.2f}"
            )
            print(f"  ({k}) {name:<30} {shown:>8}  {'PASS' if good else 'MISS'}")
    return ok


async def _phase2(
    runs: dict[str, Run],
    job: dict[str, Any],
    base: Path,
    sem: asyncio.Semaphore,
    pts: list[tuple[float, float]],
    *,
    key: str = "d",
    on: str = "b",
) -> None:
    """Train the effect model on (on)'s log, then fly (key) with it."""
    from companiond.control.effecttraining import train_from_logs

    print(f"phase 2: train on ({on})'s log, then ({key})", flush=True)
    model_path = base / f"effect-{on}.skops"
    try:
        _, fit, _ = await asyncio.to_thread(
            train_from_logs,
            [base / on / "logs"],
            model_path,
            progress=lambda m: print(f"  train ({on}): {m}"),
        )
    except Exception as exc:
        runs[key].error = f"training failed: {exc}"
        return
    print(f"  train ({on}): {json.dumps(fit.as_dict(), default=str)[:400]}")
    await run_worker(runs[key], {**job, "model": str(model_path)}, sem)
    if runs[key].result is not None:
        runs[key].evaluation = score(runs[key].result or {}, pts)


def report_hard(runs: dict[str, Run]) -> bool:
    """The issue-12 targets: both weathers against both calm floors, same seed, same run."""

    def ev(k: str) -> Evaluation | None:
        r = runs.get(k)
        return r.evaluation if r is not None else None

    def mx(k: str) -> float:
        e = ev(k)
        return e.overall.max_abs_xte_m if e is not None else math.nan

    print("\nhard weather (issue 12): max / floor, (f) autopilot calm and (r) reactive calm")
    print(f"{'mode':<16} {'max m':>7} {'>1 m':>6} {'max/f':>6} {'max/r':>6} {'max/A':>6}")
    for k in ("a", "b", "c", "d", "A", "B", "C", "D"):
        e = ev(k)
        if e is None:
            continue
        o = e.overall
        print(
            f"({k}) {runs[k].name:<12} {_fmt(o.max_abs_xte_m):>7} "
            f"{_fmt(100 * o.frac_over, '.1f'):>5}% {_fmt(o.max_abs_xte_m / mx('f')):>6} "
            f"{_fmt(o.max_abs_xte_m / mx('r')):>6} {_fmt(o.max_abs_xte_m / mx('A')):>6}"
        )
    print_adaptive(runs, ("c", "C", "r"))
    ok = True
    e_c = ev("C")
    checks = [
        ("(C) max <= 1.25 x floor (r)", mx("C") / mx("r"), 1.25),
        ("(C) path > 1 m <= 2%", e_c.overall.frac_over if e_c is not None else None, 0.02),
        ("(c) max <= 1.1 x floor (r)", mx("c") / mx("r"), 1.10),
    ]
    print("targets (issue 12), same seed, same run:")
    for name, value, target in checks:
        good = value is not None and math.isfinite(value) and value <= target
        ok &= good
        shown = "-" if value is None else f"{100 * value:.1f}%" if "%" in name else f"{value:.2f}"
        print(f"  {name:<34} {shown:>8}  {'PASS' if good else 'MISS'}")
    return ok


async def _phase2_calibrate(
    runs: dict[str, Run],
    job: dict[str, Any],
    base: Path,
    sem: asyncio.Semaphore,
    pts: list[tuple[float, float]],
) -> None:
    """`companiond calibrate` on (k)'s star, then fly (n) with what it found."""
    from companiond.maps.calibrate import (
        CalibrationError,
        calibrate,
        read_observations,
        toml_snippet,
    )

    print("phase 2: calibrate on (k)'s star, then (n)", flush=True)
    try:
        obs = await asyncio.to_thread(
            read_observations,
            [base / "k" / "logs"],
            progress=lambda m: print(f"  calibrate: {m}", flush=True),
        )
        fits = calibrate(obs)
    except CalibrationError as exc:
        runs["n"].error = f"calibration failed: {exc}"
        return
    snippet = toml_snippet(fits)
    print("  " + snippet.strip().replace("\n", "\n  "), flush=True)
    calibration: dict[str, dict[str, float]] = {}
    for f in fits:
        calibration.setdefault(f.port, {}).update({e.name: e.value for e in f.estimates})
    runs["n"].result = None
    await run_worker(runs["n"], {**job, "calibration": calibration}, sem)
    if runs["n"].result is not None:
        runs["n"].evaluation = score(runs["n"].result or {}, pts)


def print_adaptive(runs: dict[str, Run], keys: tuple[str, ...]) -> None:
    """What the online adaptation learnt in each run, and whether it flew."""
    for k in keys:
        loop = ((runs[k].result if k in runs else None) or {}).get("loop") or {}
        adaptive = (loop.get("effect_model") or {}).get("adaptive")
        if adaptive:
            learnt = {n: round(v, 3) for n, v in adaptive["parameters"].items()}
            print(
                f"({k}) adaptive: in use {adaptive['in_use']}, updates {adaptive['updates']}, "
                f"parameters {json.dumps(learnt)}"
            )


def report_miscal(runs: dict[str, Run]) -> bool:
    """The issue-12 targets: miscalibrated instruments against the calibrated run (c)."""

    def mx(k: str) -> float:
        e = runs[k].evaluation if k in runs else None
        return e.overall.max_abs_xte_m if e is not None else math.nan

    ok = True
    print_adaptive(runs, ("c", "m", "n"))
    print("\ntargets (issue 12), same seed, same run, the shipped config (online adaptation on):")
    # A run that did not finish its mission (a failsafe on a loaded machine) is no baseline.
    unfinished = [
        f"({k}) {(runs[k].result or {}).get('state')}"
        for k in ("c", "m", "n")
        if k in runs and (runs[k].result or {}).get("state") != "done"
    ]
    if unfinished:
        print(f"  not comparable, mission not done: {', '.join(unfinished)}  MISS")
        return False
    for key, target in (("m", 1.2), ("n", 1.1)):
        if key not in runs:
            continue
        ratio = mx(key) / mx("c") if mx("c") > 0 else math.nan
        good = math.isfinite(ratio) and ratio <= target
        ok &= good
        name = f"({key}) max / (c) max <= {target}"
        print(f"  {name:<34} {_fmt(ratio):>8}  {'PASS' if good else 'MISS'}")
    return ok


def modes_flown(logs: Path) -> dict[str, int]:
    """Ticks flown in each control mode during the mission, from a run's recorder log."""
    from companiond.samplelog import read_samples

    counts: dict[str, int] = {}
    if logs.is_dir():
        for rec in read_samples([logs]):
            mode = rec.get("control_mode")
            if rec.get("mission_state") == "running" and isinstance(mode, str):
                counts[mode] = counts.get(mode, 0) + 1
    return counts


async def _phase2_map(
    runs: dict[str, Run],
    key: str,
    survey: str,
    job: dict[str, Any],
    base: Path,
    sem: asyncio.Semaphore,
    pts: list[tuple[float, float]],
) -> None:
    """Train a force map on `survey`'s log, then fly `key` in predictive mode with it."""
    from companiond.maps.forcefit import train_from_logs as train_map

    print(f"phase 2: train a force map on ({survey})'s log, then ({key})", flush=True)
    path = base / f"{survey}.forcemap.skops"
    try:
        await asyncio.to_thread(
            train_map,
            [base / survey / "logs"],
            path,
            progress=lambda m: print(f"  map ({survey}): {m}", flush=True),
        )
    except Exception as exc:
        runs[key].error = f"map training failed: {exc}"
        return
    await run_worker(runs[key], {**job, "forcemap": str(path)}, sem)
    if runs[key].result is not None:
        runs[key].evaluation = score(runs[key].result or {}, pts)


def report_predictive(runs: dict[str, Run], base: Path) -> bool:
    """The issue-11 targets: predictive against reactive, same seed, same run."""

    def mx(k: str) -> float:
        e = runs[k].evaluation if k in runs else None
        return e.overall.max_abs_xte_m if e is not None else math.nan

    ok = True
    print("\ntargets (issue 11), same seed, same run:")
    for k in ("e", "h"):
        if k in runs:
            flown = modes_flown(base / k / "logs")
            total = sum(flown.values()) or 1
            shares = ", ".join(f"{m} {100 * n / total:.0f}%" for m, n in sorted(flown.items()))
            loop = (runs[k].result or {}).get("loop") or {}
            why = loop.get("fallback_reason")
            print(f"  ({k}) ticks flown: {shares or '-'}; last fallback: {why}")
    checks = []
    if "h" in runs and "g" in runs:
        checks.append(("(h) max cut vs (g) >= 20%", _cut(mx("h"), mx("g")), 0.20, True))
    if "e" in runs and "c" in runs:
        ratio = mx("e") / mx("c") if mx("c") > 0 else None
        checks.append(("(e) max / (c) max <= 1.05", ratio, 1.05, False))
    for name, value, target, at_least in checks:
        good = (
            value is not None
            and math.isfinite(value)
            and (value >= target if at_least else value <= target)
        )
        ok &= good
        shown = "-" if value is None else f"{100 * value:.1f}%" if "%" in name else f"{value:.2f}"
        print(f"  {name:<34} {shown:>8}  {'PASS' if good else 'MISS'}")
    return ok


async def main(args: argparse.Namespace) -> int:
    """Run every mode, score them and print the table."""
    leg_m = 50.0 if args.quick else 120.0
    pts = plan(leg_m)
    gparams = overrides(args.guidance)
    lparams = overrides(args.loop)
    base = Path(args.out or tempfile.mkdtemp(prefix="companiond-tracking-"))
    timeout_s = 8 * leg_m / SPEED_M_S * 2.5 + 60
    # Every boat starts pointing down the first leg.
    sim_forces = {**WIND, **CURRENT, "seed": args.seed, "heading": FORCE_BEARING_DEG}
    calm = {"seed": args.seed, "heading": FORCE_BEARING_DEG}
    varying = {**sim_forces, **VARYING}
    miscal = {**sim_forces, **MISCAL}
    jobs: dict[str, dict[str, Any]] = {
        "a": {"kind": "mission", "sim": sim_forces},
        "b": {"kind": "offboard", "control": "off", "sim": sim_forces},
        "c": {"kind": "offboard", "control": "reactive", "sim": sim_forces},
        "f": {"kind": "mission", "sim": calm},
        "s": {"kind": "offboard", "control": "reactive", "sim": varying},
        "g": {"kind": "offboard", "control": "reactive", "sim": varying},
        "m": {"kind": "offboard", "control": "reactive", "sim": miscal},
        "k": {"kind": "offboard", "control": "off", "sim": miscal},
    }
    hard = {**HARD, "seed": args.seed, "heading": FORCE_BEARING_DEG}
    jobs.update(
        {
            "r": {"kind": "offboard", "control": "reactive", "sim": calm},
            "A": {"kind": "mission", "sim": hard},
            "B": {"kind": "offboard", "control": "off", "sim": hard},
            "C": {"kind": "offboard", "control": "reactive", "sim": hard},
        }
    )
    for k, job in jobs.items():
        job.update(plan=pts, out=str(base / k), timeout_s=timeout_s, guidance=gparams, loop=lparams)
    star_pts = star(STAR_LEG_M[args.quick])
    star_len = sum(math.dist(p, q) for p, q in itertools.pairwise(star_pts))
    jobs["k"].update(plan=star_pts, timeout_s=star_len / SPEED_M_S * 2.5 + 60)
    runs = {k: Run(k, MODES[k]) for k in MODES}
    print(
        f"tracking benchmark: octagon of {leg_m:.0f} m legs at {SPEED_M_S} m/s, wind "
        f"{WIND['wind']} m/s from {WIND['wind_from']}°, current {CURRENT['current']} m/s to "
        f"{CURRENT['current_to']}°, seed {args.seed}; skipping {SKIP_M:.0f} m after turns\n"
        f"output in {base}",
        flush=True,
    )
    started = time.monotonic()
    wanted = set(("c,m,k,n" if args.case == "miscal" else args.modes).split(","))
    if args.hard:
        wanted |= set(HARD_MODES) | {"a", "b", "c", "f"}
    jobs = {k: j for k, j in jobs.items() if k in wanted}
    print("phase 1: " + " ".join(f"({k})" for k in jobs), flush=True)
    sem = asyncio.Semaphore(args.jobs)
    await asyncio.gather(*(run_worker(runs[k], jobs[k], sem) for k in jobs))
    for k in jobs:
        if runs[k].result is not None and k != "k":
            runs[k].evaluation = score(runs[k].result or {}, pts)

    def later(key: str, control: str, forces: dict[str, Any]) -> dict[str, Any]:
        return {
            "kind": "offboard",
            "control": control,
            "sim": forces,
            "plan": pts,
            "out": str(base / key),
            "timeout_s": timeout_s,
            "guidance": gparams,
            "loop": lparams,
        }

    phase2 = []
    for key, needs in (("d", "b"), ("e", "b"), ("h", "s"), ("D", "B"), ("n", "k")):
        if key not in wanted:
            continue
        if runs[needs].result is None:
            runs[key].error = f"not run (it needs ({needs}) in the same run)"
        elif key == "n":
            phase2.append(_phase2_calibrate(runs, later("n", "reactive", miscal), base, sem, pts))
        elif key == "d":
            phase2.append(_phase2(runs, later("d", "reactive", sim_forces), base, sem, pts))
        elif key == "D":
            phase2.append(
                _phase2(runs, later("D", "reactive", hard), base, sem, pts, key="D", on="B")
            )
        else:
            forces = sim_forces if key == "e" else varying
            phase2.append(
                _phase2_map(runs, key, needs, later(key, "predictive", forces), base, sem, pts)
            )
    await asyncio.gather(*phase2)
    always = ("a", "b", "c", "f") if args.case is None else ()
    shown = [k for k in ("a", "b", "c", "d", "f") if k in wanted or k in always]
    shown += [k for k in ("e", "s", "g", "h", "m", "n", *HARD_MODES) if k in wanted]
    runs = {k: runs[k] for k in shown}
    ok = report(runs, issue6=args.case is None)
    if wanted & set(HARD_MODES):
        ok &= report_hard(runs)
    if wanted & {"e", "h"}:
        ok &= report_predictive(runs, base)
    if wanted & {"m", "n"}:
        ok &= report_miscal(runs)
    print(f"\n{time.monotonic() - started:.0f} s in all")
    return 0 if ok else 1


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--quick", action="store_true", help="50 m legs instead of 120 m")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--jobs", type=int, default=4, help="modes flown at once (default 4)")
    p.add_argument("--out", help="keep logs and truth here (default: a temp directory)")
    p.add_argument(
        "--guidance", action="append", default=[], help="GuidanceParams override, key=value"
    )
    p.add_argument(
        "--loop", action="append", default=[], help="ControlLoop option, e.g. turn_lag_s=1.0"
    )
    p.add_argument(
        "--modes",
        default="a,b,c,d,f",
        help="which modes to fly (default a,b,c,d,f; add e,s,g,h for predictive mode)",
    )
    p.add_argument(
        "--hard",
        action="store_true",
        help="add the hard-weather case (r, A-D) and what it is compared with (a, b, c, f)",
    )
    p.add_argument(
        "--case",
        choices=("miscal",),
        help="miscal: the miscalibrated-instruments case, c,m,k,n (overrides --modes)",
    )
    p.add_argument("--worker", help=argparse.SUPPRESS)
    return p.parse_args(argv)


if __name__ == "__main__":
    ns = parse()
    if ns.worker:
        logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
        try:
            res = asyncio.run(_worker(json.loads(ns.worker)))
        except Exception as exc:
            _say(error=f"{type(exc).__name__}: {exc}")
            raise SystemExit(1) from exc
        _say(result=res)
        raise SystemExit(0)
    raise SystemExit(asyncio.run(main(ns)))
