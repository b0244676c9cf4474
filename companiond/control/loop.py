"""The fixed-rate control loop: vehicle state → mission progress → setpoint → PX4, every tick.

Scheduling is drift-free on absolute deadlines: tick k is due at ``start + k·period`` on the
event loop's monotonic clock, however long the previous tick took. A tick that runs more
than one full period late is skipped (and counted) rather than run in a burst; a tick less
than a period late runs at once. The loop measures its period error (the interval between
consecutive ticks minus the period) and its sensor-to-setpoint latency (from the vehicle's
position sample to the moment its setpoint has been handed to MAVSDK); `status()` shows both.

Each tick: take the latest vehicle snapshot, convert it to mission NED, `mission.update`,
compute the setpoint for the active control mode, check it is finite, send it, kick the
vehicle's watchdog, and queue a recorder sample. Modes:

- ``off``: the plain waypoint, the active leg's end B at the mission's cruise speed
  (point-to-point navigation, the paper's baseline);
- ``reactive``: the guidance carrot on the leg, shifted against the drift the effect model
  predicts from the live force estimate, with the bounded slip integral of guidance;
  it also anticipates turns: within the turn lead of a leg's end it already steers for the
  next leg, as a helmsman would, rather than overshoot the corner;
- ``predictive``: reactive's carrot, with the drift the force map predicts between the boat
  and the carrot, kept honest by the live estimate (`companiond.control.predictive`); where
  the map cannot serve it flies ``reactive``, and says why.

When reactive mode cannot fly (the estimate is absent or stale, the model fails) the tick
falls back to ``off``; `status()` shows ``mode_requested``, ``mode_active`` and
``fallback_reason``. Nothing non-finite reaches the vehicle: a setpoint that cannot be made
finite pauses the mission and holds. When the mission finishes the boat is put in HOLD;
when PX4 leaves OFFBOARD by itself (link loss failsafe, the vehicle's watchdog, an operator)
the mission is paused with the reason, and nothing is commanded behind the operator's back.

The loop never blocks: the only await on a tick is the setpoint hand-off to MAVSDK; HOLD
commands (which wait for PX4's confirmation) run as tasks beside the loop, and recorder
writes are buffered and flushed by the recorder's own task.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import math
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np

from companiond import geo
from companiond.config import ControlMode
from companiond.control.guidance import GuidanceParams, SlipIntegrator, carrot
from companiond.control.mission import Mission, MissionProgress, MissionState
from companiond.control.predictive import PREDICTIVE_SOURCES, PredictiveCorrector, Route
from companiond.control.reactive import Prediction, ReactiveCorrector
from companiond.evaluate import Track, corner_bisector, past_corner
from companiond.sensors.readings import WaterSpeed, Wind
from companiond.state import VehicleState

log = logging.getLogger(__name__)

CONTROL_MODES: tuple[str, ...] = ("off", "reactive", "predictive")
# Samples kept for the jitter and latency percentiles: ten minutes at 10 Hz.
STATS_WINDOW = 6000
# Turn anticipation in reactive mode (see `ControlLoop._turning_early`): the boat's turning
# radius at cruise (a jet-kayak at 3 m/s and ~0.5 rad/s: 6 m) and its helm lag (tuned with
# bench/tracking.py: 1.0 s overshot 45° turns by ~2 m, 1.5-2.0 s did not). 0 disables.
TURN_RADIUS_M = 6.0
TURN_LAG_S = 1.5
# How often a repeated problem is logged again (s).
LOG_REPEAT_S = 10.0
HOLD_RETRY_MIN_S = 0.5  # a HOLD that failed (link down, PX4 busy) is retried, backing off
HOLD_RETRY_MAX_S = 5.0

EventCallback = Callable[[str, str], None]
TickCallback = Callable[[], None]


class VehicleLink(Protocol):
    """What the loop needs of `companiond.vehicle.Vehicle` (a fake in unit tests)."""

    def snapshot(self) -> VehicleState | None:
        """The latest vehicle state."""
        ...

    @property
    def connected(self) -> bool:
        """True while the autopilot link is up."""
        ...

    async def send_setpoint(self, lat: float, lon: float, speed_m_s: float | None = None) -> None:
        """Send a position target."""
        ...

    async def hold(self) -> None:
        """Stop offboard; the boat holds."""
        ...

    def kick(self) -> None:
        """Tell the watchdog the loop is alive."""
        ...


class ReadingSource(Protocol):
    """What the loop reads of `companiond.sensors.hub.SensorHub` for the recorder."""

    def latest_wind(self, now: float | None = None) -> Wind | None:
        """The newest fresh wind reading."""
        ...

    def latest_water(
        self, now: float | None = None, sentence: Literal["VBW", "VHW"] | None = None
    ) -> WaterSpeed | None:
        """The newest fresh water-speed reading (of `sentence`, or either)."""
        ...


class SampleSink(Protocol):
    """Where samples go (`companiond.recorder.Recorder`)."""

    def write(self, record: dict[str, Any]) -> None:
        """Queue one record; never blocks."""
        ...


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
class SetpointInfo:
    """The setpoint of a tick, in mission NED and WGS84."""

    n: float
    e: float
    lat: float
    lon: float
    speed_m_s: float

    def as_dict(self) -> dict[str, float]:
        """A JSON-ready dict (the recorder's `setpoint`)."""
        return {
            "n": self.n,
            "e": self.e,
            "lat": self.lat,
            "lon": self.lon,
            "speed_m_s": self.speed_m_s,
        }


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
            "last_tick_mono": self.last_tick_mono,
        }


@dataclass(frozen=True, slots=True)
class LoopStatus:
    """What the loop is doing now: modes, mission progress, setpoint, prediction, stats."""

    mode_requested: str
    mode_active: str | None  # None while no mission is being flown
    fallback_reason: str | None
    note: str | None  # a caveat that does not change the mode (e.g. wind absent)
    mission_id: str | None
    mission_state: str | None
    interrupted: str | None  # why the loop paused the mission by itself, if it did
    leg: int | None
    xte_m: float | None
    setpoint: SetpointInfo | None
    drift: tuple[float, float] | None  # the predicted drift flown against (reactive)
    offset_m: float | None  # sideways shift of the carrot off the line (reactive)
    slip_m: float | None
    model: str | None
    stats: LoopStats

    def as_dict(self) -> dict[str, Any]:
        """A JSON-ready dict."""
        return {
            "mode_requested": self.mode_requested,
            "mode_active": self.mode_active,
            "fallback_reason": self.fallback_reason,
            "note": self.note,
            "mission_id": self.mission_id,
            "mission_state": self.mission_state,
            "interrupted": self.interrupted,
            "leg": self.leg,
            "xte_m": self.xte_m,
            "setpoint": None if self.setpoint is None else self.setpoint.as_dict(),
            "drift": None if self.drift is None else list(self.drift),
            "offset_m": self.offset_m,
            "slip_m": self.slip_m,
            "model": self.model,
            "stats": self.stats.as_dict(),
        }


def _pct(values: collections.deque[float], q: float) -> float | None:
    if not values:
        return None
    return float(np.percentile(np.fromiter(values, dtype=float, count=len(values)), q))


@dataclass(slots=True)
class _Flying:
    """The mission being flown and its per-mission state."""

    mission: Mission
    mission_id: str
    track: Track
    slip: SlipIntegrator
    interrupted: str | None = None
    # Set once the mission is over and the hold was commanded; never cleared.
    ended: asyncio.Event = field(default_factory=asyncio.Event)
    # Set while the loop has paused the mission by itself; cleared on resume.
    interrupted_evt: asyncio.Event = field(default_factory=asyncio.Event)


class ControlLoop:
    """The fixed-rate loop; run `run()` as a task, attach missions, read `status()`."""

    def __init__(
        self,
        vehicle: VehicleLink,
        *,
        rate_hz: float = 10.0,
        mode: ControlMode = "reactive",
        guidance: GuidanceParams | None = None,
        reactive: ReactiveCorrector | None = None,
        predictive: PredictiveCorrector | None = None,
        readings: ReadingSource | None = None,
        recorder: SampleSink | None = None,
        turn_radius_m: float = TURN_RADIUS_M,
        turn_lag_s: float = TURN_LAG_S,
        clock: Callable[[], float] | None = None,
        sleep: Callable[[float], Awaitable[None]] | None = None,
    ) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz {rate_hz} must be positive")
        self._check_mode(mode)
        self.vehicle = vehicle
        self.rate_hz = rate_hz
        self.period_s = 1.0 / rate_hz
        self.guidance = guidance or GuidanceParams()
        self.reactive = reactive
        self.predictive = predictive
        self._source: str | None = None  # predictive mode's source (map+live, map, ...)
        self._source_reason: str | None = None
        self.turn_radius_m = turn_radius_m
        self.turn_lag_s = turn_lag_s
        self._readings = readings
        self._recorder = recorder
        self._clock = clock
        self._sleep = sleep or asyncio.sleep
        self._epoch = 0  # bumped by attach() and notify_resumed(): ends pending HOLD retries
        self._mode: str = mode
        self._active: str | None = None
        self._fallback: str | None = None
        self._note: str | None = None
        self._flying: _Flying | None = None
        self._last_flown: _Flying | None = None
        self._setpoint: SetpointInfo | None = None
        self._drift: tuple[float, float] | None = None
        self._offset: float | None = None
        self._model: str | None = None
        self._progress: MissionProgress | None = None
        self._periods: collections.deque[float] = collections.deque(maxlen=STATS_WINDOW)
        self._lateness: collections.deque[float] = collections.deque(maxlen=STATS_WINDOW)
        self._latency: collections.deque[float] = collections.deque(maxlen=STATS_WINDOW)
        self._ticks = 0
        self._sched: Scheduler | None = None
        self._sent = 0
        self._send_errors = 0
        self._refused = 0
        self._last_tick: float | None = None
        self._last_tick_dt = self.period_s
        self._event_cbs: list[EventCallback] = []
        self._tick_cbs: list[TickCallback] = []
        self._logged: dict[str, float] = {}
        self._tasks: set[asyncio.Task[None]] = set()

    # -- configuration and commands ---------------------------------------------------------

    @staticmethod
    def _check_mode(mode: str) -> None:
        if mode not in CONTROL_MODES:
            raise ValueError(f"unknown control mode {mode!r}; expected one of {CONTROL_MODES}")

    @property
    def mode(self) -> str:
        """The requested control mode."""
        return self._mode

    def set_mode(self, mode: ControlMode) -> None:
        """Switch the control mode live; takes effect on the next tick."""
        self._check_mode(mode)
        if mode != self._mode:
            log.info("control mode %s -> %s", self._mode, mode)
            self._emit("mode", f"control mode {self._mode} -> {mode}")
            self._mode = mode
            if self._flying is not None:
                self._flying.slip.reset()

    def on_event(self, cb: EventCallback) -> None:
        """Call ``cb(kind, text)`` for fallback/mode/mission/refused/interrupted events."""
        self._event_cbs.append(cb)

    def on_tick(self, cb: TickCallback) -> None:
        """Call ``cb()`` after every tick (a liveness signal, e.g. systemd's WATCHDOG=1)."""
        self._tick_cbs.append(cb)

    def attach(self, mission: Mission, mission_id: str) -> None:
        """Fly `mission` (already started, vehicle already in OFFBOARD) from the next tick."""
        if self._flying is not None and not self._flying.mission.finished:
            raise RuntimeError("a mission is already attached; finish or abort it first")
        self._flying = _Flying(
            mission=mission,
            mission_id=mission_id,
            track=Track(mission=mission_id),
            slip=SlipIntegrator(self.guidance),
        )
        self._last_flown = self._flying
        self._progress = None
        self._epoch += 1
        log.info("flying mission %s: %d legs", mission_id, len(mission.legs))

    def notify_resumed(self) -> None:
        """The mission was resumed (vehicle back in OFFBOARD): clear the interruption."""
        self._epoch += 1
        if self._flying is not None:
            self._flying.interrupted = None
            self._flying.interrupted_evt.clear()
            self._flying.slip.reset()

    def notify_paused(self) -> None:
        """The mission was paused by a command: forget the integral."""
        if self._flying is not None:
            self._flying.slip.reset()

    @property
    def mission(self) -> Mission | None:
        """The attached mission, if any."""
        return self._flying.mission if self._flying is not None else None

    @property
    def track(self) -> Track | None:
        """The live track of the current (or last) mission, for evaluation."""
        f = self._flying or self._last_flown
        return f.track if f is not None else None

    async def wait_ended(self, *, or_interrupted: bool = False) -> MissionState | None:
        """Wait until the mission is done or aborted and the boat told to hold (or until the
        loop paused it by itself, if asked); return its state. None with no mission."""
        f = self._flying or self._last_flown
        if f is None:
            return None
        waits = [asyncio.ensure_future(f.ended.wait())]
        if or_interrupted:
            waits.append(asyncio.ensure_future(f.interrupted_evt.wait()))
        try:
            await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for w in waits:
                w.cancel()
        return f.mission.state

    # -- status -----------------------------------------------------------------------------

    @property
    def ticks(self) -> int:
        """Ticks run so far (cheap; `stats()` computes percentiles)."""
        return self._ticks

    def stats(self) -> LoopStats:
        """Jitter, latency and counters."""
        sched = self._sched
        periods = self._periods
        return LoopStats(
            rate_hz=self.rate_hz,
            ticks=self._ticks,
            missed_ticks=sched.missed if sched is not None else 0,
            period_error_p50_s=_pct(periods, 50),
            period_error_p99_s=_pct(periods, 99),
            period_error_max_s=max(periods) if periods else None,
            lateness_p99_s=_pct(self._lateness, 99),
            latency_p50_s=_pct(self._latency, 50),
            latency_p99_s=_pct(self._latency, 99),
            setpoints_sent=self._sent,
            send_errors=self._send_errors,
            refused_setpoints=self._refused,
            last_tick_mono=self._last_tick,
        )

    def reset_stats(self) -> None:
        """Forget the jitter and latency samples (e.g. after a warm-up)."""
        self._periods.clear()
        self._lateness.clear()
        self._latency.clear()

    def status(self) -> LoopStatus:
        """The loop's state for telemetry, the state topic and the logs."""
        f = self._flying or self._last_flown
        p = self._progress
        running = f is not None and f.mission.active_leg is not None
        return LoopStatus(
            mode_requested=self._mode,
            mode_active=self._active,
            fallback_reason=self._fallback,
            note=self._note,
            mission_id=f.mission_id if f is not None else None,
            mission_state=str(f.mission.state) if f is not None else None,
            interrupted=f.interrupted if f is not None else None,
            leg=f.mission.active_leg if f is not None else None,
            xte_m=p.xte_m if (p is not None and running) else None,
            setpoint=self._setpoint if running else None,
            drift=self._drift,
            offset_m=self._offset,
            slip_m=(
                f.slip.slip_m
                if (f is not None and self._active in ("reactive", "predictive"))
                else None
            ),
            model=self._model,
            stats=self.stats(),
        )

    # -- the loop ---------------------------------------------------------------------------

    def _now(self) -> float:
        if self._clock is not None:
            return self._clock()
        return asyncio.get_running_loop().time()

    async def run(self) -> None:
        """Tick forever on absolute deadlines, until cancelled."""
        sched = self._sched = Scheduler(self.period_s, self._now())
        prev_wake: float | None = None
        log.info("control loop running at %.1f Hz", self.rate_hz)
        try:
            while True:
                delay = sched.deadline - self._now()
                if delay > 0:
                    await self._sleep(delay)
                wake = self._now()
                self._lateness.append(max(0.0, wake - sched.deadline))
                if prev_wake is not None:
                    self._periods.append(abs((wake - prev_wake) - self.period_s))
                    self._last_tick_dt = wake - prev_wake
                prev_wake = wake
                await self._tick(wake)
                if sched.advance(self._now()):
                    # The next tick follows a gap: its interval is not a period.
                    prev_wake = None
                    self._log_every("missed", "control loop overran: ticks skipped")
        finally:
            for task in list(self._tasks):
                task.cancel()

    async def _hold_until_held(self, why: str, tell: asyncio.Event | None = None) -> None:
        """Command HOLD and retry until it takes: a failed HOLD must not leave the boat
        in OFFBOARD on its last setpoint, since this loop keeps kicking the watchdog.

        `tell` is set after the first attempt, whatever its outcome, for whoever waits for
        the end. The retries stop when a mission is attached or resumed: it owns the mode.
        """
        epoch = self._epoch
        delay = HOLD_RETRY_MIN_S
        while True:
            try:
                await self.vehicle.hold()
            except Exception as exc:
                # One line per retry: a traceback each time would flood the journal.
                log.error("HOLD %s failed (%s); retrying in %.1f s", why, exc, delay)  # noqa: TRY400
            else:
                return
            finally:
                if tell is not None:
                    tell.set()
            await self._sleep(delay)
            if self._epoch != epoch:
                log.info("HOLD %s: no longer retried, a mission took over", why)
                return
            delay = min(2.0 * delay, HOLD_RETRY_MAX_S)

    def _spawn(self, coro: Awaitable[None], name: str) -> None:
        async def guarded() -> None:
            try:
                await coro
            except Exception:
                log.exception("control loop: %s failed", name)

        task = asyncio.create_task(guarded(), name=f"loop {name}")
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def _emit(self, kind: str, text: str) -> None:
        for cb in list(self._event_cbs):
            try:
                cb(kind, text)
            except Exception:
                log.exception("control loop event callback %r failed", cb)

    def _log_every(self, key: str, text: str, level: int = logging.WARNING) -> None:
        now = time.monotonic()
        if now - self._logged.get(key, -math.inf) >= LOG_REPEAT_S:
            self._logged[key] = now
            log.log(level, "%s", text)

    def _set_fallback(self, reason: str | None, flying: str = "off") -> None:
        if reason != self._fallback:
            if reason is not None:
                log.warning("%s mode requested, flying %s: %s", self._mode, flying, reason)
                self._emit("fallback", reason)
            elif self._fallback is not None:
                log.info("%s mode flying as requested again", self._mode)
                self._emit("fallback", f"{self._mode} mode flying again")
            self._fallback = reason

    def _interrupt(self, f: _Flying, reason: str) -> None:
        """Pause the mission because the vehicle stopped flying it; command nothing."""
        if f.mission.state is MissionState.RUNNING:
            f.mission.pause()
        f.slip.reset()
        if f.interrupted is None:
            f.interrupted = reason
            log.error("mission %s paused: %s", f.mission_id, reason)
            self._emit("interrupted", reason)
        f.interrupted_evt.set()

    def _finish(self, f: _Flying) -> None:
        log.info("mission %s %s; holding", f.mission_id, f.mission.state)
        self._emit("mission", f"mission {f.mission_id} {f.mission.state}")

        self._spawn(self._hold_until_held("at mission end", f.ended), "hold at mission end")
        self._flying = None
        self._active = None

    def _refuse(self, f: _Flying, why: str) -> None:
        self._refused += 1
        log.error("setpoint refused (%s): pausing the mission and holding", why)
        self._emit("refused", why)
        if f.mission.state is MissionState.RUNNING:
            f.mission.pause()
        f.interrupted = f"setpoint refused: {why}"
        f.interrupted_evt.set()
        self._spawn(
            self._hold_until_held("after a refused setpoint"), "hold after a refused setpoint"
        )

    def _off_setpoint(self, m: Mission, p: MissionProgress) -> SetpointInfo:
        wp = m.waypoints[p.leg + 1]
        return SetpointInfo(p.b_n, p.b_e, wp.lat, wp.lon, m.speed_m_s)

    def _reactive_setpoint(
        self, f: _Flying, p: MissionProgress, pos: tuple[float, float]
    ) -> SetpointInfo | str:
        """The reactive carrot, or the reason reactive mode cannot fly this tick."""
        if self.reactive is None:
            return "no force estimate is wired (no instruments)"
        m = f.mission
        cruise = m.speed_m_s
        a, b, final = p.a, p.b, p.final_leg
        turning = self._turning_early(m, p)
        if turning:
            # Steer for the next leg already; the integral belongs to the leg being left.
            nxt = m.legs[p.leg + 1]
            a, b, final = nxt.a, nxt.b, p.leg + 1 == len(m.legs) - 1
        route = Route(m.origin, a, b, pos, self.guidance.lookahead_m)
        pred: Prediction = self._predict(self.reactive, cruise, route)
        self._model = pred.model
        self._note = pred.note
        if pred.drift is None:
            return pred.reason or "no drift prediction"
        slip = f.slip.update(p.xte_m, self._last_tick_dt)
        if turning:
            slip = 0.0
        g = carrot(a, b, pos, pred.drift, cruise, self.guidance, final_leg=final, slip_m=slip)
        # A trained model depends on the commanded speed: predict again at the speed flown.
        if abs(g.speed_m_s - cruise) > 0.05:
            again = self._predict(self.reactive, g.speed_m_s, route)
            if again.drift is not None:
                pred = again
                g = carrot(
                    a, b, pos, again.drift, cruise, self.guidance, final_leg=final, slip_m=slip
                )
        lat, lon = m.origin.to_geodetic(g.target_n, g.target_e)
        self._drift = pred.drift
        self._offset = math.hypot(g.offset_n, g.offset_e)
        return SetpointInfo(g.target_n, g.target_e, lat, lon, g.speed_m_s)

    def _predict(self, reactive: ReactiveCorrector, speed: float, route: Route) -> Prediction:
        """Reactive's prediction, or predictive's along `route` when that is requested."""
        if self._mode != "predictive" or self.predictive is None:
            self._source = None
            self._source_reason = (
                "predictive mode has no force map wired" if self._mode == "predictive" else None
            )
            return reactive.predict(speed)
        pred = self.predictive.predict(speed, route=route)
        self._source, self._source_reason = pred.source, pred.source_reason
        return pred

    def _turning_early(self, m: Mission, p: MissionProgress) -> bool:
        """True within the turn lead of a leg's end: time to steer for the next leg.

        A boat turns on an arc of radius about U / r_max and answers the helm a little late,
        so it starts the turn ``R·tan(Δψ/2) + U·lag`` before the corner (the arc's tangent
        point plus the lag), and arrives on the new line instead of overshooting it.
        """
        if p.final_leg or self.turn_radius_m <= 0:
            return False
        leg, nxt = m.legs[p.leg], m.legs[p.leg + 1]
        h0 = math.atan2(leg.b_e - leg.a_e, leg.b_n - leg.a_n)
        h1 = math.atan2(nxt.b_e - nxt.a_e, nxt.b_n - nxt.a_n)
        turn = abs(geo.wrap_pi(h1 - h0))
        # Past 120° the tangent runs away: a hairpin is taken at the corner.
        lead = self.turn_radius_m * math.tan(min(turn, math.radians(120)) / 2)
        lead += m.speed_m_s * self.turn_lag_s
        lead = min(lead, 0.5 * nxt.length, 0.5 * leg.length)
        return leg.length - p.along_m <= lead

    def _round_corner(
        self, m: Mission, p: MissionProgress, pos: tuple[float, float]
    ) -> MissionProgress:
        """Switch legs when an anticipated turn has crossed the corner's bisector.

        A boat that starts its turn early cuts the corner and may never come within the
        acceptance radius of B, nor pass B along the old leg (a turn of 90° or more): the
        mission would wait on the old leg forever. So once reactive mode is steering for the
        next leg and the boat is past the bisector (for a hairpin: within the turn lead), the
        corner counts as reached: the mission advances the leg, then is told where the boat
        really is.
        """
        if (
            m.state is not MissionState.RUNNING
            or self._active not in ("reactive", "predictive")
            or not self._turning_early(m, p)
        ):
            return p
        leg, nxt = m.legs[p.leg], m.legs[p.leg + 1]
        # A hairpin has no useful bisector: within the turn lead the corner counts as reached.
        hairpin = corner_bisector(leg.a, leg.b, nxt.b) is None
        if not (hairpin or past_corner(leg.a, leg.b, nxt.b, pos)):
            return p
        m.advance_leg()  # the next update reports leg_changed
        return m.update(*pos)

    def _setpoint_for(
        self, f: _Flying, p: MissionProgress, pos: tuple[float, float]
    ) -> SetpointInfo:
        mode = "reactive" if self._mode == "predictive" else self._mode
        if mode == "reactive":
            try:
                sp = self._reactive_setpoint(f, p, pos)
            except ValueError as exc:
                sp = f"guidance refused its input: {exc}"
            if isinstance(sp, SetpointInfo) and _finite_setpoint(sp):
                # Predictive flies when its source is the map; else it flies reactive. Either
                # way short of map+live, the fallback reason says why.
                flying = "predictive" if self._source in PREDICTIVE_SOURCES else "reactive"
                why = self._source_reason
                self._active = flying
                self._set_fallback(why, flying)
                if self._source in PREDICTIVE_SOURCES:
                    self._note = "; ".join(x for x in (f"source {self._source}", self._note) if x)
                return sp
            reason = sp if isinstance(sp, str) else "reactive setpoint not finite"
            if self._mode == "predictive" and self._source_reason:
                reason = self._source_reason
            self._set_fallback(reason)
            f.slip.reset()
        else:
            self._set_fallback(None)
            self._note = None
        self._active = "off"
        self._drift = None
        self._offset = None
        return self._off_setpoint(f.mission, p)

    async def _tick(self, now: float) -> None:
        t_unix = time.time()
        mono = time.monotonic()
        snap = self.vehicle.snapshot()
        f = self._flying
        sample: dict[str, Any] = {"t": t_unix, "mono": mono}
        _vehicle_fields(sample, snap)
        if self._readings is not None:
            _reading_fields(sample, self._readings, mono)
        progress: MissionProgress | None = None
        setpoint: SetpointInfo | None = None
        if f is not None and snap is not None and f.mission.active_leg is not None:
            m = f.mission
            try:
                n, e = m.origin.to_ned(snap.lat, snap.lon)
                progress = m.update(n, e)
                progress = self._round_corner(m, progress, (n, e))
            except ValueError as exc:
                self._log_every("position", f"vehicle position unusable: {exc}")
            if progress is not None:
                self._progress = progress
                sample.update(n=n, e=e, origin=[m.origin.lat, m.origin.lon])
                if progress.leg_changed:
                    f.slip.reset()
                    if m.state is MissionState.RUNNING:
                        log.info("mission %s: leg %d", f.mission_id, progress.leg)
                        self._emit("mission", f"leg {progress.leg}")
                if m.state is MissionState.RUNNING:
                    f.track.add(t_unix, n, e, leg=progress.leg, a=progress.a, b=progress.b)
                    setpoint = await self._fly_tick(f, snap, progress, (n, e))
                elif m.finished:
                    self._finish(f)
        elif f is not None and f.mission.finished:
            self._finish(f)
        if setpoint is not None:
            self._setpoint = setpoint
        self.vehicle.kick()
        fl = f or self._last_flown
        sample["control_mode"] = self._active
        sample["force"] = self._force_dict()
        sample["setpoint"] = setpoint.as_dict() if setpoint is not None else None
        if progress is not None and fl is not None:
            sample.update(
                leg=progress.leg,
                leg_a=list(progress.a),
                leg_b=list(progress.b),
                xte_m=progress.xte_m,
            )
        else:
            sample.update(leg=None, leg_a=None, leg_b=None, xte_m=None)
        sample["mission"] = fl.mission_id if fl is not None else None
        sample["mission_state"] = str(fl.mission.state) if fl is not None else None
        if self._recorder is not None:
            self._recorder.write(sample)
        self._ticks += 1
        self._last_tick = mono
        for cb in self._tick_cbs:
            try:
                cb()
            except Exception:
                log.exception("tick callback %r failed", cb)

    async def _fly_tick(
        self, f: _Flying, snap: VehicleState, p: MissionProgress, pos: tuple[float, float]
    ) -> SetpointInfo | None:
        """Compute and send this tick's setpoint; None when nothing was sent."""
        if not self.vehicle.connected or not snap.connected:
            self._log_every("link", "autopilot link down: no setpoints until it returns")
            return None
        if snap.flight_mode != "OFFBOARD":
            self._interrupt(f, f"the vehicle left OFFBOARD for {snap.flight_mode}")
            return None
        sp = self._setpoint_for(f, p, pos)
        if not _finite_setpoint(sp):
            self._refuse(f, f"non-finite setpoint {sp}")
            return None
        try:
            await self.vehicle.send_setpoint(sp.lat, sp.lon, sp.speed_m_s)
        except ValueError as exc:
            self._refuse(f, str(exc))
            return None
        except Exception as exc:  # VehicleError and MAVSDK errors: the link's business
            self._send_errors += 1
            self._log_every("send", f"setpoint not sent: {exc}")
            return None
        self._sent += 1
        if snap.position_t:
            self._latency.append(time.monotonic() - snap.position_t)
        return sp

    def _force_dict(self) -> dict[str, Any] | None:
        if self.reactive is None:
            return None
        try:
            return self.reactive.estimate().as_dict()
        except Exception:
            self._log_every("force", "force estimate unavailable", logging.ERROR)
            return None


def _finite_setpoint(sp: SetpointInfo) -> bool:
    return all(math.isfinite(v) for v in (sp.n, sp.e, sp.lat, sp.lon, sp.speed_m_s))


def _vehicle_fields(sample: dict[str, Any], snap: VehicleState | None) -> None:
    if snap is None:
        sample.update(
            lat=None,
            lon=None,
            n=None,
            e=None,
            origin=None,
            vn=None,
            ve=None,
            heading_rad=None,
            flight_mode=None,
            armed=None,
            connected=False,
        )
        return
    sample.update(
        lat=snap.lat,
        lon=snap.lon,
        n=None,
        e=None,
        origin=None,
        vn=snap.v_north_m_s,
        ve=snap.v_east_m_s,
        heading_rad=snap.heading_rad,
        flight_mode=snap.flight_mode,
        armed=snap.armed,
        connected=snap.connected,
        position_age_s=(time.monotonic() - snap.position_t) if snap.position_t else None,
    )


def _reading_fields(sample: dict[str, Any], src: ReadingSource, mono: float) -> None:
    w = src.latest_wind(mono)
    sample["wind_app"] = (
        None
        if w is None
        else {
            "angle_rad": w.angle_rad,
            "speed_m_s": w.speed_m_s,
            "reference": w.reference,
            "age_s": mono - w.t,
        }
    )
    # The latest reading, and the latest VBW: a VHW sent after each VBW would hide it.
    for key, ws in (
        ("water", src.latest_water(mono)),
        ("water_vbw", src.latest_water(mono, "VBW")),
    ):
        sample[key] = (
            None
            if ws is None
            else {
                "longitudinal_m_s": ws.longitudinal_m_s,
                "transverse_m_s": ws.transverse_m_s,
                "sentence": ws.sentence,
                "age_s": mono - ws.t,
            }
        )
