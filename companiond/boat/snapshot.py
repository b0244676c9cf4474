"""The flight's snapshot: the state that goes out, in one typed shape, at one moment.

It composes the loop's own `LoopStatus` (modes, mission progress, setpoint, safety) with
what the flight adds around the loop (the vehicle, the force estimate, the instruments, the
recorder, the model, the tuning). Every publisher serialises from it: the daemon's telemetry
and state (`companiond.boat.daemon`), `fly`'s logs, the tests; `as_dict()` is its full
JSON-ready form.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from companiond import geo
from companiond.boat.recorder import RecorderStats
from companiond.control.forces import ForceEstimate
from companiond.control.sender import course_velocity
from companiond.control.status import LoopStatus
from companiond.control.tuning import Tuning
from companiond.sensors.counting import PortCounters
from companiond.state import VehicleState


@dataclass(frozen=True, slots=True)
class FlightSnapshot:
    """Everything telemetry and the state topic need, at one moment."""

    t: float  # Unix seconds
    vehicle: VehicleState | None
    connected: bool
    watchdog_tripped: bool
    status: LoopStatus  # the loop's (its `stats` None when taken without loop statistics)
    mission: dict[str, Any] | None  # Mission.as_dict() of the current or last mission
    force: ForceEstimate | None
    effect_model: dict[str, Any]
    sensors: dict[str, PortCounters]
    sensor_status: dict[str, str]
    recorder: RecorderStats | None
    resumable: dict[str, Any] | None = None  # a mission a restarted daemon may resume
    tuning: Tuning | None = None  # the autopilot constants guidance flies with
    # PX4's recent warnings and worse, de-duplicated (`vehicle.statustext`), oldest first.
    autopilot_messages: tuple[dict[str, Any], ...] = ()

    def heading_deg(self) -> float | None:
        """The vehicle's heading (degrees from true north), None without a vehicle."""
        v = self.vehicle
        return geo.heading_deg(v.heading_rad) if v else None

    def cog_deg(self) -> float | None:
        """The course over ground (degrees), None without a vehicle or when nearly still."""
        v = self.vehicle
        if v is None:
            return None
        # The receiver's course where fresh and from a 3D fix, as the sender flies it (PX4's
        # velocity estimate wanders ±15° on SITL where the receiver's course is right).
        vn, ve = course_velocity(v)
        if math.hypot(vn, ve) <= 0.05:
            return None
        return geo.heading_deg(geo.bearing_of(vn, ve))

    def failsafe_dict(self) -> dict[str, Any]:
        """The safety part: the active failsafe, station-keeping, HOLD and the drift."""
        st = self.status
        d = st.failsafe
        return {
            "action": d.action.slug,
            "reason": d.reason,
            "conditions": [c.as_dict() for c in d.conditions],
            "keeping": None if st.keeping is None else st.keeping.as_dict(),
            "holding": st.holding,
            "held_at": None if st.held_at is None else list(st.held_at),
            "drift_since_hold_m": st.drift_since_hold_m,
            "drift_alarm": st.drift_alarm,
        }

    def as_dict(self) -> dict[str, Any]:
        """A JSON-ready dict; its top-level keys follow the MQTT telemetry contract."""
        return {
            **self.summary(),
            "sensors": {k: c.as_dict() for k, c in self.sensors.items()},
            "loop": None if self.status.stats is None else self.status.stats.as_dict(),
            "recorder": None if self.recorder is None else self.recorder.as_dict(),
        }

    def summary(self) -> dict[str, Any]:
        """`as_dict()` without the sensor counters and the loop and recorder statistics."""
        v = self.vehicle
        f = self.force
        st = self.status
        wind = None
        if f is not None and f.wind_valid and f.wind_speed_m_s is not None:
            wind = {"speed_m_s": f.wind_speed_m_s, "from_deg": f.wind_from_deg}
        current = None
        if f is not None and f.current_valid and f.current_speed_m_s is not None:
            current = {
                "speed_m_s": f.current_speed_m_s,
                "to_deg": f.current_to_deg,
                "partial": f.current_partial,
            }
        sp, shadow = st.setpoint, st.shadow_setpoint
        return {
            "t": self.t,
            "lat": v.lat if v else None,
            "lon": v.lon if v else None,
            "heading_deg": self.heading_deg(),
            "sog_m_s": v.sog_m_s if v else None,
            "cog_deg": self.cog_deg(),
            "armed": v.armed if v else None,
            "flight_mode": v.flight_mode if v else None,
            "battery": v.battery_remaining if v else None,
            "connected": self.connected,
            "watchdog_tripped": self.watchdog_tripped,
            "control_mode": st.mode_active or st.mode_requested,
            "control_mode_requested": st.mode_requested,
            "fallback_reason": st.fallback_reason,
            "note": st.note,
            "wind": wind,
            "current": current,
            "setpoint": (
                None if sp is None else {"lat": sp.lat, "lon": sp.lon, "speed_m_s": sp.speed_m_s}
            ),
            "leg": st.leg,
            "xte_m": st.xte_m,
            "mission_id": st.mission_id,
            "mission_state": st.mission_state,
            "interrupted": st.interrupted,
            "drift": None if st.drift is None else list(st.drift),
            "effect_model": self.effect_model,
            "sensor_status": self.sensor_status,
            "failsafe": self.failsafe_dict(),
            "resumable": self.resumable,
            "shadow_setpoint": None if shadow is None else {"lat": shadow.lat, "lon": shadow.lon},
            "autopilot_tuning": None if self.tuning is None else self.tuning.as_dict(),
        }
