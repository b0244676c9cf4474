"""The demo's survey flown headless: where do the autopilot alone and companiond lose?

Steps two `companiond.sim.world.World`s in-process at 50 Hz, as `companiond demo` flies them
in real time, on the same seed and weather and the same plan (the demo's ponds and planner):
(a) the sim's PX4-like MISSION mode on the survey's waypoints, with the demo's acceptance
radius; (b) the daemon's own `ControlLoop` at 10 Hz in control mode `reactive`, on the
in-process hull (`companiond.analysis.hullflight`, as bench/hull.py flies it): its velocity
setpoints to the sim's autopilot read as PX4 main's rover reads them, the sim's NMEA
instruments parsed by the daemon's parser into its force estimator, the turn dynamics from
the vehicle's PX4 parameters. No MAVSDK, no MQTT, no real time: a survey takes seconds.
Both are scored as the demo's report scores them (`companiond.analysis.report.Flight` on
the truth), and the errors are split per leg (lanes and the turns between them) with the
unswept gaps listed by place; the last line is companiond's figures over the autopilot's,
flown in the same run.

Before issue 22 (b) was `Mission` + `Steering` called by hand, sending position targets
with a speed (which PX4's rover ignores) and an instrument model straight into the
estimator. On the real loop (seeds 1-3, `--quick`), companiond max 0.65, 1.09, 1.03 m (was
0.59, 0.98, 0.97), mean 0.30, 0.42, 0.33 m (was 0.28, 0.41, 0.32), 53-55 s (was 54-55 s);
the autopilot's 3.52, 3.71, 3.87 m unchanged; the default pond, seed 1: max 2.58 m (was
2.44), mean 0.34 m (0.34), 193 s (196). The figures below are from before that change.

What it showed (issue 13), on the plan before it turned at the hull's radius: the worst
errors of both boats were in the planner's tight transits and S-bends (runs of 1-3 m legs
turning 100-180° within a few metres, tighter than the hull's 6 m turning circle at 3 m/s);
companiond slowed to the turning circle in every loop (64 s of the quick demo's 116 at
1-2 m/s), the autopilot alone overshot by 10 m. With the planner's turns at the sim's
radius (`demo.sim_turn_radius_m`, 6 m) neither brakes: companiond spends 1-2 s under 2 m/s.

What it shows now (seeds 1-3, `--quick` then the default pond), companiond against the
autopilot alone: max error 0.70-1.07 m against 3.52-4.79 m, and 2.76-2.91 m against
5.73-8.86 m; mean 0.31-0.44 m against 0.92-1.03 m, and 0.34-0.41 m against 1.54-1.76 m;
swept 99.8-99.9 % against 98.6-99.3 % (the quick pond's 9 m swath), and 99.3-99.5 % against
99.4-99.6 % (the default's 11 m); survey time 53-54 s against 69-73 s, and 195 s against
307-321 s; farthest past the shore polygon 0 m against up to 1.0 m, and 0 m against
1.4-4.8 m. The carrot follows the plan's arcs past the end of the active leg
(`guidance.along_route`); before it ran on along the leg's line, about L²/2R outside the
arc, and companiond flew a metre or two outside every loop (max 1.8-2.4 m, mean 1.0 m on
the quick pond). The daemon flies with the lookahead at the turning radius
(`demo.demo_lookahead_m`): at its 10 m default pure pursuit cut inside the arcs (max
2.1-2.7 m on the quick pond); since session 5 the lookahead shrinks on curves to 1.1 R
(`steering.CURVE_LOOKAHEAD_RADII`, `GuidanceParams.path_sag_m`) and `--lookahead 10` flies
0.7-1.3 m there, 2.0-2.4 m on the default pond. `--guidance KEY=V` sets GuidanceParams.

Run: .venv/bin/python bench/demo_turns.py [--quick] [--seed N] [--turn-radius R] [--swath W]
                 [--speed V] [--lookahead L] [--steer-radius R] [--steer-lag S]
                 [--legs]   (the worst places and the unswept gaps)
Each boat's line is followed by its time at speed (crawling, slowed, cruising), the path
flown and how far it got past the shore polygon.
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import json
import logging
import math
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tracking import overrides  # bench/tracking.py: KEY=V parsing

from companiond import geo
from companiond.analysis.demo import (
    DEFAULT_ORIGIN,
    FULL_POND,
    MARGIN_M,
    QUICK_POND,
    Pond,
    demo_lookahead_m,
    pond_water,
    sim_turn_radius_m,
)
from companiond.analysis.hullflight import HullRig, Readings
from companiond.analysis.report import ACCEPTANCE_RADIUS_M, Flight
from companiond.config import AutopilotConfig, FailsafeConfig
from companiond.control.effect import DefaultEffectModel
from companiond.control.forces import ForceEstimator
from companiond.control.guidance import GuidanceParams
from companiond.control.mission import Mission
from companiond.control.reactive import ReactiveCorrector
from companiond.control.tuning import resolve_tuning
from companiond.coverage.export import boat_lat_lon
from companiond.sim.autopilot import (
    MAV_CMD_DO_CHANGE_SPEED,
    MAV_CMD_NAV_WAYPOINT,
    MissionItem,
    Mode,
    px4_param_values,
)
from companiond.sim.runner import SimOptions, build_world, truth_record
from companiond.sim.world import World

DT = 0.02
TICK = 5  # 10 Hz
SPEED = 3.0
MAX_S = 1500.0


@dataclass
class Run:
    """One boat's truth rows (10 Hz) and when its survey began."""

    rows: list[dict[str, Any]] = field(default_factory=list)
    started_t: float = 0.0


def sim_world(seed: int, wind: float, current: float) -> World:
    return build_world(
        SimOptions(
            wind_m_s=wind,
            wind_from_deg=45.0,
            current_m_s=current,
            current_to_deg=90.0,
            seed=seed,
            origin=DEFAULT_ORIGIN,
        )
    )


def _record(world: World, run: Run, step: int) -> None:
    if step % TICK == 0:
        row = truth_record(world.truth())
        row["t"] = world.t
        run.rows.append(row)


def settle(world: World, seconds: float) -> None:
    """Armed and idle before the start, as the demo's boats wait for their links."""
    for _ in range(int(seconds / DT)):
        world.advance(DT)


def fly_mission(
    world: World, ned: list[tuple[float, float]], settle_s: float, speed: float = SPEED
) -> Run:
    """(a) The autopilot alone: the survey as a PX4 mission in MISSION mode."""
    ap = world.autopilot
    settle(world, settle_s)
    assert ap.arm(True).name == "ACCEPTED"
    items = [MissionItem(0, 0, MAV_CMD_DO_CHANGE_SPEED, 1.0, speed, -1.0, 0.0, 0, 0, 0.0)]
    for i, (n, e) in enumerate(ned):
        items.append(
            MissionItem(
                i + 1,
                6,
                MAV_CMD_NAV_WAYPOINT,
                0.0,
                ACCEPTANCE_RADIUS_M,
                0.0,
                math.nan,
                0,
                0,
                0.0,
                n=n,
                e=e,
            )
        )
    ap.set_mission(items)
    assert ap.start_mission(world.t).name == "ACCEPTED"
    run = Run(started_t=world.t)
    for step in range(int(MAX_S / DT)):
        world.advance(DT)
        _record(world, run, step)
        if ap.mode is not Mode.MISSION:
            break
    return run


def fly_companiond(
    world: World,
    ned: list[tuple[float, float]],
    settle_s: float,
    *,
    turn_radius_m: float | None = None,
    turn_lag_s: float | None = None,
    guidance: GuidanceParams | None = None,
    seed: int = 1,
    speed: float = SPEED,
) -> Run:
    """(b) companiond: the daemon's ControlLoop (reactive) on the in-process hull, its
    velocity setpoints to the sim's autopilot, the sim's NMEA parsed into its estimate."""
    o = world.origin
    m = Mission.from_waypoints(
        [o.to_geodetic(n, e) for n, e in ned],
        speed_m_s=speed,
        max_waypoints=500,
        origin=o,
        acceptance_radius_m=3.0,
        pass_distance_m=10.0,
    )
    run = Run()
    instruments = Readings(world=world, seed=seed)
    rig = HullRig(world, instruments, over=lambda: m.finished or world.t > run.started_t + MAX_S)
    corrector = ReactiveCorrector(
        ForceEstimator(), DefaultEffectModel(), vehicle_state=rig.vehicle.snapshot,
        clock=lambda: world.t,
    )  # fmt: skip
    instruments.corrector = corrector
    loop = rig.control_loop(
        mode="reactive",
        guidance=guidance or GuidanceParams(),
        reactive=corrector,
        failsafe=FailsafeConfig(station_keep_s=0.0),
    )
    # The turn dynamics as the daemon gets them: PX4's parameters read from the vehicle.
    ap = world.autopilot
    tuning = resolve_tuning(AutopilotConfig(), speed, px4_param_values(ap.params))
    loop.set_tuning(
        decel_m_s2=tuning.decel_m_s2,
        brake_margin_m=tuning.brake_margin_m,
        turn_radius_m=tuning.turn_radius_m if turn_radius_m is None else turn_radius_m,
        turn_lag_s=tuning.turn_lag_s if turn_lag_s is None else turn_lag_s,
    )
    steps = [0]

    def record() -> None:
        _record(world, run, steps[0])
        steps[0] += 1

    rig.on_step.append(record)

    async def fly() -> None:
        rig.settle(settle_s)
        assert ap.arm(True).name == "ACCEPTED"
        run.started_t = world.t
        await rig.engage(loop, m, "demo")
        await rig.fly(loop)

    asyncio.run(fly())
    return run


def legs_report(fl: Flight, ned: list[tuple[float, float]]) -> list[tuple[int, float, float]]:
    """(leg, length, max distance to plan) for each leg of the sequential assignment."""
    out = []
    for leg in sorted(set(fl.track.leg)):
        sel = np.asarray(fl.track.leg) == leg
        a, b = ned[leg], ned[leg + 1]
        out.append((leg, math.dist(a, b), float(fl.off_plan_m[sel].max())))
    return out


def worst(fl: Flight, k: int = 6) -> list[tuple[float, float, float, int]]:
    """The k worst samples at least 5 m apart: (distance to plan, n, e, leg)."""
    order = np.argsort(-fl.off_plan_m)
    out: list[tuple[float, float, float, int]] = []
    for i in order:
        n, e = fl.track.n[i], fl.track.e[i]
        if all(math.dist((n, e), (a, b)) > 5.0 for _, a, b, _ in out):
            out.append((float(fl.off_plan_m[i]), n, e, fl.track.leg[i]))
        if len(out) == k:
            break
    return out


def gaps(fl: Flight, water: Any, swath: float, o: geo.Origin) -> list[tuple[float, float, float]]:
    """The unswept pieces: (area m², n, e of the centroid), biggest first."""
    from shapely.geometry import LineString, Polygon

    shore = Polygon(
        [o.to_ned(lat, lon)[::-1] for lon, lat in water.exterior.coords],
        [[o.to_ned(lat, lon)[::-1] for lon, lat in h.coords] for h in water.interiors],
    )
    path = LineString(list(zip(fl.track.e, fl.track.n, strict=True)))
    left = shore.difference(path.buffer(swath / 2))
    pieces = list(getattr(left, "geoms", [left]))
    return sorted(
        ((p.area, p.centroid.y, p.centroid.x) for p in pieces if p.area > 0.5), reverse=True
    )


def ashore_m(run: Run, water: Any) -> float:
    """How far the boat got outside the shore (the water polygon, islands as holes): the
    most, in metres, over the survey (0 when it kept to the water)."""
    import shapely

    o = geo.Origin(*DEFAULT_ORIGIN)
    rows = [r for r in run.rows if r["t"] >= run.started_t]
    n, e = o.to_ned_many(np.array([r["lat"] for r in rows]), np.array([r["lon"] for r in rows]))
    lon_lat = np.column_stack([e, n])
    shore = shapely.transform(
        water, lambda xy: np.column_stack(o.to_ned_many(xy[:, 1], xy[:, 0])[::-1])
    )
    return float(shapely.distance(shore, shapely.points(lon_lat)).max()) if rows else 0.0


SPEED_BANDS = (1.0, 2.0, 2.7)  # m/s: crawling, slowed for a turn, between, at cruise


def time_at_speed(run: Run) -> str:
    """Where a flight's time goes: seconds spent in each speed band, and the path flown."""
    rows = run.rows[next((i for i, r in enumerate(run.rows) if r["t"] >= run.started_t), 0) :]
    sp = np.array([math.hypot(r["u"], r["v"]) for r in rows])
    n, e = np.array([r["n"] for r in rows]), np.array([r["e"] for r in rows])
    edges = (0.0, *SPEED_BANDS, math.inf)
    bands = [
        f"{lo:g}{'+' if math.isinf(hi) else f'-{hi:g}'} m/s "
        f"{np.sum((sp >= lo) & (sp < hi)) * TICK * DT:.0f} s"
        for lo, hi in itertools.pairwise(edges)
    ]
    path = float(np.hypot(np.diff(n), np.diff(e)).sum()) if len(rows) > 1 else 0.0
    return f"   time at speed: {', '.join(bands)}; flew {path:.0f} m"


def score(
    name: str, run: Run, plan: Any, water: Any, wps: list[tuple[float, float]], tmp: Path
) -> Flight:
    path = tmp / f"{name}.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in run.rows), encoding="utf-8")
    return Flight.from_truth(
        name, path, run.started_t, plan, water, origin=DEFAULT_ORIGIN, waypoints=wps
    )


def plan_for(
    pond: Pond, turn_radius: float | None, swath: float | None = None, speed: float = SPEED
) -> tuple[Any, Any, list[tuple[float, float]]]:
    from companiond.coverage.plan import plan_lake

    water = pond_water(pond)
    plan = plan_lake(
        water,
        spacing=pond.spacing_m,
        margin=MARGIN_M,
        speed=speed,
        turn_radius=sim_turn_radius_m(speed) if turn_radius is None else turn_radius,
        swath=pond.swath_m if swath is None else swath,
        starts=[DEFAULT_ORIGIN],
    )
    return plan, water, boat_lat_lon(plan, 0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--wind", type=float, default=7.0)
    ap.add_argument("--current", type=float, default=0.5)
    ap.add_argument("--settle", type=float, default=10.0)
    ap.add_argument("--speed", type=float, default=SPEED, help="cruise (m/s), for both boats")
    ap.add_argument("--turn-radius", type=float, default=None, help="the plan's (m)")
    ap.add_argument("--swath", type=float, default=None, help="the plan's (m)")
    ap.add_argument("--steer-radius", type=float, default=None, help="default PX4's, as flown")
    ap.add_argument("--steer-lag", type=float, default=None, help="default PX4's, as flown")
    ap.add_argument(
        "--lookahead", type=float, default=None, help="companiond's (m); default the demo's"
    )
    ap.add_argument("--legs", action="store_true", help="print per-leg maxima")
    ap.add_argument("--guidance", action="append", default=[], help="GuidanceParams key=value")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)  # the start's 'flying off' while it warms
    pond = QUICK_POND if args.quick else FULL_POND
    plan, water, wps = plan_for(pond, args.turn_radius, args.swath, args.speed)
    o = geo.Origin(*DEFAULT_ORIGIN)
    ned = [o.to_ned(lat, lon) for lat, lon in wps]
    t0 = time.perf_counter()
    runs = {
        "autopilot": fly_mission(
            sim_world(args.seed, args.wind, args.current), ned, args.settle, args.speed
        ),
        "companiond": fly_companiond(
            sim_world(args.seed, args.wind, args.current),
            ned,
            args.settle,
            turn_radius_m=args.steer_radius,
            turn_lag_s=args.steer_lag,
            guidance=GuidanceParams(
                lookahead_m=demo_lookahead_m(args.speed)
                if args.lookahead is None
                else args.lookahead,
                **overrides(args.guidance),
            ),
            seed=args.seed,
            speed=args.speed,
        ),
    }
    print(
        f"{pond.name}: {len(wps)} waypoints, {plan.total_m:.0f} m, swath {plan.swath_m:g} m "
        f"({time.perf_counter() - t0:.1f} s)"
    )
    with tempfile.TemporaryDirectory() as d:
        figures = {}
        for name, run in runs.items():
            fl = score(name, run, plan, water, wps, Path(d))
            figures[name] = fl.figures()
            print(fl.line())
            print(time_at_speed(run) + f"; farthest ashore {ashore_m(run, water):.2f} m")
            if args.legs:
                for off, n, e, leg in worst(fl):
                    print(f"   off {off:5.2f} m at n {n:6.1f} e {e:6.1f} (leg {leg})")
                for area, n, e in gaps(fl, water, plan.swath_m, o)[:8]:
                    print(f"   gap {area:6.1f} m² at n {n:6.1f} e {e:6.1f}")
    a, c = figures["autopilot"], figures["companiond"]
    print(
        "companiond / autopilot (same run): "
        + ", ".join(
            f"{k} {c[key] / a[key]:.2f}"
            for k, key in (("max", "max_xte_m"), ("mean", "mean_xte_m"), ("time", "time_s"))
        )
    )


if __name__ == "__main__":
    main()
