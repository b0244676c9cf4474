"""The mission's lifecycle in the loop: attach, progress each tick, fly or shadow, finish."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from typing import NamedTuple

from companiond import geo
from companiond.control.commanding import Commanding, Flying
from companiond.control.executor import Executor
from companiond.control.failsafe import FailsafePolicy
from companiond.control.guidance import GuidanceParams, SlipIntegrator
from companiond.control.mission import Mission, MissionProgress, MissionState
from companiond.control.ports import Events, VehicleLink
from companiond.control.reactive import ReactiveCorrector
from companiond.control.sender import SetpointSender
from companiond.control.steering import SetpointInfo, Steering, finite_setpoint
from companiond.control.xte import Track
from companiond.state import VehicleState

log = logging.getLogger("companiond.control.loop")

# PX4 accepts its last waypoint at NAV_ACC_RAD and then brakes: in shadow mode a HOLD this
# many of our acceptance radii from the end is PX4 finishing, not a pilot.
SHADOW_END_FACTOR = 2.0
# The effect model's online adaptation learns only on steady legs: this far past a leg's
# start (the turn and its transient), and this close to the line (m).
STEADY_AFTER_M = 15.0
STEADY_XTE_M = 3.0


class Where(NamedTuple):
    """Where the boat is on the mission this tick (in the mission's NED frame)."""

    progress: MissionProgress
    pos: tuple[float, float]
    origin: geo.Origin


class Lifecycle:
    """The mission flown: attached, tracked tick by tick, flown (or watched), finished."""

    def __init__(
        self,
        *,
        vehicle: VehicleLink,
        cmd: Commanding,
        executor: Executor,
        sender: SetpointSender,
        steer: Steering,
        policy: FailsafePolicy,
        reactive: ReactiveCorrector | None,
        events: Events,
        guidance: Callable[[], GuidanceParams],
    ) -> None:
        self.vehicle = vehicle
        self.cmd = cmd
        self.executor = executor
        self.sender = sender
        self.steer = steer
        self.policy = policy
        self.reactive = reactive
        self.events = events
        self._guidance = guidance
        self.progress: MissionProgress | None = None  # the latest, for the status
        self.shadow_sp: SetpointInfo | None = None  # what shadow mode would have sent

    # -- commands ----------------------------------------------------------------------------

    def attach(self, mission: Mission, mission_id: str, *, px4_flies: bool = False) -> None:
        """Fly `mission` (already started, vehicle already in OFFBOARD) from the next tick."""
        if self.cmd.flying is not None and not self.cmd.flying.mission.finished:
            raise RuntimeError("a mission is already attached; finish or abort it first")
        self.cmd.flying = Flying(
            mission=mission,
            mission_id=mission_id,
            track=Track(mission=mission_id),
            slip=SlipIntegrator(self._guidance()),
            expected_mode="MISSION" if px4_flies else "OFFBOARD",
        )
        self.cmd.last_flown = self.cmd.flying
        self.progress = None
        self.took_over("mission attached")

    def took_over(self, why: str) -> None:
        """A mission (new or resumed) owns the boat now: no keeping, no HOLD job."""
        self.executor.release(why)
        self.policy.reset()

    def notify_resumed(self) -> None:
        """The mission was resumed (vehicle back in OFFBOARD): clear the interruption."""
        self.took_over("mission resumed")
        f = self.cmd.flying
        if f is not None:
            f.interrupted = None
            f.interrupted_evt.clear()
            f.slip.reset()

    def pause(self) -> None:
        """Pause the running mission (a command)."""
        f = self.cmd.flying
        if f is not None and f.mission.state is MissionState.RUNNING:
            f.mission.pause()
            f.slip.reset()

    async def wait_ended(self, *, or_interrupted: bool = False) -> MissionState | None:
        """Wait until the mission is done or aborted (or until the loop paused it by itself,
        if asked); return its state. None with no mission."""
        f = self.cmd.flying or self.cmd.last_flown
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

    # -- each tick ---------------------------------------------------------------------------

    def track(self, snap: VehicleState | None, t_unix: float, mono: float) -> Where | None:
        """Follow the mission's progress this tick, and finish it once it is over."""
        f = self.cmd.flying
        where: Where | None = None
        if f is not None and snap is not None and f.mission.active_leg is not None:
            where = self._progress(f, snap, t_unix)
        if f is not None and where is not None and snap is not None:
            self._observe(f, where.progress, snap, mono)
            self._shadow_end(f, where.progress, snap.flight_mode)
        if f is not None and f.mission.finished:
            self._finish(f, snap)
        return where

    def _progress(self, f: Flying, snap: VehicleState, t_unix: float) -> Where | None:
        m = f.mission
        try:
            pos = m.origin.to_ned(snap.lat, snap.lon)
            progress = m.update(*pos)
            progress = self.steer.round_corner(m, progress, pos)
        except ValueError as exc:
            self.events.log_every("position", f"vehicle position unusable: {exc}")
            return None
        self.progress = progress
        if progress.leg_changed:
            f.slip.reset()
            if m.state is MissionState.RUNNING:
                log.info("mission %s: leg %d", f.mission_id, progress.leg)
                self.events.emit("mission", f"leg {progress.leg}")
        if m.state is MissionState.RUNNING:
            f.track.add(t_unix, *pos, leg=progress.leg, a=progress.a, b=progress.b)
        return Where(progress, pos, m.origin)

    def _observe(self, f: Flying, p: MissionProgress, snap: VehicleState, mono: float) -> None:
        """Show the effect model's online adaptation the drift of this tick."""
        if self.reactive is None:
            return
        m = f.mission
        steady = (
            m.state is MissionState.RUNNING
            and snap.flight_mode == f.expected_mode
            and self.cmd.keep is None
            and p.along_m >= STEADY_AFTER_M
            and abs(p.xte_m) <= STEADY_XTE_M
            and not self.steer.turning_early(m, p)
        )
        try:
            self.reactive.observe(snap, m.speed_m_s, steady=steady, now=mono)
        except Exception:
            self.events.log_every("adapt", "effect model adaptation failed", logging.ERROR)

    def _shadow_end(self, f: Flying, progress: MissionProgress, mode: str | None) -> None:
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

    def _finish(self, f: Flying, snap: VehicleState | None) -> None:
        state = f.mission.state
        self.cmd.flying = None
        self.steer.reset()
        self.executor.mission_ended(f, snap)  # act first (HOLD or keep), then report
        log.info("mission %s %s", f.mission_id, state)
        self.events.emit("mission", f"mission {f.mission_id} {state}")
        f.ended.set()

    async def fly(self, snap: VehicleState, where: Where, dt: float) -> SetpointInfo | None:
        """Compute and send this tick's mission setpoint (or, in shadow mode, only compute
        it); None when nothing was sent."""
        f = self.cmd.flying
        assert f is not None
        if f.expected_mode == "MISSION":
            sp = self.steer.setpoint(f.mission, f.slip, where.progress, where.pos, dt)
            self.shadow_sp = self.sender.checked(sp, f.mission.origin)
            return None
        if not self.vehicle.connected or not snap.connected:
            self.events.log_every("link", "autopilot link down: no setpoints until it returns")
            return None
        sp = self.steer.setpoint(f.mission, f.slip, where.progress, where.pos, dt)
        if finite_setpoint(sp):
            sp = self.sender.checked(sp, f.mission.origin)
        return await self.sender.send(sp, snap, f)
