"""The fixed-rate control loop: vehicle state → progress → failsafe policy → setpoint → PX4.

Scheduling is drift-free on absolute deadlines (`companiond.control.schedule`); the loop
measures its period error and its sensor-to-setpoint latency, and `status()` shows both.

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

The loop's rooms: `schedule` (deadlines, stats), `status` (what it reports), `commanding`
(what it commands), `lifecycle` (the mission flown), `executor` (carrying out the failsafe
and every stop: the one HOLD/RTL job), `keeping` (station keeping), `sender` (the one way
a setpoint reaches the vehicle), `sample` (the recorder's sample); this module composes
them and runs the tick.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from dataclasses import replace
from typing import Any

from companiond import geo
from companiond.config import CONTROL_MODES, ControlMode, FailsafeConfig
from companiond.control import sample
from companiond.control.commanding import Commanding
from companiond.control.executor import Executor
from companiond.control.failsafe import (
    FENCE_ACTION_MODES,
    Action,
    Decision,
    FailsafePolicy,
    Inputs,
)
from companiond.control.guidance import GuidanceParams
from companiond.control.keeping import StationKeeping
from companiond.control.lifecycle import Lifecycle, Where
from companiond.control.mission import Mission, MissionState
from companiond.control.ports import (
    EventCallback,
    Events,
    ReadingSource,
    SampleSink,
    TickCallback,
    VehicleLink,
)
from companiond.control.predictive import PredictiveCorrector
from companiond.control.reactive import ReactiveCorrector
from companiond.control.schedule import STATS_WINDOW, LoopStats, Scheduler, TickStats
from companiond.control.sender import SetpointSender
from companiond.control.stationkeep import KeepParams
from companiond.control.status import KeepInfo, LoopStatus
from companiond.control.steering import SetpointInfo, Steering
from companiond.control.xte import Track
from companiond.fence import Fence
from companiond.state import VehicleState

__all__ = [
    "STATS_WINDOW",
    "TURN_LAG_S",
    "TURN_RADIUS_M",
    "ControlLoop",
    "KeepInfo",
    "LoopStats",
    "LoopStatus",
    "ReadingSource",
    "SampleSink",
    "Scheduler",
    "VehicleLink",
]

log = logging.getLogger(__name__)

# Turn anticipation in reactive mode (see `Steering.turning_early`): the boat's turning
# radius at cruise (a jet-kayak at 3 m/s and ~0.5 rad/s: 6 m) and its helm lag (tuned with
# bench/tracking.py: 1.0 s overshot 45° turns by ~2 m, 1.5-2.0 s did not). 0 disables.
# These are the defaults of a bare loop: the daemon's come from `control.tuning` (the
# vehicle's RO_YAW_RATE_LIM, else the `[autopilot]` config) through `set_tuning`.
TURN_RADIUS_M = 6.0
TURN_LAG_S = 1.5
# Below this speed over ground a position that does not change is not suspicious: a boat at
# rest on a noiseless fix reports the same position.
FROZEN_MIN_SOG_M_S = 0.3
# At any speed: a fix that has not changed while the reported velocity covered this much
# (station keeping creeps at 0.1 m/s: 5 s) is frozen. Small against a GNSS fix's noise
# walk, large against the 1e-7° resolution of PX4's position.
FROZEN_MOVED_M = 0.5


def position_age(snap: VehicleState, mono: float) -> float:
    """How old the fix is for the failsafe: inf when invalid; a fix whose value stops
    changing while the boat says it moves is stale too."""
    if not geo.valid_lat_lon(snap.lat, snap.lon):
        return math.inf
    age = mono - snap.position_t if snap.position_t else math.inf
    if snap.position_changed_t and (
        snap.sog_m_s > FROZEN_MIN_SOG_M_S or snap.moved_since_change_m > FROZEN_MOVED_M
    ):
        age = max(age, mono - snap.position_changed_t)
    return age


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
        self.failsafe_cfg = c = failsafe or FailsafeConfig()
        self.policy = FailsafePolicy(c)
        self.keep_params = KeepParams(
            gain_per_s=c.station_keep_gain,
            max_speed_m_s=c.station_keep_max_speed_m_s,
            lead_m=c.station_keep_lead_m,
        )
        self._readings = readings
        self._recorder = recorder
        self._clock = clock
        self._sleep = sleep or asyncio.sleep
        self.events = Events()
        self.steer = Steering(
            mode=mode,
            guidance=self.guidance,
            reactive=reactive,
            predictive=predictive,
            turn_radius_m=turn_radius_m,
            turn_lag_s=turn_lag_s,
            emit=self.events.emit,
        )
        self.cmd = Commanding()
        self._stats = TickStats(rate_hz)
        self.executor = Executor(
            vehicle=vehicle,
            cmd=self.cmd,
            cfg=c,
            keep_params=self.keep_params,
            events=self.events,
            now=self._now,
            sleep=self._sleep,
        )
        self.sender = SetpointSender(
            vehicle=vehicle,
            fence=fence,
            cfg=c,
            stats=self._stats,
            events=self.events,
            now=self._now,
            on_refuse=self.executor.refused,
        )
        self.keeping = StationKeeping(
            vehicle=vehicle,
            cmd=self.cmd,
            executor=self.executor,
            sender=self.sender,
            steer=self.steer,
            reactive=reactive,
        )
        self.life = Lifecycle(
            vehicle=vehicle,
            cmd=self.cmd,
            executor=self.executor,
            sender=self.sender,
            steer=self.steer,
            policy=self.policy,
            reactive=reactive,
            events=self.events,
            guidance=lambda: self.guidance,
        )
        self._decision: Decision = self.policy.last
        self._operator_t: float | None = None
        self._stopping = False
        self._setpoint: SetpointInfo | None = None
        self._sched: Scheduler | None = None
        self._last_tick_dt = self.period_s
        self._tick_cbs: list[TickCallback] = []

    @property
    def fence(self) -> Fence | None:
        """The fence setpoints are kept inside (and the boat is checked against)."""
        return self.sender.fence

    @fence.setter
    def fence(self, fence: Fence | None) -> None:
        self.sender.fence = fence

    @property
    def policy_action(self) -> Action:
        """The action the executor carried out on the last tick."""
        return self.executor.policy_action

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
            self.events.emit("mode", f"control mode {self.steer.mode} -> {mode}")
            self.steer.mode = mode
            if self.cmd.flying is not None:
                self.cmd.flying.slip.reset()

    def set_tuning(
        self,
        *,
        decel_m_s2: float,
        brake_margin_m: float,
        turn_radius_m: float,
        turn_lag_s: float,
        yaw_rate_rad_s: float | None = None,
    ) -> None:
        """The autopilot constants guidance shares with PX4 (`control.tuning`), live; without
        `yaw_rate_rad_s` the corners take it as the mission's cruise over the radius."""
        ok = yaw_rate_rad_s is not None and math.isfinite(yaw_rate_rad_s) and yaw_rate_rad_s > 0
        self.steer.yaw_rate_max_rad_s = yaw_rate_rad_s if ok else None
        self.guidance = replace(
            self.guidance, autopilot_decel_m_s2=decel_m_s2, brake_margin_m=brake_margin_m
        )
        self.steer.guidance = self.guidance
        self.turn_radius_m = self.steer.turn_radius_m = turn_radius_m
        self.turn_lag_s = self.steer.turn_lag_s = turn_lag_s

    def on_event(self, cb: EventCallback) -> None:
        """Call ``cb(kind, text)`` for fallback/mode/mission/refused/interrupted/failsafe/
        keep/alarm events."""
        self.events.callbacks.append(cb)

    def on_tick(self, cb: TickCallback) -> None:
        """Call ``cb()`` after every tick (a liveness signal, e.g. systemd's WATCHDOG=1)."""
        self._tick_cbs.append(cb)

    def attach(self, mission: Mission, mission_id: str, *, px4_flies: bool = False) -> None:
        """Fly `mission` (already started, vehicle already in OFFBOARD) from the next tick.

        With `px4_flies` PX4 flies it in MISSION mode (shadow): the loop only watches.
        """
        self.life.attach(mission, mission_id, px4_flies=px4_flies)
        self._operator_t = self._now()
        log.info("flying mission %s: %d legs", mission_id, len(mission.legs))

    def notify_resumed(self) -> None:
        """The mission was resumed (vehicle back in OFFBOARD): clear the interruption."""
        self.life.notify_resumed()

    @asynccontextmanager
    async def engaging(self) -> AsyncIterator[None]:
        """While a start or resume enters OFFBOARD: the mode change is expected, not a pilot."""
        self.cmd.engaging += 1
        self.vehicle.set_engaging(True)
        try:
            yield
        finally:
            self.cmd.engaging -= 1
            self.vehicle.set_engaging(self.cmd.engaging > 0)

    def note_operator(self) -> None:
        """The operator was heard from (any command): resets the operator-silence timer."""
        self._operator_t = self._now()

    def set_stopping(self) -> None:
        """The daemon is stopping: the policy holds."""
        self._stopping = True

    def pause_mission(self, reason: str, *, keep: bool = True) -> None:
        """Pause the running mission (a command) and keep station, or only stop commanding."""
        self.life.pause()
        if keep:
            self.keep_station(reason)

    def keep_station(self, reason: str, *, duration_s: float | None = None) -> bool:
        """Keep station where the boat is now, for `duration_s` (default: the config's).

        False when there is no position to keep (nothing is commanded then).
        """
        snap = self.vehicle.snapshot()
        if snap is None or not geo.valid_lat_lon(snap.lat, snap.lon):
            return False
        self.executor.begin_keep(snap, reason, duration_s)
        return True

    def stop_commanding(self, reason: str) -> None:
        """Send nothing more (the caller holds): pauses a running mission, ends keeping."""
        self.executor.stop_commanding(reason, interrupt=False)

    def hold_now(self, reason: str) -> Awaitable[None]:
        """Stop commanding and HOLD through the executor's one job, sent before this returns
        (an operator's stop, SIGTERM); await it: it raises the first attempt's error."""
        running = self.cmd.running
        self.executor.stop_commanding(reason, interrupt=False)
        return self.executor.hold_now(reason, was_running=running)

    def mark_aborted(self, mission: Mission, how: str) -> None:
        """`mission` was aborted by `how`: the state says that, not an older interruption."""
        f = self.cmd.flying or self.cmd.last_flown
        if f is not None and f.mission is mission:
            f.interrupted = how

    async def settle(self) -> None:
        """End a pending HOLD/RTL job and wait until it has let go (before a new start)."""
        await self.executor.settle()

    @property
    def mission(self) -> Mission | None:
        """The attached mission, if any."""
        f = self.cmd.flying
        return f.mission if f is not None else None

    @property
    def track(self) -> Track | None:
        """The live track of the current (or last) mission, for evaluation."""
        f = self.cmd.flying or self.cmd.last_flown
        return f.track if f is not None else None

    @property
    def commanding(self) -> bool:
        """True while the loop flies a mission or keeps station (it sends, or watches PX4)."""
        return self.cmd.running

    async def wait_ended(self, *, or_interrupted: bool = False) -> MissionState | None:
        """Wait until the mission is done or aborted (or until the loop paused it by itself,
        if asked); return its state. None with no mission."""
        return await self.life.wait_ended(or_interrupted=or_interrupted)

    # -- status -----------------------------------------------------------------------------

    @property
    def ticks(self) -> int:
        """Ticks run so far (cheap; `stats()` computes percentiles)."""
        return self._stats.ticks

    def stats(self) -> LoopStats:
        """Jitter, latency and counters."""
        return self._stats.snapshot(self._sched)

    def reset_stats(self) -> None:
        """Forget the jitter and latency samples (e.g. after a warm-up)."""
        self._stats.reset()

    def status(self, *, stats: bool = True) -> LoopStatus:
        """The loop's state for telemetry, the state topic and the logs; `stats=False` leaves
        out the jitter and latency statistics (percentiles over the whole window)."""
        cmd = self.cmd
        f = cmd.flying or cmd.last_flown
        p = self.life.progress
        running = f is not None and f.mission.active_leg is not None
        held = cmd.held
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
            setpoint=self._setpoint if (running or cmd.keep is not None) else None,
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
            keeping=self.keeping.info(self._now()),
            holding=self.executor.holding,
            held_at=None if held is None else (held.lat, held.lon),
            drift_since_hold_m=cmd.drift_m,
            drift_alarm=held is not None and held.alarmed,
            shadow_setpoint=self.life.shadow_sp if running else None,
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
        st = self._stats
        prev_wake: float | None = None
        log.info("control loop running at %.1f Hz", self.rate_hz)
        try:
            while True:
                delay = sched.deadline - self._now()
                if delay > 0:
                    await self._sleep(delay)
                wake = self._now()
                st.lateness.append(max(0.0, wake - sched.deadline))
                if prev_wake is not None:
                    st.periods.append(abs((wake - prev_wake) - self.period_s))
                    self._last_tick_dt = wake - prev_wake
                prev_wake = wake
                await self._tick(wake)
                if sched.advance(self._now()):
                    # The next tick follows a gap: its interval is not a period.
                    prev_wake = None
                    self.events.log_every("missed", "control loop overran: ticks skipped")
        finally:
            self.executor.cancel_job()

    async def _tick(self, now: float) -> None:
        """One tick: observe, track the mission, decide, carry it out, command, record."""
        t_unix = time.time()
        mono = self._now()
        snap = self.vehicle.snapshot()
        rec = sample.begin(t_unix, mono, snap, self._readings)
        where = self.life.track(snap, t_unix, mono)
        decision = self._decision = self.policy.evaluate(self._inputs(snap, mono))
        self.executor.apply(decision, snap)
        setpoint = await self._command(snap, mono, where)
        self.executor.update_drift(snap)
        self._record(rec, where, setpoint, decision)
        self._ticked(mono)

    async def _command(
        self, snap: VehicleState | None, mono: float, where: Where | None
    ) -> SetpointInfo | None:
        """Send this tick's setpoint (mission or station keeping); None when none went out."""
        setpoint: SetpointInfo | None = None
        self.life.shadow_sp = None
        f = self.cmd.flying
        running = f is not None and f.mission.state is MissionState.RUNNING
        if running and snap is not None and where is not None:
            setpoint = await self.life.fly(snap, where, self._last_tick_dt)
        elif self.cmd.keep is not None and snap is not None:
            setpoint = await self.keeping.tick(snap, mono, self._last_tick_dt)
        if setpoint is not None:
            self._setpoint = setpoint
            # Only a setpoint that went out keeps the watchdog quiet: a loop that stops
            # commanding, for whatever reason, ends in HOLD.
            self.vehicle.kick()
        return setpoint

    def _record(
        self,
        rec: dict[str, Any],
        where: Where | None,
        setpoint: SetpointInfo | None,
        decision: Decision,
    ) -> None:
        sample.complete(
            rec,
            cmd=self.cmd,
            where=where,
            control_mode=self.steer.active,
            force=sample.force_dict(self.reactive, self.events),
            setpoint=setpoint,
            shadow_sp=self.life.shadow_sp,
            decision=decision,
        )
        if self._recorder is not None:
            self._recorder.write(rec)

    def _ticked(self, mono: float) -> None:
        self._stats.ticks += 1
        self._stats.last_tick = mono
        for cb in self._tick_cbs:
            try:
                cb()
            except Exception:
                log.exception("tick callback %r failed", cb)

    # -- the policy's inputs ------------------------------------------------------------------

    def _position_age(self, snap: VehicleState, mono: float) -> float:
        return position_age(snap, mono)

    def position_problem(self, snap: VehicleState | None) -> str | None:
        """Why the vehicle's position cannot be flown on now (None when it can): the same
        test the failsafe's position_stale and position_unhealthy make, for the operator's
        commands (start, resume, hold) that would otherwise act on a stale fix."""
        if snap is None:
            return "no position from the vehicle"
        age = position_age(snap, self._now())
        limit = self.failsafe_cfg.max_position_age_s
        if not math.isfinite(age) or age > limit:
            return f"the position is {age:.1f} s old (limit {limit:g} s)"
        if snap.position_ok is False:
            return "PX4 reports its global position unhealthy"
        return None

    def _inputs(self, snap: VehicleState | None, mono: float) -> Inputs:
        f = self.cmd.flying
        depth = self._readings.latest_depth(mono) if self._readings is not None else None
        inside = edge = None
        if self.fence is not None and snap is not None:
            inside = self.fence.contains(snap.lat, snap.lon)
            # Only read where PX4's geofence may have acted: not a distance every tick.
            fence_mode = snap.flight_mode in FENCE_ACTION_MODES
            if fence_mode and geo.valid_lat_lon(snap.lat, snap.lon):
                edge = self.fence.depth_m(snap.lat, snap.lon)
        return Inputs(
            now=mono,
            commanding=self.commanding,
            engaging=self.cmd.engaging > 0,
            expected_mode=(
                f.expected_mode if f is not None and self.cmd.keep is None else "OFFBOARD"
            ),
            connected=snap.connected if snap is not None else self.vehicle.connected,
            flight_mode=snap.flight_mode if snap is not None else None,
            position_age_s=self._position_age(snap, mono) if snap is not None else None,
            position_ok=snap.position_ok if snap is not None else None,
            gnss_fix_type=snap.gnss_fix_type if snap is not None else None,
            gnss_satellites=snap.gnss_satellites if snap is not None else None,
            gnss_eph_m=snap.gnss_eph_m if snap is not None else None,
            boat_inside_fence=inside,
            fence_edge_m=edge,
            operator_silent_s=None if self._operator_t is None else mono - self._operator_t,
            battery=snap.battery_remaining if snap is not None else None,
            battery_age_s=(
                None if snap is None or snap.battery_t is None else mono - snap.battery_t
            ),
            depth_m=None if depth is None else depth.depth_m,
            instruments_reason=self.steer.instruments,
            stopping=self._stopping,
            stop_pending=self.executor.stop_pending(mono),
        )
