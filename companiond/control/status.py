"""What the loop reports: the station kept and the loop's whole status, JSON-ready."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from companiond.control.failsafe import Action, Decision
from companiond.control.schedule import LoopStats
from companiond.control.steering import SetpointInfo


@dataclass(frozen=True, slots=True)
class KeepInfo:
    """The station-keeping in progress: where, why, how far off, how long still."""

    lat: float
    lon: float
    reason: str
    error_m: float | None
    remaining_s: float | None  # None: until told otherwise

    def as_dict(self) -> dict[str, Any]:
        """A JSON-ready dict."""
        return {
            "lat": self.lat,
            "lon": self.lon,
            "reason": self.reason,
            "error_m": self.error_m,
            "remaining_s": self.remaining_s,
        }


@dataclass(frozen=True, slots=True)
class LoopStatus:
    """What the loop is doing now: modes, mission progress, setpoint, safety, stats."""

    mode_requested: str
    mode_active: str | None  # None while no mission is being flown
    fallback_reason: str | None
    note: str | None  # a caveat that does not change the mode (e.g. wind absent)
    mission_id: str | None
    mission_state: str | None
    interrupted: str | None  # why the loop paused the mission by itself, if it did
    leg: int | None
    xte_m: float | None
    setpoint: SetpointInfo | None
    drift: tuple[float, float] | None  # the predicted drift flown against (reactive)
    offset_m: float | None  # sideways shift of the carrot off the line (reactive)
    slip_m: float | None
    model: str | None
    stats: LoopStats | None  # None when not asked for (its percentiles cost ~1 ms)
    failsafe: Decision = field(default_factory=lambda: Decision(Action.CONTINUE, ()))
    keeping: KeepInfo | None = None
    holding: str | None = None  # the HOLD or RTL being commanded, and why
    held_at: tuple[float, float] | None = None  # where the boat was when it stopped
    drift_since_hold_m: float | None = None
    drift_alarm: bool = False
    shadow_setpoint: SetpointInfo | None = None  # what shadow mode would have sent
