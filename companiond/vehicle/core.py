"""What every part of the PX4 link shares: its state, the MAVSDK call wrapper, events, waits.

`VehicleCore` holds the link's state and the helpers its parts build on; the parts are
`companiond.vehicle.commands` (what the daemon asks of PX4), `.origin` (PX4's local origin
and its resets), `.linkwatch` (link loss and recovery) and `.session` (the MAVSDK lifecycle,
the telemetry streams, the public `Vehicle`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Awaitable, Callable
from typing import Any, Final, Literal, TypeVar

from companiond.aio import wait_event
from companiond.config import VehicleConfig
from companiond.geo import Origin
from companiond.vehicle.errors import VehicleError
from companiond.vehicle.setpoints import Setpoint
from companiond.vehicle.statustext import AutopilotMessages
from companiond.vehicle.telemetry import StreamInbox, TelemetryCache
from companiond.vehicle.watchdog import Watchdog

log = logging.getLogger("companiond.vehicle.session")
T = TypeVar("T")

EventKind = Literal["link_lost", "link_restored", "watchdog", "mode", "origin", "autopilot_text"]
EventCallback = Callable[[str, str], None]

# How long PX4 gets to show a mode or arming change in its heartbeat.
CONFIRM_TIMEOUT_S: Final = 3.0
# How long teardown waits for blocking MAVSDK calls (commands time out in about 2 s).
INFLIGHT_WAIT_S: Final = 8.0


class VehicleCore:
    """The link's state and shared helpers (see `companiond.vehicle.session.Vehicle`)."""

    def __init__(self, cfg: VehicleConfig, *, rate_hz: float = 10.0) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz {rate_hz} must be positive")
        self._cfg = cfg
        self._rate_hz = rate_hz
        self._callbacks: list[EventCallback] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._mavsdk: Any = None
        self._conn_handle: Any = None
        self._system: Any = None
        self._telemetry: Any = None
        self._action: Any = None
        self._offboard: Any = None
        self._offboard_sync: Any = None
        self._mission: Any = None
        self._geofence: Any = None
        self._runner: asyncio.Task[None] | None = None
        self._tg: asyncio.TaskGroup | None = None
        # Blocking MAVSDK calls still running in executor threads (see `_mav`).
        self._inflight: set[asyncio.Future[Any]] = set()
        self._watchdog = Watchdog(1.0 / rate_hz + cfg.watchdog_margin_s, self._watchdog_trip)
        self._origin: Origin | None = None
        # Since when PX4's local position disagrees with ours (see `OriginTracking`).
        self._origin_mismatch_since: float | None = None
        self._link_up = False
        self._down_since: float | None = None
        self._readd_at: float | None = None
        self._setpoint: Setpoint | None = None
        # When MAVSDK's setpoint stream began (the first setpoint since the last stop).
        self._stream_since: float | None = None
        self._offboard_wanted = False
        # A start or resume is entering OFFBOARD (`set_engaging`): its first setpoint may go
        # out while PX4 is in a mode that is not ours.
        self._engaging = False
        # PX4 flies a mission the daemon started (shadow), and has not left it since.
        self._mission_wanted = False
        # Latest telemetry parts; the snapshot is assembled from them on demand.
        self.latest = TelemetryCache()
        # PX4's status texts, de-duplicated and rate-limited (`vehicle.statustext`).
        self.messages = AutopilotMessages()
        # MAVSDK's stream items on their way to `latest` (set while the streams run).
        self._inbox: StreamInbox | None = None
        # Asked on MAVSDK's thread whether a fix should wake the loop (see `on_fix`).
        self._fix_wanted: list[Callable[[], bool]] = []
        self._fix_always = False

    async def _mav(self, call: Awaitable[T]) -> T:
        """Await one blocking MAVSDK call so that teardown can wait for it.

        MAVSDK's asyncio calls run the C call in an executor thread; cancelling the await
        does not stop that thread, and destroying MAVSDK under a call still waiting for its
        answer leaves the thread stuck for good. So the call runs shielded in its own task,
        tracked until the C call returns, and `__aexit__` waits for these before destroying.
        """
        task: asyncio.Future[T] = asyncio.ensure_future(call)
        self._track(task)
        return await asyncio.shield(task)

    def _track(self, fut: asyncio.Future[Any]) -> None:
        """Keep a MAVSDK call in flight known until it returns (see `_mav`)."""
        self._inflight.add(fut)
        fut.add_done_callback(self._inflight.discard)
        fut.add_done_callback(_settled)

    @property
    def connected(self) -> bool:
        """True while MAVSDK sees the autopilot and telemetry arrived within the timeout."""
        if self._system is None:
            return False
        fresh = time.monotonic() - self.latest.last_rx < self._cfg.heartbeat_timeout_s
        # The asyncio System wraps the native one; its own is_connected() is a coroutine,
        # the native call is a cheap non-blocking read of MAVSDK's heartbeat state.
        return fresh and bool(self._system._system.is_connected())

    def drain(self) -> None:
        """Take the stream items MAVSDK queued since the last read (on the event loop)."""
        inbox = self._inbox
        if inbox is not None:
            inbox.drain()

    def kick(self) -> None:
        """Tell the watchdog the control loop is alive; call it every tick."""
        self._watchdog.kick()

    def _require_link(self, what: str) -> None:
        if self._system is None:
            raise VehicleError(f"cannot {what}: the vehicle is not connected (use `async with`)")
        if not self.connected:
            raise VehicleError(f"cannot {what}: the link to the autopilot is down")

    def _watchdog_trip(self, late_s: float) -> bool:
        """Runs in the watchdog thread: stop offboard without the event loop."""
        text = (
            f"control loop silent for {late_s:.2f} s (limit {self._watchdog.timeout_s:.2f} s): "
            "stopping offboard so the boat holds"
        )
        log.error("watchdog: %s", text)
        self._stream_since = None
        try:
            self._offboard_sync.stop()
        except Exception as exc:
            log.error("watchdog: offboard stop failed (%s); retrying", exc)  # noqa: TRY400
            self._emit_threadsafe("watchdog", f"{text}; the stop failed ({exc}), retrying")
            return False
        self._offboard_wanted = False
        self._emit_threadsafe("watchdog", text)
        return True

    def _emit_threadsafe(self, kind: EventKind, text: str) -> None:
        loop = self._loop
        if loop is None:
            return
        with contextlib.suppress(RuntimeError):  # the loop is closed: nobody to tell
            loop.call_soon_threadsafe(self._emit, kind, text)

    def _emit(self, kind: EventKind, text: str) -> None:
        for cb in list(self._callbacks):
            try:
                cb(kind, text)
            except Exception:
                log.exception("vehicle event callback %r failed", cb)

    async def _wait_change(self, timeout_s: float) -> None:
        self.latest.changed.clear()
        await wait_event(self.latest.changed, min(timeout_s, 0.5))

    async def _wait_for(self, cond: Callable[[], bool], timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not cond():
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            await self._wait_change(min(left, 0.1))
        return True

    async def _wait_mode(self, cond: Callable[[str], bool], timeout_s: float) -> bool:
        return await self._wait_for(lambda: cond(self.latest.flight_mode), timeout_s)


def _settled(task: asyncio.Future[Any]) -> None:
    """Forget a finished MAVSDK call; its error is its caller's, who may have left."""
    if not task.cancelled() and task.exception() is not None:
        log.debug("MAVSDK call ended with %r", task.exception())
