"""A log filter that lets a repeating warning or error through a few times, then counts it.

During a link loss the same ERROR can come many times a second from retries; the first
`burst` of each (logger, message template) within `window_s` pass, the rest are counted,
and the next one to pass after the window says how many were held back.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

BURST = 5
WINDOW_S = 10.0
# Distinct templates remembered; past this the oldest window is forgotten.
MAX_KEYS = 512


@dataclass(slots=True)
class _Window:
    start: float
    passed: int = 0
    held: int = 0


class RepeatFilter(logging.Filter):
    """Throttle repeats of each WARNING-or-worse message template (DEBUG/INFO pass)."""

    def __init__(
        self,
        burst: int = BURST,
        window_s: float = WINDOW_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__()
        self.burst = burst
        self.window_s = window_s
        self.clock = clock
        self._windows: dict[tuple[str, int, str], _Window] = {}

    def filter(self, record: logging.LogRecord) -> bool:
        """True to let the record through (with a note of what was held back)."""
        if record.levelno < logging.WARNING:
            return True
        key = (record.name, record.levelno, str(record.msg))
        now = self.clock()
        w = self._windows.get(key)
        if w is None:
            if len(self._windows) >= MAX_KEYS:
                self._windows.pop(next(iter(self._windows)))
            w = self._windows[key] = _Window(now)
        if now - w.start >= self.window_s:
            held, span = w.held, now - w.start
            w.start, w.passed, w.held = now, 0, 0
            if held:
                record.msg = f"{record.msg} [{held} more like this in the last {span:.0f} s]"
        if w.passed < self.burst:
            w.passed += 1
            return True
        w.held += 1
        return False
