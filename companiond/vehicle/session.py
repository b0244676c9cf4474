"""The autopilot link on MAVSDK 4.x: connect, telemetry, offboard, hold, and its own watchdog.

This module is the MAVSDK lifecycle and the telemetry streams; the commands are
`companiond.vehicle.commands`', the link watch `.linkwatch`'s, PX4's origin and its resets
`.origin`'s, the shared state `.core`'s.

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
        await v.send_velocity(0.0, 0.0, toward=(lat, lon))  # a stream comes first
        await v.start_offboard()
        while flying:                          # every tick:
            v.kick()
            await v.send_velocity(vn, ve, toward=(lat, lon))  # PX4 flies |v| over ground
    # leaving the block, however it happens, leaves the boat in HOLD
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Self

from companiond.config import VehicleConfig
from companiond.geo import Origin
from companiond.state import VehicleState
from companiond.vehicle.commands import STREAM_BEFORE_OFFBOARD_S, VehicleCommands
from companiond.vehicle.core import CONFIRM_TIMEOUT_S, INFLIGHT_WAIT_S, EventCallback
from companiond.vehicle.errors import VehicleError
from companiond.vehicle.linkwatch import LOCAL_RATE_HZ, LinkWatch
from companiond.vehicle.mavsdk_logs import route_mavsdk_logs
from companiond.vehicle.setpoints import Setpoint
from companiond.vehicle.telemetry import Handler, StreamInbox, subscribe_stream

__all__ = [
    "CONFIRM_TIMEOUT_S",
    "LOCAL_RATE_HZ",
    "STREAM_BEFORE_OFFBOARD_S",
    "EventCallback",
    "ProbeReport",
    "Vehicle",
    "probe",
]

log = logging.getLogger(__name__)


class Vehicle(VehicleCommands, LinkWatch):
    """The PX4 link through MAVSDK: telemetry snapshot, offboard setpoints, HOLD, watchdog.

    Enter it once (`async with`). Use it from the event loop's thread; only `kick()` is
    also safe from other threads.
    """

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
            # GNSS quality (GPS_RAW_INT): dead reckoning keeps the position coming.
            ("gps_info", cache.on_gps_info, False),
            ("raw_gps", cache.on_raw_gps, False),
            # PX4's own words (geofence, failsafes): rare, and the operator should see them.
            ("status_text", self._on_status_text, True),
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

    def on_event(self, cb: EventCallback) -> None:
        """Call `cb(kind, text)` on the event loop for link_lost/link_restored/watchdog/mode/
        origin/autopilot_text (PX4's status texts, `vehicle.statustext`)."""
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

    def snapshot(self) -> VehicleState | None:
        """The latest vehicle state; None before the first position arrives."""
        self.drain()
        return self.latest.snapshot(self.connected)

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

    def _on_status_text(self, st: Any, t: float | None = None) -> None:
        """A StatusText: logged and emitted unless a repeat or over the rate limit."""
        self.latest.touch(t)
        try:
            msg = self.messages.take(st.type, str(st.text), now=t)
        except Exception:  # a malformed item must not stop the streams
            log.debug("ignoring a malformed StatusText %r", st)
            return
        if msg is not None:
            log.log(msg.level, "%s", msg.line())
            self._emit("autopilot_text", msg.line())

    def _on_flight_mode(self, mode: Any, t: float | None = None) -> None:
        change = self.latest.on_flight_mode(mode, t)
        if change is not None:
            old, name = change
            log.info("flight mode %s -> %s", old, name)
            self._emit("mode", f"flight mode {old} -> {name}")
            if old == "MISSION" and self._mission_wanted:
                # PX4 ended or left the mission we started: a MISSION after this is not ours.
                self._mission_wanted = False
            if old == "OFFBOARD" and self._offboard_wanted and not self._watchdog.tripped:
                # PX4 left OFFBOARD by itself (failsafe, RC, another client).
                log.warning("PX4 left OFFBOARD for %s without being asked", name)
                self._offboard_wanted = False
                # MAVSDK ends its stream by itself (~1 s); a later start needs a new setpoint.
                self._stream_since = None
                self._watchdog.disarm()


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
