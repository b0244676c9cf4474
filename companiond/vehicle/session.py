"""The autopilot link on MAVSDK 4.x: connect, telemetry, offboard, hold, and its own watchdog.

`Vehicle` is the one place that talks to PX4. It is an async context manager: entering it
connects (a MAVSDK connection URL), waits for the autopilot, fetches PX4's GPS global origin
(the origin of PX4's local NED frame) and starts the telemetry streams in one TaskGroup;
leaving it puts the boat in HOLD if it was in OFFBOARD, whatever the reason for leaving.

Why a watchdog of our own: MAVSDK re-sends the last offboard setpoint by itself at 20 Hz, so
PX4's own offboard-loss failsafe (COM_OF_LOSS_T) never sees a daemon whose control loop has
stalled. The control loop calls `kick()` every tick; when no kick arrives for
``1/rate_hz + watchdog_margin_s`` while offboard is active, the watchdog stops offboard, which
makes PX4 switch to HOLD. The check runs in its own thread, not in an asyncio task, because
the most likely stall is code that blocks the event loop itself (a `time.sleep`, a blocking
read, a long computation) and an asyncio task would be stalled with it. The thread calls the
synchronous MAVSDK plugin directly: the native binding is thread-safe C, and ctypes releases
the GIL for the call, so a stalled event loop cannot hold it up. If that stop fails (the link
is down, PX4 refuses) the thread keeps retrying until a stop succeeds or `hold()` and
`start_offboard()` take over.

Link loss: the link counts as up while MAVSDK reports the system connected and telemetry has
arrived within ``heartbeat_timeout_s``. Transitions are logged and reported as events; while
the link is down nothing is sent (`send_setpoint` raises `VehicleError`). MAVSDK picks the
vehicle up again by itself when its messages return (UDP), and reconnects TCP itself; for a
serial link, whose device may have gone and come back, the connection is re-added after a
while. On recovery the origin is fetched again, because a PX4 that rebooted may have a new one.

Use (the control loop's side)::

    async with Vehicle(settings.vehicle, rate_hz=settings.control.rate_hz) as v:
        await v.wait_healthy()
        await v.arm()
        await v.send_setpoint(lat, lon, 3.0)   # PX4 needs a setpoint stream first
        await v.start_offboard()
        while flying:                          # every tick:
            v.kick()
            await v.send_setpoint(lat, lon, speed)
    # leaving the block, however it happens, leaves the boat in HOLD
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import math
import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Final, Literal, Self, TypeVar

from companiond.aio import sleep_on_grid, wait_event
from companiond.config import VehicleConfig
from companiond.geo import Origin, bearing_of, heading_deg, valid_lat_lon, vector_from_bearing
from companiond.state import VehicleState
from companiond.vehicle.errors import VehicleError
from companiond.vehicle.mavsdk_logs import route_mavsdk_logs
from companiond.vehicle.params import ParamReading, read_float_params
from companiond.vehicle.px4_mission import mission_items
from companiond.vehicle.setpoints import MAX_SETPOINT_RANGE_M, Setpoint, validate_setpoint
from companiond.vehicle.telemetry import Handler, StreamInbox, TelemetryCache, subscribe_stream
from companiond.vehicle.watchdog import Watchdog

log = logging.getLogger(__name__)
T = TypeVar("T")

EventKind = Literal["link_lost", "link_restored", "watchdog", "mode", "origin"]
EventCallback = Callable[[str, str], None]

# How long PX4 gets to show a mode or arming change in its heartbeat.
STREAM_BEFORE_OFFBOARD_S: Final = 1.0  # PX4: setpoints streaming for a second before OFFBOARD
CONFIRM_TIMEOUT_S: Final = 3.0
# Telemetry rates asked of PX4.
POSITION_RATE_HZ: Final = 10.0
SLOW_RATE_HZ: Final = 2.0
# PX4's local position only tells an origin reset (ORIGIN_MISMATCH_S of disagreement): its
# 10 Hz default would cost a callback each 0.1 s for nothing.
LOCAL_RATE_HZ: Final = 2.0
ORIGIN_TIMEOUT_S: Final = 5.0
ORIGIN_RETRY_S: Final = 5.0
# After this long without a link, a serial connection is added again (a USB adapter
# that was unplugged comes back as a new device).
READD_AFTER_S: Final = 5.0
# PX4's local position this far from ours (its global position through our origin), for
# this long, means PX4 moved its origin (an EKF reset): fetch it again.
ORIGIN_MISMATCH_M: Final = 5.0
ORIGIN_MISMATCH_S: Final = 1.0
# The link watch's tick (on the instruments' grid): events and re-adds only; the loop's
# failsafe reads the link itself each tick. Small against the 3 s heartbeat timeout.
LINK_POLL_S: Final = 0.2
# How long teardown waits for blocking MAVSDK calls (commands time out in about 2 s).
INFLIGHT_WAIT_S: Final = 8.0


# hold() ends these (ours); other modes belong to a pilot or a failsafe.
_MODES_WE_HOLD_FROM: Final = frozenset({"OFFBOARD", "MISSION"})


class Vehicle:
    """The PX4 link through MAVSDK: telemetry snapshot, offboard setpoints, HOLD, watchdog.

    Enter it once (`async with`). Use it from the event loop's thread; only `kick()` is
    also safe from other threads.
    """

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
        self._inflight: set[asyncio.Task[Any]] = set()
        self._watchdog = Watchdog(1.0 / rate_hz + cfg.watchdog_margin_s, self._watchdog_trip)
        self._origin: Origin | None = None
        self._link_up = False
        self._down_since: float | None = None
        self._readd_at: float | None = None
        self._setpoint: Setpoint | None = None
        # When MAVSDK's setpoint stream began (the first setpoint since the last stop).
        self._stream_since: float | None = None
        self._offboard_wanted = False
        self._speed_warned = False
        # Latest telemetry parts; the snapshot is assembled from them on demand.
        self.latest = TelemetryCache()
        # MAVSDK's stream items on their way to `latest` (set while the streams run).
        self._inbox: StreamInbox | None = None
        # Asked on MAVSDK's thread whether a fix should wake the loop (see `on_fix`).
        self._fix_wanted: list[Callable[[], bool]] = []
        self._fix_always = False

    # ------------------------------------------------------------------ lifecycle

    async def __aenter__(self) -> Self:
        """Connect, wait for the autopilot, fetch the origin, start telemetry and watchdog."""
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

        self._loop = asyncio.get_running_loop()
        route_mavsdk_logs()
        self._mavsdk = Mavsdk(
            Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        )
        try:
            await self._connect()
        except BaseException:
            try:
                await self._drain_inflight()
            finally:
                self._mavsdk.destroy()
                self._mavsdk = None
            raise
        self._watchdog.start()
        self._runner = asyncio.create_task(self._run(), name="vehicle")
        return self

    async def _connect(self) -> None:
        from mavsdk.asyncio import MavsdkConnectionError
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        url = self._cfg.connection
        try:
            self._conn_handle = await self._mav(self._mavsdk.add_any_connection(url))
        except MavsdkConnectionError as exc:
            raise VehicleError(f"cannot open the autopilot connection {url}: {exc}") from exc
        log.info("waiting up to %.1f s for an autopilot on %s", self._cfg.connect_timeout_s, url)
        system = await self._mavsdk.first_autopilot(timeout_s=self._cfg.connect_timeout_s)
        if system is None:
            raise VehicleError(
                f"no autopilot heartbeat on {url} within {self._cfg.connect_timeout_s:.1f} s "
                "(check the connection URL, the cable or radio, and that PX4 is running)"
            )
        self._system = system
        self._telemetry = TelemetryAsync(system)
        self._action = ActionAsync(system)
        self._offboard = OffboardAsync(system)
        # The watchdog thread calls the synchronous plugin under the async wrapper: the
        # same MAVSDK object, so its stop also ends MAVSDK's own 20 Hz setpoint stream.
        self._offboard_sync = self._offboard._plugin
        self._mission = MissionRawAsync(system)
        self._link_up = True
        self.latest.last_rx = time.monotonic()
        log.info("autopilot found on %s (system id %d)", url, await system.get_system_id())
        await self._set_rates()
        await self._fetch_origin()

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        """Leave the boat in HOLD if it was in OFFBOARD, then tear MAVSDK down."""
        self._watchdog.disarm()
        cancelled = False
        try:
            if self._offboard_wanted or self.latest.flight_mode == "OFFBOARD":
                cancelled = await _finish_despite_cancel(self._exit_hold())
        finally:
            # The join waits for a trip in progress: not on the event loop's thread.
            if await _finish_despite_cancel(asyncio.to_thread(self._watchdog.close)):
                cancelled = True
            try:
                await self._stop_runner()
                await self._drain_inflight()
            finally:
                # From here on every command says "not connected" (a VehicleError).
                self._system = None
                if self._mavsdk is not None:
                    # Ends MAVSDK's own setpoint stream too: PX4's COM_OF_LOSS_T then
                    # applies should the HOLD above not have got through.
                    self._mavsdk.destroy()
                    self._mavsdk = None
        if cancelled:
            raise asyncio.CancelledError

    async def _mav(self, call: Awaitable[T]) -> T:
        """Await one blocking MAVSDK call so that teardown can wait for it.

        MAVSDK's asyncio calls run the C call in an executor thread; cancelling the await
        does not stop that thread, and destroying MAVSDK under a call still waiting for its
        answer leaves the thread stuck for good. So the call runs shielded in its own task,
        tracked until the C call returns, and `__aexit__` waits for these before destroying.
        """
        task: asyncio.Task[T] = asyncio.ensure_future(call)
        self._inflight.add(task)
        task.add_done_callback(self._inflight.discard)
        task.add_done_callback(_settled)
        return await asyncio.shield(task)

    async def _drain_inflight(self) -> None:
        pending = {t for t in self._inflight if not t.done()}
        if not pending:
            return
        log.debug("waiting for %d MAVSDK call(s) before teardown", len(pending))
        _, still = await asyncio.wait(pending, timeout=INFLIGHT_WAIT_S)
        if still:
            log.error("%d MAVSDK call(s) still blocked at teardown", len(still))
        for t in pending - still:
            if not t.cancelled() and t.exception() is not None:
                log.debug("MAVSDK call ended with %r after its caller left", t.exception())

    async def _stop_runner(self) -> None:
        runner, self._runner = self._runner, None
        if runner is None:
            return
        runner.cancel()
        # wait() rather than await: a cancellation of *our* caller must still propagate.
        await asyncio.wait({runner})
        if not runner.cancelled() and runner.exception() is not None:
            log.error("vehicle tasks ended with an error", exc_info=runner.exception())

    async def _exit_hold(self) -> None:
        """Stop offboard on the way out; fall back to a plain HOLD command."""
        if not self.connected:
            # Commands would only time out. Tearing MAVSDK down ends its setpoint stream,
            # so PX4's offboard-loss failsafe (COM_OF_LOSS_T, then COM_OBL_RC_ACT) applies.
            log.warning(
                "leaving in OFFBOARD with the link down: no HOLD command possible; PX4's "
                "offboard-loss failsafe takes over once the setpoint stream stops"
            )
            return
        log.info("leaving: stopping offboard so the boat holds")
        try:
            await self._stop_offboard_or_hold()
        except VehicleError as exc:
            log.error("could not put the boat in HOLD on exit: %s", exc)  # noqa: TRY400
        else:
            if not await self._wait_mode(lambda m: m != "OFFBOARD", CONFIRM_TIMEOUT_S):
                log.error("the boat still reports OFFBOARD after the stop on exit")

    async def _run(self) -> None:
        plugin = self._telemetry._plugin  # the synchronous one: see `subscribe_stream`
        cache = self.latest
        # Mode and arming changes wake the loop at once (events, confirmations wait on
        # them; they come with the heartbeat); a fix when somebody waits for one; the rest
        # is taken by the next reader of the vehicle (the control loop's tick, telemetry)
        # or by the link watch's tick, whichever comes first.
        streams: list[tuple[str, Handler, Callable[[], bool] | bool]] = [
            ("position", cache.on_position, self._wake_for_fix),
            ("velocity_ned", cache.on_velocity, False),
            ("position_velocity_ned", self._on_local, False),
            ("heading", cache.on_heading, False),
            ("flight_mode", self._on_flight_mode, True),
            ("armed", cache.on_armed, True),
            ("battery", cache.on_battery, False),
            ("health", cache.on_health, False),
        ]
        inbox = self._inbox = StreamInbox(asyncio.get_running_loop())
        subscribed = [
            (name, subscribe_stream(inbox, plugin, name, h, urgent)) for name, h, urgent in streams
        ]
        try:
            async with asyncio.TaskGroup() as tg:
                self._tg = tg
                tg.create_task(self._watch_link(), name="vehicle link")
                if self._origin is None:
                    tg.create_task(self._origin_until_known(), name="vehicle origin")
        finally:
            for name, subscription in subscribed:
                getattr(plugin, f"unsubscribe_{name}")(subscription)
            inbox.drain()
            self._inbox = None

    # ------------------------------------------------------------------ public API

    def on_event(self, cb: EventCallback) -> None:
        """Call `cb(kind, text)` on the event loop for link_lost/link_restored/watchdog/mode."""
        self._callbacks.append(cb)

    def on_fix(
        self, cb: Callable[[float], None], *, wanted: Callable[[], bool] | None = None
    ) -> None:
        """Call `cb(t)` on the event loop after each new position fix, received at monotonic
        time `t`.

        A fix wakes the event loop for `cb` only while `wanted()` says so (asked on MAVSDK's
        thread for each fix: a quick, thread-safe read); other fixes reach `cb` with the next
        read of the vehicle (the control loop's tick at the latest), so judge a fix by its
        `t`, not by the time of the call. Without `wanted`, every fix wakes the loop.
        """
        self.latest.fix_listeners.append(cb)
        if wanted is None:
            self._fix_always = True
        else:
            self._fix_wanted.append(wanted)

    def _wake_for_fix(self) -> bool:
        # On MAVSDK's thread.
        if self._fix_always:
            return True
        try:
            return any(w() for w in self._fix_wanted)
        except Exception:
            return True  # a listener's bug must not delay the fix it waits for

    def drain(self) -> None:
        """Take the stream items MAVSDK queued since the last read (on the event loop)."""
        inbox = self._inbox
        if inbox is not None:
            inbox.drain()

    def snapshot(self) -> VehicleState | None:
        """The latest vehicle state; None before the first position arrives."""
        self.drain()
        return self.latest.snapshot(self.connected)

    @property
    def connected(self) -> bool:
        """True while MAVSDK sees the autopilot and telemetry arrived within the timeout."""
        if self._system is None:
            return False
        fresh = time.monotonic() - self.latest.last_rx < self._cfg.heartbeat_timeout_s
        # The asyncio System wraps the native one; its own is_connected() is a coroutine,
        # the native call is a cheap non-blocking read of MAVSDK's heartbeat state.
        return fresh and bool(self._system._system.is_connected())

    @property
    def origin(self) -> Origin | None:
        """PX4's local NED origin (its GPS global origin), once known."""
        return self._origin

    @property
    def flight_mode(self) -> str:
        """PX4's current flight mode name as last reported."""
        return self.latest.flight_mode

    @property
    def last_setpoint(self) -> Setpoint | None:
        """The last setpoint sent."""
        return self._setpoint

    @property
    def watchdog_tripped(self) -> bool:
        """True once the watchdog stopped offboard, until the next `start_offboard()`."""
        return self._watchdog.tripped

    @property
    def watchdog_timeout_s(self) -> float:
        """How long without a kick trips the watchdog."""
        return self._watchdog.timeout_s

    def kick(self) -> None:
        """Tell the watchdog the control loop is alive; call it every tick."""
        self._watchdog.kick()

    async def wait_healthy(self, timeout_s: float | None = None) -> None:
        """Wait until PX4 reports a global position and a home; raise VehicleError on timeout."""
        limit = self._cfg.health_timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + limit
        while True:
            missing = self._health_missing()
            if not missing:
                return
            left = deadline - time.monotonic()
            if left <= 0:
                raise VehicleError(
                    f"autopilot not healthy after {limit:.1f} s: {', '.join(missing)}"
                )
            await self._wait_change(left)

    async def arm(self) -> None:
        """Arm; raise VehicleError if PX4 refuses or does not report armed."""
        from mavsdk.exceptions import MavsdkError

        self._require_link("arm")
        try:
            await self._mav(self._action.arm())
        except MavsdkError as exc:
            raise VehicleError(f"arming refused: {exc}") from exc
        if not await self._wait_for(lambda: self.latest.armed, CONFIRM_TIMEOUT_S):
            raise VehicleError(f"PX4 accepted arming but is not armed after {CONFIRM_TIMEOUT_S} s")
        log.info("armed")

    async def disarm(self) -> None:
        """Disarm; raise VehicleError if PX4 refuses or does not report disarmed."""
        from mavsdk.exceptions import MavsdkError

        self._require_link("disarm")
        try:
            await self._mav(self._action.disarm())
        except MavsdkError as exc:
            raise VehicleError(f"disarming refused: {exc}") from exc
        if not await self._wait_for(lambda: not self.latest.armed, CONFIRM_TIMEOUT_S):
            raise VehicleError(
                f"PX4 accepted disarming but is still armed after {CONFIRM_TIMEOUT_S} s"
            )
        log.info("disarmed")

    async def send_setpoint(self, lat: float, lon: float, speed_m_s: float | None = None) -> None:
        """Send a position target (with its speed as a velocity feed-forward, when given).

        Raises ValueError for a bad target before anything is sent, VehicleError when the
        link is down or MAVSDK refuses. Yaw points from the boat to the target.
        """
        from mavsdk.asyncio.plugins.offboard import (
            PositionGlobalYaw,
            PositionNedYaw,
            VelocityNedYaw,
        )
        from mavsdk.exceptions import MavsdkError

        validate_setpoint(lat, lon, speed_m_s)
        origin = self._origin
        north = east = None
        if origin is not None:
            north, east = origin.to_ned(lat, lon)
            if math.hypot(north, east) > MAX_SETPOINT_RANGE_M:
                raise ValueError(
                    f"setpoint ({lat}, {lon}) is {math.hypot(north, east) / 1000:.1f} km from "
                    f"PX4's origin; the limit is {MAX_SETPOINT_RANGE_M / 1000:.0f} km"
                )
        self._require_link("send a setpoint")
        bearing = self._bearing_to(lat, lon)
        yaw_deg = heading_deg(bearing)
        # The synchronous plugin, on the loop's thread: a setpoint only updates what MAVSDK
        # streams (~3 µs); the asyncio wrapper's executor round trip costs 50 times that.
        offboard = self._offboard_sync
        try:
            if north is not None and east is not None:
                position = PositionNedYaw(north, east, 0.0, yaw_deg)
                if speed_m_s is None:
                    offboard.set_position_ned(position)
                else:
                    vn, ve = vector_from_bearing(speed_m_s, bearing)
                    velocity = VelocityNedYaw(vn, ve, 0.0, yaw_deg)
                    offboard.set_position_velocity_ned(position, velocity)
            else:
                if speed_m_s is not None and not self._speed_warned:
                    self._speed_warned = True
                    log.warning(
                        "no PX4 origin yet: setpoints go as global positions, without speed"
                    )
                position_global = PositionGlobalYaw(
                    lat, lon, 0.0, yaw_deg, PositionGlobalYaw.AltitudeType.REL_HOME
                )
                offboard.set_position_global(position_global)
        except MavsdkError as exc:
            raise VehicleError(f"setpoint refused by MAVSDK: {exc}") from exc
        self._setpoint = Setpoint(lat, lon, north, east, yaw_deg, speed_m_s, time.monotonic())
        if self._stream_since is None:
            self._stream_since = self._setpoint.t

    async def start_offboard(self) -> None:
        """Enter OFFBOARD (a setpoint must have been sent); confirm it from telemetry.

        PX4 wants the setpoint stream running for a while before the switch, so this waits
        until MAVSDK has streamed for STREAM_BEFORE_OFFBOARD_S since the first setpoint.
        """
        from mavsdk.exceptions import MavsdkError

        since = self._stream_since
        if since is None:
            raise VehicleError(
                "send a setpoint before starting offboard (PX4 requires a setpoint stream; "
                "a stop or HOLD ends it)"
            )
        self._require_link("start offboard")
        # Guard from the moment PX4 may switch; the waits below kick it themselves.
        self._watchdog.arm()
        self._offboard_wanted = True

        def streamed_enough() -> bool:
            self._watchdog.kick()
            return time.monotonic() - since >= STREAM_BEFORE_OFFBOARD_S

        await self._wait_for(streamed_enough, STREAM_BEFORE_OFFBOARD_S + 0.5)
        try:
            await self._mav(self._offboard.start())
        except MavsdkError as exc:
            self._watchdog.disarm()
            self._offboard_wanted = False
            raise VehicleError(f"offboard start refused: {exc}") from exc

        def in_offboard() -> bool:
            self._watchdog.kick()
            return self.latest.flight_mode == "OFFBOARD"

        if not await self._wait_for(in_offboard, CONFIRM_TIMEOUT_S):
            mode = self.latest.flight_mode
            await self.hold()
            raise VehicleError(
                f"PX4 did not enter OFFBOARD within {CONFIRM_TIMEOUT_S:.0f} s (mode {mode})"
            )
        self._watchdog.kick()
        log.info("offboard started")

    async def hold(self) -> None:
        """Stop offboard (PX4 then holds) or pause our MISSION; idempotent; confirm it.

        Modes the daemon did not put the boat in (MANUAL, POSCTL, RTL, ...: a pilot or a
        failsafe) are left alone. Raises VehicleError when the link is down or PX4 refuses;
        the watchdog then keeps guarding, so a loop that stops kicking still ends offboard.
        """
        mode = self.latest.flight_mode
        if not self._offboard_wanted and mode not in _MODES_WE_HOLD_FROM:
            self._watchdog.disarm()
            if mode != "HOLD":
                log.warning("not commanding HOLD: PX4 is in %s, which is not ours to end", mode)
            return
        self._require_link("hold")
        # The caller may be the control loop itself, which does not kick while it waits here.
        self._watchdog.kick()
        await self._stop_offboard_or_hold()
        self._watchdog.disarm()
        if not await self._wait_mode(lambda m: m == "HOLD", CONFIRM_TIMEOUT_S):
            raise VehicleError(
                f"PX4 did not report HOLD within {CONFIRM_TIMEOUT_S:.0f} s "
                f"(mode {self.latest.flight_mode})"
            )
        log.info("holding")

    async def return_to_launch(self) -> None:
        """PX4's RTL; confirm it. Raises VehicleError when refused (the caller holds instead)."""
        from mavsdk.exceptions import MavsdkError

        self._require_link("return to launch")
        self._watchdog.kick()
        try:
            await self._mav(self._action.return_to_launch())
        except MavsdkError as exc:
            raise VehicleError(f"PX4 refused RTL: {exc}") from exc
        self._offboard_wanted = False
        self._stream_since = None
        self._watchdog.disarm()
        if not await self._wait_mode(lambda m: m == "RTL", CONFIRM_TIMEOUT_S):
            raise VehicleError(
                f"PX4 did not report RTL within {CONFIRM_TIMEOUT_S:.0f} s "
                f"(mode {self.latest.flight_mode})"
            )
        log.info("returning to launch")

    async def upload_geofence(self, vertices: Sequence[tuple[float, float]]) -> None:
        """Give PX4 the inclusion fence (its own second line); raises VehicleError."""
        from mavsdk.asyncio.plugins.geofence import (
            FenceType,
            GeofenceAsync,
            GeofenceData,
            Point,
            Polygon,
        )
        from mavsdk.exceptions import MavsdkError

        self._require_link("upload the geofence")
        if self._geofence is None:
            self._geofence = GeofenceAsync(self._system)
        polygon = Polygon([Point(lat, lon) for lat, lon in vertices], FenceType.INCLUSION)
        try:
            await self._mav(self._geofence.upload_geofence(GeofenceData([polygon], [])))
        except MavsdkError as exc:
            raise VehicleError(f"PX4 refused the geofence: {exc}") from exc
        log.info("geofence of %d vertices uploaded to PX4", len(vertices))

    async def read_params(self, names: Sequence[str], *, timeout_s: float = 5.0) -> ParamReading:
        """PX4 float parameters by name, within `timeout_s`; what was not read says why."""
        if self._system is None:
            return ParamReading({}, dict.fromkeys(names, "not connected"))
        from mavsdk.asyncio.plugins.param import ParamAsync

        plugin = ParamAsync(self._system)
        return await read_float_params(plugin, names, timeout_s=timeout_s, run=self._mav)

    async def wait_idle(self, timeout_s: float = INFLIGHT_WAIT_S) -> None:
        """Wait until no MAVSDK call is in flight (a HOLD still on its way, say)."""
        pending = {t for t in self._inflight if not t.done()}
        if pending:
            await asyncio.wait(pending, timeout=timeout_s)

    async def start_mission_mode(
        self,
        waypoints: Sequence[tuple[float, float]],
        speed_m_s: float,
        *,
        acceptance_radius_m: float = 3.0,
    ) -> None:
        """Upload lat/lon waypoints with a speed as a PX4 mission and fly it in MISSION mode."""
        from mavsdk.exceptions import MavsdkError

        if len(waypoints) < 1:
            raise ValueError("a mission needs at least one waypoint")
        for lat, lon in waypoints:
            validate_setpoint(lat, lon, speed_m_s)
        self._require_link("start a mission")
        if self._offboard_wanted:
            await self.hold()
        items = mission_items(waypoints, speed_m_s, acceptance_radius_m)
        try:
            await self._mav(self._mission.upload_mission(items))
            await self._mav(self._mission.start_mission())
        except MavsdkError as exc:
            raise VehicleError(f"mission refused: {exc}") from exc
        if not await self._wait_mode(lambda m: m == "MISSION", CONFIRM_TIMEOUT_S):
            raise VehicleError(
                f"PX4 did not enter MISSION within {CONFIRM_TIMEOUT_S:.0f} s "
                f"(mode {self.latest.flight_mode})"
            )
        log.info("mission of %d waypoints started at %.1f m/s", len(waypoints), speed_m_s)

    async def mission_finished(self) -> bool:
        """True when PX4 reports the uploaded mission finished."""
        from mavsdk.exceptions import MavsdkError

        try:
            return bool(await self._mav(self._mission.is_mission_finished()))
        except MavsdkError as exc:
            raise VehicleError(f"mission progress unavailable: {exc}") from exc

    # ------------------------------------------------------------------ internals

    def _require_link(self, what: str) -> None:
        if self._system is None:
            raise VehicleError(f"cannot {what}: the vehicle is not connected (use `async with`)")
        if not self.connected:
            raise VehicleError(f"cannot {what}: the link to the autopilot is down")

    def _bearing_to(self, lat: float, lon: float) -> float:
        """Bearing from the boat to the target (the current heading when on top of it)."""
        if self.latest.position_t is None or not valid_lat_lon(self.latest.lat, self.latest.lon):
            return self.latest.heading_rad or 0.0
        north, east = Origin(self.latest.lat, self.latest.lon).to_ned(lat, lon)
        if math.hypot(north, east) < 0.1:
            return self.latest.heading_rad or 0.0
        return bearing_of(north, east)

    def _health_missing(self) -> list[str]:
        h = self.latest.health
        if h is None:
            return ["no health report yet"]
        missing = [] if self.connected else ["the link is down"]
        if not h.is_global_position_ok:
            missing.append("no global position")
        if not h.is_home_position_ok:
            missing.append("no home position")
        return missing

    async def _stop_offboard_or_hold(self) -> None:
        from mavsdk.exceptions import MavsdkError

        # MAVSDK ends its setpoint stream on stop; the next OFFBOARD needs a fresh one.
        self._stream_since = None
        try:
            if self._offboard_wanted or self.latest.flight_mode == "OFFBOARD":
                await self._mav(self._offboard.stop())
            else:
                await self._mav(self._action.hold())
        except MavsdkError as first:
            log.warning("offboard stop/hold failed (%s); sending HOLD", first)
            try:
                await self._mav(self._action.hold())
            except MavsdkError as exc:
                raise VehicleError(f"PX4 refused HOLD: {exc}") from exc
        self._offboard_wanted = False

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

    def _on_local(self, pv: Any, t: float | None = None) -> None:
        origin = self._origin
        off = self.latest.local_mismatch_m(pv, origin)
        now = time.monotonic() if t is None else t
        if off is None or off <= ORIGIN_MISMATCH_M:
            if off is not None:
                self._origin_mismatch_since = None
            return
        if self._origin_mismatch_since is None:
            self._origin_mismatch_since = now
            return
        if now - self._origin_mismatch_since < ORIGIN_MISMATCH_S or self._tg is None:
            return
        log.warning(
            "PX4's local position is %.1f m from ours through origin %s: PX4 moved its origin; "
            "sending global setpoints until the new one is known",
            off,
            origin,
        )
        self._emit("origin", "PX4 moved its local origin; fetching it again")
        self._origin = None
        self._origin_mismatch_since = None
        self._tg.create_task(self._origin_until_known(), name="vehicle origin")

    def _on_flight_mode(self, mode: Any, t: float | None = None) -> None:
        change = self.latest.on_flight_mode(mode, t)
        if change is not None:
            old, name = change
            log.info("flight mode %s -> %s", old, name)
            self._emit("mode", f"flight mode {old} -> {name}")
            if old == "OFFBOARD" and self._offboard_wanted and not self._watchdog.tripped:
                # PX4 left OFFBOARD by itself (failsafe, RC, another client).
                log.warning("PX4 left OFFBOARD for %s without being asked", name)
                self._offboard_wanted = False
                self._watchdog.disarm()

    async def _set_rates(self) -> None:
        """Ask PX4 for telemetry rates; a refusal is logged, the defaults still work."""
        from mavsdk.exceptions import MavsdkError

        t = self._telemetry
        rates = [
            ("position", t.set_rate_position, POSITION_RATE_HZ),
            ("velocity", t.set_rate_velocity_ned, POSITION_RATE_HZ),
            ("battery", t.set_rate_battery, SLOW_RATE_HZ),
            ("local position", t.set_rate_position_velocity_ned, LOCAL_RATE_HZ),
        ]
        for name, setter, hz in rates:
            try:
                await self._mav(setter(hz))
            except MavsdkError as exc:
                log.warning("PX4 refused %s telemetry at %.0f Hz: %s", name, hz, exc)

    async def _fetch_origin(self) -> bool:
        """Ask PX4 for its GPS global origin; True when known."""
        from mavsdk.exceptions import MavsdkError

        try:
            o = await asyncio.wait_for(
                self._mav(self._telemetry.get_gps_global_origin()), timeout=ORIGIN_TIMEOUT_S
            )
            origin = Origin(float(o.latitude_deg), float(o.longitude_deg), _finite_or_zero(o))
        except (MavsdkError, TimeoutError, ValueError) as exc:
            log.warning(
                "PX4 did not give its GPS global origin (%s); sending global setpoints until "
                "it does",
                exc or "timeout",
            )
            return False
        if self._origin is not None and (self._origin.lat, self._origin.lon) != (
            origin.lat,
            origin.lon,
        ):
            log.warning("PX4's origin moved from %s to %s (did PX4 restart?)", self._origin, origin)
        self._origin = origin
        log.info("PX4 local origin: %.7f, %.7f", origin.lat, origin.lon)
        return True

    async def _origin_until_known(self) -> None:
        for attempt in itertools.count(1):
            if await self._fetch_origin():
                return
            log.debug("origin attempt %d failed; next in %.0f s", attempt, ORIGIN_RETRY_S)
            await asyncio.sleep(ORIGIN_RETRY_S)

    async def _watch_link(self) -> None:
        """Turn heartbeat/telemetry silence into link_lost and its return into link_restored."""
        refetch: asyncio.Task[None] | None = None
        assert self._tg is not None  # started by _run
        while True:
            await sleep_on_grid(LINK_POLL_S)  # wakes with the instrument reader
            self.drain()
            up = self.connected
            now = time.monotonic()
            if up == self._link_up:
                if not up and self._down_since is not None:
                    await self._maybe_readd(now)
                continue
            self._link_up = up
            if not up:
                self._down_since = now
                self._readd_at = now + READD_AFTER_S
                text = (
                    f"no telemetry from the autopilot for {self._cfg.heartbeat_timeout_s:.1f} s; "
                    "sending nothing until it returns"
                )
                log.error("link lost: %s", text)
                self._emit("link_lost", text)
            else:
                down_for = now - (self._down_since or now)
                self._down_since = None
                text = (
                    f"autopilot link back after {down_for:.1f} s (mode {self.latest.flight_mode})"
                )
                log.warning("link restored: %s", text)
                self._emit("link_restored", text)
                if refetch is None or refetch.done():
                    refetch = self._tg.create_task(self._after_restore(), name="vehicle restore")

    async def _after_restore(self) -> None:
        await self._set_rates()
        if not await self._fetch_origin():
            await self._origin_until_known()

    async def _maybe_readd(self, now: float) -> None:
        """For a serial link, re-add the connection after a while without a link."""
        url = self._cfg.connection
        if not url.startswith("serial://"):
            return
        if self._readd_at is None or now < self._readd_at:
            return
        self._readd_at = now + READD_AFTER_S
        log.warning("re-adding the autopilot connection %s", url)
        try:
            if self._conn_handle is not None:
                await self._mav(self._mavsdk.remove_connection(self._conn_handle))
            self._conn_handle = await self._mav(self._mavsdk.add_any_connection(url))
        except Exception as exc:
            self._conn_handle = None
            log.warning("re-adding %s failed: %s; trying again later", url, exc)


def _settled(task: asyncio.Task[Any]) -> None:
    """Forget a finished MAVSDK call; its error is its caller's, who may have left."""
    if not task.cancelled() and task.exception() is not None:
        log.debug("MAVSDK call ended with %r", task.exception())


def _finite_or_zero(o: Any) -> float:
    alt = float(getattr(o, "altitude_m", 0.0))
    return alt if math.isfinite(alt) else 0.0


async def _finish_despite_cancel(coro: Any) -> bool:
    """Run `coro` to the end even if we are cancelled meanwhile; True if we were."""
    task: asyncio.Task[None] = asyncio.ensure_future(coro)
    cancelled = False
    while not task.done():
        try:
            await asyncio.shield(task)
        except asyncio.CancelledError:
            cancelled = True
    task.result()
    return cancelled


@dataclass(frozen=True, slots=True)
class ProbeReport:
    """What one look at the autopilot found: its origin, its state, what keeps it unhealthy."""

    origin: Origin | None
    state: VehicleState | None
    unhealthy: str | None  # None when global position and home are OK


async def probe(cfg: VehicleConfig, *, health_timeout_s: float | None = None) -> ProbeReport:
    """Connect, wait for health (bounded), and report; raises VehicleError if unreachable."""
    async with Vehicle(cfg) as v:
        unhealthy = None
        try:
            await v.wait_healthy(health_timeout_s)
        except VehicleError as exc:
            unhealthy = str(exc)
        # One more position after health, so the state is a fresh one.
        await v._wait_for(lambda: v.snapshot() is not None, 2.0)
        return ProbeReport(v.origin, v.snapshot(), unhealthy)
