"""What the daemon publishes: the telemetry and state payloads, as pydantic v2 models.

The shapes follow `docs/interfaces.md` (the MQTT contract); commands and their results are
`companiond.messages`.
"""

from __future__ import annotations

import json
from typing import Any

from pydantic import Field

from companiond.config import ControlMode
from companiond.messages import StrictModel
from companiond.sensors.counting import PortCounters


class WindOut(StrictModel):
    """True wind: speed and where it blows from."""

    speed_m_s: float
    from_deg: float
    sigma_m_s: float | None = None  # 1-sigma per axis of the filtered vector


class SensorCountsOut(StrictModel):
    """One instrument port's line counters since the daemon started."""

    lines: int
    parsed: int
    no_data: int
    unknown_sentence: int
    bad_checksum: int
    malformed: int
    overlong: int = 0
    non_ascii: int = 0

    @classmethod
    def of(cls, c: PortCounters) -> SensorCountsOut:
        """The telemetry view of a port's counters."""
        return cls(
            lines=c.lines,
            parsed=c.parsed,
            no_data=c.no_data,
            unknown_sentence=c.unknown_sentence,
            bad_checksum=c.bad_checksum,
            malformed=c.malformed,
            overlong=c.overlong,
            non_ascii=c.non_ascii,
        )


class CurrentOut(StrictModel):
    """Water current: speed and where it flows to."""

    speed_m_s: float
    to_deg: float
    sigma_m_s: float | None = None  # 1-sigma per axis of the filtered vector


class LatLon(StrictModel):
    """A geographic position."""

    lat: float
    lon: float


class Telemetry(StrictModel):
    """One telemetry message; fields are null where the value is absent."""

    t: float  # Unix seconds of the vehicle sample this describes
    lat: float | None = None
    lon: float | None = None
    heading_deg: float | None = None
    sog_m_s: float | None = None
    cog_deg: float | None = None
    armed: bool | None = None
    flight_mode: str | None = None
    connected: bool = False
    control_mode: ControlMode = "off"  # the mode in effect (a fallback shows here)
    control_mode_requested: ControlMode | None = None
    wind: WindOut | None = None
    current: CurrentOut | None = None
    setpoint: LatLon | None = None
    leg: int | None = None
    xte_m: float | None = None
    mission_state: str | None = None
    battery_pct: float | None = None
    failsafe: str | None = None  # the failsafe action in force (null: none)
    failsafe_reason: str | None = None
    drift_since_hold_m: float | None = None
    sensors: dict[str, SensorCountsOut] | None = None  # by port name
    # Which effect model flies; with the online adaptation, what it learnt (parameters and
    # their std), how much it saw and refused, and whether its correction is in use.
    effect_model: dict[str, Any] | None = None

    def to_json(self) -> bytes:
        """UTF-8 JSON; null stands for absent values (non-finite floats become null too)."""
        return self.model_dump_json().encode()


class MissionInfo(StrictModel):
    """The mission part of the state."""

    state: str = "idle"  # idle, running, paused, done, aborted
    id: str | None = None  # the daemon's mission id
    command_id: str | None = None  # the id of the mission.start that began it
    waypoints: int | None = None
    legs: int | None = None
    leg: int | None = None
    speed_m_s: float | None = None
    interrupted: str | None = None  # why the mission paused by itself, if it did
    # A mission a previous run of the daemon left running or paused: `mission.resume`
    # flies it on, `mission.abort` forgets it.
    resumable: dict[str, Any] | None = None


class ControlInfo(StrictModel):
    """The control part of the state."""

    requested: ControlMode = "off"
    active: ControlMode = "off"
    fallback_reason: str | None = None


class State(StrictModel):
    """The retained state: mission, control mode and health; published on change."""

    mission: MissionInfo = Field(default_factory=MissionInfo)
    control: ControlInfo = Field(default_factory=ControlInfo)
    # The active failsafe and its reason, station-keeping, HOLD, and the drift since holding.
    failsafe: dict[str, Any] = Field(default_factory=dict)
    health: dict[str, Any] = Field(default_factory=dict)

    def to_json(self) -> bytes:
        """UTF-8 JSON with sorted keys, so equal states give equal bytes."""
        return json.dumps(self.model_dump(mode="json"), sort_keys=True).encode()
