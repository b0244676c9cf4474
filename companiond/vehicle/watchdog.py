"""The daemon's own offboard watchdog: a thread that trips when the control loop goes quiet.

MAVSDK re-sends the last offboard setpoint by itself at 20 Hz, so PX4's offboard-loss
failsafe (COM_OF_LOSS_T) never sees a daemon whose control loop has stalled or stopped
commanding. The loop kicks this watchdog after every setpoint it actually sends; when no kick
arrives for the timeout while armed, `on_trip` runs in the watchdog's own thread (a stall is
most likely code that blocks the event loop itself, which would stall an asyncio task too).

The thread sleeps until the moment the loop would be late (the last kick it saw plus the
timeout) and checks again then, rather than polling: a kick never wakes it, so it wakes about
once per timeout while armed and not at all while disarmed. On these machines each wakeup
costs ~0.1 ms of CPU; a 50 Hz poll was half a percent of a core for nothing.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable

log = logging.getLogger(__name__)

# How far past a deadline the thread looks again (clock and scheduling jitter).
_PAST_DEADLINE_S = 0.005


class Watchdog:
    """Trips from its own thread when `kick()` stops arriving while it is armed.

    `on_trip(late_s)` runs in the watchdog thread and returns True once the vehicle is
    safe; on False it is called again every `retry_s` until it succeeds or `disarm()`.
    """

    def __init__(
        self,
        timeout_s: float,
        on_trip: Callable[[float], bool],
        *,
        retry_s: float = 0.5,
        clock: Callable[[], float] = time.monotonic,
        name: str = "companiond-watchdog",
    ) -> None:
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"watchdog timeout {timeout_s} s must be positive")
        self.timeout_s = timeout_s
        self._on_trip = on_trip
        self._retry_s = retry_s
        self._clock = clock
        self._lock = threading.Lock()
        # Wakes the thread for what changes its next deadline (arm, close); not for kicks.
        self._wake = threading.Condition(self._lock)
        self._armed = False
        self._last_kick = clock()
        self._tripped = False
        self._pending = False
        self._next_retry = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> None:
        """Start the checking thread."""
        self._thread.start()

    def close(self) -> None:
        """Stop the checking thread and wait for it (a trip in progress finishes first)."""
        with self._lock:
            self._stop.set()
            self._wake.notify()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=10.0)

    def arm(self) -> None:
        """Guard from now on; counts as a kick and clears an earlier trip."""
        with self._lock:
            self._armed = True
            self._tripped = False
            self._pending = False
            self._last_kick = self._clock()
            self._wake.notify()

    def disarm(self) -> None:
        """Stop guarding (offboard ended by other means); also ends any retrying."""
        with self._lock:
            self._armed = False
            self._pending = False

    def kick(self) -> None:
        """The control loop is alive."""
        # A plain float store is atomic under the GIL; no lock on the hot path.
        self._last_kick = self._clock()

    @property
    def armed(self) -> bool:
        """True while guarding."""
        return self._armed

    @property
    def tripped(self) -> bool:
        """True after a trip, until the next `arm()`."""
        return self._tripped

    def due(self, now: float) -> float | None:
        """How late the loop is if the trip action must run now, else None (the decision)."""
        with self._lock:
            late = now - self._last_kick
            if self._armed and late > self.timeout_s:
                self._armed = False
                self._tripped = True
                self._pending = True
                self._next_retry = now
            if self._pending and now >= self._next_retry:
                self._next_retry = now + self._retry_s
                return late
            return None

    def _settle(self, ok: bool) -> None:
        with self._lock:
            if ok:
                self._pending = False

    def next_check(self, now: float) -> float | None:
        """Seconds until `due` can next say something (None: not until armed)."""
        with self._lock:
            return self._next_check(now)

    def _next_check(self, now: float) -> float | None:
        if self._pending:
            return max(0.0, self._next_retry - now)
        if self._armed:
            # Just past the deadline, so that a loop exactly on time is not late.
            return max(0.0, self._last_kick + self.timeout_s - now) + _PAST_DEADLINE_S
        return None

    def _run(self) -> None:
        while True:
            with self._lock:
                if self._stop.is_set():
                    return
                # One lock hold from the deadline to the wait: an arm() cannot slip between.
                # A kick moves the deadline on without a wakeup: recomputed after this one.
                self._wake.wait(self._next_check(self._clock()))
                if self._stop.is_set():
                    return
            late = self.due(self._clock())
            if late is None:
                continue
            try:
                ok = self._on_trip(late)
            except Exception:
                log.exception("watchdog trip action failed; retrying")
                ok = False
            self._settle(ok)
