"""Faults the sim's autopilot side can be given live: the radio, the battery, refusals."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from companiond.sim.autopilot import Mode, Result

# What a refused DO_SET_MODE is answered with; NONE sends no COMMAND_ACK at all.
REFUSAL_RESULTS: dict[str, Result | None] = {
    "TEMPORARILY_REJECTED": Result.TEMPORARILY_REJECTED,
    "DENIED": Result.DENIED,
    "UNSUPPORTED": Result.UNSUPPORTED,
    "FAILED": Result.FAILED,
    "NONE": None,
}


class Radio:
    """The telemetry radio as pymavlink's file: `write` drops everything while the downlink
    (vehicle → GCS) is cut; `uplink` (GCS → vehicle) is checked by the reader."""

    def __init__(self, conn: Any) -> None:
        self.conn = conn
        self.downlink = True
        self.uplink = True
        self.dropped_out = 0  # messages the cut downlink swallowed
        self.dropped_in = 0  # messages the cut uplink swallowed

    def write(self, buf: bytes) -> None:
        """Send `buf` unless the downlink is cut."""
        if self.downlink:
            self.conn.write(buf)
        else:
            self.dropped_out += 1


@dataclass(slots=True)
class Battery:
    """The pack's state of charge: set live, drains linearly at `drain_pct_per_min`."""

    drain_pct_per_min: float = 0.0
    _pct: float = 100.0
    _t0: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.drain_pct_per_min) and 0.0 <= self.drain_pct_per_min <= 100.0):
            raise ValueError(
                f"battery_drain_pct_per_min = {self.drain_pct_per_min!r}: "
                "expected a number in [0, 100]"
            )

    def set(self, percent: float, now: float) -> None:
        """The charge is `percent` at sim time `now` (it drains on from there)."""
        if not (math.isfinite(percent) and 0.0 <= percent <= 100.0):
            raise ValueError(f"battery percent {percent!r}: expected a number in [0, 100]")
        self._pct, self._t0 = percent, now

    def percent(self, now: float) -> float:
        """The charge at sim time `now`, in [0, 100]."""
        return max(0.0, min(100.0, self._pct - self.drain_pct_per_min * (now - self._t0) / 60.0))


@dataclass(slots=True)
class Refusals:
    """Commands the autopilot refuses on purpose: mode changes to some modes, arming."""

    modes: frozenset[Mode] = frozenset()
    result: Result | None = Result.TEMPORARILY_REJECTED
    arm: bool = False
    refused: dict[str, int] = field(default_factory=dict)  # how many, by mode or "ARM"
    # Arming takes this long (PX4's preflight checks): the ACK and the armed state come
    # then; a disarm meanwhile cancels it. 0: at once.
    arm_delay_s: float = 0.0
    arm_due: float | None = None  # sim time the pending arm completes
    arm_requester: tuple[int, int] | None = None  # (system, component) to acknowledge

    def set_arm_delay(self, seconds: float) -> None:
        """Arming completes `seconds` after it is asked for (0: at once)."""
        if not (math.isfinite(seconds) and 0.0 <= seconds <= 60.0):
            raise ValueError(f"arm delay {seconds!r}: expected seconds in [0, 60]")
        self.arm_delay_s = seconds

    def set_modes(self, names: set[str] | frozenset[str], result: str) -> None:
        """Refuse DO_SET_MODE to these modes (by name) with `result`; an empty set clears."""
        unknown = sorted(set(names) - set(Mode.__members__))
        if unknown:
            raise ValueError(
                f"unknown mode(s) {unknown}: expected some of {list(Mode.__members__)}"
            )
        if result not in REFUSAL_RESULTS:
            raise ValueError(f"refusal result {result!r}: expected one of {list(REFUSAL_RESULTS)}")
        self.modes = frozenset(Mode[name] for name in names)
        self.result = REFUSAL_RESULTS[result]

    @property
    def result_name(self) -> str:
        """The refusal's MAV_RESULT name, or NONE."""
        return "NONE" if self.result is None else self.result.name

    def count(self, what: str) -> None:
        """Note one refusal of `what` (a mode name or ARM)."""
        self.refused[what] = self.refused.get(what, 0) + 1
