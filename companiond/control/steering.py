"""Steering a mission tick: the setpoint in the requested control mode, and what flew.

The control loop asks `Steering.setpoint` for each tick's target on the active leg and gets
the plain carrot on the line (``off``), the reactive carrot against the live drift, the
predictive one against the drift a force map predicts along the route to the carrot, or,
when the requested mode cannot fly this tick, ``off`` with the reason (`fallback`).
`round_corner` and `turning_early` are the one turn-anticipation mechanism
(`guidance.turning_early`). No I/O: the loop sends, records and decides safety.
"""

from __future__ import annotations

import itertools
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, replace

from companiond.control.guidance import (
    GuidanceParams,
    Point,
    SlipIntegrator,
    approach_speed_m_s,
    carrot,
    corner_speed_m_s,
    heading_turn_rad,
    outward_drift_m_s,
    plain_carrot,
    turn_lead_m,
    turn_speed_m_s,
    turning_early,
)
from companiond.control.holdover import DriftHoldover
from companiond.control.mission import Leg, Mission, MissionProgress, MissionState
from companiond.control.predictive import PREDICTIVE_SOURCES, PredictiveCorrector, Route
from companiond.control.reactive import Prediction, ReactiveCorrector
from companiond.control.velocity import arrival_speed_m_s
from companiond.control.xte import corner_bisector, past_corner

log = logging.getLogger(__name__)

# On a curving route the carrot's lookahead shrinks (`GuidanceParams.path_sag_m`) to no less
# than this many turning radii. bench/demo_turns.py at the daemon's 10 m lookahead, seeds
# 1-3, max and mean error: the plain 10 m flew 2.3-2.4 m and 0.65-0.71 m on the default
# pond, 2.2 m, 1.15 m and 93 % swept on the quick one (seed 1). 1.1 R: 2.0-2.4 m, 0.39-0.43 m,
# and 0.7-1.3 m, 0.28-0.40 m, 99.2-99.8 %. 1.0 R overshot the exits of arcs planned at R (up
# to 3.2 m); 1.25 R cut inside them (quick pond 0.9-1.7 m, 0.44-0.51 m).
CURVE_LOOKAHEAD_RADII = 1.1

EventCallback = Callable[[str, str], None]

# The carrot follows at most this many waypoints past the active leg (`guidance.carrot`'s
# `beyond`): a lookahead's worth of a planned arc's chords, and a bound on the work a tick.
BEYOND_LEGS = 24


@dataclass(frozen=True, slots=True)
class SetpointInfo:
    """The setpoint of a tick, in mission NED and WGS84: the carrot and the speed wanted,
    and once sent the velocity that went to PX4 (`control.velocity`)."""

    n: float
    e: float
    lat: float
    lon: float
    speed_m_s: float
    # The velocity-only setpoint sent for it (NED, m/s); None until it is sent.
    v_north_m_s: float | None = None
    v_east_m_s: float | None = None
    # True when the bearing to the carrot is a course to make good (control off: the plain
    # carrot on the line), so the sender closes the crab on it (`control.velocity.
    # CourseLoop`); False when it is already the heading that makes the course good
    # (reactive's carrot, station keeping's bow into the drift).
    course: bool = False
    # The crab the direction allows for (rad, course minus heading) when the speed is to be
    # asked along the bow (`control.velocity.bow_speed_factor`); None: as it is.
    crab_rad: float | None = None

    def as_dict(self) -> dict[str, float | str]:
        """A JSON-ready dict (the recorder's `setpoint`)."""
        d: dict[str, float | str] = {
            "n": self.n,
            "e": self.e,
            "lat": self.lat,
            "lon": self.lon,
            "speed_m_s": self.speed_m_s,
        }
        if self.v_north_m_s is not None and self.v_east_m_s is not None:
            d["kind"] = "velocity"
            d["v_north_m_s"] = self.v_north_m_s
            d["v_east_m_s"] = self.v_east_m_s
        return d


@dataclass(frozen=True, slots=True)
class _Corner:
    """A corner too sharp for cruise: where it is along the path, its speed, its turn lead."""

    s_m: float
    speed_m_s: float
    lead_m: float


def finite_setpoint(sp: SetpointInfo) -> bool:
    """True when every number of the setpoint is finite."""
    values = [sp.n, sp.e, sp.lat, sp.lon, sp.speed_m_s]
    values += [v for v in (sp.v_north_m_s, sp.v_east_m_s, sp.crab_rad) if v is not None]
    return all(math.isfinite(v) for v in values)


class Steering:
    """The mission setpoint of each tick and the state of the control mode flown."""

    def __init__(
        self,
        *,
        mode: str,
        guidance: GuidanceParams,
        reactive: ReactiveCorrector | None,
        predictive: PredictiveCorrector | None,
        turn_radius_m: float,
        turn_lag_s: float,
        emit: EventCallback,
    ) -> None:
        self.mode = mode  # requested
        self.guidance = guidance
        self.reactive = reactive
        self.predictive = predictive
        self.turn_radius_m = turn_radius_m
        self.turn_lag_s = turn_lag_s
        # The hull's yaw-rate limit (rad/s, PX4's RO_YAW_RATE_LIM) where it was read; None:
        # the mission's cruise over the turning radius (the radius is the limit's at cruise).
        self.yaw_rate_max_rad_s: float | None = None
        # Turn leads from the change of crabbed heading, not of track (`guidance.turn_lead_m`).
        self.crab_turns = True
        self._emit = emit
        self.active: str | None = None  # what flew the last tick (None with no mission)
        self.fallback: str | None = None  # why the requested mode did not fly, if it did not
        self.instruments: str | None = None  # why reactive/predictive cannot fly, if so
        self.note: str | None = None
        self.drift: tuple[float, float] | None = None
        self.offset: float | None = None
        self.model: str | None = None
        self.source: str | None = None  # predictive's source (map+live, map, ...)
        self.source_reason: str | None = None
        self._corner_key: tuple[int, int, float, float] | None = None
        self._corner_list: list[_Corner] = []
        self._leg_starts: list[float] = []  # path length at the start of each leg (cached)
        self._curve_key: tuple[GuidanceParams, float] | None = None
        self._curve = guidance
        self.holdover = DriftHoldover()

    def reset(self) -> None:
        """No mission is flown any more."""
        self.active = None
        self.holdover.reset()

    def set_fallback(self, reason: str | None, flying: str = "off") -> None:
        if reason != self.fallback:
            if reason is not None:
                log.warning("%s mode requested, flying %s: %s", self.mode, flying, reason)
                self._emit("fallback", reason)
            elif self.fallback is not None:
                log.info("%s mode flying as requested again", self.mode)
                self._emit("fallback", f"{self.mode} mode flying again")
            self.fallback = reason

    def _off_setpoint(self, m: Mission, p: MissionProgress, pos: Point) -> SetpointInfo:
        """Control off: the plain carrot on the leg's line (no drift allowed for), a course
        the sender makes good against the crab it measures (`control.velocity.CourseLoop`).

        PX4 flies a velocity's direction as a heading and the daemon closes the position
        loop, so off follows the line as PX4's own pure pursuit would, rather than aiming
        at the leg's end from wherever the boat is (an offset then never closed: on SITL
        1.4-2.3 m off an 80 m leg). `GuidanceParams.off_follows_line` False gives that
        back: the leg's end, no loop, as PX4 flies a waypoint alone (the paper's baseline)."""
        speed = self.speed_for(m, p)
        wp = m.waypoints[p.leg + 1]
        if not self.guidance.off_follows_line:  # the leg's end, no loop: PX4's waypoint
            return SetpointInfo(p.b_n, p.b_e, wp.lat, wp.lon, speed)
        try:
            g = plain_carrot(p.a, p.b, pos, speed, self.guidance, final_leg=p.final_leg)
        except ValueError:  # a position not finite: the waypoint, the sender refuses it
            return SetpointInfo(p.b_n, p.b_e, wp.lat, wp.lon, speed, course=True)
        lat, lon = m.origin.to_geodetic(g.target_n, g.target_e)
        return SetpointInfo(g.target_n, g.target_e, lat, lon, speed, course=True)

    def _arriving(self, sp: SetpointInfo, p: MissionProgress) -> SetpointInfo:
        """On the final leg, the speed braked onto its end (PX4 no longer does it: the
        setpoint is a velocity, `control.velocity.arrival_speed_m_s`)."""
        if not p.final_leg:
            return sp
        g = self.guidance
        v = arrival_speed_m_s(
            sp.speed_m_s, p.distance_to_end_m, g.autopilot_decel_m_s2, g.min_speed_m_s
        )
        return sp if v == sp.speed_m_s else replace(sp, speed_m_s=v)

    def _reactive_setpoint(
        self, m: Mission, slip_i: SlipIntegrator, p: MissionProgress, pos: Point, dt: float
    ) -> SetpointInfo | str:
        """The reactive carrot, or the reason reactive mode cannot fly this tick."""
        if self.reactive is None:
            return "no force estimate is wired (no instruments)"
        cruise = self.speed_for(m, p)
        a, b, final, k = p.a, p.b, p.final_leg, p.leg
        turning = self.turning_early(m, p)
        if turning:
            # Steer for the next leg already; the integral belongs to the leg being left.
            k = p.leg + 1
            nxt = m.legs[k]
            a, b, final = nxt.a, nxt.b, k == len(m.legs) - 1
        route = Route(m.origin, a, b, pos, self.guidance.lookahead_m)
        pred: Prediction = self._predict(self.reactive, cruise, route)
        self.model = pred.model
        self.note = pred.note
        drift = self.holdover.update(pred.drift, pred.reason, dt)
        if drift is None:
            return pred.reason or "no drift prediction"
        slip = slip_i.update(p.xte_m, dt)
        if turning:
            slip = 0.0
        legs = m.legs
        beyond = [legs[i].b for i in range(k + 1, min(k + 1 + BEYOND_LEGS, len(legs)))]
        params = self._curve_params()
        g = carrot(
            a,
            b,
            pos,
            drift,
            cruise,
            params,
            final_leg=final,
            slip_m=slip,
            beyond=beyond,
        )
        # A trained model depends on the commanded speed: predict again at the speed flown.
        if not self.holdover.holding and abs(g.speed_m_s - cruise) > 0.05:
            again = self._predict(self.reactive, g.speed_m_s, route)
            if again.drift is not None:
                drift = self.holdover.used = again.drift
                g = carrot(
                    a,
                    b,
                    pos,
                    again.drift,
                    cruise,
                    params,
                    final_leg=final,
                    slip_m=slip,
                    beyond=beyond,
                )
        lat, lon = m.origin.to_geodetic(g.target_n, g.target_e)
        self.drift = drift
        self.offset = math.hypot(g.offset_n, g.offset_e)
        crab = g.crab_rad if self.guidance.speed_along_bow else None
        return SetpointInfo(g.target_n, g.target_e, lat, lon, g.speed_m_s, crab_rad=crab)

    def _curve_params(self) -> GuidanceParams:
        """The guidance parameters with the lookahead on a curve floored near the turning
        radius (`CURVE_LOOKAHEAD_RADII`): shorter, the boat would chase an arc it cannot turn."""
        floor = max(self.guidance.min_lookahead_m, CURVE_LOOKAHEAD_RADII * self.turn_radius_m)
        if self._curve_key != (self.guidance, floor):
            self._curve_key = (self.guidance, floor)
            self._curve = replace(self.guidance, min_lookahead_m=floor)
        return self._curve

    def _predict(self, reactive: ReactiveCorrector, speed: float, route: Route) -> Prediction:
        """Reactive's prediction, or predictive's along `route` when that is requested."""
        if self.mode != "predictive" or self.predictive is None:
            self.source = None
            self.source_reason = (
                "predictive mode has no force map wired" if self.mode == "predictive" else None
            )
            return reactive.predict(speed, track_rad=route.track_rad)
        pred = self.predictive.predict(speed, route=route)
        self.source, self.source_reason = pred.source, pred.source_reason
        return pred

    def _lead(self, leg: Leg, nxt: Leg, v: float, cruise: float) -> float:
        """How far before `leg`'s end the turn onto `nxt` starts at `v` (radius scaled)."""
        return turn_lead_m(
            leg.a,
            leg.b,
            nxt.b,
            speed_m_s=v,
            turn_radius_m=self.turn_radius_m * v / cruise,
            turn_lag_s=self.turn_lag_s,
        )

    def _corner_speed(self, m: Mission, leg: int) -> float:
        """The speed the corner at the end of `leg` is taken at (`guidance.corner_speed_m_s`)."""
        this, nxt = m.legs[leg], m.legs[leg + 1]
        return corner_speed_m_s(
            this.a,
            this.b,
            nxt.b,
            speed_m_s=m.speed_m_s,
            turn_radius_m=self.turn_radius_m,
            min_speed_m_s=self.guidance.min_corner_speed_m_s,
        )

    def _corners(self, m: Mission) -> list[_Corner]:
        """The mission's corners too sharp for cruise, along the path (cached per mission)."""
        key = (id(m), len(m.legs), m.speed_m_s, self.turn_radius_m)
        if self._corner_key == key:
            return self._corner_list
        cruise, out, s = m.speed_m_s, [], 0.0
        self._leg_starts = list(
            itertools.accumulate((math.dist(leg.a, leg.b) for leg in m.legs[:-1]), initial=0.0)
        )
        for k in range(len(m.legs) - 1):
            leg, nxt = m.legs[k], m.legs[k + 1]
            s += math.dist(leg.a, leg.b)
            v = self._corner_speed(m, k)
            if v < cruise:
                out.append(_Corner(s, v, self._lead(leg, nxt, v, cruise)))
        self._corner_key, self._corner_list = key, out
        return out

    def _turn_speed(self, m: Mission, leg: int) -> float:
        """The speed the corner at the end of `leg` is turned at by the yaw-rate limit
        (`guidance.turn_speed_m_s`; cruise with `GuidanceParams.turn_speed` off)."""
        g = self.guidance
        if not g.turn_speed or self.turn_radius_m <= 0 or not 0 <= leg < len(m.legs) - 1:
            return m.speed_m_s
        this, nxt = m.legs[leg], m.legs[leg + 1]
        drift = self.drift if self.crab_turns else None
        if outward_drift_m_s(this.a, this.b, nxt.b, drift) > 0:
            # The turn lasts Δψ/r_max whatever the speed, and slower it must turn further
            # (a bigger crab): a drift across the new leg outward carries the boat further
            # out in it (bench/hull.py, hard weather, seeds 1-8: 1.34 × the calm floor
            # slowed into every corner, against 1.31 at cruise).
            return m.speed_m_s
        rate = self.yaw_rate_max_rad_s or m.speed_m_s / self.turn_radius_m
        turn = heading_turn_rad(this.a, this.b, nxt.b, speed_m_s=m.speed_m_s, drift=drift)
        return turn_speed_m_s(
            turn,
            cruise_m_s=m.speed_m_s,
            lookahead_m=g.lookahead_m,
            yaw_rate_max_rad_s=rate,
            min_speed_m_s=g.min_corner_speed_m_s,
        )

    def _turn_limited(self, m: Mission, p: MissionProgress, speed: float) -> float:
        """`speed` no faster than the yaw-rate limit lets the next corner be turned at,
        braked for before its turn begins, and held for a turning radius past the last."""
        cruise, g = m.speed_m_s, self.guidance
        if not g.turn_speed or self.turn_radius_m <= 0:
            return speed
        if p.leg > 0 and p.along_m < self.turn_radius_m:
            speed = min(speed, self._turn_speed(m, p.leg - 1))  # still coming out of it
        if p.final_leg:
            return speed
        v = self._turn_speed(m, p.leg)
        if v >= cruise:
            return speed
        leg, nxt = m.legs[p.leg], m.legs[p.leg + 1]
        lead = self._lead(leg, nxt, v, cruise)
        to_turn = math.dist(leg.a, leg.b) - p.along_m - lead - g.corner_settle_m
        return min(speed, approach_speed_m_s(to_turn, v, cruise, g.corner_decel_m_s2))

    def speed_for(self, m: Mission, p: MissionProgress) -> float:
        """This tick's cruise: the mission's, braking for the corners too sharp for it.

        Every such corner ahead within braking distance is braked for, so that the boat is
        down to its speed where its turn begins; a run of short legs (a tight transit) is
        slowed for before the first of them. Past a corner the boat keeps its speed for a
        turning radius, through the turn, whichever leg the mission has switched to (with
        legs shorter than the acceptance radius it switches several at once).
        """
        cruise = m.speed_m_s
        r = self.turn_radius_m
        if r <= 0:
            return cruise
        decel, settle = self.guidance.corner_decel_m_s2, self.guidance.corner_settle_m
        reach = cruise**2 / (2.0 * max(decel, 1e-3)) + r + settle
        corners = self._corners(m)  # also caches the legs' starts along the path
        here = self._leg_starts[p.leg] + max(0.0, p.along_m)
        speed = cruise
        for c in corners:
            if c.s_m < here - r:
                continue
            if c.s_m > here + reach:
                break
            if c.s_m <= here:
                speed = min(speed, c.speed_m_s)  # in or just out of its turn
            else:
                speed = min(
                    speed,
                    approach_speed_m_s(
                        c.s_m - here - c.lead_m - settle, c.speed_m_s, cruise, decel
                    ),
                )
        return self._turn_limited(m, p, speed)

    def turning_early(self, m: Mission, p: MissionProgress) -> bool:
        """True within the turn lead of a leg's end (`guidance.turning_early`), at the
        corner's speed."""
        if p.final_leg:
            return False
        leg, nxt = m.legs[p.leg], m.legs[p.leg + 1]
        v = min(self._corner_speed(m, p.leg), self._turn_speed(m, p.leg))
        return turning_early(
            leg.a,
            leg.b,
            nxt.b,
            p.along_m,
            speed_m_s=v,
            turn_radius_m=self.turn_radius_m * v / m.speed_m_s,
            turn_lag_s=self.turn_lag_s,
            drift=self.drift if self.crab_turns else None,
        )

    def round_corner(self, m: Mission, p: MissionProgress, pos: Point) -> MissionProgress:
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
            or self.active not in ("reactive", "predictive", "shadow")
            or not self.turning_early(m, p)
        ):
            return p
        leg, nxt = m.legs[p.leg], m.legs[p.leg + 1]
        # A hairpin has no useful bisector: within the turn lead the corner counts as reached.
        hairpin = corner_bisector(leg.a, leg.b, nxt.b) is None
        if not (hairpin or past_corner(leg.a, leg.b, nxt.b, pos)):
            return p
        m.advance_leg()  # the next update reports leg_changed
        return m.update(*pos)

    def setpoint(
        self, m: Mission, slip: SlipIntegrator, p: MissionProgress, pos: Point, dt: float
    ) -> SetpointInfo:
        """This tick's setpoint for `m` in the requested mode (off when that cannot fly)."""
        mode = "reactive" if self.mode in ("predictive", "shadow") else self.mode
        if mode == "reactive":
            try:
                sp = self._reactive_setpoint(m, slip, p, pos, dt)
            except ValueError as exc:
                sp = f"guidance refused its input: {exc}"
            if isinstance(sp, SetpointInfo) and finite_setpoint(sp):
                if self.mode == "shadow":
                    self.active, why = "shadow", None
                else:
                    # Predictive flies when its source is the map; else it flies reactive.
                    # Either way short of map+live, the fallback reason says why.
                    in_map = self.source in PREDICTIVE_SOURCES
                    self.active = "predictive" if in_map else "reactive"
                    why = self.source_reason
                    if in_map:
                        self.note = "; ".join(x for x in (f"source {self.source}", self.note) if x)
                self.instruments = None
                if self.holdover.holding:
                    # Flying on, not stepping to the plain waypoint: the state says why.
                    why = self.instruments = (
                        f"{self.holdover.reason}: flying on the last good current estimate, fading"
                    )
                self.set_fallback(why, "reactive" if self.active == "shadow" else self.active)
                return self._arriving(sp, p)
            reason = sp if isinstance(sp, str) else "reactive setpoint not finite"
            if self.mode == "predictive" and self.source_reason:
                reason = self.source_reason
            self.instruments = reason
            self.set_fallback(reason)
            slip.reset()
        else:
            self.instruments = None
            self.set_fallback(None)
            self.note = None
        self.holdover.reset()
        self.active = "off"
        self.drift = None
        self.offset = None
        return self._arriving(self._off_setpoint(m, p, pos), p)
