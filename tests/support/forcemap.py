"""Known synthetic wind and current fields, and recorder samples of a survey through them."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pymap3d

from companiond import geo
from companiond.maps.forcefit import FieldData

MAP_ORIGIN = geo.Origin(34.05, -81.21)


def current_field(n: Any, e: Any) -> tuple[np.ndarray, np.ndarray]:
    """Water motion (m/s) that changes over ~100 m: a current bending round a point."""
    n, e = np.asarray(n, dtype=float), np.asarray(e, dtype=float)
    return 0.3 + 0.25 * np.sin(n / 70.0) * np.cos(e / 90.0), 0.1 + 0.2 * np.cos(
        n / 60.0 + e / 110.0
    )


def wind_field(n: Any, e: Any) -> tuple[np.ndarray, np.ndarray]:
    """Air motion (m/s): 6 m/s from the south-west, veering slowly across the water."""
    n, e = np.asarray(n, dtype=float), np.asarray(e, dtype=float)
    return 4.0 + 1.0 * np.sin(e / 150.0), 4.0 + 1.0 * np.cos(n / 130.0)


def to_lat_lon(n: Any, e: Any, origin: geo.Origin = MAP_ORIGIN) -> tuple[np.ndarray, np.ndarray]:
    n, e = np.asarray(n, dtype=float), np.asarray(e, dtype=float)
    lat, lon, _ = pymap3d.ned2geodetic(n, e, 0.0, origin.lat, origin.lon, 0.0)
    return np.asarray(lat, dtype=float), np.asarray(lon, dtype=float)


def field_data(
    count: int, seed: int = 0, half_m: float = 150.0, noise: float = 0.05
) -> dict[str, FieldData]:
    """Scattered noisy samples of both fields over a square of ±half_m around MAP_ORIGIN."""
    rng = np.random.default_rng(seed)
    n = rng.uniform(-half_m, half_m, count)
    e = rng.uniform(-half_m, half_m, count)
    lat, lon = to_lat_lon(n, e)
    cn, ce = current_field(n, e)
    wn, we = wind_field(n, e)
    run = np.zeros(count, dtype=np.int64)
    return {
        "current": FieldData(
            lat, lon, cn + rng.normal(0, noise, count), ce + rng.normal(0, noise, count), run
        ),
        "wind": FieldData(
            lat,
            lon,
            wn + rng.normal(0, 10 * noise, count),
            we + rng.normal(0, 10 * noise, count),
            run,
        ),
    }


def survey_samples(
    *,
    mission_origin: geo.Origin,
    east_range: tuple[float, float] = (-100.0, 100.0),
    north_range: tuple[float, float] = (-100.0, 100.0),
    spacing_m: float = 25.0,
    speed_m_s: float = 3.0,
    rate_hz: float = 10.0,
    reading_hz: float = 2.0,
    seed: int = 0,
    mono0: float = 0.0,
) -> list[dict[str, Any]]:
    """Recorder samples of a lawnmower survey (lines along north) through the known fields.

    Positions are placed in MAP_ORIGIN's frame; the samples' n/e are in `mission_origin`'s.
    Instrument readings refresh at `reading_hz`, so most samples repeat the last reading,
    as the recorder's do. Each turn between lines is flown as a fast turn on the spot.
    """
    rng = np.random.default_rng(seed)
    out: list[dict[str, Any]] = []
    mono = mono0
    dt = 1.0 / rate_hz
    every = round(rate_hz / reading_hz)
    k = 0
    lines = np.arange(east_range[0], east_range[1] + 1e-9, spacing_m)
    wind_app: dict[str, Any] | None = None
    water: dict[str, Any] | None = None
    for li, e_line in enumerate(lines):
        going_north = li % 2 == 0
        start, end = north_range if going_north else north_range[::-1]
        heading = 0.0 if going_north else math.pi
        steps = int(abs(end - start) / (speed_m_s * dt))
        for turn in range(6 if li else 0):
            # A turn: the heading swings 30° a tick.
            out.append(
                _sample(
                    mono,
                    heading + math.radians(30 * (6 - turn)),
                    float(start),
                    float(e_line),
                    1.0,
                    0.0,
                    wind_app,
                    water,
                    mission_origin,
                )
            )
            mono += dt
        for i in range(steps):
            n = start + math.copysign(speed_m_s * dt * i, end - start)
            vn, ve = speed_m_s * math.cos(heading), speed_m_s * math.sin(heading)
            if k % every == 0:
                cn, ce = (float(v) for v in current_field(n, e_line))
                wn, we = (float(v) for v in wind_field(n, e_line))
                f, s = geo.ned_to_body(vn - cn, ve - ce, heading)
                af, as_ = geo.ned_to_body(wn - vn, we - ve, heading)
                water = {
                    "longitudinal_m_s": f + float(rng.normal(0, 0.03)),
                    "transverse_m_s": s + float(rng.normal(0, 0.03)),
                    "sentence": "VBW",
                    "recv": mono,
                }
                wind_app = {
                    "angle_rad": math.atan2(-as_, -af),
                    "speed_m_s": math.hypot(af, as_) + float(rng.normal(0, 0.1)),
                    "reference": "R",
                    "recv": mono,
                }
            k += 1
            out.append(
                _sample(mono, heading, n, float(e_line), vn, ve, wind_app, water, mission_origin)
            )
            mono += dt
    return out


def _sample(
    mono: float,
    heading: float,
    n: float,
    e: float,
    vn: float,
    ve: float,
    wind_app: dict[str, Any] | None,
    water: dict[str, Any] | None,
    mission_origin: geo.Origin,
) -> dict[str, Any]:
    lat, lon = (float(v[0]) for v in to_lat_lon([n], [e]))
    mn, me = mission_origin.to_ned(lat, lon)

    def aged(r: dict[str, Any] | None) -> dict[str, Any] | None:
        if r is None:
            return None
        return {**{k: v for k, v in r.items() if k != "recv"}, "age_s": mono - r["recv"]}

    return {
        "type": "sample",
        "t": 1.7e9 + mono,
        "mono": mono,
        "lat": lat,
        "lon": lon,
        "n": mn,
        "e": me,
        "origin": [mission_origin.lat, mission_origin.lon],
        "vn": vn,
        "ve": ve,
        "heading_rad": heading,
        "flight_mode": "OFFBOARD",
        "armed": True,
        "connected": True,
        "position_age_s": 0.05,
        "control_mode": "off",
        "wind_app": aged(wind_app),
        "water": aged(water),
        "force": None,
    }
