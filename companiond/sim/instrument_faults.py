"""Miscalibrated instruments: what a real paddle wheel and anemometer add to the truth.

Every field describes the *instrument's* error (what it reads given the truth); the defaults
are a perfect instrument. The daemon's `[calibration.<port>]` config holds the inverse: the
correction that undoes it (see `companiond.calibration`).

    wheel reading (each axis) = scale(t) × true water speed + offset
    scale(t)                  = scale × (1 − fouling_per_hour × hours since start)
    anemometer angle          = true apparent angle + wind_angle_offset_deg
    anemometer speed          = wind_speed_factor × true apparent speed

Fouling (weed, slime on the wheel's paddles) slows both wheels alike, so it drifts their
scales slowly downwards; it stops at a tenth of the scale.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields


@dataclass(frozen=True, slots=True)
class InstrumentFaults:
    """Scale and offset of each paddle wheel, the anemometer's mounting, the wheels' fouling."""

    wheel_long_scale: float = 1.0
    wheel_long_offset_m_s: float = 0.0
    wheel_trans_scale: float = 1.0  # < 1: the transverse wheel under-reads
    wheel_trans_offset_m_s: float = 0.0
    wind_angle_offset_deg: float = 0.0  # + : the reading is clockwise of the truth
    wind_speed_factor: float = 1.0
    wheel_fouling_per_hour: float = 0.0  # share of the wheel scale lost per hour

    def __post_init__(self) -> None:
        limits = {
            "wheel_long_scale": (0.2, 3.0),
            "wheel_long_offset_m_s": (-2.0, 2.0),
            "wheel_trans_scale": (0.0, 3.0),
            "wheel_trans_offset_m_s": (-2.0, 2.0),
            "wind_angle_offset_deg": (-180.0, 180.0),
            "wind_speed_factor": (0.2, 3.0),
            "wheel_fouling_per_hour": (0.0, 1.0),
        }
        for f in fields(self):
            value = getattr(self, f.name)
            lo, hi = limits[f.name]
            if not (isinstance(value, int | float) and math.isfinite(value) and lo <= value <= hi):
                raise ValueError(f"{f.name} = {value!r}: expected a number in [{lo}, {hi}]")

    @property
    def perfect(self) -> bool:
        """True when every instrument reads the truth (the default)."""
        return self == InstrumentFaults()

    def fouling(self, t_s: float) -> float:
        """The factor fouling has brought the wheel scales to after `t_s` seconds."""
        return max(0.1, 1.0 - self.wheel_fouling_per_hour * max(0.0, t_s) / 3600.0)

    def wheels(self, u: float, v: float, t_s: float) -> tuple[float, float]:
        """What the longitudinal and transverse wheels read for water speeds (u, v), m/s."""
        k = self.fouling(t_s)
        return (
            k * self.wheel_long_scale * u + self.wheel_long_offset_m_s,
            k * self.wheel_trans_scale * v + self.wheel_trans_offset_m_s,
        )

    def anemometer(self, angle_deg: float, speed_m_s: float) -> tuple[float, float]:
        """What the anemometer reads for the true apparent wind (from-angle off the bow, m/s)."""
        return angle_deg + self.wind_angle_offset_deg, self.wind_speed_factor * speed_m_s

    def as_dict(self) -> dict[str, float]:
        """The fields, JSON-ready (for the sim's status)."""
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}
