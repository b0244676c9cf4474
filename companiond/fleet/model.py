"""The assignment: which boat flies which lanes, what is done, and the re-plan of a failed boat.

Pure: no I/O, no clock. Positions are local (north, east) metres around the survey's origin;
the waypoints a boat is sent are lat/lon (the JSON and the daemon's contract). A boat's work
is a queue of pieces, each one `mission.start`; a piece is a polyline whose legs carry the
work unit (lane or loop of the plan) they sweep, or -1 for a connector (turn, transit,
approach). A unit is done when every leg of it flown by any boat is done.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

from companiond import geo

NE = tuple[float, float]
LatLon = tuple[float, float]
PieceState = Literal["pending", "sent", "running", "done", "failed", "refused", "moved"]
BoatStatus = Literal["waiting", "flying", "idle", "failed", "refused", "unknown"]
# Pieces that still hold work a boat will fly.
OPEN = frozenset({"pending", "sent", "running"})
CONNECTOR = -1


class FleetError(ValueError):
    """A survey or assignment that cannot be flown, said for a person."""


@dataclass(slots=True)
class Piece:
    """One mission of one boat: waypoints, the unit each leg sweeps, and how far it got."""

    id: str
    waypoints: list[LatLon]
    units: list[int]  # one per leg; CONNECTOR for a turn, transit or approach
    state: PieceState = "pending"
    leg: int = 0  # the leg being flown (the daemon's `mission.leg`)
    leg_fraction: float = 0.0  # how far along it, 0..1 (from the telemetry's position)
    note: str | None = None  # why it was refused or moved
    # The waypoints in local metres and the legs' lengths, kept while the waypoints are.
    _local: tuple[Any, list[NE], list[float]] | None = field(
        default=None, repr=False, compare=False
    )

    def __post_init__(self) -> None:
        if len(self.waypoints) < 2 or len(self.units) != len(self.waypoints) - 1:
            raise FleetError(
                f"piece {self.id}: {len(self.waypoints)} waypoints need "
                f"{max(len(self.waypoints) - 1, 0)} leg units, got {len(self.units)}"
            )

    def local(self, origin: geo.Origin) -> list[NE]:
        """The waypoints in local (north, east) metres."""
        return self._cached(origin)[1]

    def lengths(self, origin: geo.Origin) -> list[float]:
        """Each leg's length, m."""
        return self._cached(origin)[2]

    def _cached(self, origin: geo.Origin) -> tuple[Any, list[NE], list[float]]:
        key = (origin, len(self.waypoints), self.waypoints[0], self.waypoints[-1])
        if self._local is None or self._local[0] != key:
            pts = [origin.to_ned(*w) for w in self.waypoints]
            self._local = (key, pts, [math.dist(a, b) for a, b in itertools.pairwise(pts)])
        return self._local

    def length_m(self, origin: geo.Origin) -> float:
        """The whole piece, m."""
        return sum(self.lengths(origin))

    def done_m(self, origin: geo.Origin) -> float:
        """How much of it is flown, m."""
        lengths = self.lengths(origin)
        if self.state == "done":
            return sum(lengths)
        if self.state in ("pending", "sent", "refused"):
            return 0.0
        k = min(self.leg, len(lengths))
        part = lengths[k] * self.leg_fraction if k < len(lengths) else 0.0
        return sum(lengths[:k]) + part

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {
            "id": self.id,
            "waypoints": [[round(a, 8), round(b, 8)] for a, b in self.waypoints],
            "units": self.units,
            "state": self.state,
            "leg": self.leg,
            "leg_fraction": round(self.leg_fraction, 4),
            "note": self.note,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Piece:
        """The inverse of `as_dict`."""
        return cls(
            id=str(d["id"]),
            waypoints=[(float(a), float(b)) for a, b in d["waypoints"]],
            units=[int(u) for u in d["units"]],
            state=d.get("state", "pending"),
            leg=int(d.get("leg", 0)),
            leg_fraction=float(d.get("leg_fraction", 0.0)),
            note=d.get("note"),
        )


@dataclass(slots=True)
class BoatPlan:
    """One boat's queue of pieces and what the supervisor knows of it."""

    id: str
    pieces: list[Piece] = field(default_factory=list)
    status: BoatStatus = "waiting"
    reason: str | None = None
    waiting_for: str | None = None  # keeping station on our word until this boat passes

    @property
    def current(self) -> Piece | None:
        """The piece sent or flying, else the next pending one."""
        for p in self.pieces:
            if p.state in OPEN:
                return p
        return None

    @property
    def active(self) -> bool:
        """Whether the boat still takes work."""
        return self.status not in ("failed", "refused", "unknown")

    def left_m(self, origin: geo.Origin) -> float:
        """The length of the work it has not flown yet, m."""
        return sum(p.length_m(origin) - p.done_m(origin) for p in self.pieces if p.state in OPEN)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {
            "status": self.status,
            "reason": self.reason,
            "waiting_for": self.waiting_for,
            "pieces": [p.as_dict() for p in self.pieces],
        }


@dataclass(slots=True)
class Obstacle:
    """A failed boat still in the water: from where it was last seen to where it stops,
    and, once it is no longer seen, as far round that as it may have drifted since."""

    boat: str
    at: LatLon  # where it was last seen
    to: LatLon  # where it comes to rest on its last course (its predicted stop)
    reason: str
    t: float
    offline: bool = False  # it failed with its link gone: cleared when it is seen again
    seen_t: float | None = None  # when it was last seen (Unix s); None: at `t`
    drift_m_s: float = 0.0  # how fast the water it may be in grows while it is not seen
    # Where it comes to rest along the route it had ahead, when that is not on its course
    # (it may have been turning, or its course read wrong at low speed): a second arm.
    via: LatLon | None = None

    def segment(self, origin: geo.Origin) -> list[NE]:
        """The obstacle as a line (two arms from where it was seen, with `via`), local."""
        line = [origin.to_ned(*self.at), origin.to_ned(*self.to)]
        return line if self.via is None else [origin.to_ned(*self.via), *line]

    def radius_m(self, now: float) -> float:
        """How far round its line it may have drifted by `now` (Unix s), m."""
        seen = self.t if self.seen_t is None else self.seen_t
        return self.drift_m_s * max(now - seen, 0.0)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {
            "boat": self.boat,
            "at": [round(self.at[0], 8), round(self.at[1], 8)],
            "to": [round(self.to[0], 8), round(self.to[1], 8)],
            "reason": self.reason,
            "t": round(self.t, 3),
            "offline": self.offline,
            "seen_t": None if self.seen_t is None else round(self.seen_t, 3),
            "drift_m_s": round(self.drift_m_s, 3),
            "via": None if self.via is None else [round(self.via[0], 8), round(self.via[1], 8)],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Obstacle:
        """The inverse of `as_dict`."""
        seen, via = d.get("seen_t"), d.get("via")
        return cls(
            str(d["boat"]),
            (float(d["at"][0]), float(d["at"][1])),
            (float(d["to"][0]), float(d["to"][1])),
            str(d.get("reason", "")),
            float(d.get("t", 0.0)),
            bool(d.get("offline", False)),
            None if seen is None else float(seen),
            float(d.get("drift_m_s", 0.0)),
            None if via is None else (float(via[0]), float(via[1])),
        )


def hulls(
    a: Assignment, clearance_m: float, now: float, *, skip: str | None = None
) -> dict[str, tuple[list[NE], float]]:
    """Each failed boat in the water (but `skip`): its line (local) and the reach to keep
    from it at `now`, the clearance plus how far it may have drifted."""
    if clearance_m <= 0:
        return {}
    f = a.frame
    return {
        k: (o.segment(f), clearance_m + o.radius_m(now))
        for k, o in a.obstacles.items()
        if k != skip
    }


@dataclass(slots=True)
class Replan:
    """One re-plan: whose work moved, why, and where it went (metres by boat)."""

    t: float
    boat: str
    reason: str
    moved_m: dict[str, float]
    units: list[int]
    # What was not handed out for passing within the separation of a failed boat.
    left_near: list[dict[str, Any]] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {
            "t": round(self.t, 3),
            "boat": self.boat,
            "reason": self.reason,
            "moved_m": {k: round(v, 1) for k, v in self.moved_m.items()},
            "units": self.units,
            "left_near": self.left_near,
        }


@dataclass(slots=True)
class Assignment:
    """The survey's whole assignment, as published retained on `fleet/<survey>/assignment`."""

    survey: str  # the survey's name: its topics
    origin: LatLon
    speed_m_s: float
    boats: dict[str, BoatPlan]
    units: int  # how many work units the survey has (lanes and loops)
    version: int = 1
    replans: list[Replan] = field(default_factory=list)
    finished: bool = False
    notes: list[str] = field(default_factory=list)
    run: str = ""  # this run's token: in every piece id, so a new run's ids are new
    # Failed boats still in the water, by boat: kept clear of by the separation.
    obstacles: dict[str, Obstacle] = field(default_factory=dict)
    # Work left unflown for passing within the separation of a failed boat (see `replan`).
    left_near: list[dict[str, Any]] = field(default_factory=list)

    @property
    def frame(self) -> geo.Origin:
        """The local frame of positions."""
        return geo.Origin(*self.origin)

    def piece(self, piece_id: str) -> tuple[BoatPlan, Piece] | None:
        """The boat and piece of a piece id (a `mission.start`'s command id)."""
        for b in self.boats.values():
            for p in b.pieces:
                if p.id == piece_id:
                    return b, p
        return None

    def units_done(self) -> set[int]:
        """The work units every leg of which is flown."""
        done: set[int] = set()
        pending: set[int] = set()
        for b in self.boats.values():
            for p in b.pieces:
                if p.state == "moved":
                    continue  # its rest went to other pieces; its flown part counts below
                for k, u in enumerate(p.units):
                    if u == CONNECTOR:
                        continue
                    flown = p.state == "done" or (p.state in ("running", "failed") and k < p.leg)
                    (done if flown else pending).add(u)
        for b in self.boats.values():
            for p in b.pieces:
                if p.state == "moved":
                    for k, u in enumerate(p.units):
                        if u != CONNECTOR and k < p.leg:
                            done.add(u)
        # A lane part of which was left near a failed boat is not swept whole.
        left = {u for x in self.left_near for u in x.get("units", [])}
        return {u for u in done if u not in pending and u not in left}

    def work_left(self) -> bool:
        """Whether any boat that takes work still has some."""
        return any(b.current is not None for b in self.boats.values() if b.active)

    def orphaned(self) -> list[str]:
        """Boats out of the survey whose open pieces nobody took yet."""
        return [b.id for b in self.boats.values() if not b.active and b.current is not None]

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (the retained payload)."""
        f = self.frame
        return {
            "survey": self.survey,
            "run": self.run,
            "version": self.version,
            "origin": list(self.origin),
            "speed_m_s": self.speed_m_s,
            "units": self.units,
            "units_done": len(self.units_done()),
            "finished": self.finished,
            "boats": {k: b.as_dict() for k, b in self.boats.items()},
            "left_m": {k: round(b.left_m(f), 1) for k, b in self.boats.items()},
            "replans": [r.as_dict() for r in self.replans],
            "notes": self.notes,
            "obstacles": [o.as_dict() for o in self.obstacles.values()],
            "left_near": self.left_near,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Assignment:
        """The inverse of `as_dict`; raises FleetError on a payload that is not one."""
        try:
            boats = {
                k: BoatPlan(
                    k,
                    [Piece.from_dict(p) for p in v["pieces"]],
                    v.get("status", "waiting"),
                    v.get("reason"),
                    v.get("waiting_for"),
                )
                for k, v in d["boats"].items()
            }
            return cls(
                survey=str(d["survey"]),
                origin=(float(d["origin"][0]), float(d["origin"][1])),
                speed_m_s=float(d["speed_m_s"]),
                boats=boats,
                units=int(d["units"]),
                version=int(d.get("version", 1)),
                replans=[
                    Replan(
                        r["t"],
                        r["boat"],
                        r["reason"],
                        r["moved_m"],
                        r["units"],
                        list(r.get("left_near", [])),
                    )
                    for r in d.get("replans", [])
                ],
                finished=bool(d.get("finished", False)),
                notes=list(d.get("notes", [])),
                run=str(d.get("run", "")),
                obstacles={
                    o.boat: o for o in (Obstacle.from_dict(x) for x in d.get("obstacles", []))
                },
                left_near=list(d.get("left_near", [])),
            )
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise FleetError(f"not an assignment: {exc!r}") from None


# --- building an assignment ---------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class PlannedPiece:
    """One boat's piece from a plan: waypoints (lat/lon) and the unit of each leg."""

    waypoints: list[LatLon]
    units: list[int]


def assign(
    survey: str,
    origin: LatLon,
    speed_m_s: float,
    boat_ids: Sequence[str],
    pieces: Sequence[PlannedPiece],
    *,
    max_piece_m: float = math.inf,
    run: str = "",
) -> Assignment:
    """Boat k gets piece k; a piece longer than `max_piece_m` is refused, its boat idle."""
    if len(boat_ids) != len(pieces):
        raise FleetError(f"{len(boat_ids)} boats for {len(pieces)} pieces")
    if len(set(boat_ids)) != len(boat_ids):
        raise FleetError(f"a boat is named twice in {', '.join(boat_ids)}")
    units = {u for p in pieces for u in p.units if u != CONNECTOR}
    a = Assignment(survey, origin, speed_m_s, {}, len(units), run=run)
    tag = f"{survey}-{run}" if run else survey
    f = a.frame
    for k, (bid, pp) in enumerate(zip(boat_ids, pieces, strict=True)):
        piece = Piece(f"{tag}-{bid}-1", list(pp.waypoints), list(pp.units))
        boat = BoatPlan(bid, [piece])
        length = piece.length_m(f)
        if length > max_piece_m:
            piece.state = "refused"
            piece.note = (
                f"piece {k + 1} is {length:.0f} m, more than fleet.max_piece_m = "
                f"{max_piece_m:g} m (the boat's fuel): split the survey across more boats"
            )
            boat.status, boat.reason = "refused", piece.note
        a.boats[bid] = boat
    return a


# --- progress -------------------------------------------------------------------------------


MIN_LEG_M = 1.0  # the daemon refuses legs under `mission.min_leg_m` (0.5 m)


def tidy(pts: Sequence[NE], units: Sequence[int]) -> tuple[list[NE], list[int]]:
    """Drop points closer than MIN_LEG_M to the one before (the end point is kept)."""
    out, legs = [pts[0]], []
    for p, u in zip(pts[1:], units, strict=True):
        if math.dist(out[-1], p) >= MIN_LEG_M:
            out.append(p)
            legs.append(u)
        elif len(out) > 1 and p is pts[-1]:
            out[-1] = p  # the end moves to the true end
            if u != CONNECTOR:
                legs[-1] = u
    return out, legs


def leg_fraction(piece: Piece, leg: int, pos: NE, origin: geo.Origin) -> float:
    """How far along leg `leg` of the piece a position lies, 0..1."""
    if not 0 <= leg < len(piece.units):
        return 0.0
    a = origin.to_ned(*piece.waypoints[leg])
    b = origin.to_ned(*piece.waypoints[leg + 1])
    length = math.dist(a, b)
    if length == 0.0:
        return 1.0
    _, along = geo.cross_track(a, b, pos)
    return min(max(along / length, 0.0), 1.0)


# --- re-plan --------------------------------------------------------------------------------

TransitFn = Callable[[NE, NE], list[NE]]
# The predicted current (north, east) m/s at a local point (a force map's, issue 24).
CurrentFn = Callable[[NE], NE]
CostFn = Callable[[Sequence[NE]], float]
MIN_HEADWAY = 0.2  # a leg against a current the boat cannot stem: at this share of its speed
CURRENT_STEP_M = 10.0  # the current is read every this far along a leg


def leg_time_s(a: NE, b: NE, speed_m_s: float, current: CurrentFn | None = None) -> float:
    """How long a boat at `speed_m_s` through the water takes from a to b, s.

    It holds the leg (crabbing across the current), so its speed over ground is the
    current along the leg plus what is left of its own speed after the current across it.
    """
    length = math.dist(a, b)
    if length == 0.0:
        return 0.0
    if current is None:
        return length / speed_m_s
    un, ue = (b[0] - a[0]) / length, (b[1] - a[1]) / length
    n = max(int(length / CURRENT_STEP_M), 1)
    t = 0.0
    for k in range(n):
        f = (k + 0.5) / n
        cn, ce = current((a[0] + (b[0] - a[0]) * f, a[1] + (b[1] - a[1]) * f))
        along, across = cn * un + ce * ue, -cn * ue + ce * un
        sog = along + math.sqrt(max(speed_m_s**2 - across**2, 0.0))
        t += (length / n) / max(sog, MIN_HEADWAY * speed_m_s)
    return t


def path_time_s(pts: Sequence[NE], speed_m_s: float, current: CurrentFn | None = None) -> float:
    """How long a polyline takes, s (see `leg_time_s`)."""
    return sum(leg_time_s(a, b, speed_m_s, current) for a, b in itertools.pairwise(pts))


def _length(pts: Sequence[NE]) -> float:
    return sum(math.dist(a, b) for a, b in itertools.pairwise(pts))


def straight(a: NE, b: NE) -> list[NE]:
    """A transit as the straight line (no water to route around)."""
    return [a, b]


@dataclass(frozen=True, slots=True)
class Chunk:
    """Consecutive remaining legs: points (local) and the unit of each leg."""

    pts: list[NE]
    units: list[int]

    @property
    def length(self) -> float:
        """Length, m."""
        return sum(math.dist(a, b) for a, b in itertools.pairwise(self.pts))


# How far back along its piece a boat may be from the leg its daemon reports: the mission
# switches legs at its acceptance radius (3 m), several at once on legs shorter than that,
# and a turn counts as reached early; so the daemon's leg runs up to a few metres ahead.
LEAD_M = 8.0


def _flown_to(pts: Sequence[NE], k: int, frac: float, here: NE | None) -> tuple[int, NE]:
    """Where a boat reported on leg k at `frac` really is on the path: (leg, point).

    With its position, the nearest point of the path from LEAD_M before the reported point
    up to it, if nearer than the reported point; the rest starts there, never ahead of the
    boat (what lies between would be swept by nobody).
    """
    a, b = pts[k], pts[k + 1]
    cut = (a[0] + (b[0] - a[0]) * frac, a[1] + (b[1] - a[1]) * frac)
    if here is None:
        return k, cut
    best = (math.dist(here, cut), k, cut)
    back, j, end = 0.0, k, cut
    while j >= 0 and back < LEAD_M:
        start = pts[j]
        seg = math.dist(start, end)
        if seg > 0:
            t = (
                (here[0] - start[0]) * (end[0] - start[0])
                + (here[1] - start[1]) * (end[1] - start[1])
            ) / (seg * seg)
            t = min(max(t, 0.0), 1.0)
            q = (start[0] + (end[0] - start[0]) * t, start[1] + (end[1] - start[1]) * t)
            d = math.dist(here, q)
            if d < best[0] - 1e-9:
                best = (d, j, q)
        back += seg
        j, end = j - 1, start
    return best[1], best[2]


def remaining(boat: BoatPlan, origin: geo.Origin, here: NE | None = None) -> list[Chunk]:
    """What a boat has not flown: the rest of its current leg onward, piece by piece.

    `here` is where it was last seen (local): the rest of a running piece starts at the
    nearest point of its path to it a little behind the reported leg (see `_flown_to`).
    """
    out: list[Chunk] = []
    for p in boat.pieces:
        if p.state not in OPEN:
            continue
        pts = [origin.to_ned(*w) for w in p.waypoints]
        k = min(p.leg, len(p.units) - 1) if p.state == "running" else 0
        frac = p.leg_fraction if p.state == "running" else 0.0
        if p.state == "running":
            k, cut = _flown_to(pts, k, frac, here)
        else:
            cut = pts[0]
        rest = [cut, *pts[k + 1 :]]
        units = p.units[k:]
        if math.dist(rest[0], rest[1]) < 1.0 and len(rest) > 2:
            rest, units = rest[1:], units[1:]  # the leg is all but done
        out.append(Chunk(rest, list(units)))
    return out


def _cut_points(units: Sequence[int]) -> list[int]:
    """Leg indices where a new work unit starts: where the rest may be cut."""
    return [0] + [i for i in range(1, len(units)) if units[i] not in (CONNECTOR, units[i - 1])]


def _sub(chunk: Chunk, i: int, j: int) -> Chunk:
    """Legs i..j-1 of a chunk, without leading connectors (the transit replaces them)."""
    while i < j and chunk.units[i] == CONNECTOR:
        i += 1
    return Chunk(chunk.pts[i : j + 1], list(chunk.units[i:j]))


def balance(
    work: Chunk,
    takers: Sequence[tuple[str, float, NE]],
    transit: TransitFn = straight,
    *,
    cost_of: CostFn = _length,
) -> dict[str, Chunk]:
    """Cut `work` at unit boundaries into one contiguous part per taker, minimising the
    longest finish (its work left + transit to the part + the part), in `cost_of`'s unit
    (metres by default; seconds with a current, see `replan`).

    `takers` are (boat, work left in that unit, where it will be when its work is done).
    The order in which the parts go to the takers is searched too (up to 6 takers).
    """
    if not takers:
        return {}
    cuts = [*_cut_points(work.units), len(work.units)]
    n, best_cost, best = len(cuts), math.inf, None
    orders: Iterable[Sequence[tuple[str, float, NE]]]
    if len(takers) <= 6:
        orders = itertools.permutations(takers)
    else:
        orders = [sorted(takers, key=lambda t: math.dist(t[2], work.pts[0]))]
    sub_cost: dict[tuple[int, int, str], float] = {}

    def cost(i: int, j: int, taker: tuple[str, float, NE]) -> float:
        key = (i, j, taker[0])
        if key not in sub_cost:
            if i == j:
                sub_cost[key] = taker[1]
            else:
                part = _sub(work, cuts[i], cuts[j])
                if not part.units:
                    sub_cost[key] = taker[1]
                else:
                    hop = transit(taker[2], part.pts[0])
                    sub_cost[key] = taker[1] + cost_of(hop) + cost_of(part.pts)
        return sub_cost[key]

    for order in orders:
        k = len(order)
        # dp[m][j]: least longest finish when the first m takers fly cut ranges 0..j.
        dp = [[math.inf] * n for _ in range(k + 1)]
        arg = [[0] * n for _ in range(k + 1)]
        dp[0][0] = 0.0
        for m in range(1, k + 1):
            for j in range(n):
                for i in range(j + 1):
                    if dp[m - 1][i] == math.inf:
                        continue
                    c = max(dp[m - 1][i], cost(i, j, order[m - 1]))
                    if c < dp[m][j]:
                        dp[m][j], arg[m][j] = c, i
        if dp[k][n - 1] < best_cost - 1e-9:
            best_cost = dp[k][n - 1]
            bounds, j = [0] * (k + 1), n - 1
            bounds[k] = j
            for m in range(k, 0, -1):
                j = arg[m][j]
                bounds[m - 1] = j
            best = (order, bounds)
    assert best is not None
    order, bounds = best
    out: dict[str, Chunk] = {}
    for m, taker in enumerate(order):
        i, j = bounds[m], bounds[m + 1]
        if i < j:
            part = _sub(work, cuts[i], cuts[j])
            if part.units:
                out[taker[0]] = part
    return out


def seg_distance(p: NE, a: NE, b: NE) -> float:
    """The least distance from p to the segment a-b."""
    ab = (b[0] - a[0], b[1] - a[1])
    ll = ab[0] ** 2 + ab[1] ** 2
    t = 0.0 if ll == 0.0 else ((p[0] - a[0]) * ab[0] + (p[1] - a[1]) * ab[1]) / ll
    t = min(max(t, 0.0), 1.0)
    return math.dist(p, (a[0] + ab[0] * t, a[1] + ab[1] * t))


Reach = float | Sequence[float]  # one distance for every obstacle, or one for each


def _reaches(obstacles: Sequence[Sequence[NE]], sep_m: Reach) -> list[float]:
    if isinstance(sep_m, int | float):
        return [float(sep_m)] * len(obstacles)
    if len(sep_m) != len(obstacles):
        raise ValueError(f"{len(sep_m)} reaches for {len(obstacles)} obstacles")
    return [float(x) for x in sep_m]


def grown(sep_m: Reach, by: float) -> Reach:
    """Each reach `by` metres more."""
    if isinstance(sep_m, int | float):
        return sep_m + by
    return [x + by for x in sep_m]


def near_obstacle(p: NE, obstacles: Sequence[Sequence[NE]], sep_m: Reach) -> bool:
    """Whether p lies within `sep_m` of any obstacle (each a polyline, one point or more;
    `sep_m` one for all, or one for each)."""
    for o, reach in zip(obstacles, _reaches(obstacles, sep_m), strict=True):
        if len(o) == 1 and math.dist(p, o[0]) < reach:
            return True
        if any(seg_distance(p, a, b) < reach for a, b in itertools.pairwise(o)):
            return True
    return False


def path_near(
    pts: Sequence[NE], obstacles: Sequence[Sequence[NE]], sep_m: Reach, step_m: float = 1.0
) -> bool:
    """Whether a polyline passes within `sep_m` of any obstacle (checked every `step_m`)."""
    if not obstacles:
        return False
    for a, b in itertools.pairwise(pts):
        n = max(math.ceil(math.dist(a, b) / step_m), 1)
        for i in range(n + 1):
            q = (a[0] + (b[0] - a[0]) * i / n, a[1] + (b[1] - a[1]) * i / n)
            if near_obstacle(q, obstacles, sep_m):
                return True
    return len(pts) == 1 and near_obstacle(pts[0], obstacles, sep_m)


RING = 16  # points around an obstacle a transit may go round it by
TRANSIT_CLOSER_M = 0.5  # a way out from within an obstacle's reach may come this much nearer
# How much more than the reach a transit round an obstacle keeps: a turn's overshoot past a
# corner (3 m; the quick pond's b1, on a transit at the reach, passed the hull 0.4 m beyond
# the clearance, ground truth).
TRANSIT_MARGIN_M = 3.0


def _distance(p: NE, o: Sequence[NE]) -> float:
    if len(o) == 1:
        return math.dist(p, o[0])
    return min(seg_distance(p, a, b) for a, b in itertools.pairwise(o))


# Beyond the separation: the ring's chords, and where cut lanes start (a jet boat wanders
# about 4 m off its path, separation.KEEP_MARGIN_M: at 3 m, a boat given a cut loop on the
# quick pond found itself within the separation of the dead boat and waited).
RING_MARGIN_M = 5.0


WaterFn = Callable[[NE], bool]  # whether a local point is on the water (clear of the shore)


def around(
    transit: TransitFn,
    obstacles: Sequence[Sequence[NE]],
    sep_m: Reach,
    *,
    water: WaterFn | None = None,
) -> TransitFn:
    """`transit`, going round the obstacles when it would pass within `sep_m` of one
    (+ `TRANSIT_MARGIN_M`).

    A blocked transit is replaced by the shortest clear one through a ring of points
    around each obstacle (each leg by `transit`, so around islands too; a ring point off
    the `water` is none); none found, the blocked one is returned (its caller does not
    hand it out).
    """
    reaches = _reaches(obstacles, sep_m)
    if not obstacles or max(reaches) <= 0:
        return transit
    # A transit is flown with corners cut and overshot: it keeps this more (the ring's
    # chords keep RING_MARGIN_M more).
    checks = [r + TRANSIT_MARGIN_M for r in reaches]
    nodes: list[NE] = []
    for o, reach in zip(obstacles, reaches, strict=True):
        c = (sum(p[0] for p in o) / len(o), sum(p[1] for p in o) / len(o))
        half = max(math.dist(c, p) for p in o)
        r = (reach + RING_MARGIN_M + half) / math.cos(math.pi / RING)
        ring = [
            (
                c[0] + r * math.cos(2 * math.pi * k / RING),
                c[1] + r * math.sin(2 * math.pi * k / RING),
            )
            for k in range(RING)
        ]
        # A ring point on land would be reached by a transit that cannot get there (the
        # water transit then goes straight, over the shore).
        nodes += [q for q in ring if water is None or water(q)]
    cache: dict[tuple[NE, NE], list[NE]] = {}

    def clear(a: NE, b: NE, reach: Sequence[float]) -> list[NE] | None:
        if (a, b) not in cache:
            cache[(a, b)] = transit(a, b)
        way = cache[(a, b)]
        return None if path_near(way, obstacles, reach) else way

    def go(p: NE, q: NE) -> list[NE]:
        # From a point within an obstacle's reach (a boat the hull came to rest by), a
        # way out that comes no nearer than it is is clear.
        here = []
        for o, r in zip(obstacles, checks, strict=True):
            d = _distance(p, o)
            here.append(r if d >= r else d - TRANSIT_CLOSER_M)
        direct = transit(p, q)
        if not path_near(direct, obstacles, here):
            return direct
        # Dijkstra over p, the rings and q, the legs checked as they are reached.
        pts = [p, *nodes, q]
        dist = [math.inf] * len(pts)
        prev: list[tuple[int, list[NE]] | None] = [None] * len(pts)
        dist[0] = 0.0
        done = [False] * len(pts)
        while True:
            i = min((k for k in range(len(pts)) if not done[k]), key=lambda k: dist[k])
            if dist[i] == math.inf:
                return direct
            if i == len(pts) - 1:
                break
            done[i] = True
            for j in range(len(pts)):
                if done[j] or dist[i] + math.dist(pts[i], pts[j]) >= dist[j]:
                    continue
                way = clear(pts[i], pts[j], here if i == 0 else checks)
                if way is not None:
                    d = dist[i] + _length(way)
                    if d < dist[j]:
                        dist[j], prev[j] = d, (i, way)
        out: list[NE] = [q]
        k = len(pts) - 1
        while (step := prev[k]) is not None:
            i, way = step
            out = [*way[:-1], *out]
            k = i
        return out

    return go


def clear_of(
    work: Chunk, obstacles: Sequence[Sequence[NE]], sep_m: Reach, step_m: float = 1.0
) -> tuple[list[Chunk], list[Chunk]]:
    """Split a route into the runs clear of every obstacle by `sep_m` and the parts near one.

    Each leg is cut where it enters and leaves an obstacle's separation (to `step_m`); the
    clear runs keep their order, the near parts are what no boat is to fly. A run of
    connectors only, or shorter than MIN_LEG_M, sweeps nothing and is dropped.
    """
    if not obstacles or max(_reaches(obstacles, sep_m)) <= 0:
        return [work], []
    runs: list[Chunk] = []
    near: list[Chunk] = []
    cur_pts: list[NE] = []
    cur_units: list[int] = []
    cur_near = False
    last_leg = -1  # the leg of work the current part's last point came from

    def close() -> None:
        nonlocal cur_pts, cur_units, last_leg
        if len(cur_pts) >= 2:
            (near if cur_near else runs).append(Chunk(cur_pts, cur_units))
        cur_pts, cur_units, last_leg = [], [], -1

    for k, (a, b) in enumerate(itertools.pairwise(work.pts)):
        u = work.units[k]
        n = max(math.ceil(math.dist(a, b) / step_m), 1)
        q = [(a[0] + (b[0] - a[0]) * i / n, a[1] + (b[1] - a[1]) * i / n) for i in range(n + 1)]
        bad = [near_obstacle(x, obstacles, sep_m) for x in q]
        for i in range(n):
            is_near = bad[i] or bad[i + 1]
            if cur_pts and is_near != cur_near:
                close()
            if not cur_pts:
                cur_pts, cur_near = [q[i]], is_near
            if last_leg == k and len(cur_pts) >= 2:
                cur_pts[-1] = q[i + 1]  # still the same leg: one straight leg, not many
            else:
                cur_pts.append(q[i + 1])
                cur_units.append(u)
            last_leg = k
    close()
    keep = [r for r in runs if r.length >= MIN_LEG_M and any(u != CONNECTOR for u in r.units)]
    # Leading and trailing connectors fly nowhere useful; a part that begins with one
    # would start its new piece with a turn.
    out = []
    for r in keep:
        i, j = 0, len(r.units)
        while r.units[i] == CONNECTOR:
            i += 1
        while r.units[j - 1] == CONNECTOR:
            j -= 1
        out.append(Chunk(r.pts[i : j + 1], r.units[i:j]))
    return out, near


def _end_of(boat: BoatPlan, origin: geo.Origin, here: NE | None) -> NE:
    """Where a boat will be when its open work is done (or where it is, idle)."""
    for p in reversed(boat.pieces):
        if p.state in OPEN:
            return origin.to_ned(*p.waypoints[-1])
    if here is not None:
        return here
    for p in reversed(boat.pieces):
        if p.state == "done":
            return origin.to_ned(*p.waypoints[-1])
    raise FleetError(f"boat {boat.id}: where it is is not known")


# The water a failed boat may be in is planned round as it will be this long ahead (it
# grows with its drift while it is not seen): work is cut round it again when it grows past
# that (`reroute`, at most about once this often a boat).
PLAN_AHEAD_S = 60.0


def _runs_into(c: Chunk, segs: Sequence[Sequence[NE]], keep: Reach, cut: Reach) -> bool:
    """Whether a route's work legs pass within `cut` of an obstacle, or its connectors
    after its first work leg within `keep` (the leading transit was routed round them
    when it was made; from a boat already inside `keep` none could be)."""
    started = False
    for k, (p, q) in enumerate(itertools.pairwise(c.pts)):
        work = c.units[k] != CONNECTOR
        started = started or work
        if work and path_near([p, q], segs, cut):
            return True
        if not work and started and path_near([p, q], segs, keep):
            return True
    return False


def replan(
    a: Assignment,
    failed: str,
    reason: str,
    now: float,
    *,
    positions: dict[str, NE] | None = None,
    transit: TransitFn = straight,
    max_piece_m: float = math.inf,
    current: CurrentFn | None = None,
    min_separation_m: float = 0.0,
    hull_clearance_m: float | None = None,
    water: WaterFn | None = None,
) -> Replan | None:
    """Move a failed boat's open work to the others (in place); None when nothing moved.

    The failed boat's remaining legs (from its last leg and progress) are joined into one
    route, cut at unit boundaries and balanced over the boats still in the survey by the
    time they need (at the survey's speed; against the predicted `current` when given,
    e.g. a force map's); each part becomes a new piece appended after that boat's queue,
    led by a transit from where the boat will be. A part past `max_piece_m` is not given.

    Nothing within `hull_clearance_m` (default `min_separation_m`) of a failed boat in the
    water (`a.obstacles`, this one's included, each grown by its drift `PLAN_AHEAD_S`
    ahead of `now`, Unix s) is given: those parts of lanes (cut `RING_MARGIN_M` beyond),
    and any part whose transit would pass that near, are left and said in the re-plan's
    and the assignment's `left_near`. Transits go round them on the `water`.
    """
    boat = a.boats[failed]
    f = a.frame
    if boat.status not in ("failed", "refused", "unknown"):
        boat.status = "failed"
    boat.reason = reason
    chunks = remaining(boat, f, (positions or {}).get(failed))
    for p in boat.pieces:
        if p.state in OPEN:
            p.state, p.note = "moved", reason
    work_pts: list[NE] = []
    work_units: list[int] = []
    for c in chunks:
        if not c.units:
            continue
        if not work_pts:
            work_pts.append(c.pts[0])
        elif math.dist(work_pts[-1], c.pts[0]) > 1e-6:
            work_pts.append(c.pts[0])
            work_units.append(CONNECTOR)  # the hop between two of its pieces
        work_pts += c.pts[1:]
        work_units += c.units
    if len(work_pts) < 2 or all(u == CONNECTOR for u in work_units):
        a.version += 1
        return None
    whole = Chunk(work_pts, work_units)
    pos = positions or {}
    speed = a.speed_m_s
    clearance = min_separation_m if hull_clearance_m is None else hull_clearance_m
    keep = hulls(a, clearance, now + PLAN_AHEAD_S)
    obstacles = {k: v[0] for k, v in keep.items()}
    segs = list(obstacles.values())
    reach = [v[1] for v in keep.values()]
    reach_of = {k: v[1] for k, v in keep.items()}
    # Lanes are cut a little beyond the reach, so a transit can reach the cut clear.
    works, near = clear_of(whole, segs, grown(reach, RING_MARGIN_M)) if segs else ([whole], [])
    transit = around(transit, segs, reach, water=water) if segs else transit
    left: list[dict[str, Any]] = []

    def which(pts: Sequence[NE]) -> str:
        """The failed boat nearest a part (the one it was left for)."""
        return min(
            obstacles,
            key=lambda k: min(_distance(p, obstacles[k]) for p in pts),
        )

    for c in near:
        lanes = sorted({u for u in c.units if u != CONNECTOR})
        if lanes:
            left.append({"what": "lane", "units": lanes, "length_m": round(c.length, 1),
                         "near": which(c.pts)})  # fmt: skip

    def blocked(pts: Sequence[NE]) -> bool:
        return bool(segs) and path_near(pts, segs, reach)

    def cost_of(pts: Sequence[NE]) -> float:
        # A transit through a failed boat's water is never chosen while another exists.
        return path_time_s(pts, speed, current) + (1e9 if blocked(pts) else 0.0)

    def left_s(b: BoatPlan) -> float:
        return sum(path_time_s(c.pts, speed, current) for c in remaining(b, f, pos.get(b.id)))

    moved: dict[str, float] = {}
    units: list[int] = []
    for work in works:
        takers = [
            (b.id, left_s(b), _end_of(b, f, pos.get(b.id)))
            for b in a.boats.values()
            if b.active and b.id != failed
        ]
        parts = balance(work, takers, transit, cost_of=cost_of)
        for bid, given in parts.items():
            taker = a.boats[bid]
            start = _end_of(taker, f, pos.get(bid))
            part = given
            if segs and math.dist(start, given.pts[-1]) < math.dist(start, given.pts[0]):
                # Cut round a hull, a part may start where its transit arrives against it:
                # flown from its nearer end, it is entered along its way (the quick pond's b1
                # turned back into the first lane of its part, toward the hull, to 6.5 m).
                part = Chunk(given.pts[::-1], given.units[::-1])
            hop = transit(start, part.pts[0])
            part_units = sorted({u for u in part.units if u != CONNECTOR})
            if math.dist(start, part.pts[0]) >= 1.0 and blocked(hop):
                left.append({"what": "transit", "units": part_units,
                             "length_m": round(part.length, 1), "near": which(hop),
                             "for": bid})  # fmt: skip
                continue
            pts = [*hop[:-1], *part.pts] if math.dist(start, part.pts[0]) >= 1.0 else part.pts
            legs = [CONNECTOR] * (len(pts) - 1 - len(part.units)) + part.units
            pts, legs = tidy(pts, legs)
            if len(pts) < 2:
                continue
            piece = Piece(
                f"{a.survey}-{a.run}-{bid}-{len(taker.pieces) + 1}"
                if a.run
                else f"{a.survey}-{bid}-{len(taker.pieces) + 1}",
                [f.to_geodetic(*p) for p in pts],
                legs,
                note=f"from {failed} ({reason})",
            )
            length = piece.length_m(f)
            if taker.left_m(f) + length > max_piece_m:
                a.notes.append(
                    f"{bid} cannot take {length:.0f} m of {failed}'s work: it would fly more "
                    f"than fleet.max_piece_m = {max_piece_m:g} m"
                )
                continue
            taker.pieces.append(piece)
            moved[bid] = moved.get(bid, 0.0) + length
            units += part_units
    for x in left:
        x["boat"] = failed
        a.notes.append(
            f"{x['what']} {x['units']} of {failed}'s work ({x['length_m']:.0f} m) left: it "
            f"passes within {reach_of[x['near']]:.0f} m of {x['near']}, failed in the water"
        )
    a.left_near += left
    r = Replan(now, failed, reason, moved, sorted(set(units)), left)
    a.replans.append(r)
    a.version += 1
    return r


def reroute(
    a: Assignment,
    bid: str,
    *,
    positions: dict[str, NE],
    transit: TransitFn = straight,
    min_separation_m: float,
    now: float = 0.0,
    hull_clearance_m: float | None = None,
    water: WaterFn | None = None,
) -> bool:
    """Cut a boat's own open work clear of the failed boats in the water (in place).

    At the reach the re-plan cuts at (`hull_clearance_m`, default `min_separation_m`,
    plus each hull's drift by `now`, + `RING_MARGIN_M`): when a lane it has left passes
    that near an obstacle, or a transit between its lanes within the reach itself, its
    open pieces are marked moved and the clear runs (cut round the hulls as they will be
    `PLAN_AHEAD_S` on) become new pieces of its own, led by transits round the obstacles
    from where it is; the parts left are said in `left_near`. True when it changed (a
    running mission of the boat is to be aborted).
    """
    boat = a.boats[bid]
    f = a.frame
    clearance = min_separation_m if hull_clearance_m is None else hull_clearance_m
    keep_now = hulls(a, clearance, now, skip=bid)
    if not keep_now:
        return False
    here = positions.get(bid)
    # Each open piece's rest, and where its work came from (a re-plan's note), kept on.
    whence = [p.note for p in boat.pieces if p.state in OPEN]
    rests = list(zip(remaining(boat, f, here), whence, strict=True))
    chunks = [c for c, _ in rests if c.units]
    notes = [w for c, w in rests if c.units]
    segs = [v[0] for v in keep_now.values()]
    reach_now = [v[1] for v in keep_now.values()]
    if not any(_runs_into(c, segs, reach_now, grown(reach_now, RING_MARGIN_M)) for c in chunks):
        return False
    keep = hulls(a, clearance, now + PLAN_AHEAD_S, skip=bid)
    obstacles = {k: v[0] for k, v in keep.items()}
    reach = [v[1] for v in keep.values()]
    reach_of = {k: v[1] for k, v in keep.items()}
    go = around(transit, segs, reach, water=water)
    cut = grown(reach, RING_MARGIN_M)
    for p in boat.pieces:
        if p.state in OPEN:
            p.state, p.note = "moved", "cut clear of a failed boat"
    start = here if here is not None else chunks[0].pts[0]
    n = len(boat.pieces)
    for c, whose in zip(chunks, notes, strict=True):
        runs, near = clear_of(c, segs, cut)
        for x in near:
            lanes = sorted({u for u in x.units if u != CONNECTOR})
            if lanes:
                nearest = min(
                    obstacles, key=lambda k: min(_distance(q, obstacles[k]) for q in x.pts)
                )
                a.left_near.append({"what": "lane", "units": lanes, "length_m": round(x.length, 1),
                                    "near": nearest, "boat": bid})  # fmt: skip
                a.notes.append(
                    f"lane {lanes} of {bid}'s own work ({x.length:.0f} m) left: it passes "
                    f"within {reach_of[nearest]:.0f} m of {nearest}, failed in the water"
                )
        for r in runs:
            hop = go(start, r.pts[0]) if math.dist(start, r.pts[0]) >= 1.0 else [start]
            pts = [*hop[:-1], *r.pts]
            legs = [CONNECTOR] * (len(pts) - 1 - len(r.units)) + r.units
            pts, legs = tidy(pts, legs)
            if len(pts) < 2:
                continue
            n += 1
            pid = f"{a.survey}-{a.run}-{bid}-{n}" if a.run else f"{a.survey}-{bid}-{n}"
            # Cut again, said once.
            note = whose if (whose or "").startswith("cut clear") else "cut clear"
            if whose and note != whose:
                note = f"cut clear ({whose})"
            boat.pieces.append(Piece(pid, [f.to_geodetic(*q) for q in pts], legs, note=note))
            start = r.pts[-1]
    a.version += 1
    return True
