"""What may be sent to the autopilot: the checks every setpoint passes, and its record."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

from companiond.geo import valid_lat_lon

# A setpoint further than this from PX4's origin is a bug, not a survey line: the local
# tangent plane is also no longer accurate out there.
MAX_SETPOINT_RANGE_M: Final = 50_000.0
MAX_SPEED_M_S: Final = 20.0


def validate_setpoint(lat: float, lon: float, speed_m_s: float | None) -> None:
    """Raise ValueError for a setpoint that must never reach the autopilot."""
    if not valid_lat_lon(lat, lon):
        raise ValueError(f"setpoint ({lat}, {lon}) is not a finite, in-range lat/lon")
    if speed_m_s is not None and not (math.isfinite(speed_m_s) and speed_m_s >= 0.0):
        raise ValueError(f"setpoint speed {speed_m_s} m/s is not a finite, non-negative number")
    if speed_m_s is not None and speed_m_s > MAX_SPEED_M_S:
        raise ValueError(f"setpoint speed {speed_m_s} m/s exceeds {MAX_SPEED_M_S} m/s")


def validate_velocity(v_north_m_s: float, v_east_m_s: float) -> None:
    """Raise ValueError for a velocity setpoint that must never reach the autopilot."""
    if not (math.isfinite(v_north_m_s) and math.isfinite(v_east_m_s)):
        raise ValueError(f"velocity setpoint ({v_north_m_s}, {v_east_m_s}) m/s is not finite")
    speed = math.hypot(v_north_m_s, v_east_m_s)
    if speed > MAX_SPEED_M_S:
        raise ValueError(f"velocity setpoint {speed:.1f} m/s exceeds {MAX_SPEED_M_S} m/s")


def refuse_position_speed(speed_m_s: float | None) -> None:
    """Raise ValueError for a speed sent with a position target.

    PX4 main's rover drives a position target at RO_SPEED_LIM and ignores a velocity sent
    with it (and DO_CHANGE_SPEED in OFFBOARD): a caller that means a speed must send a
    velocity (`Vehicle.send_velocity`)."""
    if speed_m_s is not None:
        raise ValueError(
            f"a position setpoint with a speed ({speed_m_s} m/s): PX4's rover ignores it and "
            "drives at RO_SPEED_LIM; send a velocity where the speed matters"
        )


@dataclass(frozen=True, slots=True)
class Setpoint:
    """What was last sent to the autopilot, in both frames when the origin is known.

    `kind` "position" is a position target (`speed_m_s` None: PX4 flies its own cruise);
    "velocity" a velocity-only setpoint toward (lat, lon), `speed_m_s` its magnitude."""

    lat: float
    lon: float
    north_m: float | None
    east_m: float | None
    yaw_deg: float
    speed_m_s: float | None
    t: float
    kind: str = "position"
    v_north_m_s: float | None = None
    v_east_m_s: float | None = None
