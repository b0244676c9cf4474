"""Typed, frozen instrument readings: what the sensors hand to the rest of the daemon."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True, slots=True)
class Wind:
    """MWV: wind angle and speed; reference R is apparent and relative to the bow."""

    angle_rad: float  # clockwise from the bow (R) or from the bow as true-relative (T)
    speed_m_s: float
    reference: Literal["R", "T"]
    t: float  # time.monotonic() at receipt
    port: str


@dataclass(frozen=True, slots=True)
class WaterSpeed:
    """VBW/VHW: the hull's velocity through the water, along (+forward) and across (+starboard)."""

    longitudinal_m_s: float
    transverse_m_s: float | None  # None when only one paddle wheel (VHW) is fitted
    t: float
    port: str
    sentence: Literal["VBW", "VHW"] = "VBW"


@dataclass(frozen=True, slots=True)
class Depth:
    """DPT/DBT: water depth below the transducer (plus DPT's offset when given)."""

    depth_m: float
    t: float
    port: str
    offset_m: float = 0.0


Reading = Wind | WaterSpeed | Depth
