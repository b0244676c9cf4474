"""Missions: validated legs in local NED, progress along them, and their life cycle.

States: ``idle → running → paused ↔ running → done | aborted``. A mission is built with
`Mission.from_waypoints`, which refuses a bad one with a `MissionError` carrying a slug
`code` and a message for a person. `update(n, e)` tracks the active leg and switches to
the next one at the acceptance radius, or once the boat has passed the leg's end within
`pass_distance_m` of it (a leg passed farther off is not done: the boat turns back).
After a resume the pass rule waits until the boat is back on its leg: a boat that braked
round a turn while paused passed legs it never flew.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

from companiond import geo

log = logging.getLogger(__name__)


class MissionError(ValueError):
    """A mission that cannot be flown, or a command that is illegal now; `code` is a slug."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message

    def as_dict(self) -> dict[str, str]:
        """The `error` object of a command result."""
        return {"code": self.code, "message": self.message}


class MissionState(StrEnum):
    """Where a mission is in its life cycle."""

    IDLE = "idle"
    RUNNING = "running"
    PAUSED = "paused"
    DONE = "done"
    ABORTED = "aborted"


@dataclass(frozen=True)
class Waypoint:
    """A WGS84 waypoint, decimal degrees."""

    lat: float
    lon: float


@dataclass(frozen=True, slots=True)
class Leg:
    """One straight leg A→B in local NED metres."""

    a_n: float
    a_e: float
    b_n: float
    b_e: float
    length: float

    @property
    def a(self) -> tuple[float, float]:
        """The start (N, E)."""
        return self.a_n, self.a_e

    @property
    def b(self) -> tuple[float, float]:
        """The end (N, E)."""
        return self.b_n, self.b_e


@dataclass(frozen=True, slots=True)
class MissionProgress:
    """Where the boat is relative to the active leg."""

    leg: int  # index of the leg reported (the last one once done)
    a_n: float
    a_e: float
    b_n: float
    b_e: float
    along_m: float  # projection distance from A along the leg
    progress: float  # along / length, clamped to 0..1
    xte_m: float  # signed, + right of A→B
    distance_to_end_m: float  # straight-line distance to B
    leg_changed: bool  # this update switched to a new leg (or finished the last)
    state: MissionState
    final_leg: bool

    @property
    def a(self) -> tuple[float, float]:
        """The leg's start (N, E)."""
        return self.a_n, self.a_e

    @property
    def b(self) -> tuple[float, float]:
        """The leg's end (N, E)."""
        return self.b_n, self.b_e


def _as_waypoint(w: Any, i: int) -> Waypoint:
    if isinstance(w, Waypoint):
        lat, lon = w.lat, w.lon
    else:
        try:
            lat, lon = (float(v) for v in w)
        except (TypeError, ValueError) as exc:
            raise MissionError(
                "invalid_coordinate", f"waypoint {i} is not a (lat, lon) pair: {w!r}"
            ) from exc
    if not isinstance(lat, int | float) or not isinstance(lon, int | float):
        raise MissionError("invalid_coordinate", f"waypoint {i} has non-numeric coordinates")
    if not geo.valid_lat_lon(float(lat), float(lon)):
        raise MissionError(
            "invalid_coordinate",
            f"waypoint {i} ({lat}, {lon}) is not a finite lat/lon in range",
        )
    return Waypoint(float(lat), float(lon))


def _check_fence(fence: Sequence[tuple[float, float]], waypoints: Sequence[Waypoint]) -> None:
    from companiond.fence import Fence, FenceError

    try:
        poly = Fence(fence)
    except FenceError as exc:
        raise MissionError("invalid_geofence", str(exc)) from exc
    for i, w in enumerate(waypoints):
        if not poly.contains(w.lat, w.lon):
            raise MissionError(
                "outside_geofence", f"waypoint {i} ({w.lat}, {w.lon}) is outside the geofence"
            )
    for i in range(len(waypoints) - 1):
        a, b = waypoints[i], waypoints[i + 1]
        if not poly.covers_segment((a.lat, a.lon), (b.lat, b.lon)):
            raise MissionError("outside_geofence", f"leg {i} leaves the geofence")


def _check_turns(points: Sequence[tuple[float, float]], min_radius_m: float) -> None:
    import numpy as np

    from companiond.coverage.turns import corner_radii

    # corner_radii takes (x, y); a turn's radius is the same in (n, e).
    radii = corner_radii(np.asarray(points, dtype=float))
    if radii.size and float(radii.min()) < min_radius_m:
        i = int(np.argmin(radii))
        raise MissionError(
            "turn_too_tight",
            f"the turn at waypoint {i + 1} asks for a radius of {float(radii[i]):.2f} m, "
            f"tighter than the boat's {min_radius_m:g} m (mission.min_turn_radius_m); "
            "plan with `companiond plan --turn-radius`",
        )


class Mission:
    """An ordered list of legs with its progress and life cycle; pure, no I/O."""

    def __init__(
        self,
        waypoints: Sequence[Waypoint],
        legs: Sequence[Leg],
        origin: geo.Origin,
        speed_m_s: float,
        acceptance_radius_m: float,
        *,
        pass_distance_m: float = math.inf,
    ) -> None:
        self.pass_distance_m = max(pass_distance_m, acceptance_radius_m)
        self.waypoints: tuple[Waypoint, ...] = tuple(waypoints)
        self.legs: list[Leg] = list(legs)
        self.origin = origin
        self._speed_m_s = speed_m_s
        self._leg_speeds: tuple[float, ...] | None = None
        self.acceptance_radius_m = acceptance_radius_m
        self._state = MissionState.IDLE
        self._leg = 0
        self._last: MissionProgress | None = None
        self._pending_change = False  # advance_leg() happened since the last update
        # Resumed and not yet back within the acceptance radius of the active leg's line:
        # legs passed now (braked or drifted past while paused) are not flown, so not done.
        self._rejoining = False
        # Asked once, at the end of the last leg, for more waypoints to fly on to before the
        # mission is done (the survey's re-fly of its holidays); None or [] ends it there.
        self.on_end: Callable[[], Sequence[tuple[float, float]] | None] | None = None
        self.appended_legs = 0

    @classmethod
    def from_waypoints(
        cls,
        waypoints: Sequence[tuple[float, float]] | Sequence[Waypoint],
        *,
        speed_m_s: float,
        max_waypoints: int,
        min_leg_m: float = 0.5,
        geofence: Sequence[tuple[float, float]] = (),
        acceptance_radius_m: float = 3.0,
        origin: geo.Origin | None = None,
        max_leg_m: float = math.inf,
        max_total_m: float = math.inf,
        pass_distance_m: float = math.inf,
        min_turn_radius_m: float = 0.0,
    ) -> Mission:
        """Validate waypoints and build the mission; raise MissionError with a reason.

        ``min_turn_radius_m`` > 0 refuses a corner whose arc, tangent to both legs and
        using at most half of each, is tighter than that (`coverage.turns.corner_radii`,
        the room steering slows for): a boat that cannot slow enough would leave the
        planned water there. 0 (the default) lets the daemon slow for sharp corners."""
        if isinstance(speed_m_s, bool) or not isinstance(speed_m_s, int | float):
            raise MissionError("invalid_speed", f"speed must be a number, got {speed_m_s!r}")
        if not (math.isfinite(speed_m_s) and speed_m_s > 0):
            raise MissionError("invalid_speed", f"speed must be finite and positive: {speed_m_s}")
        if not (math.isfinite(acceptance_radius_m) and acceptance_radius_m > 0):
            raise MissionError(
                "invalid_acceptance_radius",
                f"acceptance radius must be finite and positive: {acceptance_radius_m}",
            )
        if len(waypoints) < 2:
            raise MissionError(
                "too_few_waypoints", f"a mission needs at least 2 waypoints, got {len(waypoints)}"
            )
        if len(waypoints) > max_waypoints:
            raise MissionError(
                "too_many_waypoints",
                f"{len(waypoints)} waypoints is more than the maximum of {max_waypoints}",
            )
        wps = [_as_waypoint(w, i) for i, w in enumerate(waypoints)]
        if geofence:
            _check_fence(geofence, wps)
        org = origin if origin is not None else geo.Origin(wps[0].lat, wps[0].lon)
        points = [org.to_ned(w.lat, w.lon) for w in wps]
        legs: list[Leg] = []
        for i in range(len(points) - 1):
            (an, ae), (bn, be) = points[i], points[i + 1]
            length = math.hypot(bn - an, be - ae)
            if not length >= min_leg_m:
                raise MissionError(
                    "zero_length_leg",
                    f"leg {i} (waypoint {i} to {i + 1}) is {length:.2f} m long; "
                    f"the minimum is {min_leg_m} m",
                )
            if length > max_leg_m:
                raise MissionError(
                    "leg_too_long",
                    f"leg {i} (waypoint {i} to {i + 1}) is {length / 1000:.3f} km long; "
                    f"the maximum is {max_leg_m / 1000:g} km (mission.max_leg_m)",
                )
            legs.append(Leg(an, ae, bn, be, length))
        if min_turn_radius_m > 0:
            _check_turns(points, min_turn_radius_m)
        total = sum(leg.length for leg in legs)
        if total > max_total_m:
            raise MissionError(
                "mission_too_long",
                f"the mission is {total / 1000:.3f} km long; the maximum is "
                f"{max_total_m / 1000:g} km (mission.max_total_m)",
            )
        return cls(
            wps, legs, org, float(speed_m_s), acceptance_radius_m, pass_distance_m=pass_distance_m
        )

    def start_distance_m(self, n: float, e: float) -> float:
        """How far the boat at (n, e) NED is from the first waypoint."""
        first = self.legs[0]
        return math.hypot(first.a_n - n, first.a_e - e)

    @property
    def speed_m_s(self) -> float:
        """The speed to fly now: the active leg's (a plan's DO_CHANGE_SPEED), else the mission's."""
        if self._leg_speeds is not None:
            return self._leg_speeds[min(self._leg, len(self._leg_speeds) - 1)]
        return self._speed_m_s

    def set_leg_speeds(self, speeds: Sequence[float]) -> None:
        """Give each leg its own speed (m/s) before the start; raise MissionError if unfit."""
        if self._state is not MissionState.IDLE:
            raise MissionError("invalid_state", f"leg speeds of a mission that is {self._state}")
        if len(speeds) != len(self.legs):
            raise MissionError(
                "invalid_speed", f"{len(speeds)} leg speeds for {len(self.legs)} legs"
            )
        for i, v in enumerate(speeds):
            if (
                isinstance(v, bool)
                or not isinstance(v, int | float)
                or not (math.isfinite(v) and v > 0)
            ):
                raise MissionError(
                    "invalid_speed", f"leg {i} speed must be finite and positive: {v!r}"
                )
        self._leg_speeds = tuple(float(v) for v in speeds)

    # -- life cycle -------------------------------------------------------------------

    @property
    def state(self) -> MissionState:
        """The current life-cycle state."""
        return self._state

    @property
    def active_leg(self) -> int | None:
        """Index of the leg being flown (or paused on); None when idle, done or aborted."""
        if self._state in (MissionState.RUNNING, MissionState.PAUSED):
            return self._leg
        return None

    @property
    def finished(self) -> bool:
        """True once done or aborted."""
        return self._state in (MissionState.DONE, MissionState.ABORTED)

    def _transition(self, allowed: tuple[MissionState, ...], to: MissionState, verb: str) -> None:
        if self._state not in allowed:
            raise MissionError("invalid_state", f"cannot {verb} a mission that is {self._state}")
        self._state = to

    def start(self) -> None:
        """idle → running, on the first leg."""
        self._transition((MissionState.IDLE,), MissionState.RUNNING, "start")
        self._leg = 0

    def pause(self) -> None:
        """running → paused."""
        self._transition((MissionState.RUNNING,), MissionState.PAUSED, "pause")

    def resume(self) -> None:
        """paused → running, on the same leg (rejoined before a leg passed counts)."""
        self._transition((MissionState.PAUSED,), MissionState.RUNNING, "resume")
        self._rejoining = True

    def abort(self) -> None:
        """idle, running or paused → aborted."""
        self._transition(
            (MissionState.IDLE, MissionState.RUNNING, MissionState.PAUSED),
            MissionState.ABORTED,
            "abort",
        )

    # -- tracking ---------------------------------------------------------------------

    def _progress(self, i: int, n: float, e: float, changed: bool) -> MissionProgress:
        leg = self.legs[i]
        xte, along = geo.cross_track(leg.a, leg.b, (n, e))
        return MissionProgress(
            leg=i,
            a_n=leg.a_n,
            a_e=leg.a_e,
            b_n=leg.b_n,
            b_e=leg.b_e,
            along_m=along,
            progress=min(max(along / leg.length, 0.0), 1.0),
            xte_m=xte,
            distance_to_end_m=math.hypot(leg.b_n - n, leg.b_e - e),
            leg_changed=changed,
            state=self._state,
            final_leg=i == len(self.legs) - 1,
        )

    def _leg_complete(self, i: int, n: float, e: float) -> bool:
        leg = self.legs[i]
        to_end = math.hypot(leg.b_n - n, leg.b_e - e)
        if to_end <= self.acceptance_radius_m:
            return True
        # Passed the end close by (overshot, or a turn begun early): done. Passed far off
        # (blown wide, or a leg behind the boat at the start): not done, fly to its end.
        xte, along = geo.cross_track(leg.a, leg.b, (n, e))
        near_line = abs(xte) <= self.acceptance_radius_m
        if self._rejoining:
            if not (near_line and 0.0 <= along <= leg.length):
                # Passed only if it went by on the line (a straight overshoot while braking).
                return along > leg.length and near_line
            self._rejoining = False  # back on the leg: the pass rule holds again
        return along > leg.length and to_end <= self.pass_distance_m

    def update(self, n: float, e: float) -> MissionProgress:
        """Track the boat at (n, e) NED; switch legs only while running."""
        if not (math.isfinite(n) and math.isfinite(e)):
            raise ValueError(f"mission update refuses a non-finite position ({n}, {e})")
        changed = self._pending_change
        self._pending_change = False
        if self._state is MissionState.RUNNING:
            # A fast boat or a short leg may complete more than one leg in one tick.
            while self._leg_complete(self._leg, n, e):
                changed = True
                if self._leg == len(self.legs) - 1 and not self._extend_at_end():
                    self._state = MissionState.DONE
                    break
                self._leg += 1
        self._last = self._progress(self._leg, n, e, changed)
        return self._last

    def advance_leg(self) -> None:
        """End the active leg now, as if its end were reached (done after the last leg).

        For a caller that knows better than the acceptance radius, e.g. a turn anticipated
        so early that the boat cut the corner; the next `update` reports `leg_changed`.
        """
        if self._state is not MissionState.RUNNING:
            raise MissionError(
                "invalid_state", f"cannot advance the leg of a mission that is {self._state}"
            )
        self._pending_change = True
        if self._leg == len(self.legs) - 1 and not self._extend_at_end():
            self._state = MissionState.DONE
        else:
            self._leg += 1

    def _extend_at_end(self, min_leg_m: float = 0.5) -> bool:
        """At the last leg's end: ask `on_end` (once) for more waypoints and fly on to them."""
        cb, self.on_end = self.on_end, None
        if cb is None:
            return False
        try:
            more = list(cb() or ())
        except Exception:
            # A failed re-fly plan must not stop the mission from ending normally.
            log.exception("mission end: the extension failed; the mission ends here")
            return False
        last = self.waypoints[-1]
        an, ae = self.origin.to_ned(last.lat, last.lon)
        added: list[Leg] = []
        wps: list[Waypoint] = []
        for lat, lon in more:
            if not geo.valid_lat_lon(lat, lon):
                log.error("mission end: the extension has a bad waypoint (%r, %r)", lat, lon)
                return False
            bn, be = self.origin.to_ned(lat, lon)
            length = math.hypot(bn - an, be - ae)
            if length < min_leg_m:
                continue
            added.append(Leg(an, ae, bn, be, length))
            wps.append(Waypoint(lat, lon))
            an, ae = bn, be
        if not added:
            return False
        self.legs.extend(added)
        self.waypoints = (*self.waypoints, *wps)
        if self._leg_speeds is not None:
            self._leg_speeds = (*self._leg_speeds, *([self._speed_m_s] * len(added)))
        self.appended_legs += len(added)
        total = sum(g.length for g in added)
        log.info("mission end: %d more legs flown on (%.0f m)", len(added), total)
        return True

    def as_dict(self) -> dict[str, Any]:
        """A JSON-ready snapshot for the MQTT state topic."""
        last = self._last
        return {
            "state": str(self._state),
            "leg": self.active_leg,
            "n_legs": len(self.legs),
            "speed_m_s": self.speed_m_s,
            "leg_speeds_m_s": None if self._leg_speeds is None else list(self._leg_speeds),
            "acceptance_radius_m": self.acceptance_radius_m,
            "origin": {"lat": self.origin.lat, "lon": self.origin.lon},
            "waypoints": [{"lat": w.lat, "lon": w.lon} for w in self.waypoints],
            "progress": None if last is None else round(last.progress, 4),
            "xte_m": None if last is None or self.active_leg is None else last.xte_m,
        }
