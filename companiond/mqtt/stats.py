"""The link's counters."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(slots=True)
class MqttStats:
    """Counters of the link; not in the state, where each telemetry would count as a change."""

    connects: int = 0
    disconnects: int = 0
    telemetry_sent: int = 0
    telemetry_dropped: int = 0
    commands: int = 0
    duplicates: int = 0
    rejected: int = 0
    rate_limited: int = 0
    publishes_denied: int = 0
    shed: int = 0
    safety_lane: int = 0  # messages read ahead of the others as safety commands
    results_sent: int = 0
    results_dropped: int = 0
    results_too_large: int = 0
    state_sent: int = 0
    provider_errors: int = 0
