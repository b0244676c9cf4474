"""Flight: the vehicle, the instruments, the force estimate, the recorder and the control loop.

`Flight` supervises everything that flies a mission, in ONE `asyncio.TaskGroup`: the
instruments (`SensorHub.run`), the recorder's flush task and the control loop run as its
tasks; the `Vehicle` link (with its own telemetry tasks and watchdog thread) is entered
before them and left after them. Leaving `Flight` — normally, by an exception or by
cancellation — stops the loop first, then leaves the vehicle (which puts the boat in HOLD if
it was in OFFBOARD), then flushes and closes the recorder. If one of the tasks fails, the
TaskGroup cancels the code inside ``async with Flight(...)`` and the error comes out of it.

This module is the composition root and the lifecycle. The operator's commands
(`start_mission`, `pause`, `hold`, `resume`, `abort`, `set_control_mode`) are
`companiond.boat.commands`'s, serialised by its lock; the mission kept on disk is
`companiond.boat.persistence`'s; `snapshot()` builds `companiond.boat.snapshot`'s cheap,
typed picture of everything for telemetry and state. Flight knows nothing of MQTT: the
daemon builds on it.

If the vehicle leaves OFFBOARD by itself (PX4's link-loss failsafe, the vehicle watchdog, an
operator), the loop pauses the mission and says why; `resume()` re-enters OFFBOARD. Nothing
is resumed automatically: a human or the mission logic decides.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Callable, Sequence
from types import TracebackType
from typing import Any, Self

from companiond.boat.commands import Commands
from companiond.boat.compose import build_recorder, guidance_params, load_model
from companiond.boat.missionstate import MissionStore
from companiond.boat.snapshot import FlightSnapshot
from companiond.config import ControlMode, Settings
from companiond.control.effect import EffectModel
from companiond.control.forces import ForceEstimate, ForceEstimator, ForceParams
from companiond.control.guidance import GuidanceParams
from companiond.control.loop import ControlLoop
from companiond.control.mission import Mission, MissionState, Waypoint
from companiond.control.predictive import PredictiveCorrector
from companiond.control.reactive import ReactiveCorrector
from companiond.control.tuning import PX4_PARAMS, Tuning, resolve_tuning
from companiond.control.wheelscale import WheelScaleParams
from companiond.control.xte import Evaluation
from companiond.fence import Fence, Zone, build_fence
from companiond.sensors.hub import SensorHub
from companiond.survey.live import LiveSurvey
from companiond.vehicle import Vehicle, VehicleError

__all__ = ["MODEL_INFO_S", "Flight", "FlightSnapshot", "guidance_params"]

log = logging.getLogger(__name__)

EventCallback = Callable[[str, str], None]

# Snapshots (telemetry at 5 Hz, the state) describe the effect model at most this often.
MODEL_INFO_S = 1.0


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
        self._model: EffectModel
        if effect_model is not None:
            self._model, self._model_error = effect_model, None
        else:
            self._model, self._model_error = load_model(settings)
        self.vehicle = vehicle or Vehicle(settings.vehicle, rate_hz=c.rate_hz)
        self.survey = LiveSurvey(
            settings.survey, self.vehicle.snapshot, turn_radius_m=self.tuning.turn_radius_m
        )
        self.hub = hub or SensorHub(settings.sensors, on_line=self.survey.on_line)
        self.hub.add_listener(self.survey.on_reading)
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
        self.recorder = build_recorder(settings)
        self.survey.recorder = self.recorder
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
        # The effect model's description for snapshots, and when it was taken (monotonic).
        self._model_info: dict[str, Any] | None = None
        self._model_info_t = -math.inf
        self._stack: contextlib.AsyncExitStack | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._event_cbs: list[EventCallback] = []
        self.store = MissionStore(settings.mission_state_file)
        self.commands = Commands(
            settings,
            vehicle=self.vehicle,
            loop=self.loop,
            store=self.store,
            recorder=self.recorder,
            fence=self.fence,
            relay=self._relay,
            started=lambda: self._stack is not None,
        )
        self.vehicle.on_event(self._relay)
        self.loop.on_event(self._relay)
        self.loop.on_event(self.commands.persist_on)

    # -- life cycle -------------------------------------------------------------------------

    async def __aenter__(self) -> Self:
        """Connect the vehicle, then start the instruments, the recorder and the loop."""
        stack = contextlib.AsyncExitStack()
        await stack.__aenter__()
        try:
            # The mission store's last writes are finished before Flight is left.
            stack.push_async_callback(asyncio.to_thread, self.commands.writer.close)
            if self.recorder is not None:
                # Registered first, so it closes last: every sample the loop queued, up to
                # the loop's stop just before the vehicle's exit HOLD, is written.
                stack.push_async_callback(self.recorder.close)
            await stack.enter_async_context(self.vehicle)
            stack.push_async_callback(self.commands.stop_fence_upload)
            tg = await stack.enter_async_context(asyncio.TaskGroup())
            stack.push_async_callback(self._stop_tasks)
            self._tasks = [tg.create_task(self.hub.run(), name="flight sensors")]
            if self.recorder is not None:
                self._tasks.append(tg.create_task(self.recorder.run(), name="flight recorder"))
            if self.settings.survey.enabled:
                self._tasks.append(tg.create_task(self.survey.run(), name="flight survey"))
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
            yaw_rate_rad_s=tuning.yaw_rate_rad_s,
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

    # -- the operator's commands (`companiond.boat.commands`) -------------------------------

    @property
    def resumable(self) -> dict[str, Any] | None:
        """A mission a previous run left running or paused, until resumed or forgotten."""
        return self.commands.resumable

    @property
    def starting(self) -> bool:
        """True while a mission start is arming or entering OFFBOARD."""
        return self.commands.starting

    def build_mission(
        self,
        waypoints: Sequence[tuple[float, float]] | Sequence[Waypoint],
        *,
        speed_m_s: float | None = None,
    ) -> Mission:
        """A validated mission under this configuration's limits; raises MissionError."""
        return self.commands.build_mission(waypoints, speed_m_s=speed_m_s)

    async def start_mission(
        self,
        mission: Mission,
        control_mode: ControlMode | None = None,
        *,
        force: bool = False,
        zones: Sequence[Zone] = (),
        refly: bool = False,
    ) -> str:
        """Arm if needed, enter OFFBOARD (or PX4 MISSION, in shadow) and fly `mission`, within
        a plan's geofence `zones` too; with `refly`, the survey's holidays are flown on at its
        end (docs/survey.md)."""
        mission_id = await self.commands.start_mission(
            mission, control_mode, force=force, zones=zones
        )
        if refly and self.loop.mode == "shadow":
            # PX4 flies its own copy of the waypoints in shadow: legs added at the end would
            # be the daemon's alone.
            log.warning("mission %s: no re-fly in shadow mode (PX4 flies the mission)", mission_id)
            refly = False
        if self.settings.survey.enabled:
            # The re-fly is planned and checked inside the mission's fence (the config's,
            # with the plan's zones): the water the boat is allowed on, as far as it knows.
            fence = self.loop.fence
            water = None if fence is None else fence.region_en(mission.origin)
            await self.survey.begin(mission, mission_id, refly=refly, water=water)
        return mission_id

    async def pause(self) -> None:
        """Pause the mission and keep station (then HOLD); MissionError if it is not running."""
        await self.commands.pause()

    async def hold(self, *, force: bool = False) -> dict[str, Any]:
        """Keep station where the boat is (pausing a mission), then HOLD; say what was done."""
        return await self.commands.hold(force=force)

    async def resume(self) -> None:
        """Fly on from the active leg (or a mission a restart interrupted); needs `paused`."""
        await self.commands.resume()

    async def abort(self) -> None:
        """Abort the mission and hold; raises MissionError if there is none."""
        await self.commands.abort()

    def set_control_mode(self, mode: ControlMode) -> None:
        """Switch the control mode live (not to or from shadow while a mission flies)."""
        self.commands.set_control_mode(mode)

    def note_operator(self) -> None:
        """The operator was heard from (any command)."""
        self.loop.note_operator()

    async def wait_mission_end(
        self, *, or_interrupted: bool = False, timeout_s: float | None = None
    ) -> MissionState | None:
        """Wait for the mission to be done or aborted (or paused by itself, if asked).

        Returns the mission's state then (None with no mission); TimeoutError on timeout.
        """
        if self.commands.mission is None:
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
        m = self.commands.mission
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
            status=st,
            mission=m.as_dict() if m is not None else None,
            force=force,
            effect_model=self._snapshot_model_info(),
            sensors=self.hub.counters(),
            sensor_status={k: str(v) for k, v in self.hub.port_status().items()},
            recorder=self.recorder.stats() if self.recorder is not None else None,
            resumable=self.commands.resumable,
            tuning=self.tuning,
            autopilot_messages=tuple(self.vehicle.messages.as_list()),
        )
