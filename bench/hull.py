"""The tracking bench's pattern on the in-process hull, through the real control loop, fast.

`bench/tracking.py` flies every mode in real time through MAVSDK and the sim's subprocess;
this flies the same octagon (legs heading the predominant force + 45°·k) on the same
simulated world (`companiond.sim.runner.build_world`, the same seeds and options), with the
daemon's own `ControlLoop`, `Steering`, `ReactiveCorrector` and force estimator, the sim's
NMEA instruments parsed by the daemon's parser, and no MAVLink: the loop's clock is the
world's, and its sleep steps the world, so a run takes seconds
(`companiond.analysis.hullflight`, the in-process hull the tests fly too). It is where guidance and
the effect model are tuned; the real-time bench confirms at the end.

Modes (every one on the same seed and world options):
  mission    the autopilot alone (the sim's MISSION mode)        [baseline]
  off        plain offboard waypoints                            [baseline]
  reactive   the carrot against the live drift (adaptation off)
  adaptive   as reactive, with the online adaptation of the effect model (the default)
  floor      the autopilot alone in calm water
  calm       reactive (adaptive) in calm water: the daemon's own floor
Weathers: `paper` (7 m/s wind from 45°, 0.5 m/s current to 225°, as tracking.py) and
`hard` (10 m/s with 50 % gusts, 1.0 m/s varying ±30 % and ±20° across the water; the
gusts as tracking.py's GUST_NOTE reads them) and `storm`, the hard weather with the gusts'
standard deviation at 50 % of the mean (3-sigma gusts of 25 m/s: beyond the hull's steering).

Run: .venv/bin/python bench/hull.py [--quick] [--seed N|1-8] [--weather paper,hard] [--where]
         [--try KEY=V ...]  (GuidanceParams flown beside the defaults, as mode+, same seeds)
         [--guidance KEY=V ...] [--loop turn_lag_s=1.0 ...] [--force tau_s=3 ...]
         [--sim gps_sigma_m=0 ...]   (SimOptions over the weather's)
         [--faults wheel_long_scale=1.15 ...] [--calibration water_longitudinal_scale=0.87 ...]
The floors fly with perfect instruments and no calibration; --faults and --calibration
apply to the other modes (tracking.py's miscal case: the faults of its MISCAL).
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import logging
import math
import time
from dataclasses import replace
from typing import Any

# The same pattern, gusts, parsing and scoring as the real-time bench.
from tracking import FORCE_BEARING_DEG, GUST_STD, SKIP_M, overrides, plan, score_points

from companiond.analysis.evaluate import Evaluation, sequential_track
from companiond.analysis.hullflight import DT, HullRig, Readings
from companiond.config import AutopilotConfig, CalibrationConfig, FailsafeConfig
from companiond.control.adaptive import AdaptiveEffectModel, AdaptiveParams
from companiond.control.effect import DefaultEffectModel, EffectModel
from companiond.control.forces import ForceEstimator, ForceParams
from companiond.control.guidance import GuidanceParams
from companiond.control.mission import Mission
from companiond.control.reactive import ReactiveCorrector
from companiond.control.tuning import resolve_tuning
from companiond.control.wheelscale import WheelScaleParams
from companiond.geo import cross_track
from companiond.sim.autopilot import MissionItem, Mode, px4_param_values
from companiond.sim.instrument_faults import InstrumentFaults
from companiond.sim.runner import SimOptions, build_world
from companiond.sim.world import World

SPEED_M_S = 3.0
ACCEPTANCE_M = 3.0
WEATHERS: dict[str, dict[str, Any]] = {
    "paper": {"wind_m_s": 7.0, "wind_from_deg": 45.0, "current_m_s": 0.5, "current_to_deg": 225.0},
    "hard": {
        "wind_m_s": 10.0,
        "wind_from_deg": 45.0,
        "gust_rel": GUST_STD,
        "current_m_s": 1.0,
        "current_to_deg": 225.0,
        "current_variation": 0.3,
        "current_turn_deg": 20.0,
    },
    "calm": {},
}
WEATHERS["storm"] = {**WEATHERS["hard"], "gust_rel": 0.5}


def _world(
    seed: int,
    weather: str,
    sim: dict[str, Any],
    hull: dict[str, Any] | None = None,
    autopilot: dict[str, Any] | None = None,
) -> World:
    opts = SimOptions(seed=seed, heading_deg=FORCE_BEARING_DEG, **{**WEATHERS[weather], **sim})
    world = build_world(opts)
    if hull:
        # The boat itself changes; its autopilot keeps the tuning it had (a user's PX4).
        world.hull = replace(world.hull, **hull)
    if autopilot:
        world.autopilot.params = replace(world.autopilot.params, **autopilot)
    return world


def worst_point(
    pts: list[tuple[float, float]], truth: list[tuple[float, float, float]]
) -> dict[str, Any]:
    """Where the scored maximum is: its leg, how far along, the phase, the side of the turn.

    Phases: ``rest`` (the first scored leg's first 20 m, the boat still coming up to speed
    and taking up its crab after the run-in from rest), ``exit`` (a leg's first 20 m after a
    corner; the first `SKIP_M` are not scored), ``entry`` (its last 10 m, into the next
    corner; ``end`` on the final leg), else ``mid``. Every corner of the octagon turns
    right, so its outside is to the left (xte < 0)."""
    legs = list(itertools.pairwise(pts))
    track = sequential_track(legs, truth, acceptance_radius_m=ACCEPTANCE_M)
    best: dict[str, Any] = {"xte_m": 0.0}
    for t, n, e, k in zip(track.t, track.n, track.e, track.leg, strict=True):
        if k == 0:
            continue
        a, b = track.legs[k]
        x, along = cross_track(a, b, (n, e))
        if along < SKIP_M or abs(x) <= abs(best["xte_m"]):
            continue
        length = math.dist(a, b)
        if along < 2 * SKIP_M:
            phase = "rest" if k == 1 else "exit"
        elif along > length - SKIP_M:
            phase = "end" if k == len(legs) - 1 else "entry"
        else:
            phase = "mid"
        side = "out" if x < 0 else "in"
        best = {"leg": k, "along_m": along, "xte_m": x, "t": t, "phase": phase, "side": side}
    return best


def fly(
    mode: str,
    weather: str,
    *,
    seed: int,
    leg_m: float,
    guidance: GuidanceParams,
    loop_kw: dict[str, Any],
    force: ForceParams,
    adaptive: AdaptiveParams,
    wheel: WheelScaleParams | None = None,
    sim: dict[str, Any] | None = None,
    faults: dict[str, Any] | None = None,
    calibration: dict[str, Any] | None = None,
    hull: dict[str, Any] | None = None,
    autopilot: dict[str, Any] | None = None,
) -> tuple[Evaluation, dict[str, Any]]:
    """Fly the octagon once; its cross-track figures (truth) and the model's description."""
    world = _world(seed, weather, sim or {}, hull, autopilot)
    world.advance(DT)
    ap = world.autopilot
    ap.arm(True)
    pts = plan(leg_m)
    wps = [world.origin.to_geodetic(n, e) for n, e in pts]
    truth: list[tuple[float, float, float]] = []
    info: dict[str, Any] = {}
    if mode in ("mission", "floor"):
        items = [
            MissionItem(i, 6, 16, 0.0, ACCEPTANCE_M, 0.0, math.nan, 0, 0, 0.0, n=n, e=e)
            for i, (n, e) in enumerate(pts[1:])
        ]
        ap.set_mission(items)
        ap.change_speed(SPEED_M_S)
        ap.set_mode(Mode.MISSION, world.t)
        for step in range(int(60 * leg_m / DT)):
            world.advance(DT)
            if step % 5 == 0:
                truth.append((world.t, world.state.n, world.state.e))
            if ap.mission_finished:
                break
    else:
        base: EffectModel = DefaultEffectModel()
        model: EffectModel = base
        if mode in ("adaptive", "calm"):
            model = AdaptiveEffectModel(base, adaptive)
        instruments = Readings(world=world, seed=seed, errors=InstrumentFaults(**(faults or {})))
        mission = Mission.from_waypoints(
            wps, speed_m_s=SPEED_M_S, max_waypoints=50, acceptance_radius_m=ACCEPTANCE_M
        )
        rig = HullRig(world, instruments, over=lambda: mission.finished or world.t > 60 * leg_m)
        rig.on_tick.append(lambda: truth.append((world.t, world.state.n, world.state.e)))
        cal = {"sim": CalibrationConfig(**calibration)} if calibration else None
        corrector = ReactiveCorrector(
            ForceEstimator(force, calibration=cal, wheel_scale=wheel),
            model,
            vehicle_state=rig.vehicle.snapshot,
            clock=lambda: world.t,
        )
        instruments.corrector = corrector
        loop = rig.control_loop(
            mode="off" if mode == "off" else "reactive",
            guidance=guidance,
            reactive=corrector,
            failsafe=FailsafeConfig(station_keep_s=0.0),
            **{k: v for k, v in loop_kw.items() if k != "crab_turns"},
        )
        loop.steer.crab_turns = bool(loop_kw.get("crab_turns", True))
        # The turn dynamics the corners need, as the daemon gets them: PX4's parameters
        # (RO_YAW_RATE_LIM, RO_DECEL_LIM) read from the vehicle, the rest from the config.
        tuning = resolve_tuning(AutopilotConfig(), SPEED_M_S, px4_param_values(ap.params))
        loop.set_tuning(
            decel_m_s2=tuning.decel_m_s2,
            brake_margin_m=tuning.brake_margin_m,
            turn_radius_m=loop_kw.get("turn_radius_m", tuning.turn_radius_m),
            turn_lag_s=loop_kw.get("turn_lag_s", tuning.turn_lag_s),
            yaw_rate_rad_s=tuning.yaw_rate_rad_s,
        )
        info["turn_radius_m"] = loop.turn_radius_m

        async def run() -> None:
            rig.settle(6.0)  # a settle like the real bench's, so the estimate is warm
            await rig.engage(loop, mission, "hull")
            await rig.fly(loop)

        asyncio.run(run())
        info.update(model.describe())
        info["wheel_scale"] = corrector.estimator.describe_wheel_scale()
    info["worst"] = worst_point(pts, truth)
    return score_points(pts, truth), info


def _seeds(text: str) -> list[int]:
    """`7`, `1-8` or `1,3,5`: the seeds to fly."""
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out.extend(range(int(lo), int(hi or lo) + 1))
    return out


def _where(w: dict[str, Any]) -> str:
    if "leg" not in w:
        return ""
    return (
        f"  worst: leg {w['leg']} at {w['along_m']:.0f} m, {w['phase']}, "
        f"{w['xte_m']:+.2f} m ({w['side']}side), t {w['t']:.0f} s"
    )


def main() -> None:
    """Fly every mode in each weather and print the table with ratios against both floors."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="50 m legs instead of 120 m")
    p.add_argument("--seed", default="7", help="a seed, or several: 1-8, 1,3,5 (pooled)")
    p.add_argument("--weather", default="paper,hard")
    p.add_argument("--modes", default="mission,off,reactive,adaptive")
    p.add_argument("--guidance", action="append", default=[], help="GuidanceParams key=value")
    p.add_argument(
        "--try",
        dest="trial",
        action="append",
        default=[],
        help="GuidanceParams key=value: every mode but the floors flown again with these, "
        "as mode+ (before and after in the same run)",
    )
    p.add_argument("--where", action="store_true", help="print where each run's max error is")
    p.add_argument("--loop", action="append", default=[], help="ControlLoop key=value")
    p.add_argument("--force", action="append", default=[], help="ForceParams key=value")
    p.add_argument("--adaptive", action="append", default=[], help="AdaptiveParams key=value")
    p.add_argument("--wheel", action="append", default=[], help="WheelScaleParams key=value")
    p.add_argument("--sim", action="append", default=[], help="SimOptions key=value, gps_sigma_m=0")
    p.add_argument(
        "--faults", action="append", default=[], help="the instruments' InstrumentFaults key=value"
    )
    p.add_argument("--calibration", action="append", default=[], help="[calibration.sim] key=value")
    p.add_argument(
        "--hull", action="append", default=[], help="the simulated hull's HullParams key=value"
    )
    p.add_argument(
        "--autopilot",
        action="append",
        default=[],
        help="the sim autopilot's AutopilotParams key=value (yaw_rate_max=0.3: a slower turn)",
    )
    args = p.parse_args()
    logging.basicConfig(level=logging.ERROR)  # the HOLD at each mission's end is expected
    leg_m = 50.0 if args.quick else 120.0
    guidance = GuidanceParams(**overrides(args.guidance))
    variants = {"": guidance}
    if args.trial:
        variants["+"] = replace(guidance, **overrides(args.trial))
    seeds = _seeds(args.seed)
    started = time.perf_counter()
    # (weather, mode) -> the max of each seed; the floors' per seed.
    maxima: dict[tuple[str, str], list[float]] = {}
    floors: dict[str, list[float]] = {"f": [], "r": []}
    phases: dict[tuple[str, str], list[str]] = {}
    for seed in seeds:
        kw: dict[str, Any] = {
            "seed": seed,
            "leg_m": leg_m,
            "guidance": guidance,
            "loop_kw": overrides(args.loop),
            # The daemon's defaults (config [control], ForceParams' own), then the overrides.
            "force": ForceParams(**overrides(args.force)),
            "adaptive": AdaptiveParams(**overrides(args.adaptive)),
            "wheel": WheelScaleParams(**overrides(args.wheel)),
            "sim": overrides(args.sim),
            "faults": overrides(args.faults),
            "calibration": overrides(args.calibration),
            "hull": overrides(args.hull),
            "autopilot": overrides(args.autopilot),
        }
        perfect: dict[str, Any] = {**kw, "faults": None, "calibration": None}
        floor, _ = fly("floor", "calm", **perfect)
        f_max = floor.overall.max_abs_xte_m
        floors["f"].append(f_max)
        r_of: dict[str, float] = {}
        for tag, g in variants.items():
            calm, cinfo = fly("calm", "calm", **{**perfect, "guidance": g})
            r_of[tag] = calm.overall.max_abs_xte_m
            maxima.setdefault(("calm", f"calm{tag}"), []).append(r_of[tag])
            phases.setdefault(("calm", f"calm{tag}"), []).append(cinfo["worst"].get("phase", "-"))
        r_max = r_of[""]
        floors["r"].append(r_max)
        trial = f", (r+) {r_of['+']:.2f} m" if "+" in r_of else ""
        print(
            f"seed {seed}, octagon of {leg_m:g} m legs at {SPEED_M_S:g} m/s; floors: "
            f"(f) autopilot calm {f_max:.2f} m, (r) reactive calm {r_max:.2f} m{trial}"
        )
        head = f"{'max m':>6} {'mean m':>6} {'>1 m':>6} {'/f':>5} {'/r':>5}"
        print(f"{'weather':8} {'mode':10} {head}")
        for weather in args.weather.split(","):
            for mode in args.modes.split(","):
                for tag, g in variants.items():
                    if tag and mode == "mission":
                        continue  # the autopilot alone flies no guidance
                    ev, info = fly(mode, weather, **{**kw, "guidance": g})
                    o = ev.overall
                    maxima.setdefault((weather, mode + tag), []).append(o.max_abs_xte_m)
                    phases.setdefault((weather, mode + tag), []).append(
                        info["worst"].get("phase", "-")
                    )
                    extra = f"  R {info['turn_radius_m']:.1f} m" if "turn_radius_m" in info else ""
                    a = info.get("adaptive")
                    if a:
                        extra = f"  in use {a['in_use']}, {a['updates']} updates"
                    for port, w in info.get("wheel_scale", {}).items():
                        extra += (
                            f"  wheel {port} x{w['estimate']:.3f}±{w['std']:.3f}"
                            f"{' in use' if w['in_use'] else ''}"
                        )
                    if args.where:
                        extra += _where(info["worst"])
                    print(
                        f"{weather:8} {mode + tag:10} {o.max_abs_xte_m:6.2f} "
                        f"{o.mean_abs_xte_m:6.2f} {100 * o.frac_over:5.1f}% "
                        f"{o.max_abs_xte_m / f_max:5.2f} {o.max_abs_xte_m / r_max:5.2f}{extra}",
                        flush=True,
                    )
    if len(seeds) > 1 or args.trial:
        f_mean = sum(floors["f"]) / len(seeds)
        r_mean = sum(floors["r"]) / len(seeds)
        print(
            f"pooled over seeds {args.seed}: mean of the max errors over the calm floor's mean, "
            f"(r) {r_mean:.2f} m, (f) {f_mean:.2f} m"
        )
        for (weather, mode), xs in maxima.items():
            m = sum(xs) / len(xs)
            # A trial's ratio is over its own calm floor (calm+), as the default's over (r).
            own = maxima["calm", "calm+" if mode.endswith("+") else "calm"]
            r_mean = sum(own) / len(own)
            where = ", ".join(f"{ph} {phases[weather, mode].count(ph)}" for ph in _PHASES)
            print(
                f"  {weather:8} {mode:10} max {m:5.2f} m  /r {m / r_mean:5.2f}  "
                f"worst seed {max(xs):5.2f} m  at: {where}"
            )
    print(f"({time.perf_counter() - started:.0f} s)")


_PHASES = ("rest", "exit", "mid", "entry", "end")


if __name__ == "__main__":
    main()
