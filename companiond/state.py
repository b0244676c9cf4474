"""Snapshots shared across rooms: the vehicle's latest state."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class VehicleState:
    """The latest known state of the vehicle, as the loop and the telemetry see it."""

    t: float  # time.monotonic() when this snapshot was made
    lat: float
    lon: float
    v_north_m_s: float
    v_east_m_s: float
    heading_rad: float  # clockwise from true north
    flight_mode: str  # PX4 mode name: MANUAL, HOLD, MISSION, OFFBOARD, ...
    armed: bool
    battery_remaining: float | None = None  # 0..1, None when unknown
    connected: bool = True
    position_t: float = 0.0  # time.monotonic() of the position sample itself
    # time.monotonic() when the position last changed value (a frozen fix keeps coming)
    position_changed_t: float = 0.0
    position_ok: bool | None = None  # PX4's global-position health; None before a report
    battery_t: float | None = None  # time.monotonic() of the last battery report
    # The distance the reported velocity covered since the position last changed value.
    moved_since_change_m: float = 0.0
    # GNSS quality from GPS_RAW_INT (MAVSDK's GpsInfo and RawGps); None before a report.
    # A position keeps coming while PX4 dead-reckons: only these say there is no fix.
    gnss_fix_type: int | None = None  # MAVLink GPS_FIX_TYPE: 3 is a 3D fix
    gnss_satellites: int | None = None
    gnss_eph_m: float | None = None  # horizontal accuracy (PX4's eph); None unknown
    # The receiver's own course and speed over ground (GPS_RAW_INT cog, vel), fresh (within
    # `telemetry.GNSS_COURSE_MAX_AGE_S`) and from a 3D fix; None otherwise. On PX4 SITL
    # the estimator's velocity swung +-15 deg about the boat's true course where this one
    # did not (docs/tracking.md, session 9): the course loop reads this one.
    gnss_course_rad: float | None = None  # clockwise from true north
    gnss_speed_m_s: float | None = None

    @property
    def sog_m_s(self) -> float:
        """Speed over ground."""
        return float((self.v_north_m_s**2 + self.v_east_m_s**2) ** 0.5)
