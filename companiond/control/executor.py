"""Carrying out every stop: the policy's decision each tick, the operator's abort, pause and
hold, the mission's end, station keeping running out, SIGTERM; the one HOLD/RTL job.

The policy (`companiond.control.failsafe`) decides; this module acts: it stops commanding,
starts station-keeping, and commands HOLD or RTL as one task beside the loop, retried until
it takes (an RTL that PX4 refuses becomes a HOLD). It acts first: a HOLD is handed to the
vehicle (`VehicleLink.hold_soon`) before any event, log line or persistence, so nothing an
event's listener does (an fsync on a slow SD card) can delay it. Whether a PX4 mode is the
daemon's to end is `companiond.modes.whose_mode`'s answer. It also watches the drift since
the boat was stopped.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Awaitable, Callable

from companiond import geo
from companiond.config import FailsafeConfig
from companiond.control.commanding import Commanding, Flying, Held, Keep
from companiond.control.failsafe import Action, Decision
from companiond.control.mission import MissionState
from companiond.control.ports import Events, VehicleLink
from companiond.control.stationkeep import KeepParams, StationKeeper
from companiond.modes import Owner, whose_mode
from companiond.state import VehicleState

log = logging.getLogger("companiond.control.loop")

HOLD_RETRY_MIN_S = 0.5  # a HOLD that failed (link down, PX4 busy) is retried, backing off
HOLD_RETRY_MAX_S = 5.0
# A HOLD or RTL we commanded is "on its way" this long at most: PX4 shows a mode with its
# next heartbeat (~1 s), the vehicle waits 3 s for it; meanwhile OFFBOARD is not a stranger's.
STOP_PENDING_S = 5.0


class Executor:
    """Carries out the policy's decisions and every stop; owns the one HOLD/RTL job."""

    def __init__(
        self,
        *,
        vehicle: VehicleLink,
        cmd: Commanding,
        cfg: FailsafeConfig,
        keep_params: KeepParams,
        events: Events,
        now: Callable[[], float],
        sleep: Callable[[float], Awaitable[None]],
    ) -> None:
        self.vehicle = vehicle
        self.cmd = cmd
        self.cfg = cfg
        self.keep_params = keep_params
        self.events = events
        self._now = now
        self._sleep = sleep
        self._job: asyncio.Task[None] | None = None
        self._job_kind: str | None = None
        self._job_reason: str | None = None
        self._job_t = -math.inf  # when the job began (the loop's clock)
        self._first: asyncio.Future[None] | None = None  # the job's first attempt
        self.policy_action = Action.CONTINUE
        # The condition last reported: a new event when another one decides, not when the
        # same one's text changes (a stale fix's age grows every tick).
        self._last_cause: str | None = None

    # -- HOLD and RTL, commanded beside the loop ---------------------------------------------

    @property
    def job(self) -> asyncio.Task[None] | None:
        """The HOLD/RTL task, if one was started (it may be done)."""
        return self._job

    @property
    def holding(self) -> str | None:
        """The HOLD or RTL being commanded, and why; None when none is."""
        if self._job is None or self._job.done():
            return None
        return f"{self._job_kind}: {self._job_reason}"

    def cancel_job(self) -> None:
        """Stop commanding HOLD/RTL (a mission took over)."""
        job, self._job = self._job, None
        if job is not None and not job.done():
            log.info("%s no longer commanded: %s", self._job_kind, "a mission took over")
            job.cancel()

    def stop_pending(self, now: float) -> bool:
        """True while a HOLD or RTL we commanded is on its way (STOP_PENDING_S at most)."""
        job = self._job
        return job is not None and not job.done() and now - self._job_t < STOP_PENDING_S

    def start_job(self, kind: str, reason: str, snap: VehicleState | None = None) -> None:
        """Command HOLD or RTL beside the loop, retried until it takes; HOLD overrides RTL.

        A HOLD is handed to the vehicle before this returns (act first, report after).
        """
        job = self._job
        if job is not None and not job.done():
            if kind in (self._job_kind, "rtl"):
                return
            job.cancel()
        first: Awaitable[None] | None = None
        if kind == "hold":
            try:
                first = self.vehicle.hold_soon()
            except Exception as exc:  # the link is down: the job retries
                first = _failed(exc)
        self.mark_held(snap)
        self._job_kind, self._job_reason = kind, reason
        self._job_t = self._now()
        self._first = asyncio.get_running_loop().create_future()
        self._job = asyncio.create_task(
            self._run_job(kind, reason, first, self._first), name=f"loop {kind}"
        )

    async def _run_job(
        self,
        kind: str,
        reason: str,
        first: Awaitable[None] | None,
        attempt: asyncio.Future[None],
    ) -> None:
        """Command HOLD (or RTL) and retry until it takes: a failed HOLD must not leave the
        boat in OFFBOARD on its last setpoint. An RTL that PX4 refuses becomes a HOLD."""
        delay = HOLD_RETRY_MIN_S
        log.warning("commanding %s: %s", kind.upper(), reason)
        try:
            while True:
                try:
                    if first is not None:
                        sent, first = first, None
                        await sent
                    elif kind == "rtl":
                        await self.vehicle.return_to_launch()
                    else:
                        await self.vehicle.hold()
                except asyncio.CancelledError:
                    raise
                except Exception as exc:
                    if not attempt.done():
                        attempt.set_exception(exc)
                    if kind == "rtl":
                        log.error("RTL refused (%s): holding instead", exc)  # noqa: TRY400
                        self.events.emit("failsafe", f"RTL refused ({exc}); holding instead")
                        kind = self._job_kind = "hold"
                        continue
                    # One line per retry at most every few seconds: a link loss must not flood.
                    self.events.log_every(
                        "hold", f"HOLD ({reason}) failed ({exc}); retrying", logging.ERROR
                    )
                else:
                    if not attempt.done():
                        attempt.set_result(None)
                    log.info("%s taken (%s)", kind.upper(), reason)
                    return
                await self._sleep(delay)
                delay = min(2.0 * delay, HOLD_RETRY_MAX_S)
        finally:
            if first is not None and asyncio.iscoroutine(first):
                first.close()  # cancelled before its confirmation was awaited
            if not attempt.done():
                attempt.cancel()
            elif not attempt.cancelled():
                attempt.exception()  # retrieved: a caller may never have asked

    def hold_now(
        self, reason: str, snap: VehicleState | None = None, *, was_running: bool = False
    ) -> Awaitable[None]:
        """HOLD through the one job, sent before this returns (an operator's stop, SIGTERM);
        await the result: it resolves once PX4 took it and raises the first attempt's error
        (the job goes on retrying). A HOLD already on its way is waited for (STOP_PENDING_S
        at most), not sent twice; a pilot's mode is left alone."""
        job = self._job
        if job is not None and not job.done() and self._job_kind == "hold":
            return _wait_for(job)
        snap = snap or self.vehicle.snapshot()
        mode = snap.flight_mode if snap is not None else None
        ours = self.cmd.running or was_running or self.mission_ours()
        if not ours and whose_mode(mode, mission_ours=False) is Owner.PILOT:
            log.warning("not commanding HOLD (%s): PX4 is in %s, the pilot's", reason, mode)
            return _wait_for(None)
        self.start_job("hold", reason, snap)
        return _first_attempt(self._first)

    async def settle(self) -> None:
        """End a pending HOLD/RTL job and wait until it has let go (before a new start)."""
        job = self._job
        self.cancel_job()
        if job is not None:
            await asyncio.wait({job})

    # -- stopping and keeping ------------------------------------------------------------------

    def release(self, why: str) -> None:
        """A mission (new or resumed) owns the boat now: no keeping, no HOLD job."""
        if self.cmd.keep is not None:
            log.info("station-keeping ends: %s", why)
        self.cmd.keep = None
        self.cmd.held = None
        self.cmd.drift_m = None
        self.cancel_job()

    def mark_held(self, snap: VehicleState | None) -> None:
        """Remember where the boat stopped (once), for the drift since holding."""
        if self.cmd.held is None:
            snap = snap or self.vehicle.snapshot()
            if snap is not None and geo.valid_lat_lon(snap.lat, snap.lon):
                self.cmd.held = Held(snap.lat, snap.lon)

    def begin_keep(self, snap: VehicleState, reason: str, duration_s: float | None = None) -> None:
        """Keep station where the boat is for `duration_s` (default: the config's), or HOLD."""
        duration = self.cfg.station_keep_s if duration_s is None else duration_s
        if duration <= 0:
            self.start_job("hold", reason, snap)
            return
        self.cancel_job()
        if self.cmd.keep is None:
            log.warning("keeping station for %.0f s: %s", duration, reason)
            self.events.emit("keep", f"keeping station for {duration:.0f} s: {reason}")
        self.cmd.keep = Keep(
            origin=geo.Origin(snap.lat, snap.lon),
            reason=reason,
            until=self._now() + duration,
            keeper=StationKeeper(self.keep_params),
        )

    def keep_over(self, k: Keep, snap: VehicleState) -> None:
        """Station-keeping ran out: HOLD."""
        self.cmd.keep = None
        self.start_job("hold", f"station-keeping over ({k.reason})", snap)
        self.events.emit("keep", f"station-keeping over ({k.reason}): holding")

    def stop_commanding(self, reason: str, *, interrupt: bool = True) -> None:
        """Send nothing more: pause a running mission (interrupted, if asked), end keeping."""
        f = self.cmd.flying
        if f is not None and f.mission.state is MissionState.RUNNING:
            if interrupt:
                f.interrupt(reason, self.events)
            else:
                f.mission.pause()
                f.slip.reset()
        if self.cmd.keep is not None:
            log.warning("station-keeping ends: %s", reason)
            self.cmd.keep = None

    def mission_ended(self, f: Flying, snap: VehicleState | None) -> None:
        """What the boat does once a mission we flew is done: keep station or HOLD."""
        if f.mission.state is MissionState.DONE and f.expected_mode == "OFFBOARD":
            if self.cfg.on_mission_end == "station_keep" and snap is not None:
                self.begin_keep(snap, f"mission {f.mission_id} done")
            else:
                self.start_job("hold", "at mission end", snap)
        # An aborted mission is held by whoever aborted it; the policy backs that up
        # (OFFBOARD with nothing commanded is HOLD).

    def refused(self, f: Flying | None, why: str) -> None:
        """A setpoint was refused (non-finite, invalid): pause the mission `f` and HOLD."""
        self.cmd.keep = None
        self.start_job("hold", f"after a refused setpoint: {why}")
        log.error("setpoint refused (%s): holding", why)
        self.events.emit("refused", why)
        if f is not None:
            f.interrupt(f"setpoint refused: {why}", self.events)

    # -- the policy's decisions ---------------------------------------------------------------

    def mission_ours(self) -> bool:
        """True while PX4 flies a mission the daemon started (shadow) and still runs."""
        f = self.cmd.flying
        return (
            f is not None
            and f.expected_mode == "MISSION"
            and f.mission.state is MissionState.RUNNING
        )

    def _ours(self, mode: str | None) -> bool:
        """True for a PX4 mode the daemon put the boat in, and may end."""
        return whose_mode(mode, mission_ours=self.mission_ours()) is Owner.OURS

    def apply(self, d: Decision, snap: VehicleState | None) -> None:
        """Carry out the policy's decision for this tick: act first, then report."""
        prev = self.policy_action
        self.policy_action = d.action
        self._act(d, snap)
        p = d.primary
        cause = None if p is None else p.name
        if d.action != prev or (cause != self._last_cause and d.action >= Action.STATION_KEEP):
            self._last_cause = cause
            if d.action > Action.FALLBACK:
                log.warning("failsafe %s: %s", d.action.slug, d.reason)
                self.events.emit("failsafe", f"{d.action.slug}: {d.reason}")
            elif prev > Action.FALLBACK:
                held = ", ".join(c.name for c in d.latched)
                text = f"clear (latched until resumed: {held})" if held else "clear"
                log.info("failsafe %s", text)
                self.events.emit("failsafe", text)

    def _act(self, d: Decision, snap: VehicleState | None) -> None:
        why = d.reason or ""
        if d.action is Action.HANDS_OFF:
            self.stop_commanding(why)
        elif d.action is Action.HOLD:
            if self.cmd.running:
                self.start_job("hold", why, snap)
                self.stop_commanding(why)
            elif snap is not None and self.cmd.engaging == 0 and self._ours(snap.flight_mode):
                self.start_job("hold", why, snap)
        elif d.action is Action.RTL:
            if self.cmd.running:
                self.start_job("rtl", why, snap)
                self.stop_commanding(why)
        elif d.action is Action.STATION_KEEP:
            f = self.cmd.flying
            if f is not None and f.mission.state is MissionState.RUNNING and snap is not None:
                if f.expected_mode == "MISSION":
                    self.start_job("hold", why, snap)  # shadow: nothing of ours to keep with
                    f.interrupt(why, self.events)
                else:
                    f.interrupt(why, self.events)
                    self.begin_keep(snap, why)

    def update_drift(self, snap: VehicleState | None) -> None:
        """The drift since the boat was stopped, and its alarm (once)."""
        held = self.cmd.held
        if held is None or snap is None or not geo.valid_lat_lon(snap.lat, snap.lon):
            return
        n, e = geo.Origin(held.lat, held.lon).to_ned(snap.lat, snap.lon)
        self.cmd.drift_m = drift = math.hypot(n, e)
        limit = self.cfg.drift_alarm_m
        if drift > limit and not held.alarmed:
            held.alarmed = True
            text = f"the boat drifted {drift:.1f} m since it stopped (alarm at {limit:g} m)"
            log.error("drift alarm: %s", text)
            self.events.emit("alarm", text)


async def _failed(exc: Exception) -> None:
    """An attempt that failed before it could be sent (the link is down, say)."""
    raise exc


async def _wait_for(job: asyncio.Task[None] | None) -> None:
    """Wait for a job already on its way (bounded), without its error."""
    if job is not None:
        await asyncio.wait({job}, timeout=STOP_PENDING_S)


async def _first_attempt(first: asyncio.Future[None] | None) -> None:
    """The result of a job's first attempt."""
    if first is not None:
        await asyncio.shield(first)
