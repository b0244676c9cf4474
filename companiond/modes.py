"""Whose PX4 mode it is: the one answer the failsafe, the executor, the vehicle and the
operator's commands all ask.

OFFBOARD is always the daemon's to end (nobody else should fly a boat we stream setpoints
to, and OFFBOARD with nothing commanded is the most dangerous state there is). MISSION is
ours only while PX4 flies a mission the daemon started (shadow mode) and PX4 has not left
it since; a ground station's or a pilot's MISSION is theirs. HOLD, READY and UNKNOWN are
nobody's. Every other mode (MANUAL, POSCTL, RTL, LAND, ...: a pilot or PX4's own failsafe),
and any name PX4 may add, belongs to the pilot: the daemon never takes the boat from it.
"""

from __future__ import annotations

import enum

# Every mode MAVSDK 4.x reports for PX4 (telemetry.FlightMode, RETURN_TO_LAUNCH as RTL),
# and PX4's precision landing, which older MAVSDK builds named.
PX4_MODES = frozenset(
    {
        "UNKNOWN",
        "READY",
        "TAKEOFF",
        "HOLD",
        "MISSION",
        "RTL",
        "LAND",
        "OFFBOARD",
        "FOLLOW_ME",
        "MANUAL",
        "ALTCTL",
        "POSCTL",
        "ACRO",
        "STABILIZED",
        "RATTITUDE",
        "PRECISION_LAND",
    }
)
NOBODYS_MODES = frozenset({"HOLD", "READY", "UNKNOWN"})


class Owner(enum.Enum):
    """Who a PX4 mode belongs to."""

    OURS = "ours"  # the daemon put the boat in it, and may end it
    PILOT = "pilot"  # a pilot, a ground station or PX4's own failsafe: never ours to end
    NOBODY = "nobody"  # PX4 holds or waits: anybody may start from it

    def __str__(self) -> str:
        return self.value


def whose_mode(mode: str | None, *, mission_ours: bool) -> Owner:
    """Who `mode` belongs to; `mission_ours` when PX4 flies a mission the daemon started."""
    if mode is None or mode in NOBODYS_MODES:
        return Owner.NOBODY
    if mode == "OFFBOARD":
        return Owner.OURS
    if mode == "MISSION" and mission_ours:
        return Owner.OURS
    return Owner.PILOT


# The modes that are a pilot's whatever the daemon does (for wording and the docs).
PILOT_MODES = frozenset(m for m in PX4_MODES if whose_mode(m, mission_ours=False) is Owner.PILOT)
