"""Flight: the vehicle, the instruments, the force estimate, the recorder and the control loop.

`Flight` supervises everything that flies a mission, in ONE `asyncio.TaskGroup`: the
instruments (`SensorHub.run`), the recorder's flush task and the control loop run as its
tasks; the `Vehicle` link (with its own telemetry tasks and watchdog thread) is entered
before them and left after them. Leaving `Flight` — normally, by an exception or by
cancellation — stops the loop first, then leaves the vehicle (which puts the boat in HOLD if
it was in OFFBOARD), then flushes and closes the recorder. If one of the tasks fails, the
TaskGroup cancels the code inside ``async with Flight(...)`` and the error comes out of it.

Commands (`start_mission`, `pause`, `resume`, `abort`, `set_control_mode`) are serialised
by a lock; `snapshot()` is a cheap, typed picture of everything for telemetry and state.
Flight knows nothing of MQTT: the daemon builds on it.

Offboard protocol: a mission starts with one setpoint sent, then OFFBOARD (PX4 requires
setpoints before the switch), and only then does the loop take over. If the vehicle leaves
OFFBOARD by itself (PX4's link-loss failsafe, the vehicle watchdog, an operator), the loop
pauses the mission and says why; `resume()` re-enters OFFBOARD. Nothing is resumed
automatically: a human or the mission logic decides.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Self

from companiond import geo
from companiond.boat.missionstate import MissionStore
from companiond.boat.recorder import Recorder, RecorderStats
from companiond.config import CONTROL_MODES, ControlMode, Settings
from companiond.control.adaptive import AdaptiveEffectModel, AdaptiveParams
from companiond.control.effect import DefaultEffectModel, EffectModel, EffectModelError
from companiond.control.failsafe import PILOT_MODES, Decision
from companiond.control.forces import ForceEstimate, ForceEstimator, ForceParams
from companiond.control.guidance import GuidanceParams
from companiond.control.loop import ControlLoop, KeepInfo, LoopStats
from companiond.control.mission import Mission, MissionError, MissionState, Waypoint
from companiond.control.predictive import PredictiveCorrector
from companiond.control.reactive import ReactiveCorrector
from companiond.control.steering import SetpointInfo
from companiond.control.tuning import PX4_PARAMS, Tuning, resolve_tuning
from companiond.control.wheelscale import WheelScaleParams
from companiond.control.xte import Evaluation
from companiond.fence import Fence, build_fence
from companiond.sensors.hub import SensorHub
from companiond.sensors.source import PortCounters
from companiond.state import VehicleState
from companiond.vehicle import Vehicle, VehicleError

log = logging.getLogger(__name__)

EventCallback = Callable[[str, str], None]
_ids = itertools.count(1)


def guidance_params(settings: Settings, **overrides: Any) -> GuidanceParams:
    """Guidance parameters from `[control]` and `[autopilot]`, with keyword overrides."""
    c = settings.control
    base: dict[str, Any] = {
        "lookahead_m": c.lookahead_m,
        "max_offset_m": c.max_offset_m,
        "min_speed_m_s": c.min_speed_m_s,
        "max_speed_m_s": c.max_speed_m_s,
        "autopilot_decel_m_s2": settings.autopilot.decel_m_s2,
        "brake_margin_m": settings.autopilot.brake_margin_m,
    }
    base.update(overrides)
    return GuidanceParams(**base)


# Snapshots (telemetry at 5 Hz, the state) describe the effect model at most this often.
MODEL_INFO_S = 1.0


@dataclass(frozen=True, slots=True)
class FlightSnapshot:
    """Everything telemetry and the state topic need, at one moment."""

    t: float  # Unix seconds
    vehicle: VehicleState | None
    connected: bool
    watchdog_tripped: bool
    control_mode: str  # requested
    control_mode_active: str | None  # what flies this tick (None with no mission)
    fallback_reason: str | None
    note: str | None
    mission: dict[str, Any] | None  # Mission.as_dict() of the current or last mission
    mission_id: str | None
    mission_state: str | None
    interrupted: str | None  # why the mission paused by itself
    leg: int | None
    xte_m: float | None
    setpoint: SetpointInfo | None
    force: ForceEstimate | None
    drift: tuple[float, float] | None
    effect_model: dict[str, Any]
    sensors: dict[str, PortCounters]
    sensor_status: dict[str, str]
    loop: LoopStats | None  # None when the snapshot was taken without loop statistics
    recorder: RecorderStats | None
    failsafe: Decision | None = None
    keeping: KeepInfo | None = None
    holding: str | None = None
    held_at: tuple[float, float] | None = None
    drift_since_hold_m: float | None = None
    drift_alarm: bool = False
    resumable: dict[str, Any] | None = None  # a mission a restarted daemon may resume
    shadow_setpoint: SetpointInfo | None = None
    tuning: Tuning | None = None  # the autopilot constants guidance flies with

    def failsafe_dict(self) -> dict[str, Any]:
        """The safety part: the active failsafe, station-keeping, HOLD and the drift."""
        d = self.failsafe
        return {
            "action": d.action.slug if d is not None else "continue",
            "reason": d.reason if d is not None else None,
            "conditions": [c.as_dict() for c in d.conditions] if d is not None else [],
            "keeping": None if self.keeping is None else self.keeping.as_dict(),
            "holding": self.holding,
            "held_at": None if self.held_at is None else list(self.held_at),
            "drift_since_hold_m": self.drift_since_hold_m,
            "drift_alarm": self.drift_alarm,
        }

    def as_dict(self) -> dict[str, Any]:
        """A JSON-ready dict; its top-level keys follow the MQTT telemetry contract."""
        return {
            **self.summary(),
            "sensors": {k: c.as_dict() for k, c in self.sensors.items()},
            "loop": None if self.loop is None else self.loop.as_dict(),
            "recorder": None if self.recorder is None else self.recorder.as_dict(),
        }

    def summary(self) -> dict[str, Any]:
        """`as_dict()` without the sensor counters and the loop and recorder statistics: what
        telemetry reads, five times a second."""
        v = self.vehicle
        f = self.force
        wind = None
        if f is not None and f.wind_valid and f.wind_speed_m_s is not None:
            wind = {"speed_m_s": f.wind_speed_m_s, "from_deg": f.wind_from_deg}
        current = None
        if f is not None and f.current_valid and f.current_speed_m_s is not None:
            current = {
                "speed_m_s": f.current_speed_m_s,
                "to_deg": f.current_to_deg,
                "partial": f.current_partial,
            }
        return {
            "t": self.t,
            "lat": v.lat if v else None,
            "lon": v.lon if v else None,
            "heading_deg": geo.heading_deg(v.heading_rad) if v else None,
            "sog_m_s": v.sog_m_s if v else None,
            "cog_deg": (
                geo.heading_deg(geo.bearing_of(v.v_north_m_s, v.v_east_m_s))
                if v and v.sog_m_s > 0.05
                else None
            ),
            "armed": v.armed if v else None,
            "flight_mode": v.flight_mode if v else None,
            "battery": v.battery_remaining if v else None,
            "connected": self.connected,
            "watchdog_tripped": self.watchdog_tripped,
            "control_mode": self.control_mode_active or self.control_mode,
            "control_mode_requested": self.control_mode,
            "fallback_reason": self.fallback_reason,
            "note": self.note,
            "wind": wind,
            "current": current,
            "setpoint": (
                None
                if self.setpoint is None
                else {
                    "lat": self.setpoint.lat,
                    "lon": self.setpoint.lon,
                    "speed_m_s": self.setpoint.speed_m_s,
                }
            ),
            "leg": self.leg,
            "xte_m": self.xte_m,
            "mission_id": self.mission_id,
            "mission_state": self.mission_state,
            "interrupted": self.interrupted,
            "drift": None if self.drift is None else list(self.drift),
            "effect_model": self.effect_model,
            "sensor_status": self.sensor_status,
            "failsafe": self.failsafe_dict(),
            "resumable": self.resumable,
            "shadow_setpoint": (
                None
                if self.shadow_setpoint is None
                else {"lat": self.shadow_setpoint.lat, "lon": self.shadow_setpoint.lon}
            ),
            "autopilot_tuning": None if self.tuning is None else self.tuning.as_dict(),
        }


def _load_model(settings: Settings) -> tuple[EffectModel, str | None]:
    """The configured model (or the default), wrapped in the online adaptation when on."""
    base, error = _load_base_model(settings)
    a = settings.adaptive
    if not a.enabled:
        return base, error
    return AdaptiveEffectModel(base, AdaptiveParams(**a.model_dump())), error


def _default_model(settings: Settings) -> DefaultEffectModel:
    c = settings.control
    return DefaultEffectModel(c.leeway_coeff, c.apparent_leeway_s_m)


def _load_base_model(settings: Settings) -> tuple[EffectModel, str | None]:
    path = settings.control.effect_model
    if path is None:
        return _default_model(settings), None
    from companiond.control.effect import load_effect_model

    try:
        return load_effect_model(path), None
    except EffectModelError as exc:
        # A bad model file must not ground the boat: fly the physical default, say so loudly.
        log.error("effect model %s refused (%s); flying the default model", path, exc)  # noqa: TRY400
        return _default_model(settings), str(exc)


class Flight:
    """Supervises Vehicle + SensorHub + force estimate + Recorder + ControlLoop.

    `effect_model` given flies as it is (no adaptation wrapped around it); by default the
    configured model flies inside the online adaptation (`[adaptive]`). The autopilot
    constants come from `[autopilot]` until the vehicle's parameters are read (just after
    connecting, beside the start); `turn_radius_m` / `turn_lag_s` given override both.
    """

    def __init__(
        self,
        settings: Settings,
        *,
        effect_model: EffectModel | None = None,
        guidance: GuidanceParams | None = None,
        vehicle: Vehicle | None = None,
        hub: SensorHub | None = None,
        turn_radius_m: float | None = None,
        turn_lag_s: float | None = None,
    ) -> None:
        self.settings = settings
        c = settings.control
        self.tuning = resolve_tuning(settings.autopilot, c.cruise_speed_m_s)
        self._turn_override = (turn_radius_m, turn_lag_s)
        if effect_model is not None:
            self._model, self._model_error = effect_model, None
        else:
            self._model, self._model_error = _load_model(settings)
        self.vehicle = vehicle or Vehicle(settings.vehicle, rate_hz=c.rate_hz)
        self.hub = hub or SensorHub(settings.sensors)
        self.reactive = ReactiveCorrector(
            ForceEstimator(
                ForceParams(
                    tau_s=c.force_tau_s,
                    wind_tau_s=c.wind_tau_s,
                    true_wind_reference=c.true_wind_reference,
                ),
                settings.calibration,
                WheelScaleParams(**settings.wheel_scale.model_dump()),
            ),
            self._model,
            vehicle_state=self.vehicle.snapshot,
        )
        self.hub.add_listener(self.reactive.on_reading)
        # A bad map is logged here and flies reactive, saying why; it never stops the start.
        self.predictive = PredictiveCorrector.from_file(self.reactive, c.forcemap)
        r = settings.recorder
        self.recorder: Recorder | None = (
            Recorder(
                r.dir,
                rotate_bytes=r.rotate_bytes,
                flush_interval_s=r.flush_interval_s,
                metadata={
                    "rate_hz": c.rate_hz,
                    "vehicle": settings.vehicle.connection,
                    "sensors": [s.name for s in settings.sensors],
                    # The corrections the estimate applied; the samples' readings are raw.
                    "calibration": {k: v.model_dump() for k, v in settings.calibration.items()},
                    # What `evaluate.audit_setpoints` checks every setpoint against.
                    "fence": [list(v) for v in settings.mission.geofence] or None,
                    "max_position_age_s": settings.failsafe.max_position_age_s,
                },
            )
            if r.enabled
            else None
        )
        self.fence: Fence | None = build_fence(settings.mission.geofence)
        self.loop = ControlLoop(
            self.vehicle,
            rate_hz=c.rate_hz,
            mode=c.mode,
            guidance=guidance or guidance_params(settings),
            reactive=self.reactive,
            predictive=self.predictive,
            readings=self.hub,
            recorder=self.recorder,
            failsafe=settings.failsafe,
            fence=self.fence,
            turn_radius_m=self.tuning.turn_radius_m if turn_radius_m is None else turn_radius_m,
            turn_lag_s=self.tuning.turn_lag_s if turn_lag_s is None else turn_lag_s,
        )
        self._lock = asyncio.Lock()
        # The effect model's description for snapshots, and when it was taken (monotonic).
        self._model_info: dict[str, Any] | None = None
        self._model_info_t = -math.inf
        self._stack: contextlib.AsyncExitStack | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._mission: Mission | None = None
        self._mission_id: str | None = None
        self._px4_flies = False  # the mission is flown by PX4 in MISSION mode (shadow)
        self._starting: asyncio.Task[Any] | None = None  # a start in progress, to pre-empt
        self._event_cbs: list[EventCallback] = []
        self.store = MissionStore(settings.mission_state_file)
        # A mission a previous run left running or paused: reported, resumed only on command.
        self.resumable: dict[str, Any] | None = self.store.load()
        if self.resumable is not None:
            log.warning(
                "mission %s was %s on leg %d when the daemon stopped: send mission.resume to "
                "fly on, or mission.abort to forget it",
                self.resumable["id"],
                self.resumable["state"],
                self.resumable["leg"],
            )
        self.vehicle.on_event(self._relay)
        self.loop.on_event(self._relay)
        self.loop.on_event(self._persist_on)

    # -- life cycle -------------------------------------------------------------------------

    async def __aenter__(self) -> Self:
        """Connect the vehicle, then start the instruments, the recorder and the loop."""
        stack = contextlib.AsyncExitStack()
        await stack.__aenter__()
        try:
            if self.recorder is not None:
                # Registered first, so it closes last: every sample the loop queued, up to
                # the loop's stop just before the vehicle's exit HOLD, is written.
                stack.push_async_callback(self.recorder.close)
            await stack.enter_async_context(self.vehicle)
            tg = await stack.enter_async_context(asyncio.TaskGroup())
            stack.push_async_callback(self._stop_tasks)
            self._tasks = [tg.create_task(self.hub.run(), name="flight sensors")]
            if self.recorder is not None:
                self._tasks.append(tg.create_task(self.recorder.run(), name="flight recorder"))
            self._tasks.append(tg.create_task(self.loop.run(), name="flight loop"))
            if self.fence is not None and self.settings.failsafe.upload_fence:
                self._tasks.append(tg.create_task(self._upload_fence(), name="flight fence"))
            if self.settings.autopilot.read_params:
                self._tasks.append(tg.create_task(self._read_tuning(), name="flight tuning"))
        except BaseException:
            await stack.aclose()
            raise
        self._stack = stack
        log.info(
            "flight ready: control %s at %.0f Hz, model %s, recorder %s",
            self.loop.mode,
            self.loop.rate_hz,
            self._model.name,
            self.recorder.directory if self.recorder is not None else "off",
        )
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> bool | None:
        """Stop the loop, leave the vehicle in HOLD, flush the recorder."""
        stack, self._stack = self._stack, None
        if stack is None:
            return None
        if isinstance(exc, Exception):
            # The body's own error (a refused mission, say) comes out as it is, not wrapped
            # in the TaskGroup's ExceptionGroup: the tasks are stopped first, so a clean exit
            # of the group is the truth about them.
            await stack.__aexit__(None, None, None)
            return None
        return await stack.__aexit__(exc_type, exc, tb)

    async def _read_tuning(self) -> None:
        """Read PX4's tuning parameters and fly with them; on silence, keep the config's."""
        a = self.settings.autopilot
        try:
            reading = await self.vehicle.read_params(PX4_PARAMS, timeout_s=a.param_timeout_s)
            self.tuning = resolve_tuning(
                a, self.settings.control.cruise_speed_m_s, reading.values, reading.errors
            )
        except Exception:
            # The config's constants fly already; a failure here must not stop the flight.
            log.exception("reading the autopilot's parameters failed: flying the config's")
            return
        self.apply_tuning(self.tuning)
        for m in self.tuning.mismatches:
            self._relay("tuning", m)
        log.info(
            "autopilot tuning: decel %.2f m/s² (%s), turn radius %.1f m (%s)",
            self.tuning.decel_m_s2,
            self.tuning.sources["decel_m_s2"],
            self.loop.turn_radius_m,
            self.tuning.sources["turn_radius_m"],
        )

    def apply_tuning(self, tuning: Tuning) -> None:
        """Fly with `tuning` from the next tick (the turn overrides given still win)."""
        radius, lag = self._turn_override
        self.loop.set_tuning(
            decel_m_s2=tuning.decel_m_s2,
            brake_margin_m=tuning.brake_margin_m,
            turn_radius_m=tuning.turn_radius_m if radius is None else radius,
            turn_lag_s=tuning.turn_lag_s if lag is None else lag,
        )

    async def _upload_fence(self) -> None:
        """Give PX4 the fence as its own second line; the daemon's own fence works without."""
        assert self.fence is not None
        try:
            await self.vehicle.upload_geofence(self.fence.vertices)
        except VehicleError as exc:
            log.warning("geofence not uploaded to PX4 (%s); the daemon's own fence holds", exc)

    async def _stop_tasks(self) -> None:
        # The loop goes first so no setpoint follows the HOLD that the vehicle's exit sends.
        for task in reversed(self._tasks):
            task.cancel()

    # -- events -----------------------------------------------------------------------------

    def on_event(self, cb: EventCallback) -> None:
        """Call ``cb(kind, text)`` for vehicle events (link_lost, link_restored, watchdog,
        mode) and loop events (fallback, mode, mission, refused, interrupted)."""
        self._event_cbs.append(cb)

    def on_tick(self, cb: Callable[[], None]) -> None:
        """Call ``cb()`` after every control-loop tick (liveness, e.g. systemd WATCHDOG=1)."""
        self.loop.on_tick(cb)

    def _relay(self, kind: str, text: str) -> None:
        for cb in list(self._event_cbs):
            try:
                cb(kind, text)
            except Exception:
                log.exception("flight event callback %r failed", cb)

    def _persist_on(self, kind: str, _text: str) -> None:
        if kind in ("mission", "interrupted", "failsafe"):
            self._persist()

    def _persist(self) -> None:
        """Keep the mission's state and leg on disk (or forget it once it ended)."""
        m, mid = self._mission, self._mission_id
        if m is None or mid is None:
            return
        if m.finished:
            self.store.clear()
            return
        self.store.save(
            {
                "id": mid,
                "state": str(m.state),
                "leg": m.active_leg if m.active_leg is not None else 0,
                "waypoints": [[w.lat, w.lon] for w in m.waypoints],
                "speed_m_s": m.speed_m_s,
                "control": self.loop.mode,
                "interrupted": self.loop.status(stats=False).interrupted,
                "t": time.time(),
            }
        )

    # -- missions ---------------------------------------------------------------------------

    def build_mission(
        self,
        waypoints: Sequence[tuple[float, float]] | Sequence[Waypoint],
        *,
        speed_m_s: float | None = None,
    ) -> Mission:
        """A validated mission under this configuration's limits; raises MissionError."""
        s = self.settings
        speed = s.control.cruise_speed_m_s if speed_m_s is None else speed_m_s
        if not (
            isinstance(speed, int | float)
            and math.isfinite(speed)
            and s.control.min_speed_m_s <= speed <= s.control.max_speed_m_s
        ):
            raise MissionError(
                "invalid_speed",
                f"speed {speed} m/s is outside [{s.control.min_speed_m_s}, "
                f"{s.control.max_speed_m_s}] m/s",
            )
        return Mission.from_waypoints(
            waypoints,
            speed_m_s=float(speed),
            max_waypoints=s.mission.max_waypoints,
            min_leg_m=s.mission.min_leg_m,
            geofence=s.mission.geofence,
            acceptance_radius_m=s.control.acceptance_radius_m,
            max_leg_m=s.mission.max_leg_m,
            max_total_m=s.mission.max_total_m,
            pass_distance_m=s.mission.pass_distance_m,
            min_turn_radius_m=s.mission.min_turn_radius_m,
        )

    def _require_started(self) -> None:
        if self._stack is None:
            raise RuntimeError("Flight is not running: use `async with Flight(settings)`")

    async def _engage(self, mission: Mission) -> None:
        """Send the active leg's end as the first setpoint, then enter OFFBOARD."""
        v = self.vehicle
        leg = mission.active_leg if mission.active_leg is not None else 0
        wp = mission.waypoints[leg + 1]
        async with self.loop.engaging():
            await v.send_setpoint(wp.lat, wp.lon, mission.speed_m_s)
            await v.start_offboard()

    @property
    def starting(self) -> bool:
        """True while a mission start is arming or entering OFFBOARD."""
        return self._starting is not None and not self._starting.done()

    async def _preempt(self) -> bool:
        """Cancel a mission start still arming or engaging: abort, pause and hold go first.

        True when a start was cancelled (its mission is then aborted and the boat held).
        """
        task = self._starting
        if task is None or task.done() or task is asyncio.current_task():
            return False
        log.warning("a mission start is in progress: pre-empting it")
        task.cancel()
        await asyncio.wait({task})
        return True

    def _check_takeover(self, snap: VehicleState, force: bool, what: str) -> None:
        """Refuse to take the boat from a pilot unless told to (`force`)."""
        if snap.flight_mode in PILOT_MODES and not force:
            raise MissionError(
                "pilot_in_control",
                f"PX4 is in {snap.flight_mode}: a pilot (or PX4 itself) has the boat; "
                f'{what} with "force": true to take it',
            )

    def _check_run_in(self, snap: VehicleState, mission: Mission) -> None:
        """The first waypoint must be near the boat, and the run to it stay in the fence."""
        limit = self.settings.mission.max_start_distance_m
        away = mission.start_distance_m(*mission.origin.to_ned(snap.lat, snap.lon))
        if away > limit:
            raise MissionError(
                "start_too_far",
                f"waypoint 0 is {away / 1000:.3f} km from the boat; the maximum is "
                f"{limit / 1000:g} km (mission.max_start_distance_m)",
            )
        if self.fence is None:
            return
        wp0 = mission.waypoints[0]
        if not self.fence.contains(snap.lat, snap.lon):
            raise MissionError("outside_geofence", "the boat itself is outside the geofence")
        if not self.fence.covers_segment((snap.lat, snap.lon), (wp0.lat, wp0.lon)):
            raise MissionError(
                "outside_geofence", "the run-in from the boat to waypoint 0 leaves the geofence"
            )

    async def start_mission(
        self, mission: Mission, control_mode: ControlMode | None = None, *, force: bool = False
    ) -> str:
        """Arm if needed, enter OFFBOARD (or PX4 MISSION, in shadow) and fly `mission`.

        Raises MissionError("busy") when a mission is running or paused, ("pilot_in_control")
        when a pilot has the boat and `force` is not given, ("arming_disabled") when the boat
        is disarmed and remote arming is off, ("outside_geofence") for a run-in that leaves
        the fence; VehicleError when the vehicle is not ready or refuses: the mission is then
        aborted and the boat holds. A pause, abort or hold pre-empts a start in progress.
        """
        self._require_started()
        self._starting = asyncio.current_task()
        try:
            return await self._start_mission(mission, control_mode, force)
        finally:
            self._starting = None

    async def _start_mission(
        self, mission: Mission, control_mode: ControlMode | None, force: bool
    ) -> str:
        async with self._lock:
            current = self._mission
            if current is not None and not current.finished:
                raise MissionError(
                    "busy",
                    f"mission {self.loop.status(stats=False).mission_id} is {current.state}; "
                    "abort it",
                )
            if mission.state is not MissionState.IDLE:
                raise MissionError("invalid_state", f"the mission is {mission.state}, not idle")
            v = self.vehicle
            if not v.connected:
                raise VehicleError("cannot start a mission: the autopilot link is down")
            await v.wait_healthy()
            snap = v.snapshot()
            if snap is None:
                raise VehicleError("cannot start a mission: no position from the vehicle yet")
            self._check_takeover(snap, force, "send mission.start")
            self._check_run_in(snap, mission)
            if not snap.armed and not self.settings.mission.allow_remote_arm:
                raise MissionError(
                    "arming_disabled",
                    "the boat is disarmed and remote arming is off (mission.allow_remote_arm): "
                    "arm it at the boat",
                )
            mode = control_mode if control_mode is not None else self.loop.mode
            # A HOLD still being retried from before must not land after this start.
            await self.loop.settle()
            await v.wait_idle()
            if control_mode is not None:
                self.loop.set_mode(control_mode)
            mission_id = f"{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}-{next(_ids)}"
            mission.start()
            self._mission, self._mission_id = mission, mission_id
            self._px4_flies = mode == "shadow"
            self.resumable = None
            try:
                if not snap.armed:
                    await v.arm()
                if self._px4_flies:
                    await self._start_px4_mission(mission, 0)
                else:
                    await self._engage(mission)
            except BaseException:
                mission.abort()
                self.store.clear()
                with contextlib.suppress(VehicleError):
                    await v.hold()
                if not snap.armed:
                    # This start armed the boat and did not get it flying (refused, or cut
                    # short by a pre-emption or a SIGTERM): leave it as it was, disarmed.
                    try:
                        await v.disarm()
                    except VehicleError as exc:
                        log.warning("could not disarm after the failed start: %s", exc)
                raise
            self._record_mission(mission, mission_id)
            self.loop.attach(mission, mission_id, px4_flies=self._px4_flies)
            self._persist()
            log.info(
                "mission %s started: %d legs at %.1f m/s, control %s",
                mission_id,
                len(mission.legs),
                mission.speed_m_s,
                self.loop.mode,
            )
            self._relay("mission", f"mission {mission_id} started")
            return mission_id

    async def _start_px4_mission(self, mission: Mission, leg: int) -> None:
        """Shadow: PX4 flies the waypoints from `leg` on in its own MISSION mode."""
        wps = [(w.lat, w.lon) for w in mission.waypoints[leg:]]
        async with self.loop.engaging():
            await self.vehicle.start_mission_mode(
                wps, mission.speed_m_s, acceptance_radius_m=mission.acceptance_radius_m
            )

    def _record_mission(self, mission: Mission, mission_id: str) -> None:
        if self.recorder is None:
            return
        self.recorder.write(
            {
                "type": "mission",
                "mission": mission_id,
                "t": time.time(),
                "mono": time.monotonic(),
                "origin": [mission.origin.lat, mission.origin.lon],
                "legs": [[g.a_n, g.a_e, g.b_n, g.b_e] for g in mission.legs],
                "waypoints": [[w.lat, w.lon] for w in mission.waypoints],
                "speed_m_s": mission.speed_m_s,
                "control_mode": self.loop.mode,
                "fence": None if self.fence is None else self.fence.as_latlon(),
                "max_position_age_s": self.settings.failsafe.max_position_age_s,
            }
        )

    def _active(self, verb: str) -> Mission:
        m = self._mission
        if m is None or m.finished:
            raise MissionError("no_mission", f"there is no mission to {verb}")
        return m

    async def pause(self) -> None:
        """Pause the mission and keep station (then HOLD); MissionError if it is not running."""
        self._require_started()
        preempted = await self._preempt()
        async with self._lock:
            if preempted and (self._mission is None or self._mission.finished):
                return  # the start it pre-empted is abandoned, and the boat held
            m = self._active("pause")
            if m.state is not MissionState.RUNNING:
                raise MissionError("invalid_state", f"cannot pause a mission that is {m.state}")
            if self._px4_flies:
                # Shadow mode sends nothing of its own: PX4 holds.
                self.loop.pause_mission("paused by the operator", keep=False)
                await self.vehicle.hold()
            else:
                self.loop.pause_mission("paused by the operator")
            self._persist()
            self._relay("mission", "mission paused")

    async def hold(self, *, force: bool = False) -> dict[str, Any]:
        """Keep station where the boat is (pausing a mission), then HOLD; say what was done.

        A disarmed boat, or one whose PX4 refuses OFFBOARD, gets a plain PX4 HOLD. A pilot's
        mode is left alone unless `force`.
        """
        self._require_started()
        await self._preempt()
        async with self._lock:
            v = self.vehicle
            snap = v.snapshot()
            if snap is None or not v.connected:
                raise VehicleError("cannot hold: no position or no link to the autopilot")
            m = self._mission
            running = m is not None and m.state is MissionState.RUNNING and not self._px4_flies
            if not running:
                self._check_takeover(snap, force, "send hold")
            duration = self.settings.failsafe.station_keep_s
            if not snap.armed or duration <= 0 or self._px4_flies:
                self.loop.stop_commanding("hold command")
                await v.hold()
                self._persist()
                return {"station_keeping": False, "note": "PX4 HOLD (no station-keeping)"}
            if running:
                self.loop.pause_mission("hold command")
            elif snap.flight_mode == "OFFBOARD":
                self.loop.keep_station("hold command")
            else:
                await self.loop.settle()
                await v.wait_idle()
                try:
                    # Keeping begins inside `engaging`: until PX4 shows OFFBOARD, its HOLD is
                    # the expected one, not a pilot's.
                    async with self.loop.engaging():
                        self.loop.keep_station("hold command")
                        await v.send_setpoint(snap.lat, snap.lon, 0.0)
                        await v.start_offboard()
                except VehicleError:
                    self.loop.stop_commanding("OFFBOARD refused for station-keeping")
                    await v.hold()
                    raise
            self._persist()
            self._relay("mission", "holding: station-keeping")
            return {"station_keeping": True, "for_s": duration}

    async def resume(self) -> None:
        """Fly on from the active leg (or a mission a restart interrupted); needs `paused`."""
        self._require_started()
        async with self._lock:
            if (self._mission is None or self._mission.finished) and self.resumable is not None:
                self._adopt(self.resumable)
            m = self._active("resume")
            if m.state is not MissionState.PAUSED:
                raise MissionError("invalid_state", f"cannot resume a mission that is {m.state}")
            v = self.vehicle
            if not v.connected:
                raise VehicleError("cannot resume: the autopilot link is down")
            snap = v.snapshot()
            if snap is None:
                raise VehicleError("cannot resume: no position from the vehicle")
            if snap.flight_mode not in ("OFFBOARD", "HOLD", "MISSION"):
                self._check_takeover(snap, False, "take the boat back, then send mission.resume")
            await self.loop.settle()
            await v.wait_idle()
            # OFFBOARD first, RUNNING after: the loop pauses a running mission not in OFFBOARD.
            if self._px4_flies:
                await self._start_px4_mission(m, m.active_leg or 0)
            else:
                await self._engage(m)
            m.resume()
            self.loop.notify_resumed()
            self._persist()
            self._relay("mission", "mission resumed")

    def _adopt(self, rec: dict[str, Any]) -> None:
        """Take over the mission a previous run left: rebuilt, on its leg, paused."""
        mission = self.build_mission(
            [tuple(w) for w in rec["waypoints"]], speed_m_s=rec["speed_m_s"]
        )
        mission.start()
        for _ in range(int(rec["leg"])):
            mission.advance_leg()
        mission.pause()
        control = rec.get("control")
        self._px4_flies = control == "shadow"
        if isinstance(control, str) and control in CONTROL_MODES:
            self.loop.set_mode(control)
        self._mission, self._mission_id = mission, str(rec["id"])
        self.resumable = None
        self.loop.attach(mission, self._mission_id, px4_flies=self._px4_flies)
        log.info("mission %s taken over from the previous run, on leg %d", rec["id"], rec["leg"])

    async def abort(self) -> None:
        """Abort the mission and hold; raises MissionError if there is none."""
        self._require_started()
        preempted = await self._preempt()
        async with self._lock:
            if preempted and (self._mission is None or self._mission.finished):
                return  # the start it pre-empted is abandoned, and the boat held
            if (self._mission is None or self._mission.finished) and self.resumable is not None:
                log.info("forgetting mission %s of the previous run", self.resumable["id"])
                self.resumable = None
                self.store.clear()
                return
            m = self._active("abort")
            m.abort()
            self.loop.stop_commanding("mission aborted")
            self.store.clear()
            self._relay("mission", "mission aborted")
            await self.loop.settle()
            await self.vehicle.hold()

    def set_control_mode(self, mode: ControlMode) -> None:
        """Switch the control mode live (off, reactive, predictive); not to or from shadow
        while a mission flies, since PX4 and the daemon fly in different modes."""
        m = self._mission
        if m is not None and not m.finished and (mode == "shadow") != self._px4_flies:
            raise MissionError(
                "invalid_state",
                "shadow mode cannot be switched on or off while a mission flies; abort it first",
            )
        self.loop.set_mode(mode)

    def note_operator(self) -> None:
        """The operator was heard from (any command)."""
        self.loop.note_operator()

    async def wait_mission_end(
        self, *, or_interrupted: bool = False, timeout_s: float | None = None
    ) -> MissionState | None:
        """Wait for the mission to be done or aborted (or paused by itself, if asked).

        Returns the mission's state then (None with no mission); TimeoutError on timeout.
        """
        if self._mission is None:
            return None
        return await asyncio.wait_for(
            self.loop.wait_ended(or_interrupted=or_interrupted), timeout=timeout_s
        )

    def mission_report(self, *, skip_m: float = 0.0, threshold_m: float = 1.0) -> Evaluation | None:
        """Cross-track figures of the current or last mission, from the live track."""
        track = self.loop.track
        if track is None:
            return None
        return track.evaluate(skip_m=skip_m, threshold_m=threshold_m)

    # -- snapshot ---------------------------------------------------------------------------

    def effect_model_info(self) -> dict[str, Any]:
        """Which effect model flies, and why, for the state."""
        info = dict(self._model.describe())
        # The wheel's learnt scale moves the current, so the drift, as the adaptation does.
        info["wheel_scale"] = self.reactive.estimator.describe_wheel_scale()
        if self._model_error is not None:
            info["load_error"] = self._model_error
        return info

    def _snapshot_model_info(self) -> dict[str, Any]:
        """`effect_model_info()`, taken again at most every MODEL_INFO_S for snapshots.

        The adaptive model's description inverts its information matrix (~0.1 ms hot, up to
        a millisecond cold): five times a second, for numbers that change on a window of
        seconds, it was the larger part of each telemetry message.
        """
        now = time.monotonic()
        if self._model_info is None or now - self._model_info_t >= MODEL_INFO_S:
            self._model_info, self._model_info_t = self.effect_model_info(), now
        return self._model_info

    def snapshot(self, *, loop_stats: bool = True) -> FlightSnapshot:
        """A typed picture of the vehicle, the mission, the control and the instruments;
        `loop_stats=False` leaves out the loop's jitter and latency statistics."""
        st = self.loop.status(stats=loop_stats)
        m = self._mission
        force: ForceEstimate | None
        try:
            force = self.reactive.estimate()
        except Exception:
            force = None
        return FlightSnapshot(
            t=time.time(),
            vehicle=self.vehicle.snapshot(),
            connected=self.vehicle.connected,
            watchdog_tripped=self.vehicle.watchdog_tripped,
            control_mode=st.mode_requested,
            control_mode_active=st.mode_active,
            fallback_reason=st.fallback_reason,
            note=st.note,
            mission=m.as_dict() if m is not None else None,
            mission_id=st.mission_id,
            mission_state=st.mission_state,
            interrupted=st.interrupted,
            leg=st.leg,
            xte_m=st.xte_m,
            setpoint=st.setpoint,
            force=force,
            drift=st.drift,
            effect_model=self._snapshot_model_info(),
            sensors=self.hub.counters(),
            sensor_status={k: str(v) for k, v in self.hub.port_status().items()},
            loop=st.stats,
            recorder=self.recorder.stats() if self.recorder is not None else None,
            failsafe=st.failsafe,
            keeping=st.keeping,
            holding=st.holding,
            held_at=st.held_at,
            drift_since_hold_m=st.drift_since_hold_m,
            drift_alarm=st.drift_alarm,
            resumable=self.resumable,
            shadow_setpoint=st.shadow_setpoint,
            tuning=self.tuning,
        )


# -- `companiond fly` ---------------------------------------------------------------------


def read_waypoints(path: str | Any) -> tuple[list[tuple[float, float]], float | None]:
    """Waypoints (and an optional speed) from JSON: a list of [lat, lon] or {lat, lon}, or
    ``{"waypoints": [...], "speed_m_s": 3.0}``. Raises MissionError("invalid_waypoints")."""
    import json
    from pathlib import Path

    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise MissionError("invalid_waypoints", f"{path}: {exc.strerror or exc}") from exc
    except json.JSONDecodeError as exc:
        raise MissionError("invalid_waypoints", f"{path}: not valid JSON: {exc}") from exc
    speed = None
    if isinstance(doc, dict):
        speed = doc.get("speed_m_s")
        doc = doc.get("waypoints")
        if speed is not None and (isinstance(speed, bool) or not isinstance(speed, int | float)):
            raise MissionError("invalid_speed", f"{path}: speed_m_s must be a number")
    if not isinstance(doc, list):
        raise MissionError("invalid_waypoints", f"{path}: expected a list of waypoints")
    out: list[tuple[float, float]] = []
    for i, item in enumerate(doc):
        is_obj = isinstance(item, dict) and {"lat", "lon"} <= set(item)
        w = [item["lat"], item["lon"]] if is_obj else item
        if not (
            isinstance(w, list | tuple)
            and len(w) == 2
            and all(isinstance(v, int | float) and not isinstance(v, bool) for v in w)
        ):
            raise MissionError(
                "invalid_waypoints", f"{path}: waypoint {i} is not [lat, lon] or {{lat, lon}}"
            )
        out.append((float(w[0]), float(w[1])))
    return out, None if speed is None else float(speed)


# How long `fly` waits for a current estimate before a reactive mission starts anyway.
ESTIMATE_WAIT_S = 15.0


async def _wait_for_estimate(flight: Flight, timeout_s: float) -> None:
    """Give the instruments a moment, so a reactive mission does not start on `off`."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        force = flight.reactive.estimate()
        if force.current_valid and not force.current_partial:
            return
        await asyncio.sleep(0.2)
    log.warning(
        "no current estimate after %.0f s (%s): starting; the loop flies `off` until there is",
        timeout_s,
        flight.reactive.estimate().reason,
    )


async def fly(
    settings: Settings,
    waypoints: Sequence[tuple[float, float]],
    *,
    speed_m_s: float | None = None,
    control_mode: ControlMode | None = None,
    timeout_s: float | None = None,
    skip_m: float = 0.0,
) -> tuple[MissionState | None, Evaluation | None]:
    """Fly one mission and leave the boat in HOLD; return its end state and figures."""
    async with Flight(settings) as flight:
        mission = flight.build_mission(waypoints, speed_m_s=speed_m_s)
        mode = control_mode or settings.control.mode
        if mode != "off" and settings.sensors:
            await _wait_for_estimate(flight, ESTIMATE_WAIT_S)
        await flight.start_mission(mission, control_mode)
        try:
            state = await flight.wait_mission_end(or_interrupted=True, timeout_s=timeout_s)
        except TimeoutError:
            log.error("mission not finished after %.0f s: aborting", timeout_s or 0.0)  # noqa: TRY400
            await flight.abort()
            state = MissionState.ABORTED
        if state is MissionState.PAUSED:
            log.error("mission interrupted: %s", flight.snapshot().interrupted)
        if state is not MissionState.DONE and not mission.finished:
            await flight.abort()
        report = flight.mission_report(skip_m=skip_m)
    return state, report


def run_fly_command(
    config: Any,
    waypoints_path: Any,
    *,
    mode: ControlMode | None = None,
    speed_m_s: float | None = None,
    timeout_s: float | None = None,
    skip_m: float = 0.0,
) -> int:
    """`companiond fly`: 0 when the mission completed, 1 when it did not, 2 on bad input."""
    import sys

    from companiond.config import ConfigError, load_settings

    try:
        settings = load_settings(config)
        wps, file_speed = read_waypoints(waypoints_path)
    except (ConfigError, MissionError) as exc:
        print(f"fly: {exc}", file=sys.stderr)
        return 2
    try:
        state, report = asyncio.run(
            fly(
                settings,
                wps,
                speed_m_s=speed_m_s if speed_m_s is not None else file_speed,
                control_mode=mode,
                timeout_s=timeout_s,
                skip_m=skip_m,
            )
        )
    except MissionError as exc:
        print(f"fly: mission refused: {exc.message} ({exc.code})", file=sys.stderr)
        return 2
    except VehicleError as exc:
        print(f"fly: {exc}", file=sys.stderr)
        return 1
    print(f"mission {state}")
    if report is not None and report.overall.samples:
        print(report.table())
    return 0 if state is MissionState.DONE else 1
