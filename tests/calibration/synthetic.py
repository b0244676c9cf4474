"""Synthetic control-off runs with known instrument errors, written as recorder logs."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from companiond import geo
from companiond.sim.instrument_faults import InstrumentFaults


@dataclass(frozen=True)
class Leg:
    """One straight leg: true heading (deg), speed through the water (m/s), leeway (m/s)."""

    heading_deg: float
    speed_m_s: float
    leeway_m_s: float = 0.0
    duration_s: float = 40.0


def star(speeds: Sequence[float] = (3.0,), leeway: float = 0.0) -> list[Leg]:
    """The calibration star's eight headings, at each speed in turn."""
    return [
        Leg(45.0 * k, s, leeway * (1 if k % 2 else -1))
        for s in speeds
        for k in (0, 4, 1, 5, 2, 6, 3, 7)
    ]


def samples(
    legs: Sequence[Leg],
    faults: InstrumentFaults,
    *,
    current: tuple[float, float] = (0.5, 225.0),
    wind: tuple[float, float] = (7.0, 45.0),
    control_mode: str = "off",
    seed: int = 0,
    dt: float = 0.5,
    wheel_noise: float = 0.05,
    wind_noise: float = 0.3,
    gust_rel: float = 0.0,
    veer_deg: float = 0.0,
) -> list[dict[str, Any]]:
    """Sample records: GNSS velocity and heading exact, readings as `faults` make them.

    `gust_rel` and `veer_deg`: the true wind's speed (relative) and direction wander as the
    sim's do (Ornstein-Uhlenbeck, 8 s and 30 s); 0 is a steady wind."""
    rng = np.random.default_rng(seed)
    gust_rng = np.random.default_rng([seed, 1])
    cn, ce = geo.current_vector(*current)
    gust, veer = 0.0, 0.0
    out: list[dict[str, Any]] = []
    t = 1000.0
    for leg in legs:
        psi = math.radians(leg.heading_deg)
        for _ in range(int(leg.duration_s / dt)):
            za, zb = gust_rng.standard_normal(2)
            gust = _ou(gust, gust_rel * wind[0], 8.0, dt, float(za))
            veer = _ou(veer, veer_deg, 30.0, dt, float(zb))
            wn, we = geo.wind_vector(wind[0] + gust, wind[1] + veer)
            u, v = leg.speed_m_s, leg.leeway_m_s
            bn, be = geo.body_to_ned(u, v, psi)
            vn, ve = bn + cn, be + ce
            af, as_ = geo.ned_to_body(wn - vn, we - ve, psi)
            ang_deg, spd = faults.anemometer(
                math.degrees(math.atan2(-as_, -af)), math.hypot(af, as_)
            )
            lon, tr = faults.wheels(u, v, t - 1000.0)
            z = rng.standard_normal(4)
            out.append(
                {
                    "type": "sample",
                    "t": t,
                    "mono": t,
                    "vn": vn,
                    "ve": ve,
                    "heading_rad": psi,
                    "control_mode": control_mode,
                    "wind_app": {
                        "angle_rad": math.radians(ang_deg) + math.radians(3.0) * z[0],
                        "speed_m_s": spd + wind_noise * z[1],
                        "reference": "R",
                        "port": "vane",
                        "age_s": 0.02,
                    },
                    "water_vbw": {
                        "longitudinal_m_s": lon + wheel_noise * z[2],
                        "transverse_m_s": tr + wheel_noise * z[3],
                        "sentence": "VBW",
                        "port": "wheel",
                        "age_s": 0.02,
                    },
                }
            )
            t += dt
    return out


def _ou(x: float, sigma: float, tau: float, dt: float, z: float) -> float:
    """One exact step of an Ornstein-Uhlenbeck process with stationary std `sigma`."""
    a = math.exp(-dt / tau)
    return a * x + sigma * math.sqrt(1.0 - a * a) * z


def write_log(path: Path, records: Sequence[dict[str, Any]]) -> Path:
    """A one-file recorder log (header first) at `path`."""
    head = {"type": "header", "version": 1, "created": 0.0, "name": "cal", "part": 0}
    with path.open("w", encoding="utf-8") as f:
        for rec in (head, *records):
            f.write(json.dumps(rec) + "\n")
    return path
