"""Typed, frozen instrument readings: what the sensors hand to the rest of the daemon."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

WindReference = Literal["R", "T", "N"]
"""R: apparent, angle from the bow; T: true, angle from the bow; N: true, angle from true north."""

WindSentence = Literal["MWV", "VWR", "VWT", "MWD"]


@dataclass(frozen=True, slots=True)
class Wind:
    """MWV/VWR/VWT/MWD: where the wind comes from, and its speed.

    R (MWV R, VWR) is the apparent wind felt on board; T (MWV T, VWT) and N (MWD) are the
    true wind the instrument computed, referred to the water or to the ground depending on
    the instrument (config `control.true_wind_reference` says which).
    """

    angle_rad: float  # clockwise from the bow (R, T) or from true north (N), 0..2π
    speed_m_s: float
    reference: WindReference
    t: float  # time.monotonic() at receipt
    port: str
    sentence: WindSentence = "MWV"


@dataclass(frozen=True, slots=True)
class WaterSpeed:
    """VBW/VHW: the hull's velocity through the water, along (+forward) and across (+starboard)."""

    longitudinal_m_s: float
    transverse_m_s: float | None  # None when only one paddle wheel (VHW) is fitted
    t: float
    port: str
    sentence: Literal["VBW", "VHW"] = "VBW"


DepthDatum = Literal["transducer", "surface", "keel"]


@dataclass(frozen=True, slots=True)
class Depth:
    """DPT/DBT/DBS/DBK: water depth below the datum the sentence names (plus DPT's offset)."""

    depth_m: float
    t: float
    port: str
    offset_m: float = 0.0  # DPT only: + transducer to waterline, - transducer to keel
    datum: DepthDatum = "transducer"  # DBS: below the surface, DBK: below the keel
    sentence: Literal["DPT", "DBT", "DBS", "DBK"] = "DBT"


Reading = Wind | WaterSpeed | Depth
