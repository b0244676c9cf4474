"""Guidance in the simulated hull, without MAVSDK: how straight does each correction fly?

Flies the daemon's real `ControlLoop` (its `Steering`, `ReactiveCorrector`, force estimator,
sender and recorder sample) on `companiond.sim.world.World` (the hull physics, its PX4-like
autopilot reading velocity setpoints as PX4 main's rover does, its noisy navigation
estimate) on the world's clock, as `bench/hull.py` does (`companiond.analysis.hullflight`):
no MAVLink, no real time, so modes can be compared quickly on the same seed. The
instruments are the sim's NMEA sentences parsed by the daemon's parser into its
`SensorHub`. The pattern is the paper's: 120 m legs at 3 m/s, at 45° increments relative
to the current, each flown from a 25 m run-in on the leg's extension (a leg of the mission
of its own); the first 10 m of each leg are skipped for every mode alike. Cross-track error
is measured on the true position.

Modes:
  waypoint   the plain offboard waypoint B (control `off`): the baseline
  carrot     control `reactive` with an effect model that predicts no drift, no slip
  oracle     carrot + feed-forward from the TRUE wind and current (default effect model)
  reactive   control `reactive` as the daemon flies it: the live estimate, the default
             effect model, the slip integral
  no-slip    as reactive, without the slip integral
  trained    as reactive, with a linear effect model fitted on the `waypoint` run's
             recorder samples (the loop's own, as `companiond train` reads them)
  floor      plain waypoints in calm water: the floor navigation noise sets

Before issue 22 this bench re-implemented the loop (its own carrot calls, a position
target with a speed PX4's rover ignores, an instrument model straight into the estimator);
seed 7, 8 legs, max m (max/floor) then: waypoint 7.97 (13.6), carrot 2.25 (3.85), oracle
0.75 (1.29), reactive 0.77 (1.31), no-slip 0.83 (1.41), trained 0.97 (1.66), floor 0.59.
The figures on the real loop are in docs/tracking.md ("The in-process benches on the
real loop").

Run: .venv/bin/python bench/guidance.py [--quick] [--seed N] [--legs K]
(--quick: 4 legs of 60 m)
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from companiond import geo
from companiond.analysis.hullflight import DT, HullRig, Readings
from companiond.config import ControlMode, FailsafeConfig
from companiond.control.effect import DefaultEffectModel, EffectModel, fit_effect_model
from companiond.control.effecttraining import training_set_from_samples
from companiond.control.forces import ForceEstimate, ForceEstimator
from companiond.control.guidance import GuidanceParams
from companiond.control.mission import Mission
from companiond.control.reactive import Prediction, ReactiveCorrector
from companiond.sensors.hub import SensorHub
from companiond.sim.environment import Bathymetry, CurrentField
from companiond.sim.environment import Wind as WindField
from companiond.sim.physics import HullState
from companiond.sim.world import GpsNoise, World

CRUISE = 3.0
LEG_M = 120.0
RUN_IN_M = 25.0
SKIP_M = 10.0
ACCEPT_M = 3.0
CURRENT_TO_DEG = 120.0
CURRENT_M_S = 0.5
WIND_FROM_DEG = 45.0
WIND_M_S = 7.0


@dataclass
class LegResult:
    """Cross-track errors of one leg (m, absolute, after the skip) and its samples."""

    xte: list[float]
    samples: list[dict[str, Any]]
    smg_m_s: float


def make_world(seed: int, calm: bool, start: HullState) -> World:
    """The seeded lake: 0.5 m/s current (varying ±15 %, ±10°), 7 m/s gusty wind."""
    return World(
        origin=geo.Origin(47.0, 8.0),
        current=CurrentField(0.0 if calm else CURRENT_M_S, CURRENT_TO_DEG, seed=seed),
        wind=WindField(0.0 if calm else WIND_M_S, WIND_FROM_DEG, gusts=not calm, seed=seed),
        bathymetry=Bathymetry(seed=seed),
        gps=GpsNoise(seed=seed),
        state=start,
    )


class NoDrift(EffectModel):
    """Predicts no drift at all: the carrot alone."""

    name = "none"

    def predict(
        self, force: ForceEstimate, speed_cmd: float, track_rad: float | None = None
    ) -> tuple[float, float]:
        """Zero."""
        return 0.0, 0.0

    def describe(self) -> dict[str, Any]:
        """The model's name."""
        return {"name": self.name}


class OracleCorrector(ReactiveCorrector):
    """The corrector with the world's TRUE wind and current in place of its estimate."""

    world: World

    def predict(
        self, speed_cmd: float, now: float | None = None, *, track_rad: float | None = None
    ) -> Prediction:
        """The default effect model's drift for the true forces."""
        tr = self.world.truth()
        force = replace(
            self.estimate(now),
            wind_n=tr.wind_n,
            wind_e=tr.wind_e,
            current_n=tr.current_n,
            current_e=tr.current_e,
            wind_valid=True,
            current_valid=True,
            current_partial=False,
        )
        return self.drift_for(force, speed_cmd, track_rad=track_rad)


class Samples(list[dict[str, Any]]):
    """The loop's recorder samples, kept (the `SampleSink` the loop writes to)."""

    def write(self, record: dict[str, Any]) -> None:
        """Keep one."""
        self.append(record)


def fly_leg(
    seed: int,
    leg: int,
    heading_deg: float,
    mode: str,
    params: GuidanceParams,
    model: EffectModel | None = None,
    calm: bool = False,
    run_in_m: float = RUN_IN_M,
    leg_m: float = LEG_M,
) -> LegResult:
    """Fly one leg (its run-in first) in one mode with the real loop; its errors."""
    h = math.radians(heading_deg)
    un, ue = math.cos(h), math.sin(h)
    # Legs start in different places so the current field varies between them.
    a = (200.0 * leg * un, 200.0 * leg * ue)
    b = (a[0] + leg_m * un, a[1] + leg_m * ue)
    run_start = (a[0] - run_in_m * un, a[1] - run_in_m * ue)
    start = HullState(n=run_start[0], e=run_start[1], psi=h, u=CRUISE)
    world = make_world(seed * 100 + leg, calm, start)
    world.advance(DT)
    world.autopilot.arm(True)
    hub = SensorHub()
    instruments = Readings(world=world, seed=seed * 100 + leg)
    instruments.listeners = [hub.ingest]
    o = world.origin
    mission = Mission.from_waypoints(
        [o.to_geodetic(*p) for p in (run_start, a, b)],
        speed_m_s=CRUISE,
        max_waypoints=10,
        acceptance_radius_m=ACCEPT_M,
        origin=o,
    )
    rig = HullRig(world, instruments, over=lambda: mission.finished or world.t > 200.0)
    slip = mode in ("reactive", "trained", "oracle")
    control: ControlMode = "off" if mode in ("waypoint", "floor") else "reactive"
    effect: EffectModel = NoDrift() if mode == "carrot" else model or DefaultEffectModel()
    kind = OracleCorrector if mode == "oracle" else ReactiveCorrector
    corrector = kind(
        ForceEstimator(), effect, vehicle_state=rig.vehicle.snapshot, clock=lambda: world.t
    )
    if isinstance(corrector, OracleCorrector):
        corrector.world = world
    instruments.corrector = corrector
    samples = Samples()
    loop = rig.control_loop(
        mode=control,
        guidance=replace(params, slip_enabled=params.slip_enabled and slip),
        reactive=corrector,
        readings=hub,
        recorder=samples,
        failsafe=FailsafeConfig(station_keep_s=0.0),
    )
    xte: list[float] = []
    t0: list[float] = []  # when the leg's scoring began, and where along
    along0: list[float] = []

    def score() -> None:
        s = world.state
        tx, talong = geo.cross_track(a, b, (s.n, s.e))
        if SKIP_M <= talong <= leg_m:
            if not t0:
                t0.append(world.t)
                along0.append(talong)
            xte.append(abs(tx))

    rig.on_step.append(score)

    async def run() -> None:
        await rig.engage(loop, mission, f"{leg}", speed_m_s=CRUISE)  # under way already
        await rig.fly(loop)

    asyncio.run(run())
    smg = 0.0
    if t0:
        s = world.state
        smg = (geo.cross_track(a, b, (s.n, s.e))[1] - along0[0]) / max(world.t - t0[0], 1e-9)
    return LegResult(xte, list(samples), smg)


def summarise(results: list[LegResult]) -> dict[str, float]:
    """Max, mean, p95 and fraction over 1 m over every leg of a mode."""
    xs = np.concatenate([np.asarray(r.xte) for r in results])
    return {
        "max": float(xs.max()),
        "mean": float(xs.mean()),
        "p95": float(np.percentile(xs, 95)),
        "over1": float((xs > 1.0).mean()),
        "smg": float(np.mean([r.smg_m_s for r in results])),
    }


def main() -> None:
    """Fly every mode on the same seed and print the table with ratios."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="4 legs of 60 m")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--legs", type=int, default=None, help="legs at 45° increments (8)")
    defaults = GuidanceParams()
    parser.add_argument("--lookahead", type=float, default=defaults.lookahead_m)
    parser.add_argument("--slip-gain", type=float, default=defaults.slip_gain_per_s)
    parser.add_argument("--slip-radius", type=float, default=defaults.slip_radius_m)
    parser.add_argument("--run-in", type=float, default=RUN_IN_M, help="m before each leg")
    args = parser.parse_args()
    logging.basicConfig(level=logging.ERROR)  # the start's 'flying off' while it warms
    legs = args.legs if args.legs is not None else 4 if args.quick else 8
    leg_m = 60.0 if args.quick else LEG_M
    params = GuidanceParams(
        lookahead_m=args.lookahead,
        slip_gain_per_s=args.slip_gain,
        slip_radius_m=args.slip_radius,
    )
    headings = [CURRENT_TO_DEG + 45.0 * k for k in range(legs)]
    table: dict[str, dict[str, float]] = {}
    t_start = time.perf_counter()

    def run(mode: str, model: EffectModel | None = None, calm: bool = False) -> list[LegResult]:
        res = [
            fly_leg(args.seed, i, hd, mode, params, model, calm, args.run_in, leg_m)
            for i, hd in enumerate(headings)
        ]
        table[mode] = summarise(res)
        return res

    baseline = run("waypoint")
    ts = training_set_from_samples(s for r in baseline for s in r.samples)
    trained, report = fit_effect_model(ts.X, ts.Y, groups=ts.groups)
    for mode in ("carrot", "oracle", "reactive", "no-slip"):
        run(mode)
    run("trained", trained)
    run("floor", calm=True)
    elapsed = time.perf_counter() - t_start

    base, floor = table["waypoint"]["max"], table["floor"]["max"]
    print(
        f"seed {args.seed}, {legs} legs of {leg_m:g} m at {CRUISE:g} m/s, current "
        f"{CURRENT_M_S} m/s to {CURRENT_TO_DEG:g}°, wind {WIND_M_S} m/s from {WIND_FROM_DEG:g}°,"
        f" lookahead {params.lookahead_m:g} m, slip gain {params.slip_gain_per_s:g}/s within"
        f" {params.slip_radius_m:g} m, run-in {args.run_in:g} m; the real ControlLoop"
    )
    print(
        f"trained model: {ts.n_samples} samples, CV R² {report.cv_r2:.3f}, "
        f"RMSE {report.cv_rmse_m_s:.3f} m/s (default model {report.default_rmse_m_s:.3f} m/s), "
        f"drift vs {ts.reference} speed"
    )
    print(
        f"{'mode':10} {'max m':>7} {'mean m':>7} {'p95 m':>7} {'>1 m':>6} {'SMG':>5}"
        f" {'max/waypoint':>13} {'max/floor':>10}"
    )
    for mode, r in table.items():
        print(
            f"{mode:10} {r['max']:7.2f} {r['mean']:7.2f} {r['p95']:7.2f} {r['over1']:6.1%}"
            f" {r['smg']:5.2f} {r['max'] / base:13.2f} {r['max'] / floor:10.2f}"
        )
    print(f"({elapsed:.1f} s)")


if __name__ == "__main__":
    main()
