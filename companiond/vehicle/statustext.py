"""PX4's status texts (MAVLink STATUSTEXT: "Geofence: ...", "Failsafe activated") for people.

PX4 says why it did something only in these texts: the geofence's warning before it acts,
its failsafes, a refused arm. MAVSDK hands each one over (`subscribe_status_text`);
`AutopilotMessages` decides which reach the log and the operator: the same text again within
`repeat_s` is counted, not repeated, and at most `burst` texts go out per `window_s` (PX4
repeats a warning each second while it lasts), the rest counted and said with the next one
that goes out. What went out at `min_severity` or above is kept, the last `keep` of them,
for the state's `health.autopilot_messages`. No I/O: the vehicle logs and emits.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Final

# MAVSDK's StatusTextType (0 DEBUG ... 7 EMERGENCY; MAVLink's MAV_SEVERITY counts the
# other way) by value, as names and as logging levels.
SEVERITIES: Final = (
    "debug",
    "info",
    "notice",
    "warning",
    "error",
    "critical",
    "alert",
    "emergency",
)
_LEVELS: Final = (
    logging.DEBUG,
    logging.INFO,
    logging.INFO,
    logging.WARNING,
    logging.ERROR,
    logging.CRITICAL,
    logging.CRITICAL,
    logging.CRITICAL,
)
# A STATUSTEXT carries at most 50 characters; MAVSDK joins chunked ones. Bounded anyway.
MAX_TEXT_CHARS: Final = 200


@dataclass(frozen=True, slots=True)
class AutopilotMessage:
    """One text that went out: when (Unix s), how severe, what, and how often it came."""

    t: float
    severity: str
    text: str
    repeats: int = 0  # the same text again since it last went out (de-duplicated)
    suppressed: int = 0  # other texts held back by the rate limit before this one

    @property
    def level(self) -> int:
        """The logging level for it."""
        return _LEVELS[SEVERITIES.index(self.severity)]

    def line(self) -> str:
        """The log line and the event's text."""
        more = []
        if self.repeats:
            more.append(f"{self.repeats} repeats")
        if self.suppressed:
            more.append(f"{self.suppressed} other texts held back")
        tail = f" ({', '.join(more)})" if more else ""
        return f"PX4 {self.severity}: {self.text}{tail}"

    def as_dict(self) -> dict[str, Any]:
        """The state's form."""
        return {
            "t": round(self.t, 1),
            "severity": self.severity,
            "text": self.text,
            "repeats": self.repeats,
        }


def severity_of(kind: Any) -> str:
    """MAVSDK's StatusTextType (or its int value) as a name; unknown ones are `warning`."""
    try:
        value = int(kind)
    except (TypeError, ValueError):
        return "warning"
    return SEVERITIES[value] if 0 <= value < len(SEVERITIES) else "warning"


class AutopilotMessages:
    """De-duplicates and rate-limits PX4's status texts; keeps the recent serious ones."""

    def __init__(
        self,
        *,
        repeat_s: float = 30.0,
        window_s: float = 10.0,
        burst: int = 5,
        min_severity: str = "warning",
        keep: int = 5,
    ) -> None:
        self.repeat_s = repeat_s
        self.window_s = window_s
        self.burst = burst
        self.min_rank = SEVERITIES.index(min_severity)
        self.recent: deque[AutopilotMessage] = deque(maxlen=keep)
        # (severity, text) -> (monotonic time it last went out, repeats since)
        self._seen: dict[tuple[str, str], tuple[float, int]] = {}
        self._sent: deque[float] = deque()  # monotonic times of the texts that went out
        self._suppressed = 0
        self.dropped = 0  # repeats and rate-limited texts, in all

    def take(
        self, kind: Any, text: str, *, now: float | None = None, unix: float | None = None
    ) -> AutopilotMessage | None:
        """The message to log and emit for this text, or None when it is held back."""
        mono = time.monotonic() if now is None else now
        wall = time.time() if unix is None else unix
        severity = severity_of(kind)
        text = " ".join(str(text).split())[:MAX_TEXT_CHARS]  # one line, bounded
        if not text:
            return None
        key = (severity, text)
        last = self._seen.get(key)
        if last is not None and mono - last[0] < self.repeat_s:
            self._seen[key] = (last[0], last[1] + 1)
            self.dropped += 1
            return None
        while self._sent and mono - self._sent[0] >= self.window_s:
            self._sent.popleft()
        # The rate limit spares what is at least as severe as an error: a failsafe's text.
        if len(self._sent) >= self.burst and SEVERITIES.index(severity) < 4:
            self._suppressed += 1
            self.dropped += 1
            return None
        if len(self._seen) > 256:  # texts with numbers in them: forget the stale ones
            self._seen = {k: v for k, v in self._seen.items() if mono - v[0] < self.repeat_s}
        msg = AutopilotMessage(
            wall,
            severity,
            text,
            repeats=0 if last is None else last[1],
            suppressed=self._suppressed,
        )
        self._seen[key] = (mono, 0)
        self._sent.append(mono)
        self._suppressed = 0
        if SEVERITIES.index(severity) >= self.min_rank:
            self.recent.append(msg)
        return msg

    def as_list(self) -> list[dict[str, Any]]:
        """The recent serious messages, oldest first (the state's `autopilot_messages`)."""
        return [m.as_dict() for m in self.recent]
