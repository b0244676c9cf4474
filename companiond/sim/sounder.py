"""A survey flown kinematically along a route over the simulated lake bed, as a sample log.

For the survey's tests and bench: the boat follows the route at a steady speed with a slow
sideways wander (an Ornstein-Uhlenbeck offset), its reported position carries a slowly
varying GNSS error, the sounder pings at `sonar_hz` from a transducer below the waterline
(DPT with its offset, as the sim's NMEA sounder), and the log holds the samples (10 Hz) and
sounding records the daemon's recorder writes. The truth (where each ping really was and
the true depth there) comes back with it. Real flights through the daemon are
`bench/hull.py`'s business; this is the seconds-fast stand-in for the data alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companiond import geo
from companiond.samplelog import FORMAT_VERSION, encode_record
from companiond.sim.environment import Bathymetry

TRANSDUCER_M = 0.3
T0 = 1_800_000_000.0  # a fixed Unix start, so logs are reproducible


@dataclass(frozen=True, slots=True)
class Flown:
    """Where the pings really were and what they saw."""

    n: np.ndarray
    e: np.ndarray
    depth: np.ndarray  # true depth below the surface at the ping
    t: np.ndarray
    path: Path
    end_t: float


def _along(xy: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points at arc lengths s along a polyline, with their segment index and heading."""
    seg = np.hypot(*np.diff(xy, axis=0).T)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    f = (s - cum[k]) / np.maximum(seg[k], 1e-9)
    p = xy[k] + f[:, None] * (xy[k + 1] - xy[k])
    d = xy[k + 1] - xy[k]
    return p, k, np.arctan2(d[:, 1], d[:, 0])


def fly_route(
    route_ne: np.ndarray,
    origin: geo.Origin,
    bed: Bathymetry,
    out: Path,
    *,
    speed_m_s: float = 3.0,
    sonar_hz: float = 10.0,
    sample_hz: float = 10.0,
    wander_m: float = 0.4,
    gnss_m: float = 0.2,
    noise_m: float = 0.05,
    fraction: float = 1.0,
    seed: int = 0,
    t0: float = T0,
    spikes: int = 0,
) -> Flown:
    """Fly the polyline (N, 2) of (north, east) and write its log to `out` (a .jsonl file)."""
    rng = np.random.default_rng(seed)
    xy = np.asarray(route_ne, dtype=float)
    keep = np.concatenate([[True], np.hypot(*np.diff(xy, axis=0).T) > 1e-6])
    xy = xy[keep]
    total = float(np.hypot(*np.diff(xy, axis=0).T).sum()) * fraction
    duration = total / speed_m_s
    dt = 1.0 / max(sonar_hz, sample_hz) / 2.0
    tt = np.arange(0.0, duration, dt)
    p, k, psi = _along(xy, tt * speed_m_s)

    # The sideways wander and the GNSS error: first-order, a few seconds' memory.
    def ou(sigma: float, tau: float) -> np.ndarray:
        a = math.exp(-dt / tau)
        z = rng.standard_normal(tt.size) * sigma * math.sqrt(1 - a * a)
        x = np.zeros(tt.size)
        for i in range(1, tt.size):
            x[i] = a * x[i - 1] + z[i]
        return x

    side = ou(wander_m, 8.0)
    true_n = p[:, 0] - np.sin(psi) * side
    true_e = p[:, 1] + np.cos(psi) * side
    nav_n = true_n + ou(gnss_m, 20.0)
    nav_e = true_e + ou(gnss_m, 20.0)
    vn = np.gradient(true_n, dt)
    ve = np.gradient(true_e, dt)
    lat, lon = origin.to_geodetic_many(nav_n, nav_e)
    sample_every = max(1, round(1.0 / sample_hz / dt))
    ping_every = max(1, round(1.0 / sonar_hz / dt))
    depth = bed.depth_many(true_n, true_e)
    out.parent.mkdir(parents=True, exist_ok=True)
    pings: list[int] = []
    with out.open("wb") as f:
        f.write(
            encode_record(
                {
                    "type": "header",
                    "version": FORMAT_VERSION,
                    "created": t0,
                    "name": out.stem,
                    "part": 0,
                    "companiond": "sim.sounder",
                    "rate_hz": sample_hz,
                }
            )
        )
        spike_at = set(rng.choice(np.arange(0, tt.size, ping_every), size=spikes, replace=False))
        for i in range(tt.size):
            t = t0 + float(tt[i])
            if i % sample_every == 0:
                f.write(
                    encode_record(
                        {
                            "type": "sample",
                            "t": t,
                            "mono": float(tt[i]),
                            "lat": float(lat[i]),
                            "lon": float(lon[i]),
                            "vn": float(vn[i]),
                            "ve": float(ve[i]),
                            "heading_rad": float(psi[i]) % (2 * math.pi),
                            "position_age_s": 0.0,
                            "leg": int(k[i]),
                            "xte_m": float(side[i]),
                        }
                    )
                )
            if i % ping_every == 0:
                d = float(depth[i]) - TRANSDUCER_M + noise_m * float(rng.standard_normal())
                if i in spike_at:
                    d *= 0.3  # a fish, weed, a second echo: far off the bed
                pings.append(i)
                f.write(
                    encode_record(
                        {
                            "type": "sounding",
                            "t": t,
                            "mono": float(tt[i]),
                            "depth_m": round(d, 3),
                            "offset_m": TRANSDUCER_M,
                            "datum": "transducer",
                            "sentence": "DPT",
                            "port": "sonar",
                        }
                    )
                )
    idx = np.asarray(pings, dtype=np.int64)
    return Flown(
        true_n[idx],
        true_e[idx],
        depth[idx],
        t0 + tt[idx],
        out,
        t0 + float(tt[-1]) if tt.size else t0,
    )
