"""The operator's commands on the flight: start, pause, hold, resume, abort, control mode.

Commands are serialised by a lock. Abort, pause and hold pre-empt a start still arming or
entering OFFBOARD. Offboard protocol: a mission starts with one setpoint sent, then OFFBOARD
(PX4 requires setpoints before the switch), and only then does the loop take over.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import math
import time
from collections.abc import Awaitable, Callable, Sequence
from typing import Any, TypeVar

from companiond.aio import stop_task
from companiond.boat.missionstate import MissionStore, StoreWriter
from companiond.boat.persistence import persist, rebuild
from companiond.boat.recorder import Recorder
from companiond.config import CONTROL_MODES, ControlMode, Settings
from companiond.control.loop import ControlLoop
from companiond.control.mission import Mission, MissionError, MissionState, Waypoint
from companiond.control.velocity import velocity_from
from companiond.fence import Fence, FenceError, Zone
from companiond.modes import Owner, whose_mode
from companiond.state import VehicleState
from companiond.vehicle import Vehicle, VehicleError

log = logging.getLogger("companiond.boat.flight")

_ids = itertools.count(1)
T = TypeVar("T")
EventCallback = Callable[[str, str], None]


class Commands:
    """The mission in hand and the operator's commands on it."""

    def __init__(
        self,
        settings: Settings,
        *,
        vehicle: Vehicle,
        loop: ControlLoop,
        store: MissionStore,
        recorder: Recorder | None,
        fence: Fence | None,
        relay: EventCallback,
        started: Callable[[], bool],
    ) -> None:
        self.settings = settings
        self.vehicle = vehicle
        self.loop = loop
        self.store = store
        # Every write leaves the event loop's thread (see `StoreWriter`).
        self.writer = StoreWriter(store)
        self.recorder = recorder
        self.fence = fence
        self._relay = relay
        self._started = started
        self._lock = asyncio.Lock()
        self.mission: Mission | None = None
        self.mission_id: str | None = None
        self._px4_flies = False  # the mission is flown by PX4 in MISSION mode (shadow)
        # Starts, resumes and holds in progress (arming, entering OFFBOARD), to pre-empt.
        self._engagers: dict[asyncio.Task[Any], str] = {}
        # The plan's zones PX4 has (or is being given) as its own fence, with the config's;
        # None after a failed upload: unknown, so the next start uploads again.
        self._px4_zones: tuple[Zone, ...] | None = ()
        self._px4_fence: asyncio.Task[None] | None = None
        # A mission a previous run left running or paused: reported, resumed only on command.
        self.resumable: dict[str, Any] | None = store.load()
        if self.resumable is not None:
            log.warning(
                "mission %s was %s on leg %d when the daemon stopped: send mission.resume to "
                "fly on, or mission.abort to forget it",
                self.resumable["id"],
                self.resumable["state"],
                self.resumable["leg"],
            )

    def persist(self) -> None:
        """Keep the mission's state and leg on disk (or forget it once it ended)."""
        persist(
            self.writer,
            self.mission,
            self.mission_id,
            control=self.loop.mode,
            interrupted=self.loop.status(stats=False).interrupted,
        )

    def persist_on(self, kind: str, _text: str) -> None:
        """A loop event: persist on a change of the mission, an interruption, a failsafe."""
        if kind in ("mission", "interrupted", "failsafe"):
            self.persist()

    def _require_started(self) -> None:
        if not self._started():
            raise RuntimeError("Flight is not running: use `async with Flight(settings)`")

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

    async def _engage(self, mission: Mission) -> None:
        """Stream a first setpoint (at rest, bow toward the active leg's end: a velocity, as
        every setpoint the loop sends), then enter OFFBOARD; the loop's first tick flies on."""
        v = self.vehicle
        leg = mission.active_leg if mission.active_leg is not None else 0
        wp = mission.waypoints[leg + 1]
        async with self.loop.engaging():
            await v.send_velocity(*self._at_rest((wp.lat, wp.lon)), toward=(wp.lat, wp.lon))
            await v.start_offboard()

    def _at_rest(self, toward: tuple[float, float]) -> tuple[float, float]:
        """A velocity of no speed over ground, bow toward (lat, lon) (or kept, on top of it)."""
        snap = self.vehicle.snapshot()
        if snap is None:
            return 0.0, 0.0
        return velocity_from(snap.lat, snap.lon, snap.heading_rad, toward, 0.0)

    @property
    def starting(self) -> bool:
        """True while a mission start is arming or entering OFFBOARD."""
        return any(w == "mission start" and not t.done() for t, w in self._engagers.items())

    async def _preempt(self) -> bool:
        """Cancel the starts, resumes and holds still arming or entering OFFBOARD: abort,
        pause and hold go first (they do not wait for their lock), and the boat is held.

        True when one was cancelled (a start's mission is then aborted).
        """
        me = asyncio.current_task()
        tasks = {t: w for t, w in self._engagers.items() if not t.done() and t is not me}
        if not tasks:
            return False
        log.warning("pre-empting: %s", ", ".join(sorted(set(tasks.values()))))
        for t in tasks:
            t.cancel()
        await asyncio.wait(tasks)
        # A start holds on its way out; a resume or a hold leaves a boat entering OFFBOARD.
        with contextlib.suppress(VehicleError):
            await self.loop.hold_now("pre-empted by a safety command")
        return True

    async def _engaging(self, what: str, work: Awaitable[T]) -> T:
        """Run `work` as a command that a safety command may pre-empt."""
        task = asyncio.current_task()
        assert task is not None
        self._engagers[task] = what
        try:
            return await work
        finally:
            self._engagers.pop(task, None)

    def _check_takeover(self, snap: VehicleState, force: bool, what: str) -> None:
        """Refuse to take the boat from a pilot unless told to (`force`)."""
        mission_ours = self.loop.executor.mission_ours()
        if whose_mode(snap.flight_mode, mission_ours=mission_ours) is Owner.PILOT and not force:
            raise MissionError(
                "pilot_in_control",
                f"PX4 is in {snap.flight_mode}: a pilot (or PX4 itself) has the boat; "
                f'{what} with "force": true to take it',
            )

    def _check_position(self, snap: VehicleState, what: str) -> None:
        """Refuse to fly on a stale or unhealthy fix (the failsafe would stop it at once);
        a VehicleError, so the wire says `vehicle_unavailable` (docs/interfaces.md)."""
        problem = self.loop.position_problem(snap)
        if problem is not None:
            raise VehicleError(f"cannot {what}: {problem}")

    def _mission_fence(self, mission: Mission, zones: Sequence[Zone]) -> Fence | None:
        """The config's fence with the plan's zones; every leg checked against it."""
        try:
            fence = Fence.with_zones(self.fence, zones)
        except FenceError as exc:
            raise MissionError("invalid_geofence", str(exc)) from None
        if fence is not None and zones:
            wps = mission.waypoints
            for i in range(len(wps) - 1):
                a, b = (wps[i].lat, wps[i].lon), (wps[i + 1].lat, wps[i + 1].lon)
                if not fence.covers_segment(a, b):
                    raise MissionError(
                        "outside_geofence",
                        f"leg {i} (waypoint {i} to {i + 1}) leaves the plan's geofence or "
                        "crosses one of its exclusions",
                    )
        return fence

    def check_run_in(
        self, snap: VehicleState, mission: Mission, fence: Fence | None = None
    ) -> None:
        """The first waypoint must be near the boat, and the run to it stay in the fence."""
        limit = self.settings.mission.max_start_distance_m
        away = mission.start_distance_m(*mission.origin.to_ned(snap.lat, snap.lon))
        if away > limit:
            raise MissionError(
                "start_too_far",
                f"waypoint 0 is {away / 1000:.3f} km from the boat; the maximum is "
                f"{limit / 1000:g} km (mission.max_start_distance_m)",
            )
        fence = fence if fence is not None else self.fence
        if fence is None:
            return
        wp0 = mission.waypoints[0]
        if not fence.contains(snap.lat, snap.lon):
            raise MissionError("outside_geofence", "the boat itself is outside the geofence")
        if not fence.covers_segment((snap.lat, snap.lon), (wp0.lat, wp0.lon)):
            raise MissionError(
                "outside_geofence", "the run-in from the boat to waypoint 0 leaves the geofence"
            )

    async def start_mission(
        self,
        mission: Mission,
        control_mode: ControlMode | None = None,
        *,
        force: bool = False,
        zones: Sequence[Zone] = (),
    ) -> str:
        """Arm if needed, enter OFFBOARD (or PX4 MISSION, in shadow) and fly `mission`.

        Raises MissionError("busy") when a mission is running or paused, ("pilot_in_control")
        when a pilot has the boat and `force` is not given, ("arming_disabled") when the boat
        is disarmed and remote arming is off, ("outside_geofence") for a run-in that leaves
        the fence; VehicleError when the vehicle is not ready or refuses: the mission is then
        aborted and the boat holds. A pause, abort or hold pre-empts a start in progress.
        """
        self._require_started()
        return await self._engaging(
            "mission start", self._start_mission(mission, control_mode, force, zones)
        )

    async def _start_mission(
        self,
        mission: Mission,
        control_mode: ControlMode | None,
        force: bool,
        zones: Sequence[Zone],
    ) -> str:
        async with self._lock:
            current = self.mission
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
            self._check_position(snap, "start")
            fence = self._mission_fence(mission, zones)
            self.check_run_in(snap, mission, fence)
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
            self.mission, self.mission_id = mission, mission_id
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
                self.writer.clear()
                with contextlib.suppress(VehicleError):
                    await self.loop.hold_now("the start failed")
                if not snap.armed:
                    # This start armed the boat and did not get it flying (refused, or cut
                    # short by a pre-emption or a SIGTERM): leave it as it was, disarmed.
                    try:
                        await v.disarm()
                    except VehicleError as exc:
                        log.warning("could not disarm after the failed start: %s", exc)
                raise
            self._record_mission(mission, mission_id)
            # The plan's zones apply from now on, to this mission and what follows it.
            self.loop.fence = fence
            self._give_px4_the_fence(tuple(zones))
            self.loop.attach(mission, mission_id, px4_flies=self._px4_flies)
            self.persist()
            log.info(
                "mission %s started: %d legs at %.1f m/s, control %s",
                mission_id,
                len(mission.legs),
                mission.speed_m_s,
                self.loop.mode,
            )
            self._relay("mission", f"mission {mission_id} started")
            return mission_id

    def _give_px4_the_fence(self, zones: tuple[Zone, ...]) -> None:
        """Upload the config's fence with the plan's `zones` to PX4 when they changed, beside
        the mission (not before it: a slow or refused upload must not hold the start up);
        a refusal is logged, the daemon's own fence holds."""
        if not self.settings.failsafe.upload_fence or zones == self._px4_zones:
            return
        self._px4_zones = zones
        vertices = self.fence.vertices if self.fence is not None else ()
        if self._px4_fence is not None:
            self._px4_fence.cancel()  # superseded: the newest fence is what PX4 must have
        self._px4_fence = asyncio.create_task(self._upload_px4_fence(vertices, zones))

    async def _upload_px4_fence(
        self, vertices: Sequence[tuple[float, float]], zones: tuple[Zone, ...]
    ) -> None:
        try:
            await self.vehicle.upload_geofence(vertices, zones)
        except VehicleError as exc:
            if self._px4_zones == zones:
                self._px4_zones = None
            log.warning("the plan's geofence not uploaded to PX4 (%s); the daemon's holds", exc)

    async def stop_fence_upload(self) -> None:
        """Cancel a fence upload still under way (the daemon is leaving)."""
        task, self._px4_fence = self._px4_fence, None
        if task is not None and not task.done():
            with contextlib.suppress(asyncio.CancelledError):
                await stop_task(task)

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
        m = self.mission
        if m is None or m.finished:
            raise MissionError("no_mission", f"there is no mission to {verb}")
        return m

    async def pause(self) -> None:
        """Pause the mission and keep station (then HOLD); MissionError if it is not running."""
        self._require_started()
        preempted = await self._preempt()
        async with self._lock:
            if preempted and (
                self.mission is None
                or self.mission.finished
                or self.mission.state is MissionState.PAUSED
            ):
                return  # what it pre-empted is abandoned, and the boat held
            m = self._active("pause")
            if m.state is not MissionState.RUNNING:
                raise MissionError("invalid_state", f"cannot pause a mission that is {m.state}")
            if self._px4_flies:
                # Shadow mode sends nothing of its own: PX4 holds.
                await self.loop.hold_now("paused by the operator")  # pauses, then HOLD
            else:
                self.loop.pause_mission("paused by the operator")
            self.persist()
            self._relay("mission", "mission paused")

    async def hold(self, *, force: bool = False) -> dict[str, Any]:
        """Keep station where the boat is (pausing a mission), then HOLD; say what was done.

        A disarmed boat, or one whose PX4 refuses OFFBOARD, gets a plain PX4 HOLD. A pilot's
        mode is left alone unless `force`. It pre-empts a start, a resume or a hold in
        progress, and may itself be pre-empted while it enters OFFBOARD.
        """
        self._require_started()
        await self._preempt()
        return await self._engaging("hold", self._hold(force))

    async def _hold(self, force: bool) -> dict[str, Any]:
        async with self._lock:
            v = self.vehicle
            snap = v.snapshot()
            if snap is None or not v.connected:
                raise VehicleError("cannot hold: no position or no link to the autopilot")
            m = self.mission
            running = m is not None and m.state is MissionState.RUNNING and not self._px4_flies
            if not running:
                self._check_takeover(snap, force, "send hold")
            duration = self.settings.failsafe.station_keep_s
            stale = self.loop.position_problem(snap)
            if not snap.armed or duration <= 0 or self._px4_flies or stale is not None:
                # Station keeping on a stale fix would steer towards where the boat was.
                await self.loop.hold_now("hold command")
                self.persist()
                note = "PX4 HOLD (no station-keeping)"
                if stale is not None:
                    note = f"PX4 HOLD, no station-keeping: {stale}"
                return {"station_keeping": False, "note": note}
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
                        here = (snap.lat, snap.lon)
                        await v.send_velocity(*self._at_rest(here), toward=here)
                        await v.start_offboard()
                except VehicleError:
                    await self.loop.hold_now("OFFBOARD refused for station-keeping")
                    raise
            self.persist()
            self._relay("mission", "holding: station-keeping")
            return {"station_keeping": True, "for_s": duration}

    async def resume(self) -> None:
        """Fly on from the active leg (or a mission a restart interrupted); needs `paused`.
        Abort, pause and hold pre-empt it while it enters OFFBOARD."""
        self._require_started()
        await self._engaging("resume", self._resume())

    async def _resume(self) -> None:
        async with self._lock:
            if (self.mission is None or self.mission.finished) and self.resumable is not None:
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
            self._check_position(snap, "resume")
            await self.loop.settle()
            await v.wait_idle()
            # OFFBOARD first, RUNNING after: the loop pauses a running mission not in OFFBOARD.
            if self._px4_flies:
                await self._start_px4_mission(m, m.active_leg or 0)
            else:
                await self._engage(m)
            m.resume()
            self.loop.notify_resumed()
            self.persist()
            self._relay("mission", "mission resumed")

    def _adopt(self, rec: dict[str, Any]) -> None:
        """Take over the mission a previous run left: rebuilt, on its leg, paused."""
        mission = rebuild(rec, self.build_mission)
        control = rec.get("control")
        self._px4_flies = control == "shadow"
        if isinstance(control, str) and control in CONTROL_MODES:
            self.loop.set_mode(control)
        self.mission, self.mission_id = mission, str(rec["id"])
        self.resumable = None
        self.loop.attach(mission, self.mission_id, px4_flies=self._px4_flies)
        log.info("mission %s taken over from the previous run, on leg %d", rec["id"], rec["leg"])

    async def abort(self) -> None:
        """Abort the mission and hold; raises MissionError if there is none."""
        self._require_started()
        preempted = await self._preempt()
        async with self._lock:
            if preempted and (self.mission is None or self.mission.finished):
                return  # the start it pre-empted is abandoned, and the boat held
            if (self.mission is None or self.mission.finished) and self.resumable is not None:
                log.info("forgetting mission %s of the previous run", self.resumable["id"])
                self.resumable = None
                self.writer.clear()
                return
            m = self._active("abort")
            # Act first: the HOLD (the executor's one job) leaves before the report; asked
            # before the abort, so that a shadow mission PX4 still flies counts as ours.
            hold = self.loop.hold_now("mission aborted")
            m.abort()
            # What happened last: an earlier failsafe's pause is not why it ended.
            self.loop.mark_aborted(m, "mission.abort")
            self.writer.clear()
            self._relay("mission", "mission aborted")
            await hold

    def set_control_mode(self, mode: ControlMode) -> None:
        """Switch the control mode live (off, reactive, predictive); not to or from shadow
        while a mission flies, since PX4 and the daemon fly in different modes."""
        m = self.mission
        if m is not None and not m.finished and (mode == "shadow") != self._px4_flies:
            raise MissionError(
                "invalid_state",
                "shadow mode cannot be switched on or off while a mission flies; abort it first",
            )
        self.loop.set_mode(mode)
