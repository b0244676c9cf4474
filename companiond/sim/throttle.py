"""Warnings that may repeat at stream rate (20 Hz setpoints), logged at most every few seconds."""

from __future__ import annotations

import logging
import math
import time


class ThrottledLog:
    """Logs each kind of warning at most once per `period_s`, counting the ones it held back."""

    def __init__(self, logger: logging.Logger, period_s: float = 5.0) -> None:
        self._log = logger
        self._period = period_s
        self._state: dict[str, tuple[float, int]] = {}

    def warning(self, key: str, msg: str, *args: object) -> None:
        """Log `msg % args` unless `key` was logged within the period."""
        now = time.monotonic()
        last, held = self._state.get(key, (-math.inf, 0))
        if now - last < self._period:
            self._state[key] = (last, held + 1)
            return
        if held:
            msg += " (and %d more like it since the last report)"
            args = (*args, held)
        self._log.warning(msg, *args)
        self._state[key] = (now, 0)
