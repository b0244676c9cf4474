"""The autopilot constants guidance shares with PX4: from the vehicle where PX4 has them.

Guidance pushes its carrot beyond the autopilot's braking distance (its planned
deceleration) and starts turns early by the autopilot's turn radius and helm lag. These
are the autopilot's own tuning, so they are read from PX4's parameters (MAVSDK Param
plugin, PX4 rover v1.16+ names) where there is one, and taken from the `[autopilot]`
config where there is not:

| constant | PX4 parameter | how |
| --- | --- | --- |
| `GuidanceParams.autopilot_decel_m_s2` | `RO_DECEL_LIM` (m/s²) | as it is |
| turn radius (`turn_radius_m`) | `RO_YAW_RATE_LIM` (deg/s) | cruise speed / yaw-rate limit |
| `GuidanceParams.brake_margin_m` | none | config |
| turn lag (`turn_lag_s`) | none | config |

PX4 has no parameter for the turn radius itself, so it is derived (a boat at U turning at
its yaw-rate limit r turns on R = U / r); nor for the helm's lag or a braking margin.

`NAV_ACC_RAD` and `PP_LOOKAHD_GAIN/MIN/MAX` are read too and reported (they shape how PX4
follows the carrot) but change nothing here. A value the vehicle gives that is not
positive (PX4's "no limit" is -1) leaves the config's. A difference between the config and
the vehicle beyond the tolerance is a *mismatch*: logged as a warning and listed in the
state, and the vehicle's value flies (it is what the autopilot does).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from companiond.config import AutopilotConfig

log = logging.getLogger(__name__)

DECEL_PARAM = "RO_DECEL_LIM"
YAW_RATE_PARAM = "RO_YAW_RATE_LIM"
# Read and reported, not used by guidance.
REPORTED_PARAMS: tuple[str, ...] = (
    "NAV_ACC_RAD",
    "PP_LOOKAHD_GAIN",
    "PP_LOOKAHD_MIN",
    "PP_LOOKAHD_MAX",
)
PX4_PARAMS: tuple[str, ...] = (DECEL_PARAM, YAW_RATE_PARAM, *REPORTED_PARAMS)


@dataclass(frozen=True, slots=True)
class Tuning:
    """The constants guidance flies with, where each came from, and what disagreed."""

    decel_m_s2: float
    brake_margin_m: float
    turn_radius_m: float
    turn_lag_s: float
    sources: dict[str, str]  # constant -> "vehicle RO_DECEL_LIM" / "config" / "config (...)"
    vehicle: dict[str, float] = field(default_factory=dict)  # every parameter read
    mismatches: tuple[str, ...] = ()
    error: str | None = None  # why the vehicle's parameters were not (all) read
    # The yaw-rate limit the turn radius was derived from (rad/s; the corners' turn speed).
    yaw_rate_rad_s: float = math.nan

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready, for the state."""
        return {
            "decel_m_s2": self.decel_m_s2,
            "brake_margin_m": self.brake_margin_m,
            "turn_radius_m": self.turn_radius_m,
            "turn_lag_s": self.turn_lag_s,
            "sources": dict(self.sources),
            "vehicle": dict(self.vehicle),
            "mismatches": list(self.mismatches),
            "error": self.error,
        }

    def state_dict(self) -> dict[str, Any]:
        """The state's part: the braking and turning figures, their sources, the mismatches."""
        # The fleet supervisor predicts a boat's stop from decel and margin (fleet/separation).
        return {
            "decel_m_s2": self.decel_m_s2,
            "brake_margin_m": self.brake_margin_m,
            "turn_radius_m": self.turn_radius_m,
            "sources": dict(self.sources),
            "mismatches": list(self.mismatches),
        }


def _usable(v: float | None) -> bool:
    return v is not None and math.isfinite(v) and v > 0


def resolve_tuning(
    cfg: AutopilotConfig,
    cruise_m_s: float,
    vehicle: Mapping[str, float] | None = None,
    errors: Mapping[str, str] | None = None,
) -> Tuning:
    """The constants from the vehicle's parameters (`vehicle`, None: not read) and `cfg`."""
    if not (math.isfinite(cruise_m_s) and cruise_m_s > 0):
        raise ValueError(f"cruise speed must be positive, got {cruise_m_s}")
    got = dict(vehicle or {})
    errs = dict(errors or {})
    sources: dict[str, str] = {"brake_margin_m": "config", "turn_lag_s": "config"}
    mismatches: list[str] = []

    def pick(key: str, param: str, configured: float, unit: str) -> float:
        value = got.get(param)
        if vehicle is None:
            sources[key] = "config (parameters not read)"
            return configured
        if not _usable(value):
            why = errs.get(param) or (
                "not set on the vehicle" if value is not None else "not reported"
            )
            sources[key] = f"config ({param}: {why})"
            return configured
        assert value is not None
        sources[key] = f"vehicle {param}"
        if abs(value - configured) > cfg.mismatch_tolerance * abs(configured):
            mismatches.append(
                f"{param} is {value:g} {unit} on the vehicle, {configured:g} {unit} in the "
                f"config: flying the vehicle's"
            )
        return value

    decel = pick("decel_m_s2", DECEL_PARAM, cfg.decel_m_s2, "m/s²")
    yaw_deg = pick("turn_radius_m", YAW_RATE_PARAM, cfg.yaw_rate_max_deg_s, "deg/s")
    radius = cruise_m_s / math.radians(yaw_deg)
    error = None
    if vehicle is None:
        error = "parameters not read"
    elif errs:
        error = "; ".join(f"{k}: {v}" for k, v in sorted(errs.items()))
    for m in mismatches:
        log.warning("autopilot tuning mismatch: %s", m)
    return Tuning(
        decel_m_s2=decel,
        brake_margin_m=cfg.brake_margin_m,
        turn_radius_m=radius,
        turn_lag_s=cfg.turn_lag_s,
        sources=sources,
        vehicle=got,
        mismatches=tuple(mismatches),
        error=error,
        yaw_rate_rad_s=math.radians(yaw_deg),
    )
