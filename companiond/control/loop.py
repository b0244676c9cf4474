"""The fixed-rate control loop: vehicle state → progress → failsafe policy → setpoint → PX4.

Scheduling is drift-free on absolute deadlines: tick k is due at ``start + k·period`` on the
event loop's monotonic clock, however long the previous tick took. A tick that runs more
than one full period late is skipped (and counted) rather than run in a burst; a tick less
than a period late runs at once. The loop measures its period error (the interval between
consecutive ticks minus the period) and its sensor-to-setpoint latency (from the vehicle's
position sample to the moment its setpoint has been handed to MAVSDK); `status()` shows both.

Each tick: take the latest vehicle snapshot, track the mission's progress, ask the
failsafe policy (`companiond.control.failsafe`) what the boat does next, carry that out,
compute and send this tick's setpoint when the boat is being commanded, and queue a
recorder sample. What the loop commands is one of:

- a mission, in control mode ``off`` (the plain waypoint: the leg's end B at the mission's
  speed), ``reactive`` (the guidance carrot shifted against the drift the effect model
  predicts from the live force estimate, with turn anticipation), ``predictive`` (the same
  carrot with the drift a force map predicts between the boat and the carrot, kept honest
  by the live estimate: `companiond.control.predictive`; where the map cannot serve, it
  flies reactive and says why) or ``shadow`` (PX4 flies the mission itself in MISSION mode;
  the loop computes and records the reactive setpoints it would send, sends nothing);
- station-keeping at a point (`companiond.control.stationkeep`) after a pause, at the end
  of a mission or on a `hold`, for ``station_keep_s``, then HOLD;
- nothing: PX4 holds, or a pilot or PX4's own failsafe has the boat.

Commanding is what keeps the boat in OFFBOARD: the vehicle's watchdog is kicked only after a
fresh setpoint has actually been sent, so every path that stops commanding ends in a HOLD,
either the one the loop commands (retried until it takes) or the watchdog's, which also ends
MAVSDK's own setpoint stream and so leaves PX4's ``COM_OF_LOSS_T`` as the last line.
Nothing non-finite, stale or outside the fence reaches the vehicle: setpoints are checked
and clipped to the fence, and the policy stops commanding on a stale position.

The loop never blocks: the only await on a tick is the setpoint hand-off to MAVSDK; HOLD
and RTL commands (which wait for PX4's confirmation) run as one task beside the loop, and
recorder writes are buffered and flushed by the recorder's own task.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import math
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from dataclasses import dataclass, field, replace
from typing import Any, Literal, Protocol

import numpy as np

from companiond import geo
from companiond.config import CONTROL_MODES, ControlMode, FailsafeConfig
from companiond.control.failsafe import Action, Decision, FailsafePolicy, Inputs
from companiond.control.guidance import GuidanceParams, SlipIntegrator
from companiond.control.mission import Mission, MissionProgress, MissionState
from companiond.control.predictive import PredictiveCorrector
from companiond.control.reactive import ReactiveCorrector
from companiond.control.stationkeep import KeepParams, StationKeeper
from companiond.control.steering import SetpointInfo, Steering, finite_setpoint
from companiond.control.xte import Track
from companiond.fence import Fence
from companiond.sensors.readings import Depth, WaterSpeed, Wind
from companiond.state import VehicleState

log = logging.getLogger(__name__)

# Samples kept for the jitter and latency percentiles: ten minutes at 10 Hz.
STATS_WINDOW = 6000
# Turn anticipation in reactive mode (see `ControlLoop._turning_early`): the boat's turning
# radius at cruise (a jet-kayak at 3 m/s and ~0.5 rad/s: 6 m) and its helm lag (tuned with
# bench/tracking.py: 1.0 s overshot 45° turns by ~2 m, 1.5-2.0 s did not). 0 disables.
# These are the defaults of a bare loop: the daemon's come from `control.tuning` (the
# vehicle's RO_YAW_RATE_LIM, else the `[autopilot]` config) through `set_tuning`.
TURN_RADIUS_M = 6.0
TURN_LAG_S = 1.5
# PX4 accepts its last waypoint at NAV_ACC_RAD and then brakes: in shadow mode a HOLD this
# many of our acceptance radii from the end is PX4 finishing, not a pilot.
SHADOW_END_FACTOR = 2.0
# The effect model's online adaptation learns only on steady legs: this far past a leg's
# start (the turn and its transient), and this close to the line (m).
STEADY_AFTER_M = 15.0
STEADY_XTE_M = 3.0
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

    async def return_to_launch(self) -> None:
        """PX4's RTL."""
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

    def latest_depth(self, now: float | None = None) -> Depth | None:
        """The newest fresh depth reading."""
        ...


class SampleSink(Protocol):
    """Where samples go (`companiond.boat.recorder.Recorder`)."""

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


@dataclass(frozen=True, slots=True)
class KeepInfo:
    """The station-keeping in progress: where, why, how far off, how long still."""

    lat: float
    lon: float
    reason: str
    error_m: float | None
    remaining_s: float | None  # None: until told otherwise

    def as_dict(self) -> dict[str, Any]:
        """A JSON-ready dict."""
        return {
            "lat": self.lat,
            "lon": self.lon,
            "reason": self.reason,
            "error_m": self.error_m,
            "remaining_s": self.remaining_s,
        }


@dataclass(frozen=True, slots=True)
class LoopStatus:
    """What the loop is doing now: modes, mission progress, setpoint, safety, stats."""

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
    stats: LoopStats | None  # None when not asked for (its percentiles cost ~1 ms)
    failsafe: Decision = field(default_factory=lambda: Decision(Action.CONTINUE, ()))
    keeping: KeepInfo | None = None
    holding: str | None = None  # the HOLD or RTL being commanded, and why
    held_at: tuple[float, float] | None = None  # where the boat was when it stopped
    drift_since_hold_m: float | None = None
    drift_alarm: bool = False
    shadow_setpoint: SetpointInfo | None = None  # what shadow mode would have sent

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
            "stats": None if self.stats is None else self.stats.as_dict(),
            "failsafe": self.failsafe.as_dict(),
            "keeping": None if self.keeping is None else self.keeping.as_dict(),
            "holding": self.holding,
            "held_at": None if self.held_at is None else list(self.held_at),
            "drift_since_hold_m": self.drift_since_hold_m,
            "drift_alarm": self.drift_alarm,
            "shadow_setpoint": (
                None if self.shadow_setpoint is None else self.shadow_setpoint.as_dict()
            ),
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
    expected_mode: str = "OFFBOARD"  # MISSION when PX4 flies it (shadow)
    interrupted: str | None = None
    # Set once the mission is over (done or aborted); never cleared.
    ended: asyncio.Event = field(default_factory=asyncio.Event)
    # Set while the loop has paused the mission by itself; cleared on resume.
    interrupted_evt: asyncio.Event = field(default_factory=asyncio.Event)


@dataclass(slots=True)
class _Keep:
    """Station-keeping in progress, in a NED frame whose origin is where it began."""

    origin: geo.Origin
    reason: str
    until: float | None  # monotonic; None: until told otherwise
    keeper: StationKeeper

    @property
    def point(self) -> tuple[float, float]:
        """The point kept (lat, lon): where the boat came to rest."""
        return self.origin.to_geodetic(*self.keeper.point)


@dataclass(slots=True)
class _Held:
    """Where the boat was when the daemon stopped it (for the drift since holding)."""

    lat: float
    lon: float
    alarmed: bool = False


# Below this speed over ground a position that does not change is not suspicious: a boat at
# rest on a noiseless fix reports the same position.
FROZEN_MIN_SOG_M_S = 0.3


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
        failsafe: FailsafeConfig | None = None,
        fence: Fence | None = None,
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
        self.turn_radius_m = turn_radius_m
        self.turn_lag_s = turn_lag_s
        self.fence = fence
        self.failsafe_cfg = failsafe or FailsafeConfig()
        self.policy = FailsafePolicy(self.failsafe_cfg)
        c = self.failsafe_cfg
        self.keep_params = KeepParams(
            gain_per_s=c.station_keep_gain,
            max_speed_m_s=c.station_keep_max_speed_m_s,
            lead_m=c.station_keep_lead_m,
        )
        self._readings = readings
        self._recorder = recorder
        self._clock = clock
        self._sleep = sleep or asyncio.sleep
        self._event_cbs: list[EventCallback] = []
        self.steer = Steering(
            mode=mode,
            guidance=self.guidance,
            reactive=reactive,
            predictive=predictive,
            turn_radius_m=turn_radius_m,
            turn_lag_s=turn_lag_s,
            emit=self._emit,
        )
        self._flying: _Flying | None = None
        self._last_flown: _Flying | None = None
        self._keep: _Keep | None = None
        self._held: _Held | None = None
        self._drift_m: float | None = None
        self._decision: Decision = self.policy.last
        self._job: asyncio.Task[None] | None = None
        self._job_kind: str | None = None
        self._job_reason: str | None = None
        self._engaging = 0
        self.policy_action = Action.CONTINUE
        self._last_reason: str | None = None
        self._operator_t: float | None = None
        self._stopping = False
        self._setpoint: SetpointInfo | None = None
        self._shadow_sp: SetpointInfo | None = None
        self._progress: MissionProgress | None = None
        self._periods: collections.deque[float] = collections.deque(maxlen=STATS_WINDOW)
        self._lateness: collections.deque[float] = collections.deque(maxlen=STATS_WINDOW)
        self._latency: collections.deque[float] = collections.deque(maxlen=STATS_WINDOW)
        self._ticks = 0
        self._sched: Scheduler | None = None
        self._sent = 0
        self._send_errors = 0
        self._refused = 0
        self._clipped = 0
        self._last_tick: float | None = None
        self._last_tick_dt = self.period_s
        self._tick_cbs: list[TickCallback] = []
        self._logged: dict[str, float] = {}

    # -- configuration and commands ---------------------------------------------------------

    @staticmethod
    def _check_mode(mode: str) -> None:
        if mode not in CONTROL_MODES:
            raise ValueError(f"unknown control mode {mode!r}; expected one of {CONTROL_MODES}")

    @property
    def mode(self) -> str:
        """The requested control mode."""
        return self.steer.mode

    def set_mode(self, mode: ControlMode) -> None:
        """Switch the control mode live; takes effect on the next tick."""
        self._check_mode(mode)
        if mode != self.steer.mode:
            log.info("control mode %s -> %s", self.steer.mode, mode)
            self._emit("mode", f"control mode {self.steer.mode} -> {mode}")
            self.steer.mode = mode
            if self._flying is not None:
                self._flying.slip.reset()

    def set_tuning(
        self, *, decel_m_s2: float, brake_margin_m: float, turn_radius_m: float, turn_lag_s: float
    ) -> None:
        """The autopilot constants guidance shares with PX4 (`control.tuning`), live."""
        self.guidance = replace(
            self.guidance, autopilot_decel_m_s2=decel_m_s2, brake_margin_m=brake_margin_m
        )
        self.steer.guidance = self.guidance
        self.turn_radius_m = self.steer.turn_radius_m = turn_radius_m
        self.turn_lag_s = self.steer.turn_lag_s = turn_lag_s

    def on_event(self, cb: EventCallback) -> None:
        """Call ``cb(kind, text)`` for fallback/mode/mission/refused/interrupted/failsafe/
        keep/alarm events."""
        self._event_cbs.append(cb)

    def on_tick(self, cb: TickCallback) -> None:
        """Call ``cb()`` after every tick (a liveness signal, e.g. systemd's WATCHDOG=1)."""
        self._tick_cbs.append(cb)

    def attach(self, mission: Mission, mission_id: str, *, px4_flies: bool = False) -> None:
        """Fly `mission` (already started, vehicle already in OFFBOARD) from the next tick.

        With `px4_flies` PX4 flies it in MISSION mode (shadow): the loop only watches.
        """
        if self._flying is not None and not self._flying.mission.finished:
            raise RuntimeError("a mission is already attached; finish or abort it first")
        self._flying = _Flying(
            mission=mission,
            mission_id=mission_id,
            track=Track(mission=mission_id),
            slip=SlipIntegrator(self.guidance),
            expected_mode="MISSION" if px4_flies else "OFFBOARD",
        )
        self._last_flown = self._flying
        self._progress = None
        self._took_over("mission attached")
        self._operator_t = self._now()
        log.info("flying mission %s: %d legs", mission_id, len(mission.legs))

    def _took_over(self, why: str) -> None:
        """A mission (new or resumed) owns the boat now: no keeping, no HOLD job."""
        if self._keep is not None:
            log.info("station-keeping ends: %s", why)
        self._keep = None
        self._held = None
        self._drift_m = None
        self._cancel_job()
        self.policy.reset()

    def notify_resumed(self) -> None:
        """The mission was resumed (vehicle back in OFFBOARD): clear the interruption."""
        self._took_over("mission resumed")
        if self._flying is not None:
            self._flying.interrupted = None
            self._flying.interrupted_evt.clear()
            self._flying.slip.reset()

    @asynccontextmanager
    async def engaging(self) -> AsyncIterator[None]:
        """While a start or resume enters OFFBOARD: the mode change is expected, not a pilot."""
        self._engaging += 1
        try:
            yield
        finally:
            self._engaging -= 1

    def note_operator(self) -> None:
        """The operator was heard from (any command): resets the operator-silence timer."""
        self._operator_t = self._now()

    def set_stopping(self) -> None:
        """The daemon is stopping: the policy holds."""
        self._stopping = True

    def pause_mission(self, reason: str, *, keep: bool = True) -> None:
        """Pause the running mission (a command) and keep station, or only stop commanding."""
        f = self._flying
        if f is not None and f.mission.state is MissionState.RUNNING:
            f.mission.pause()
            f.slip.reset()
        if keep:
            self.keep_station(reason)

    def keep_station(self, reason: str, *, duration_s: float | None = None) -> bool:
        """Keep station where the boat is now, for `duration_s` (default: the config's).

        False when there is no position to keep (nothing is commanded then).
        """
        snap = self.vehicle.snapshot()
        if snap is None or not geo.valid_lat_lon(snap.lat, snap.lon):
            return False
        self._begin_keep(snap, reason, duration_s)
        return True

    def stop_commanding(self, reason: str) -> None:
        """Send nothing more (the caller holds): pauses a running mission, ends keeping."""
        self._stop_commanding(reason, interrupt=False)

    async def settle(self) -> None:
        """End a pending HOLD/RTL job and wait until it has let go (before a new start)."""
        job = self._job
        self._cancel_job()
        if job is not None:
            await asyncio.wait({job})

    @property
    def mission(self) -> Mission | None:
        """The attached mission, if any."""
        return self._flying.mission if self._flying is not None else None

    @property
    def track(self) -> Track | None:
        """The live track of the current (or last) mission, for evaluation."""
        f = self._flying or self._last_flown
        return f.track if f is not None else None

    @property
    def commanding(self) -> bool:
        """True while the loop flies a mission or keeps station (it sends, or watches PX4)."""
        f = self._flying
        running = f is not None and f.mission.state is MissionState.RUNNING
        return running or self._keep is not None

    async def wait_ended(self, *, or_interrupted: bool = False) -> MissionState | None:
        """Wait until the mission is done or aborted (or until the loop paused it by itself,
        if asked); return its state. None with no mission."""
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
            fence_clipped=self._clipped,
            last_tick_mono=self._last_tick,
        )

    def reset_stats(self) -> None:
        """Forget the jitter and latency samples (e.g. after a warm-up)."""
        self._periods.clear()
        self._lateness.clear()
        self._latency.clear()

    def _keep_info(self) -> KeepInfo | None:
        k = self._keep
        if k is None:
            return None
        left = None if k.until is None else max(0.0, k.until - self._now())
        last = k.keeper.last
        lat, lon = k.point
        return KeepInfo(lat, lon, k.reason, None if last is None else last.error_m, left)

    def status(self, *, stats: bool = True) -> LoopStatus:
        """The loop's state for telemetry, the state topic and the logs; `stats=False` leaves
        out the jitter and latency statistics (percentiles over the whole window)."""
        f = self._flying or self._last_flown
        p = self._progress
        running = f is not None and f.mission.active_leg is not None
        held = self._held
        job = self._job is not None and not self._job.done()
        return LoopStatus(
            mode_requested=self.steer.mode,
            mode_active=self.steer.active,
            fallback_reason=self.steer.fallback,
            note=self.steer.note,
            mission_id=f.mission_id if f is not None else None,
            mission_state=str(f.mission.state) if f is not None else None,
            interrupted=f.interrupted if f is not None else None,
            leg=f.mission.active_leg if f is not None else None,
            xte_m=p.xte_m if (p is not None and running) else None,
            setpoint=self._setpoint if (running or self._keep is not None) else None,
            drift=self.steer.drift,
            offset_m=self.steer.offset,
            slip_m=(
                f.slip.slip_m
                if (f is not None and self.steer.active in ("reactive", "predictive"))
                else None
            ),
            model=self.steer.model,
            stats=self.stats() if stats else None,
            failsafe=self._decision,
            keeping=self._keep_info(),
            holding=f"{self._job_kind}: {self._job_reason}" if job else None,
            held_at=None if held is None else (held.lat, held.lon),
            drift_since_hold_m=self._drift_m,
            drift_alarm=held is not None and held.alarmed,
            shadow_setpoint=self._shadow_sp if running else None,
        )

    # -- the loop ---------------------------------------------------------------------------

    def _now(self) -> float:
        if self._clock is not None:
            return self._clock()
        return asyncio.get_running_loop().time()

    async def run(self) -> None:
        """Tick forever on absolute deadlines, until cancelled."""
        start = self._now()
        if self._clock is None:
            # On the event loop's clock: start on the grid of aio.sleep_on_grid, so that the
            # ticks wake the loop together with the link watch and the instrument reader (a
            # wakeup costs ~0.3 ms of CPU on these machines, the tick itself about as much).
            start = math.ceil(start / self.period_s) * self.period_s
        sched = self._sched = Scheduler(self.period_s, start)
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
            self._cancel_job()

    # -- HOLD and RTL, commanded beside the loop ---------------------------------------------

    def _cancel_job(self) -> None:
        job, self._job = self._job, None
        if job is not None and not job.done():
            log.info("%s no longer commanded: %s", self._job_kind, "a mission took over")
            job.cancel()

    def _start_job(self, kind: str, reason: str, snap: VehicleState | None = None) -> None:
        """Command HOLD or RTL beside the loop, retried until it takes; HOLD overrides RTL."""
        job = self._job
        if job is not None and not job.done():
            if kind in (self._job_kind, "rtl"):
                return
            job.cancel()
        self._mark_held(snap)
        self._job_kind, self._job_reason = kind, reason
        self._job = asyncio.create_task(self._run_job(kind, reason), name=f"loop {kind}")

    async def _run_job(self, kind: str, reason: str) -> None:
        """Command HOLD (or RTL) and retry until it takes: a failed HOLD must not leave the
        boat in OFFBOARD on its last setpoint. An RTL that PX4 refuses becomes a HOLD."""
        delay = HOLD_RETRY_MIN_S
        log.warning("commanding %s: %s", kind.upper(), reason)
        while True:
            try:
                if kind == "rtl":
                    await self.vehicle.return_to_launch()
                else:
                    await self.vehicle.hold()
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                if kind == "rtl":
                    log.error("RTL refused (%s): holding instead", exc)  # noqa: TRY400
                    self._emit("failsafe", f"RTL refused ({exc}); holding instead")
                    kind = self._job_kind = "hold"
                    continue
                # One line per retry at most every few seconds: a link loss must not flood.
                self._log_every("hold", f"HOLD ({reason}) failed ({exc}); retrying", logging.ERROR)
            else:
                log.info("%s taken (%s)", kind.upper(), reason)
                return
            await self._sleep(delay)
            delay = min(2.0 * delay, HOLD_RETRY_MAX_S)

    # -- the policy's decisions ---------------------------------------------------------------

    def _mark_held(self, snap: VehicleState | None) -> None:
        if self._held is None:
            snap = snap or self.vehicle.snapshot()
            if snap is not None and geo.valid_lat_lon(snap.lat, snap.lon):
                self._held = _Held(snap.lat, snap.lon)

    def _begin_keep(self, snap: VehicleState, reason: str, duration_s: float | None = None) -> None:
        c = self.failsafe_cfg
        duration = c.station_keep_s if duration_s is None else duration_s
        if duration <= 0:
            self._start_job("hold", reason, snap)
            return
        self._cancel_job()
        if self._keep is None:
            log.warning("keeping station for %.0f s: %s", duration, reason)
            self._emit("keep", f"keeping station for {duration:.0f} s: {reason}")
        self._keep = _Keep(
            origin=geo.Origin(snap.lat, snap.lon),
            reason=reason,
            until=self._now() + duration,
            keeper=StationKeeper(self.keep_params),
        )

    def _stop_commanding(self, reason: str, *, interrupt: bool = True) -> None:
        f = self._flying
        if f is not None and f.mission.state is MissionState.RUNNING:
            if interrupt:
                self._interrupt(f, reason)
            else:
                f.mission.pause()
                f.slip.reset()
        if self._keep is not None:
            log.warning("station-keeping ends: %s", reason)
            self._keep = None

    def _ours(self, mode: str | None) -> bool:
        """True for a PX4 mode the daemon put the boat in, and may end."""
        if mode == "OFFBOARD":
            return True
        f = self._flying
        return mode == "MISSION" and f is not None and f.expected_mode == "MISSION"

    def _apply(self, d: Decision, snap: VehicleState | None) -> None:
        """Carry out the policy's decision for this tick."""
        prev = self.policy_action
        self.policy_action = d.action
        if d.action != prev or (d.reason != self._last_reason and d.action >= Action.STATION_KEEP):
            self._last_reason = d.reason
            if d.action > Action.FALLBACK:
                log.warning("failsafe %s: %s", d.action.slug, d.reason)
                self._emit("failsafe", f"{d.action.slug}: {d.reason}")
            elif prev > Action.FALLBACK:
                log.info("failsafe clear")
                self._emit("failsafe", "clear")
        why = d.reason or ""
        if d.action is Action.HANDS_OFF:
            self._stop_commanding(why)
        elif d.action is Action.HOLD:
            if self.commanding:
                self._stop_commanding(why)
                self._start_job("hold", why, snap)
            elif snap is not None and self._engaging == 0 and self._ours(snap.flight_mode):
                self._start_job("hold", why, snap)
        elif d.action is Action.RTL:
            if self.commanding:
                self._stop_commanding(why)
                self._start_job("rtl", why, snap)
        elif d.action is Action.STATION_KEEP:
            f = self._flying
            if f is not None and f.mission.state is MissionState.RUNNING and snap is not None:
                self._interrupt(f, why)
                if f.expected_mode == "MISSION":
                    self._start_job("hold", why, snap)  # shadow: nothing of ours to keep with
                else:
                    self._begin_keep(snap, why)

    def _position_age(self, snap: VehicleState, mono: float) -> float:
        if not geo.valid_lat_lon(snap.lat, snap.lon):
            return math.inf
        age = mono - snap.position_t if snap.position_t else math.inf
        # A fix whose value stops changing while the boat says it moves is stale too.
        if snap.position_changed_t and snap.sog_m_s > FROZEN_MIN_SOG_M_S:
            age = max(age, mono - snap.position_changed_t)
        return age

    def _inputs(self, snap: VehicleState | None, mono: float) -> Inputs:
        f = self._flying
        depth = self._readings.latest_depth(mono) if self._readings is not None else None
        inside = None
        if self.fence is not None and snap is not None:
            inside = self.fence.contains(snap.lat, snap.lon)
        return Inputs(
            now=mono,
            commanding=self.commanding,
            engaging=self._engaging > 0,
            expected_mode=(f.expected_mode if f is not None and self._keep is None else "OFFBOARD"),
            connected=snap.connected if snap is not None else self.vehicle.connected,
            flight_mode=snap.flight_mode if snap is not None else None,
            position_age_s=self._position_age(snap, mono) if snap is not None else None,
            position_ok=snap.position_ok if snap is not None else None,
            boat_inside_fence=inside,
            operator_silent_s=None if self._operator_t is None else mono - self._operator_t,
            battery=snap.battery_remaining if snap is not None else None,
            depth_m=None if depth is None else depth.depth_m,
            instruments_reason=self.steer.instruments,
            stopping=self._stopping,
        )

    # -- helpers ----------------------------------------------------------------------------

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

    def _interrupt(self, f: _Flying, reason: str) -> None:
        """Pause the mission because it cannot go on; the policy says what the boat does."""
        if f.mission.state is MissionState.RUNNING:
            f.mission.pause()
        f.slip.reset()
        if f.interrupted is None:
            f.interrupted = reason
            log.error("mission %s paused: %s", f.mission_id, reason)
            self._emit("interrupted", reason)
        f.interrupted_evt.set()

    def _finish(self, f: _Flying, snap: VehicleState | None) -> None:
        state = f.mission.state
        log.info("mission %s %s", f.mission_id, state)
        self._emit("mission", f"mission {f.mission_id} {state}")
        self._flying = None
        self.steer.reset()
        c = self.failsafe_cfg
        if state is MissionState.DONE and f.expected_mode == "OFFBOARD":
            if c.on_mission_end == "station_keep" and snap is not None:
                self._begin_keep(snap, f"mission {f.mission_id} done")
            else:
                self._start_job("hold", "at mission end", snap)
        # An aborted mission is held by whoever aborted it; the policy backs that up
        # (OFFBOARD with nothing commanded is HOLD).
        f.ended.set()

    def _shadow_end(self, f: _Flying, progress: MissionProgress, mode: str | None) -> None:
        """PX4 holds once it has flown its own mission: near the last waypoint that is the
        end of the mission, not a pilot (shadow mode only)."""
        m = f.mission
        if (
            f.expected_mode == "MISSION"
            and mode == "HOLD"
            and m.state is MissionState.RUNNING
            and progress.final_leg
            and progress.distance_to_end_m <= SHADOW_END_FACTOR * m.acceptance_radius_m
        ):
            log.info(
                "mission %s: PX4 ended its mission %.1f m from the last waypoint",
                f.mission_id,
                progress.distance_to_end_m,
            )
            m.advance_leg()

    def _refuse(self, f: _Flying | None, why: str) -> None:
        self._refused += 1
        log.error("setpoint refused (%s): holding", why)
        self._emit("refused", why)
        if f is not None:
            self._interrupt(f, f"setpoint refused: {why}")
        self._keep = None
        self._start_job("hold", f"after a refused setpoint: {why}")

    def _checked(self, sp: SetpointInfo, origin: geo.Origin) -> SetpointInfo:
        """The setpoint moved inside the fence (by its margin) if it would leave it."""
        if self.fence is None:
            return sp
        clip = self.fence.clip(sp.lat, sp.lon, self.failsafe_cfg.fence_margin_m)
        if not clip.clipped:
            return sp
        self._clipped += 1
        self._log_every(
            "clip",
            f"setpoint {clip.moved_m:.1f} m outside the fence's margin: moved inside",
        )
        n, e = origin.to_ned(clip.lat, clip.lon)
        return SetpointInfo(n, e, clip.lat, clip.lon, sp.speed_m_s)

    async def _send(self, sp: SetpointInfo, snap: VehicleState, f: _Flying | None) -> bool:
        """Hand one setpoint to the vehicle; True when it went out."""
        if not finite_setpoint(sp):
            self._refuse(f, f"non-finite setpoint {sp}")
            return False
        try:
            await self.vehicle.send_setpoint(sp.lat, sp.lon, sp.speed_m_s)
        except ValueError as exc:
            self._refuse(f, str(exc))
            return False
        except Exception as exc:  # VehicleError and MAVSDK errors: the link's business
            self._send_errors += 1
            self._log_every("send", f"setpoint not sent: {exc}")
            return False
        self._sent += 1
        if snap.position_t:
            self._latency.append(self._now() - snap.position_t)
        return True

    async def _fly_tick(
        self, f: _Flying, snap: VehicleState, p: MissionProgress, pos: tuple[float, float]
    ) -> SetpointInfo | None:
        """Compute and send this tick's mission setpoint; None when nothing was sent."""
        if not self.vehicle.connected or not snap.connected:
            self._log_every("link", "autopilot link down: no setpoints until it returns")
            return None
        sp = self.steer.setpoint(f.mission, f.slip, p, pos, self._last_tick_dt)
        if finite_setpoint(sp):
            sp = self._checked(sp, f.mission.origin)
        return sp if await self._send(sp, snap, f) else None

    async def _keep_tick(self, snap: VehicleState, mono: float) -> SetpointInfo | None:
        """Compute and send this tick's station-keeping setpoint; None when nothing was sent."""
        k = self._keep
        assert k is not None
        if k.until is not None and mono >= k.until:
            self._keep = None
            self._emit("keep", f"station-keeping over ({k.reason}): holding")
            self._start_job("hold", f"station-keeping over ({k.reason})", snap)
            return None
        if not self.vehicle.connected or not snap.connected:
            return None
        drift = None
        if self.reactive is not None:
            pred = self.reactive.predict(0.0)
            drift = pred.drift
        try:
            pos = k.origin.to_ned(snap.lat, snap.lon)
            settled = k.keeper.settled
            r = k.keeper.update(pos, snap.sog_m_s, snap.heading_rad, drift, self._last_tick_dt)
        except ValueError as exc:
            self._refuse(None, f"station-keeping: {exc}")
            return None
        if k.keeper.settled and not settled:
            # The drift since holding counts from where the boat came to rest.
            lat0, lon0 = k.point
            self._held = _Held(lat0, lon0)
            log.info("station-keeping at %.7f, %.7f", lat0, lon0)
        lat, lon = k.origin.to_geodetic(r.target_n, r.target_e)
        sp = self._checked(SetpointInfo(r.target_n, r.target_e, lat, lon, r.speed_m_s), k.origin)
        self.steer.drift = drift
        return sp if await self._send(sp, snap, None) else None

    def _update_drift(self, snap: VehicleState | None) -> None:
        held = self._held
        if held is None or snap is None or not geo.valid_lat_lon(snap.lat, snap.lon):
            return
        n, e = geo.Origin(held.lat, held.lon).to_ned(snap.lat, snap.lon)
        self._drift_m = math.hypot(n, e)
        limit = self.failsafe_cfg.drift_alarm_m
        if self._drift_m > limit and not held.alarmed:
            held.alarmed = True
            text = f"the boat drifted {self._drift_m:.1f} m since it stopped (alarm at {limit:g} m)"
            log.error("drift alarm: %s", text)
            self._emit("alarm", text)

    async def _tick(self, now: float) -> None:
        t_unix = time.time()
        mono = self._now()
        snap = self.vehicle.snapshot()
        f = self._flying
        sample: dict[str, Any] = {"t": t_unix, "mono": mono}
        _vehicle_fields(sample, snap, mono)
        if self._readings is not None:
            _reading_fields(sample, self._readings, mono)
        progress: MissionProgress | None = None
        pos: tuple[float, float] | None = None
        if f is not None and snap is not None and f.mission.active_leg is not None:
            m = f.mission
            try:
                pos = m.origin.to_ned(snap.lat, snap.lon)
                progress = m.update(*pos)
                progress = self.steer.round_corner(m, progress, pos)
            except ValueError as exc:
                self._log_every("position", f"vehicle position unusable: {exc}")
            if progress is not None and pos is not None:
                self._progress = progress
                sample.update(n=pos[0], e=pos[1], origin=[m.origin.lat, m.origin.lon])
                if progress.leg_changed:
                    f.slip.reset()
                    if m.state is MissionState.RUNNING:
                        log.info("mission %s: leg %d", f.mission_id, progress.leg)
                        self._emit("mission", f"leg {progress.leg}")
                if m.state is MissionState.RUNNING:
                    f.track.add(t_unix, *pos, leg=progress.leg, a=progress.a, b=progress.b)
        if f is not None and progress is not None and snap is not None:
            self._observe(f, progress, snap, mono)
            self._shadow_end(f, progress, snap.flight_mode)
        if f is not None and f.mission.finished:
            self._finish(f, snap)
            f = None
        decision = self._decision = self.policy.evaluate(self._inputs(snap, mono))
        self._apply(decision, snap)
        setpoint: SetpointInfo | None = None
        self._shadow_sp = None
        f = self._flying
        if (
            f is not None
            and f.mission.state is MissionState.RUNNING
            and snap is not None
            and progress is not None
            and pos is not None
        ):
            if f.expected_mode == "MISSION":
                sp = self.steer.setpoint(f.mission, f.slip, progress, pos, self._last_tick_dt)
                self._shadow_sp = self._checked(sp, f.mission.origin)
            else:
                setpoint = await self._fly_tick(f, snap, progress, pos)
        elif self._keep is not None and snap is not None:
            setpoint = await self._keep_tick(snap, mono)
        if setpoint is not None:
            self._setpoint = setpoint
            # Only a setpoint that went out keeps the watchdog quiet: a loop that stops
            # commanding, for whatever reason, ends in HOLD.
            self.vehicle.kick()
        self._update_drift(snap)
        fl = f or self._last_flown
        sample["control_mode"] = self.steer.active if f is not None else None
        sample["force"] = self._force_dict()
        sample["setpoint"] = setpoint.as_dict() if setpoint is not None else None
        if self._shadow_sp is not None:
            sample["shadow_setpoint"] = self._shadow_sp.as_dict()
        if self._keep is not None:
            lat, lon = self._keep.point
            sample["keep"] = {"lat": lat, "lon": lon, "settled": self._keep.keeper.settled}
        if decision.action is not Action.CONTINUE:
            sample["failsafe"] = {"action": decision.action.slug, "reason": decision.reason}
        if self._drift_m is not None:
            sample["drift_since_hold_m"] = self._drift_m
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

    def _observe(self, f: _Flying, p: MissionProgress, snap: VehicleState, mono: float) -> None:
        """Show the effect model's online adaptation the drift of this tick."""
        if self.reactive is None:
            return
        m = f.mission
        steady = (
            m.state is MissionState.RUNNING
            and snap.flight_mode == f.expected_mode
            and self._keep is None
            and p.along_m >= STEADY_AFTER_M
            and abs(p.xte_m) <= STEADY_XTE_M
            and not self.steer.turning_early(m, p)
        )
        try:
            self.reactive.observe(snap, m.speed_m_s, steady=steady, now=mono)
        except Exception:
            self._log_every("adapt", "effect model adaptation failed", logging.ERROR)

    def _force_dict(self) -> dict[str, Any] | None:
        if self.reactive is None:
            return None
        try:
            return self.reactive.estimate().as_dict()
        except Exception:
            self._log_every("force", "force estimate unavailable", logging.ERROR)
            return None


def _vehicle_fields(sample: dict[str, Any], snap: VehicleState | None, mono: float) -> None:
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
        position_age_s=(mono - snap.position_t) if snap.position_t else None,
        battery=snap.battery_remaining,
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
            "port": w.port,
            "age_s": mono - w.t,
        }
    )
    d = src.latest_depth(mono)
    sample["depth_m"] = None if d is None else d.depth_m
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
                "port": ws.port,
                "age_s": mono - ws.t,
            }
        )
