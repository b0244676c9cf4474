"""Sending setpoints: checked finite, moved inside the fence, handed to the vehicle, counted.

Every setpoint goes to PX4 as a velocity (`control.velocity`): PX4's rover drives a
position target at RO_SPEED_LIM whatever speed comes with it, so a carrot and its speed
become the velocity from the boat toward the carrot at that speed, each tick. PX4 flies
that direction as a heading; where it is a course to make good (control off), the crab
measured is taken off it (`control.velocity.CourseLoop`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

from companiond import geo
from companiond.config import FailsafeConfig
from companiond.control.commanding import Flying
from companiond.control.ports import Events, VehicleLink
from companiond.control.schedule import TickStats
from companiond.control.steering import SetpointInfo, finite_setpoint
from companiond.control.velocity import CourseLoop, SpeedTrim, bow_speed_factor, velocity_from
from companiond.fence import Fence
from companiond.state import VehicleState

# What to do about a refused setpoint (the executor pauses the mission and holds).
RefuseCallback = Callable[[Flying | None, str], None]


def course_velocity(snap: VehicleState) -> tuple[float, float]:
    """The boat's velocity over ground for its course: the GNSS receiver's where fresh.

    On PX4 SITL (SIH rover, still water) PX4's velocity estimate swung about the boat's true
    course (sd 5-8 deg, up to 14-24) on a 20-30 s period, where the receiver's course was
    off SIH's ground truth by white noise of sd 2 deg (docs/tracking.md, session 9): a crab
    learnt from the estimate was a swing the boat did not make. The estimator's velocity
    where there is no fresh course from a 3D fix (`VehicleState.gnss_course_rad`)."""
    if snap.gnss_course_rad is None or snap.gnss_speed_m_s is None:
        return snap.v_north_m_s, snap.v_east_m_s
    return geo.vector_from_bearing(snap.gnss_speed_m_s, snap.gnss_course_rad)


class SetpointSender:
    """The one way a setpoint reaches the vehicle: nothing non-finite or outside the fence."""

    def __init__(
        self,
        *,
        vehicle: VehicleLink,
        fence: Fence | None,
        cfg: FailsafeConfig,
        stats: TickStats,
        events: Events,
        now: Callable[[], float],
        on_refuse: RefuseCallback,
    ) -> None:
        self.vehicle = vehicle
        self.fence = fence
        self.cfg = cfg
        self.stats = stats
        self.events = events
        self._now = now
        self._on_refuse = on_refuse
        # A mission's speeds, trimmed for PX4's speed loop's steady error.
        self.trim = SpeedTrim()
        self._trim_t: float | None = None
        # A course to make good, less the crab measured (control off's carrot on the line).
        self.course = CourseLoop()
        self._course_t: float | None = None
        # The speed asked along the bow where the setpoint says so (`speed_along_bow`), not
        # while the bow turns faster than this (rad/s): a planned arc, a corner. At 10°/s
        # the fleet's quick pond of 6 m arcs swept 0.916 of its water (hard weather 1.23 ×
        # the calm floor pooled); at 3°/s 1.000 (hard 1.31); ungated 0.947 (hard 1.19).
        self.bow_max_turn_rad_s = math.radians(3.0)

    def checked(self, sp: SetpointInfo, origin: geo.Origin) -> SetpointInfo:
        """The setpoint moved inside the fence (by its margin) if it would leave it."""
        if self.fence is None:
            return sp
        clip = self.fence.clip(sp.lat, sp.lon, self.cfg.fence_margin_m)
        if not clip.clipped:
            return sp
        self.stats.clipped += 1
        self.events.log_every(
            "clip",
            f"setpoint {clip.moved_m:.1f} m outside the fence's margin: moved inside",
        )
        n, e = origin.to_ned(clip.lat, clip.lon)
        return replace(sp, n=n, e=e, lat=clip.lat, lon=clip.lon)

    def _trimmed(self, speed: float, snap: VehicleState, f: Flying | None) -> float:
        """A mission's speed through the trim; station keeping's (a position loop) as is."""
        if f is None:
            self.trim.reset()
            self._trim_t = None
            return speed
        now = self._now()
        dt = 0.0 if self._trim_t is None else now - self._trim_t
        self._trim_t = now
        return self.trim.command(speed, snap.sog_m_s, now, dt)

    def _crab_closed(
        self, vn: float, ve: float, sp: SetpointInfo, snap: VehicleState, f: Flying | None
    ) -> tuple[float, float]:
        """The velocity turned against the measured crab where `sp` is a course (a mission's
        control off); none where it is already a heading, or with no mission (`CourseLoop`)."""
        if f is None:
            self.course.reset()
            self._course_t = None
            return vn, ve
        now = self._now()
        dt = 0.0 if self._course_t is None else now - self._course_t
        self._course_t = now
        cn, ce = course_velocity(snap)
        self.course.update(cn, ce, snap.heading_rad, dt, on=sp.course)
        return self.course.steer(vn, ve)

    def refuse(self, f: Flying | None, why: str) -> None:
        """Count a setpoint that must not go out, and have the boat stopped."""
        self.stats.refused += 1
        self._on_refuse(f, why)

    async def send(
        self, sp: SetpointInfo, snap: VehicleState, f: Flying | None
    ) -> SetpointInfo | None:
        """Hand one setpoint to the vehicle as a velocity; what went out, or None."""
        if not finite_setpoint(sp):
            self.refuse(f, f"non-finite setpoint {sp}")
            return None
        speed = self._trimmed(sp.speed_m_s, snap, f)
        try:
            # The carrot's bearing from where the boat is now (the daemon closes the loop).
            vn, ve = velocity_from(snap.lat, snap.lon, snap.heading_rad, (sp.lat, sp.lon), speed)
            vn, ve = self._crab_closed(vn, ve, sp, snap, f)
            turning = abs(self.course.turn_rad_s) > self.bow_max_turn_rad_s
            if f is not None and sp.crab_rad is not None and not sp.course and not turning:
                # PX4 holds the ground speed's norm: asked along the bow (`bow_speed_factor`)
                # where the guidance allowed for a crab. Not on control off's course (its
                # crab is the one measured; on SITL the course's wander made the speed
                # wander), nor in a turn, where the course lags the bow: more speed there
                # widens the turn.
                k = bow_speed_factor(
                    sp.crab_rad, snap.v_north_m_s, snap.v_east_m_s, snap.heading_rad
                )
                vn, ve = vn * k, ve * k
            await self.vehicle.send_velocity(vn, ve, toward=(sp.lat, sp.lon))
        except ValueError as exc:
            self.refuse(f, str(exc))
            return None
        except Exception as exc:  # VehicleError and MAVSDK errors: the link's business
            self.stats.send_errors += 1
            self.events.log_every("send", f"setpoint not sent: {exc}")
            return None
        self.stats.sent += 1
        if snap.position_t:
            self.stats.latency.append(self._now() - snap.position_t)
        return replace(sp, v_north_m_s=vn, v_east_m_s=ve)
