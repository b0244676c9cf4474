"""The loop's clock: drift-free absolute deadlines, and how well it keeps them (jitter, latency).

Tick k is due at ``start + k·period`` on the event loop's monotonic clock, however long the
previous tick took. A tick that runs more than one full period late is skipped (and
counted) rather than run in a burst; a tick less than a period late runs at once. The
period error is the interval between consecutive ticks minus the period; the latency runs
from the vehicle's position sample to the moment its setpoint has been handed to MAVSDK.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

# Samples kept for the jitter and latency percentiles: ten minutes at 10 Hz.
STATS_WINDOW = 6000


class Scheduler:
    """Absolute deadlines ``start + k·period``; skips ticks that are a full period overdue."""

    def __init__(self, period_s: float, start: float) -> None:
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period {period_s} s must be positive")
        self.period_s = period_s
        self.start = start
        self.index = 0
        self.missed = 0

    @property
    def deadline(self) -> float:
        """When the next tick is due."""
        return self.start + self.index * self.period_s

    def advance(self, now: float) -> int:
        """Move past the tick just run; return how many ticks were skipped to catch up."""
        self.index += 1
        # The most recent deadline that has already passed: run it now (less than a period
        # late) and skip the ones before it.
        latest_due = math.floor((now - self.start) / self.period_s)
        skipped = max(0, latest_due - self.index)
        self.index += skipped
        self.missed += skipped
        return skipped


@dataclass(frozen=True, slots=True)
class LoopStats:
    """How well the loop keeps time, and how fresh its setpoints are."""

    rate_hz: float
    ticks: int
    missed_ticks: int
    period_error_p50_s: float | None  # |interval between ticks − period|
    period_error_p99_s: float | None
    period_error_max_s: float | None
    lateness_p99_s: float | None  # tick start after its deadline
    latency_p50_s: float | None  # vehicle position sample → setpoint handed to MAVSDK
    latency_p99_s: float | None
    setpoints_sent: int
    send_errors: int
    refused_setpoints: int  # non-finite or invalid setpoints that never reached the vehicle
    fence_clipped: int  # setpoints moved back inside the fence
    last_tick_mono: float | None

    @property
    def period_error_p99_frac(self) -> float | None:
        """p99 period error as a fraction of the period."""
        if self.period_error_p99_s is None:
            return None
        return self.period_error_p99_s * self.rate_hz

    def as_dict(self) -> dict[str, Any]:
        """A JSON-ready dict."""
        return {
            "rate_hz": self.rate_hz,
            "ticks": self.ticks,
            "missed_ticks": self.missed_ticks,
            "period_error_p50_s": self.period_error_p50_s,
            "period_error_p99_s": self.period_error_p99_s,
            "period_error_max_s": self.period_error_max_s,
            "period_error_p99_frac": self.period_error_p99_frac,
            "lateness_p99_s": self.lateness_p99_s,
            "latency_p50_s": self.latency_p50_s,
            "latency_p99_s": self.latency_p99_s,
            "setpoints_sent": self.setpoints_sent,
            "send_errors": self.send_errors,
            "refused_setpoints": self.refused_setpoints,
            "fence_clipped": self.fence_clipped,
            "last_tick_mono": self.last_tick_mono,
        }


def _pct(values: collections.deque[float], q: float) -> float | None:
    if not values:
        return None
    return float(np.percentile(np.fromiter(values, dtype=float, count=len(values)), q))


class TickStats:
    """The counters and the sliding windows behind `LoopStats`."""

    def __init__(self, rate_hz: float) -> None:
        self.rate_hz = rate_hz
        self.periods: collections.deque[float] = collections.deque(maxlen=STATS_WINDOW)
        self.lateness: collections.deque[float] = collections.deque(maxlen=STATS_WINDOW)
        self.latency: collections.deque[float] = collections.deque(maxlen=STATS_WINDOW)
        self.ticks = 0
        self.sent = 0
        self.send_errors = 0
        self.refused = 0
        self.clipped = 0
        self.last_tick: float | None = None

    def snapshot(self, sched: Scheduler | None) -> LoopStats:
        """Jitter, latency and counters now."""
        periods = self.periods
        return LoopStats(
            rate_hz=self.rate_hz,
            ticks=self.ticks,
            missed_ticks=sched.missed if sched is not None else 0,
            period_error_p50_s=_pct(periods, 50),
            period_error_p99_s=_pct(periods, 99),
            period_error_max_s=max(periods) if periods else None,
            lateness_p99_s=_pct(self.lateness, 99),
            latency_p50_s=_pct(self.latency, 50),
            latency_p99_s=_pct(self.latency, 99),
            setpoints_sent=self.sent,
            send_errors=self.send_errors,
            refused_setpoints=self.refused,
            fence_clipped=self.clipped,
            last_tick_mono=self.last_tick,
        )

    def reset(self) -> None:
        """Forget the jitter and latency samples (e.g. after a warm-up)."""
        self.periods.clear()
        self.lateness.clear()
        self.latency.clear()
