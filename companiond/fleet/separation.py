"""Keeping boats apart: who keeps station so that no two come within the separation.

Pure. Each boat's next `horizon_s` is predicted along the route it has left (its position,
then its remaining waypoints, transits included) at its speed (the survey's); a boat that
keeps station is predicted where it will stop (`stop_m`: from its own speed now, its
telemetry's, v²/(2·decel) + margin with the boat's own published braking figures, `BRAKE_S`
of that speed without them). Boats are taken in order of the work they have left, most
first (a boat already waiting last): a boat whose prediction, moving, comes within the
separation (plus a margin) of any boat before it, as that boat is predicted, keeps station
until it no longer would (with a wider margin to resume, so it does not flap). When the
waiting boat would itself be in the other's way, the other waits instead. A boat stopped
for its own reasons that still makes way (`coasting`: its park or mission aborted, its
failsafe) is predicted at its stop and kept clear of until it is at rest, as is a boat
keeping station on our word while it still brakes. A stopped boat outside the survey is
nobody's to wait for (it is re-planned); one still in it (`parked`) is nobody's to wait for
either, but no boat comes to rest within the separation of it or of a boat keeping
station: a boat whose stop would end there, when only the margin (not the separation) says
it must stop, flies on past.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

NE = tuple[float, float]

HORIZON_S = 25.0
STEP_S = 0.5
START_MARGIN_M = 5.0  # keep station when the prediction comes within separation + this
RESUME_MARGIN_M = 8.0  # resume when it stays beyond separation + this
# A boat told to keep station, whose braking figures are not known, comes to rest about this
# far ahead (its speed ×).
BRAKE_S = 2.5
# Around where it stops, a jet boat keeping station wanders: it cannot hover, so it circles
# its point (the three-boat flight: up to 4 m off it, at 0.85 m/s).
KEEP_MARGIN_M = 5.0
OBSTACLE_RESUME_M = 2.0  # a boat waiting short of a failed boat goes on this beyond the separation
OBSTACLE_CLOSER_M = 1.0  # a boat within an obstacle's reach may go on unless it gets this nearer
# A boat stopped for its own reasons (its park aborted, a mission ended, its failsafe) that
# still makes this much way coasts on to its stop: it is not where it is (the three-boat
# flight, 15 m separation: a boat re-parked, its park aborted at 2.5 m/s, was taken as
# standing, and the boat waiting for it let go passed it at 8.3 m).
COAST_M_S = 0.3


@dataclass(frozen=True, slots=True)
class Mover:
    """One boat as the separation rule sees it."""

    id: str
    pos: NE
    path: Sequence[NE]  # the route ahead: first point where it is heading now
    speed_m_s: float  # the speed it flies its route at (the moving prediction)
    left_m: float  # work left: who has less gives way
    moving: bool  # flying its mission (False: paused by us, holding, idle, failed)
    yielding: bool = False  # keeping station on our word now
    waits_for: str | None = None  # the boat it keeps station for
    # Its autopilot's braking, (decel m/s², margin m), as its state publishes them; None:
    # not published (an older daemon), `BRAKE_S` stands in.
    brake: tuple[float, float] | None = None
    # Its speed over ground now (telemetry), which it brakes from; None: `speed_m_s`.
    sog_m_s: float | None = None
    # At rest on its own and still in the survey (finished and parked, held, not started):
    # nobody waits for it, but no boat told to keep station comes to rest within the
    # separation of it.
    parked: bool = False


def stop_m(m: Mover) -> float:
    """How far ahead a boat flying at its speed now comes to rest when told to keep station."""
    v = m.speed_m_s if m.sog_m_s is None else m.sog_m_s
    if m.brake is None:
        return v * BRAKE_S
    decel, margin = m.brake
    return v**2 / (2.0 * decel) + margin


def along(pos: NE, path: Sequence[NE], dist: float) -> NE:
    """The point `dist` metres ahead of `pos` on pos → path[0] → path[1] → …"""
    here = pos
    for p in path:
        seg = math.dist(here, p)
        if seg >= dist and seg > 0:
            f = dist / seg
            return (here[0] + (p[0] - here[0]) * f, here[1] + (p[1] - here[1]) * f)
        dist -= seg
        here = p
    return here


def track(
    m: Mover, moving: bool, horizon_s: float = HORIZON_S, step_s: float = STEP_S
) -> np.ndarray:
    """Where the boat will be at each step, (steps, 2), moving along its path or stopping."""
    n = int(horizon_s / step_s) + 1
    if not moving:
        # A boat flying now stops a little ahead, as does one still coasting or still
        # braking on our word; one stopped stays.
        rest = along(m.pos, m.path, stop_m(m)) if m.moving or making_way(m) else m.pos
        out = np.empty((n, 2))
        out[:] = rest  # np.tile's price, hundreds of boats a tick, for the same array
        return out
    # A few waypoints a boat, hundreds of boats a tick: lists, not small arrays.
    pts = [m.pos, *m.path]
    cum = [0.0]
    for a, b in itertools.pairwise(pts):
        cum.append(cum[-1] + math.dist(a, b))
    s = np.minimum(_steps(n, step_s) * m.speed_m_s, cum[-1])
    out = np.empty((n, 2))
    out[:, 0] = np.interp(s, cum, [p[0] for p in pts])
    out[:, 1] = np.interp(s, cum, [p[1] for p in pts])
    return out


@functools.cache
def _steps(n: int, step_s: float) -> np.ndarray:
    steps = step_s * np.arange(n)
    steps.setflags(write=False)
    return steps


def closest(a: np.ndarray, b: np.ndarray) -> float:
    """The least distance between two predictions at the same times."""
    return float(np.min(np.hypot(*(a - b).T)))


def least(many: np.ndarray, one: np.ndarray) -> np.ndarray:
    """The least distance of each of several predictions (k, steps, 2) to one, (k,)."""
    d = many - one
    out: np.ndarray = np.sqrt(np.min(np.einsum("knj,knj->kn", d, d), axis=1))
    return out


def boxes(tracks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each prediction's bounding box, (k, 2) corners low and high, of tracks (k, steps, 2)."""
    return tracks.min(axis=1), tracks.max(axis=1)


def may_come_within(
    lo: np.ndarray, hi: np.ndarray, mine_lo: np.ndarray, mine_hi: np.ndarray, limit_m: float
) -> np.ndarray:
    """Whether each box (lo, hi: (k, 2)) comes within `limit_m` of one box, (k,) bool.

    A prefilter, never a decision: boxes farther apart than the limit on either axis hold
    no two points nearer than it, so only the others need the exact comparison.
    """
    # The slack keeps a rounding in the exact distance (sqrt of a sum of squares) from
    # ever putting a pair the box test dropped below the limit.
    reach = limit_m + 1e-6
    gap = np.maximum(lo - mine_hi, mine_lo - hi)
    out: np.ndarray = np.all(gap < reach, axis=1)
    return out


class Tracks:
    """Predicted tracks by boat, asked many times in one tick: the comparisons vectorised."""

    def __init__(self) -> None:
        self.ids: list[str] = []
        self._index: dict[str, int] = {}
        self._pos: list[NE] = []
        self._tracks: list[np.ndarray] = []
        self._arrays: tuple[np.ndarray, np.ndarray] | None = None
        self._boxes: tuple[np.ndarray, np.ndarray] | None = None

    def add(self, bid: str, pos: NE, predicted: np.ndarray) -> None:
        """A boat's position and predicted track (replacing any before, in its place)."""
        k = self._index.get(bid)
        if k is None:
            self._index[bid] = len(self.ids)
            self.ids.append(bid)
            self._pos.append(pos)
            self._tracks.append(predicted)
        else:
            self._pos[k], self._tracks[k] = pos, predicted
        self._arrays = self._boxes = None

    def __len__(self) -> int:
        return len(self.ids)

    def _stacked(self) -> tuple[np.ndarray, np.ndarray]:
        """The positions (k, 2) and tracks (k, steps, 2) as arrays, made once per change."""
        if self._arrays is None:
            self._arrays = (np.asarray(self._pos, dtype=float), np.stack(self._tracks))
        return self._arrays

    def near(self, pos: NE, reach_m: float, skip: str | None = None) -> np.ndarray:
        """The indices of the boats within `reach_m` of `pos` (but `skip`), in their order."""
        if not self.ids:
            return np.zeros(0, dtype=np.intp)
        d = np.hypot(*(self._stacked()[0] - np.asarray(pos, dtype=float)).T)
        k = self._index.get(skip) if skip is not None else None
        if k is not None:
            d[k] = math.inf
        return np.flatnonzero(d <= reach_m)

    def may_come_within(self, idx: np.ndarray, mine: np.ndarray, limit_m: float) -> np.ndarray:
        """Those of the boats `idx` (in their order) whose track's bounding box comes within
        `limit_m` of `mine`'s: the only ones `first_within` can find (a prefilter)."""
        if idx.size == 0:
            return idx
        if self._boxes is None:
            self._boxes = boxes(self._stacked()[1])
        lo, hi = self._boxes
        keep = may_come_within(lo[idx], hi[idx], mine.min(axis=0), mine.max(axis=0), limit_m)
        out: np.ndarray = idx[keep]
        return out

    def first_within(self, idx: np.ndarray, mine: np.ndarray, limit_m: float) -> str | None:
        """The first of the boats `idx` whose track comes within `limit_m` of `mine`."""
        if idx.size == 0:
            return None
        hit = np.flatnonzero(least(self._stacked()[1][idx], mine) < limit_m)
        return self.ids[int(idx[hit[0]])] if hit.size else None


@dataclass(frozen=True, slots=True)
class Decision:
    """Who keeps station, and on whose account."""

    wait: dict[str, str]  # boat → the boat it waits for
    closest_m: dict[tuple[str, str], float]  # predicted least distance of each pair


def making_way(m: Mover) -> bool:
    """Not flying its mission but still under way (`COAST_M_S`): it comes to rest ahead."""
    return not m.moving and m.sog_m_s is not None and m.sog_m_s > COAST_M_S


def coasting(m: Mover) -> bool:
    """Stopped for its own reasons (not on our word) but still making way (`COAST_M_S`)."""
    return making_way(m) and not m.yielding


def _order(boats: Sequence[Mover]) -> list[Mover]:
    """Boats coasting to a stop of their own first (nobody can tell them to give way), then
    flying boats by work left (most first), then those waiting on our word; a boat that
    waits for a waiting boat after that one (so it is checked against where it stands)."""
    waiting = {m.id for m in boats if m.yielding}
    return sorted(
        boats,
        key=lambda m: (
            not coasting(m),
            m.yielding,
            m.yielding and m.waits_for in waiting,
            -m.left_m,
            m.id,
        ),
    )


def decide(
    boats: Sequence[Mover],
    min_separation_m: float,
    horizon_s: float = HORIZON_S,
    *,
    moving: Callable[[Mover], np.ndarray] | None = None,
    obstacles: Mapping[str, Sequence[NE]] | None = None,
    obstacle_reach_m: Mapping[str, float] | None = None,
    prefilter: bool = True,
) -> Decision:
    """Which boats must keep station now (see the module doc); `moving` gives a boat's
    moving prediction if it is at hand already (`track(m, True, horizon_s)`).

    `obstacles` are failed boats still in the water (by boat: a line from where each was
    last seen to its predicted stop): a boat whose prediction comes within the separation
    of one (or its `obstacle_reach_m`: the hull's clearance and drift) keeps station short
    of it, waiting for that boat. `prefilter=False` compares every pair exactly (the
    reference the bounding-box prefilter is tested against: the same decisions).
    """
    # A boat waiting now stays behind those flying, though its work left is now the more:
    # otherwise the two would swap at every tick.
    order = _order(boats)
    n = int(horizon_s / STEP_S) + 1
    planned = np.zeros((len(order), n, 2))
    # Each planned track's bounding box, kept with it: the prefilter before the exact
    # comparisons (which decide).
    lo = np.zeros((len(order), 2))
    hi = np.zeros((len(order), 2))
    live = np.zeros(len(order), dtype=bool)  # flying as planned: someone to wait for
    # Keeping station on our word: still there, and to be kept clear of, until it goes on.
    kept = np.zeros(len(order), dtype=bool)
    in_way_m = min_separation_m + KEEP_MARGIN_M
    wait: dict[str, str] = {}
    gaps: dict[tuple[str, str], float] = {}

    by_id = {m.id: m for m in order}
    # Where each boat standing comes to rest (parked, or keeping station on our word: a
    # boat still braking, at its stop): no stop is to end within the separation of one.
    # A boat keeping station is planned only after those flying, so it is looked up here.
    standing = [o for o in order if o.yielding or (o.parked and not o.moving)]
    rests = np.asarray([track(o, False, 0.0)[0] for o in standing], dtype=float).reshape(-1, 2)
    standing_at = {o.id: i for i, o in enumerate(standing)}

    def stops_near(bid: str, at: np.ndarray) -> bool:
        """Whether a boat coming to rest at `at` is within the separation of one standing."""
        d = np.hypot(*(rests - at).T)
        own = standing_at.get(bid)
        if own is not None:
            d[own] = np.inf
        return bool(np.any(d < min_separation_m))

    def waits_on(a: str, b: str) -> bool:
        """Whether boat a waits, through others perhaps, for boat b (this tick's word first)."""
        seen: set[str] = set()
        x: str | None = a
        while x is not None and x not in seen:
            seen.add(x)
            x = wait.get(x, by_id[x].waits_for if x in by_id else None)
            if x == b:
                return True
        return False

    def plan(j: int, predicted: np.ndarray) -> None:
        planned[j] = predicted
        lo[j], hi[j] = predicted.min(axis=0), predicted.max(axis=0)

    def stop_for(j: int, bid: str) -> None:
        wait[order[j].id] = bid
        plan(j, track(order[j], False, horizon_s))
        live[j], kept[j] = False, True

    for k, m in enumerate(order):
        if not (m.moving or m.yielding):
            plan(k, track(m, False, horizon_s))  # stopped for its own reasons
            # Still coasting to that stop: kept clear of, as a boat keeping station is.
            kept[k] = coasting(m)
            continue
        mine = moving(m) if moving is not None else track(m, True, horizon_s)
        stop = track(m, False, horizon_s)
        limit = min_separation_m + (RESUME_MARGIN_M if m.yielding else START_MARGIN_M)
        # Every boat before it at once: the least distance over the horizon to each, with
        # m flying on, and with m keeping station where it would stop.
        # Only the boats whose box comes within what either is compared with: the others
        # are farther, so left at inf they decide nothing, as exactly compared they would not.
        near = (
            np.arange(k)
            if not prefilter
            else np.flatnonzero(
                may_come_within(
                    lo[:k],
                    hi[:k],
                    np.minimum(mine.min(axis=0), stop.min(axis=0)),
                    np.maximum(mine.max(axis=0), stop.max(axis=0)),
                    max(limit, in_way_m),
                )
            )
        )
        gap = np.full(k, np.inf)
        blocks = np.full(k, np.inf)
        if near.size:
            gap[near] = least(planned[near], mine)
            blocks[near] = least(planned[near], stop)
        moves = True
        hard = False  # a reason to stop that is the separation itself, not its margin
        # A boat keeping station on our word is passed by nobody: m waits for it (unless
        # it waits for m: then it is let go, or not, when its own turn comes, below).
        for j in np.flatnonzero(kept[:k] & (gap < limit)):
            if waits_on(order[j].id, m.id):
                continue
            gaps[(order[j].id, m.id)] = float(gap[j])
            moves = False
            hard |= bool(gap[j] < min_separation_m)
            wait.setdefault(m.id, order[j].id)
        for j in np.flatnonzero(live[:k] & (gap < limit)):
            other = order[j]
            gaps[(other.id, m.id)] = float(gap[j])
            # m waits for the other to pass where it stops, unless it would be in the
            # other's way there and the other, stopped, would keep clearer of m flying on
            # (each in the other's way: the one that keeps them farther apart waits). A
            # boat waiting already stays so unless that is clearly better (no swapping).
            if blocks[j] < min_separation_m and moves:
                swap = closest(mine, track(other, False, horizon_s))
                keep = KEEP_MARGIN_M if m.yielding else 0.0
                # Swapping keeps the separation where staying would not: always better.
                if swap >= min_separation_m or swap > blocks[j] + keep:
                    stop_for(int(j), m.id)  # the other waits for m instead
                    continue
            moves = False
            hard |= bool(gap[j] < min_separation_m)
            wait.setdefault(m.id, other.id)
        for oid, seg in (obstacles or {}).items():
            if oid == m.id:
                continue
            # The separation alone: the obstacle's line is its stop already, and the re-plan
            # hands out lanes from a little beyond it (so a re-planned boat never waits).
            # A boat waiting for it goes on only 2 m beyond (it wanders keeping station: a
            # lane ~the separation off it flapped, wait, go, wait, in the three-boat flight).
            ds = route_distance(mine, [seg])
            d = float(np.min(ds))
            reach = (obstacle_reach_m or {}).get(oid, min_separation_m)
            # A boat already within the reach (the hull came to rest, or drifted, near it)
            # is kept short only of coming nearer: waiting there is no clearer than going
            # away, and it waited for ever (the quick pond ended blocked at 0.45 swept).
            limit = reach + (OBSTACLE_RESUME_M if m.yielding else 0.0)
            if float(ds[0]) < reach:
                limit = float(ds[0]) - OBSTACLE_CLOSER_M
            if d < limit:
                gaps[(oid, m.id)] = d
                moves = False
                hard |= d < reach
                wait.setdefault(m.id, oid)
        if not moves and not hard and stops_near(m.id, stop[0]):
            # Stopping here would leave it within the separation of a boat standing, for
            # a margin only (it flies on clear of every boat it would wait for): it flies
            # on past, and keeps station once its stop is clear (the three-boat flight,
            # 15 m: two boats keeping station 14.9 m apart, settling to 14.6 m).
            moves = True
            wait.pop(m.id, None)
        if moves:
            plan(k, mine)
            live[k] = True
            continue
        plan(k, stop)
        kept[k] = True
        # m keeps station: a boat flying by where it stops waits for it (it used to fly on
        # past a waiting boat, measured 6.5 m off one in the three-boat flight), except the
        # boat m waits for (chosen above as the one that passes it clearest).
        for j in np.flatnonzero(live[:k] & (blocks < in_way_m)):
            # Not a boat m waits for, through others perhaps: three waiting in a ring
            # stood for minutes in the three-boat flight (b1 for b3, b3 for b2, b2 for b1).
            # But one m waits for only through others (m for b2, b2 for it) is not the one
            # chosen to pass m: it waits too if, stopped, it keeps the separation from m
            # (the three-boat flight at 15 m: b1 passed b3, waiting for b2, at 9.0 m).
            if waits_on(m.id, order[j].id) and (
                wait.get(m.id, m.waits_for) == order[j].id
                or closest(track(order[j], False, horizon_s), planned[k]) < min_separation_m
            ):
                continue
            gaps[(order[j].id, m.id)] = float(blocks[j])
            stop_for(int(j), m.id)
    return Decision(wait, gaps)


def min_pair_distance(tracks: dict[str, np.ndarray]) -> float:
    """The least distance between any two of several equally sampled tracks."""
    best = math.inf
    for a, b in itertools.combinations(tracks, 2):
        best = min(best, closest(tracks[a], tracks[b]))
    return best


# --- parking a boat that has finished --------------------------------------------------

PARK_MARGIN_M = 5.0  # beyond the separation: its station keeping wanders, others' tracking too
PARK_KEEP_M = 2.0  # a parking spot is chosen again only once a route comes this much nearer


def route_distance(points: np.ndarray, routes: Sequence[Sequence[NE]]) -> np.ndarray:
    """Each point's least distance to any leg of the routes, (n,); inf with no routes."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    best = np.full(pts.shape[0], np.inf)
    for r in routes:
        leg_pts = np.asarray(r, dtype=float).reshape(-1, 2)
        if leg_pts.shape[0] == 0:
            continue
        if leg_pts.shape[0] == 1:
            best = np.minimum(best, np.hypot(*(pts - leg_pts[0]).T))
            continue
        a, b = leg_pts[:-1], leg_pts[1:]
        ab = b - a
        ll = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
        t = np.clip(np.einsum("pij,ij->pi", pts[:, None, :] - a[None], ab) / ll, 0.0, 1.0)
        q = a[None] + t[..., None] * ab[None]
        best = np.minimum(best, np.min(np.hypot(*(pts[:, None, :] - q).transpose(2, 0, 1)), axis=1))
    return best


def _sampled(path: Sequence[NE], step_m: float = 1.0) -> np.ndarray:
    """Points every `step_m` along a polyline (its ends included)."""
    out: list[NE] = [path[0]]
    for a, b in itertools.pairwise(path):
        n = max(int(math.dist(a, b) / step_m), 1)
        out += [
            (a[0] + (b[0] - a[0]) * k / n, a[1] + (b[1] - a[1]) * k / n) for k in range(1, n + 1)
        ]
    return np.asarray(out, dtype=float)


def park_kept(clear_m: float, chosen_clear_m: float | None, clearance_m: float) -> bool:
    """Whether a boat stays where it is or parks: `clear_m` from the routes now, its spot
    `chosen_clear_m` clear when chosen (the farthest when nothing was clear; None: no spot)."""
    if chosen_clear_m is None:
        return clear_m >= clearance_m
    return clear_m >= min(clearance_m, chosen_clear_m) - PARK_KEEP_M


def park_spot(
    here: NE,
    routes: Sequence[Sequence[NE]],
    candidates: Sequence[NE],
    clearance_m: float,
    transit: Callable[[NE, NE], list[NE]],
    *,
    min_separation_m: float,
) -> tuple[NE, list[NE]] | None:
    """Where a boat with nothing left to fly waits out of the others' way, and the way there.

    `routes` are what the other boats have left to fly (from where each is); `candidates`
    are points known to be water (the pieces' waypoints, the tracks flown). None when where
    it is is clear of every route by `clearance_m` already. Otherwise the nearest candidate
    (by its transit) that is clear, preferring one whose way there keeps `min_separation_m`
    from every route (crossing one, the separation rule makes someone wait); with no clear
    candidate, the one farthest from the routes, if farther than where it is.
    """
    if not routes or route_distance(np.asarray([here]), routes)[0] >= clearance_m:
        return None
    if not candidates:
        return None
    cand = np.asarray(candidates, dtype=float).reshape(-1, 2)
    clear = route_distance(cand, routes)
    ok = np.flatnonzero(clear >= clearance_m)
    if ok.size == 0:
        k = int(np.argmax(clear))
        if clear[k] <= route_distance(np.asarray([here]), routes)[0] + 1.0:
            return None
        spot = (float(cand[k, 0]), float(cand[k, 1]))
        return spot, transit(here, spot)
    # The nearest first as the crow flies; the transit (around islands) only for a few.
    ok = ok[np.argsort(np.hypot(*(cand[ok] - np.asarray(here)).T))][:12]
    best: tuple[tuple[bool, float], NE, list[NE]] | None = None
    for j in ok:
        spot = (float(cand[j, 0]), float(cand[j, 1]))
        way = transit(here, spot)
        length = sum(math.dist(a, b) for a, b in itertools.pairwise(way))
        crosses = bool(np.min(route_distance(_sampled(way), routes)) < min_separation_m)
        key = (crosses, length)
        if best is None or key < best[0]:
            best = (key, spot, way)
    assert best is not None
    return best[1], best[2]
