"""Guidance in the simulated hull, without MAVSDK: how straight does each correction fly?

Steps `companiond.sim.world.World` (the hull physics, its PX4-like autopilot and its noisy
navigation estimate) at 50 Hz and sends it an offboard position target at 10 Hz, exactly as
the control loop would, but in-process, so modes can be compared quickly on the same seed.
The pattern is the paper's: 120 m legs at 3 m/s, at 45° increments relative to the current,
each flown from a 25 m run-in on the leg's extension; the first 10 m of each leg are skipped
for every mode alike. Cross-track error is measured on the true position.

Modes:
  waypoint   the plain offboard waypoint B (control `off`): the baseline
  carrot     the guidance carrot with no feed-forward
  oracle     carrot + feed-forward from the TRUE wind and current (default effect model)
  reactive   carrot + feed-forward from the force estimator fed with simulated instruments
             (MWV apparent wind, VBW), the default effect model, and the slip integral
  no-slip    as reactive, without the slip integral
  trained    as reactive, with a linear effect model fitted on the `waypoint` run
  floor      plain waypoints in calm water: the floor navigation noise sets

Run: .venv/bin/python bench/guidance.py [--seed N] [--legs K]
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from companiond import geo
from companiond.control.effect import DefaultEffectModel, EffectModel, fit_effect_model
from companiond.control.effecttraining import training_set_from_samples
from companiond.control.forces import ForceEstimator
from companiond.control.guidance import GuidanceParams, SlipIntegrator, carrot
from companiond.sensors.readings import WaterSpeed, Wind
from companiond.sim.autopilot import Mode
from companiond.sim.environment import Bathymetry, CurrentField
from companiond.sim.environment import Wind as WindField
from companiond.sim.physics import HullState
from companiond.sim.world import GpsNoise, World

CRUISE = 3.0
LEG_M = 120.0
RUN_IN_M = 25.0
SKIP_M = 10.0
ACCEPT_M = 3.0
DT = 0.02  # the sim's integration step
TICK = 5  # physics steps per control tick: 10 Hz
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


Controller = Callable[[World, tuple[float, float], tuple[float, float], float], tuple[float, ...]]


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


class Instruments:
    """MWV (4 Hz) and VBW (2 Hz) readings from the sim's truth, with instrument noise."""

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng([seed, 99])
        self.next_wind = 0.0
        self.next_water = 0.0
        self.water: dict[str, float] | None = None

    def feed(self, world: World, est: ForceEstimator) -> None:
        """Hand the estimator whatever readings are due now."""
        nav = world.nav
        if world.t >= self.next_wind:
            self.next_wind = world.t + 0.25
            fwd, stbd = world.apparent_wind_body()
            speed = math.hypot(fwd, stbd) + self.rng.normal(0, 0.2)
            angle = math.atan2(-stbd, -fwd) + math.radians(self.rng.normal(0, 3.0))
            est.update_wind(
                Wind(angle, max(speed, 0.0), "R", world.t, "sim"), nav.vn, nav.ve, nav.psi
            )
        if world.t >= self.next_water:
            self.next_water = world.t + 0.5
            s = world.state
            reading = WaterSpeed(
                s.u + self.rng.normal(0, 0.04), s.v + self.rng.normal(0, 0.04), world.t, "sim"
            )
            est.update_water(reading, nav.vn, nav.ve, nav.psi)
            self.water = {"longitudinal_m_s": reading.longitudinal_m_s, "age_s": 0.0}


def fly_leg(
    seed: int,
    leg: int,
    heading_deg: float,
    mode: str,
    params: GuidanceParams,
    model: EffectModel | None = None,
    calm: bool = False,
    run_in_m: float = RUN_IN_M,
) -> LegResult:
    """Fly one leg in one mode and return its cross-track errors."""
    h = math.radians(heading_deg)
    un, ue = math.cos(h), math.sin(h)
    # Legs start in different places so the current field varies between them.
    a = (200.0 * leg * un, 200.0 * leg * ue)
    b = (a[0] + LEG_M * un, a[1] + LEG_M * ue)
    start = HullState(n=a[0] - run_in_m * un, e=a[1] - run_in_m * ue, psi=h, u=CRUISE)
    world = make_world(seed * 100 + leg, calm, start)
    world.advance(DT)
    ap = world.autopilot
    ap.arm(True)
    ap.set_position_target(b[0], b[1], CRUISE, world.t)
    ap.set_mode(Mode.OFFBOARD, world.t)
    est = ForceEstimator()
    instruments = Instruments(seed * 100 + leg)
    slip = SlipIntegrator(params)
    eff = model or DefaultEffectModel()
    xte: list[float] = []
    samples: list[dict[str, Any]] = []
    run_start = (start.n, start.e)
    t0: float | None = None
    along0 = 0.0
    for step in range(int(200 / DT)):
        instruments.feed(world, est)
        if step % TICK == 0:
            nav = world.nav
            pos = (nav.n, nav.e)
            # The run-in is a leg of its own, flown the same way, so every mode enters alike.
            la, lb = (run_start, a) if geo.cross_track(run_start, a, pos)[1] < run_in_m else (a, b)
            x, along = geo.cross_track(la, lb, pos)
            if lb == b and (math.dist(pos, b) < ACCEPT_M or along > LEG_M):
                break
            force = est.estimate(world.t)
            if mode in ("waypoint", "floor"):
                target = (*lb, CRUISE)
            else:
                drift = (0.0, 0.0)
                if mode == "oracle":
                    tr = world.truth()
                    drift = DefaultEffectModel().predict(
                        replace(
                            force,
                            wind_n=tr.wind_n,
                            wind_e=tr.wind_e,
                            current_n=tr.current_n,
                            current_e=tr.current_e,
                            wind_valid=True,
                            current_valid=True,
                            current_partial=False,
                        ),
                        CRUISE,
                    )
                elif mode != "carrot" and force.current_valid:
                    drift = eff.predict(force, CRUISE)
                use_slip = mode in ("reactive", "trained", "oracle")
                s_m = slip.update(x, TICK * DT) if use_slip else 0.0
                g = carrot(la, lb, pos, drift, CRUISE, params, final_leg=False, slip_m=s_m)
                target = (g.target_n, g.target_e, g.speed_m_s)
            ap.set_position_target(target[0], target[1], target[2], world.t)
            samples.append(
                {
                    "flight_mode": "OFFBOARD",
                    "control_mode": "off" if mode in ("waypoint", "floor") else "reactive",
                    "vn": nav.vn,
                    "ve": nav.ve,
                    "heading_rad": nav.psi,
                    "force": force.as_dict(),
                    "water": instruments.water,
                    "setpoint": {"speed_m_s": target[2]},
                    "mission": f"{leg}",
                    "leg_a": list(la),
                    "leg_b": list(lb),
                }
            )
        world.advance(DT)
        s = world.state
        tx, talong = geo.cross_track(a, b, (s.n, s.e))
        if SKIP_M <= talong <= LEG_M:
            if t0 is None:
                t0, along0 = world.t, talong
            xte.append(abs(tx))
    smg = 0.0
    if t0 is not None:
        s = world.state
        smg = (geo.cross_track(a, b, (s.n, s.e))[1] - along0) / max(world.t - t0, 1e-9)
    return LegResult(xte, samples, smg)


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
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--legs", type=int, default=8, help="legs at 45° increments")
    defaults = GuidanceParams()
    parser.add_argument("--lookahead", type=float, default=defaults.lookahead_m)
    parser.add_argument("--slip-gain", type=float, default=defaults.slip_gain_per_s)
    parser.add_argument("--slip-radius", type=float, default=defaults.slip_radius_m)
    parser.add_argument("--run-in", type=float, default=RUN_IN_M, help="m before each leg")
    args = parser.parse_args()
    params = GuidanceParams(
        lookahead_m=args.lookahead,
        slip_gain_per_s=args.slip_gain,
        slip_radius_m=args.slip_radius,
    )
    headings = [CURRENT_TO_DEG + 45.0 * k for k in range(args.legs)]
    table: dict[str, dict[str, float]] = {}
    t_start = time.perf_counter()

    def run(mode: str, model: EffectModel | None = None, calm: bool = False) -> list[LegResult]:
        res = [
            fly_leg(args.seed, i, hd, mode, params, model, calm, args.run_in)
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
        f"seed {args.seed}, {args.legs} legs of {LEG_M:g} m at {CRUISE:g} m/s, current "
        f"{CURRENT_M_S} m/s to {CURRENT_TO_DEG:g}°, wind {WIND_M_S} m/s from {WIND_FROM_DEG:g}°,"
        f" lookahead {params.lookahead_m:g} m, slip gain {params.slip_gain_per_s:g}/s within"
        f" {params.slip_radius_m:g} m, run-in {args.run_in:g} m"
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
