"""The flight's snapshot: everything telemetry and the state topic need, at one moment."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from companiond import geo
from companiond.boat.recorder import RecorderStats
from companiond.control.failsafe import Decision
from companiond.control.forces import ForceEstimate
from companiond.control.loop import KeepInfo, LoopStats
from companiond.control.steering import SetpointInfo
from companiond.control.tuning import Tuning
from companiond.sensors.source import PortCounters
from companiond.state import VehicleState


@dataclass(frozen=True, slots=True)
class FlightSnapshot:
    """Everything telemetry and the state topic need, at one moment."""

    t: float  # Unix seconds
    vehicle: VehicleState | None
    connected: bool
    watchdog_tripped: bool
    control_mode: str  # requested
    control_mode_active: str | None  # what flies this tick (None with no mission)
    fallback_reason: str | None
    note: str | None
    mission: dict[str, Any] | None  # Mission.as_dict() of the current or last mission
    mission_id: str | None
    mission_state: str | None
    interrupted: str | None  # why the mission paused by itself
    leg: int | None
    xte_m: float | None
    setpoint: SetpointInfo | None
    force: ForceEstimate | None
    drift: tuple[float, float] | None
    effect_model: dict[str, Any]
    sensors: dict[str, PortCounters]
    sensor_status: dict[str, str]
    loop: LoopStats | None  # None when the snapshot was taken without loop statistics
    recorder: RecorderStats | None
    failsafe: Decision | None = None
    keeping: KeepInfo | None = None
    holding: str | None = None
    held_at: tuple[float, float] | None = None
    drift_since_hold_m: float | None = None
    drift_alarm: bool = False
    resumable: dict[str, Any] | None = None  # a mission a restarted daemon may resume
    shadow_setpoint: SetpointInfo | None = None
    tuning: Tuning | None = None  # the autopilot constants guidance flies with

    def failsafe_dict(self) -> dict[str, Any]:
        """The safety part: the active failsafe, station-keeping, HOLD and the drift."""
        d = self.failsafe
        return {
            "action": d.action.slug if d is not None else "continue",
            "reason": d.reason if d is not None else None,
            "conditions": [c.as_dict() for c in d.conditions] if d is not None else [],
            "keeping": None if self.keeping is None else self.keeping.as_dict(),
            "holding": self.holding,
            "held_at": None if self.held_at is None else list(self.held_at),
            "drift_since_hold_m": self.drift_since_hold_m,
            "drift_alarm": self.drift_alarm,
        }

    def as_dict(self) -> dict[str, Any]:
        """A JSON-ready dict; its top-level keys follow the MQTT telemetry contract."""
        return {
            **self.summary(),
            "sensors": {k: c.as_dict() for k, c in self.sensors.items()},
            "loop": None if self.loop is None else self.loop.as_dict(),
            "recorder": None if self.recorder is None else self.recorder.as_dict(),
        }

    def summary(self) -> dict[str, Any]:
        """`as_dict()` without the sensor counters and the loop and recorder statistics: what
        telemetry reads, five times a second."""
        v = self.vehicle
        f = self.force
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
        return {
            "t": self.t,
            "lat": v.lat if v else None,
            "lon": v.lon if v else None,
            "heading_deg": geo.heading_deg(v.heading_rad) if v else None,
            "sog_m_s": v.sog_m_s if v else None,
            "cog_deg": (
                geo.heading_deg(geo.bearing_of(v.v_north_m_s, v.v_east_m_s))
                if v and v.sog_m_s > 0.05
                else None
            ),
            "armed": v.armed if v else None,
            "flight_mode": v.flight_mode if v else None,
            "battery": v.battery_remaining if v else None,
            "connected": self.connected,
            "watchdog_tripped": self.watchdog_tripped,
            "control_mode": self.control_mode_active or self.control_mode,
            "control_mode_requested": self.control_mode,
            "fallback_reason": self.fallback_reason,
            "note": self.note,
            "wind": wind,
            "current": current,
            "setpoint": (
                None
                if self.setpoint is None
                else {
                    "lat": self.setpoint.lat,
                    "lon": self.setpoint.lon,
                    "speed_m_s": self.setpoint.speed_m_s,
                }
            ),
            "leg": self.leg,
            "xte_m": self.xte_m,
            "mission_id": self.mission_id,
            "mission_state": self.mission_state,
            "interrupted": self.interrupted,
            "drift": None if self.drift is None else list(self.drift),
            "effect_model": self.effect_model,
            "sensor_status": self.sensor_status,
            "failsafe": self.failsafe_dict(),
            "resumable": self.resumable,
            "shadow_setpoint": (
                None
                if self.shadow_setpoint is None
                else {"lat": self.shadow_setpoint.lat, "lon": self.shadow_setpoint.lon}
            ),
            "autopilot_tuning": None if self.tuning is None else self.tuning.as_dict(),
        }
