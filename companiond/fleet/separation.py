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
        out = np.empty((n, 2))
        out[:] = rest_point(m)  # np.tile's price, hundreds of boats a tick, for the same array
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


def rest_point(m: Mover) -> NE:
    """Where a boat told to keep station now comes to rest (`track(m, False)`'s point)."""
    # A boat flying now stops a little ahead, as does one still coasting or still braking
    # on our word; one stopped stays.
    return along(m.pos, m.path, stop_m(m)) if m.moving or making_way(m) else m.pos


def tracks(
    boats: Sequence[Mover],
    moving: bool | Sequence[bool],
    horizon_s: float = HORIZON_S,
    step_s: float = STEP_S,
) -> np.ndarray:
    """`track` of every boat at once, (boats, steps, 2): the same numbers, bit for bit.

    Hundreds of boats a tick: a handful of array operations for all of them, not a
    handful each. `np.interp`'s own arithmetic (the segment a time falls in, its slope,
    the end held) across all boats' routes padded to one length; a boat whose figures are
    not all finite is left to `track` itself (its own corner cases).
    """
    n = int(horizon_s / step_s) + 1
    flags = [moving] * len(boats) if isinstance(moving, bool) else list(moving)
    out = np.empty((len(boats), n, 2))
    if not boats:
        return out
    fly = [k for k, f in enumerate(flags) if f]
    for k, f in enumerate(flags):
        if not f:
            out[k] = rest_point(boats[k])
    if not fly:
        return out
    width = max(len(boats[k].path) for k in fly) + 1
    # Each route padded with its end (at +inf along it: never a segment found).
    cum = np.full((len(fly), width), np.inf)
    xs = np.empty((len(fly), width))
    ys = np.empty((len(fly), width))
    total = np.empty(len(fly))
    speed = np.empty(len(fly))
    count = np.empty(len(fly), dtype=np.intp)
    for r, k in enumerate(fly):
        m = boats[k]
        pts = [m.pos, *m.path]
        c = [0.0]
        for a, b in itertools.pairwise(pts):
            c.append(c[-1] + math.dist(a, b))  # `track`'s sums, in its order
        p = len(pts)
        cum[r, :p] = c
        xs[r, :p] = [q[0] for q in pts]
        ys[r, :p] = [q[1] for q in pts]
        xs[r, p:], ys[r, p:] = pts[-1]
        total[r], speed[r], count[r] = c[-1], m.speed_m_s, p
    finite = np.isfinite(xs).all() and np.isfinite(ys).all() and np.isfinite(speed).all()
    if not finite or (speed < 0).any():
        for k in fly:
            out[k] = track(boats[k], True, horizon_s, step_s)
        return out
    s = np.minimum(_steps(n, step_s)[None, :] * speed[:, None], total[:, None])
    # The segment each time falls in: the last point at or before it (np.interp's pick).
    j = np.sum(cum[:, None, :] <= s[:, :, None], axis=2) - 1
    j = np.minimum(j, np.maximum(count - 2, 0)[:, None])
    j1 = np.minimum(j + 1, (count - 1)[:, None])
    x0 = np.take_along_axis(cum, j, axis=1)
    x1 = np.take_along_axis(cum, j1, axis=1)
    at_end = s >= total[:, None]
    on_point = s == x0
    with np.errstate(divide="ignore", invalid="ignore"):
        dx = x1 - x0
        for col, coord in ((0, xs), (1, ys)):
            y0 = np.take_along_axis(coord, j, axis=1)
            y1 = np.take_along_axis(coord, j1, axis=1)
            v = (y1 - y0) / dx * (s - x0) + y0
            v = np.where(on_point, y0, v)
            end = coord[np.arange(len(fly)), count - 1][:, None]
            out[fly, :, col] = np.where(at_end, end, v)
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
    out: np.ndarray = (gap < reach).all(axis=1)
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

    def first_within_each(
        self,
        pos: Sequence[NE],
        mines: np.ndarray,
        reach_m: float,
        limit_m: float,
        *,
        skip: Sequence[str],
        exclude: np.ndarray,
    ) -> list[str | None]:
        """For each of several tracks `mines` (k, steps, 2) from `pos`, what `near` (within
        `reach_m`, but `skip`), `may_come_within`, dropping `exclude` (k, boats) and
        `first_within` (`limit_m`) give one by one: all at once (the same boats)."""
        out: list[str | None] = [None] * len(pos)
        if not self.ids or not len(pos):
            return out
        fpos, ftracks = self._stacked()
        here = np.asarray(pos, dtype=float)
        d = np.hypot(fpos[None, :, 0] - here[:, None, 0], fpos[None, :, 1] - here[:, None, 1])
        for r, bid in enumerate(skip):
            k = self._index.get(bid)
            if k is not None:
                d[r, k] = math.inf
        if self._boxes is None:
            self._boxes = boxes(ftracks)
        lo, hi = self._boxes
        mine_lo, mine_hi = boxes(mines)
        keep = (d <= reach_m) & ~exclude
        for ax in (0, 1):
            gap = np.maximum(
                lo[None, :, ax] - mine_hi[:, None, ax], mine_lo[:, None, ax] - hi[None, :, ax]
            )
            keep &= gap < limit_m + 1e-6  # `may_come_within`'s slack
        rows, cols = keep.nonzero()  # by track, then in the boats' order
        for c in range(0, rows.size, PAIRS_CHUNK):
            r, f = rows[c : c + PAIRS_CHUNK], cols[c : c + PAIRS_CHUNK]
            dd = ftracks[f] - mines[r]  # as `least`: each boat's track minus the one
            sq = dd[..., 0] * dd[..., 0] + dd[..., 1] * dd[..., 1]
            hit = np.sqrt(np.min(sq, axis=1)) < limit_m
            for row, col in zip(r[hit].tolist(), f[hit].tolist(), strict=True):
                if out[row] is None:
                    out[row] = self.ids[col]
        return out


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
    batched: bool = True,
) -> Decision:
    """Which boats must keep station now (see the module doc); `moving` gives a boat's
    moving prediction if it is at hand already (`track(m, True, horizon_s)`).

    `obstacles` are failed boats still in the water (by boat: a line from where each was
    last seen to its predicted stop): a boat whose prediction comes within the separation
    of one (or its `obstacle_reach_m`: the hull's clearance and drift) keeps station short
    of it, waiting for that boat. `prefilter=False` compares every pair exactly (the
    reference the bounding-box prefilter is tested against: the same decisions);
    `batched=False` predicts each boat by itself with `track` (the reference `tracks`,
    every boat's predictions at once, is tested against: the same numbers).
    """
    # A boat waiting now stays behind those flying, though its work left is now the more:
    # otherwise the two would swap at every tick.
    order = _order(boats)
    n = int(horizon_s / STEP_S) + 1
    count = len(order)
    # Each boat's two predictions, flying on and keeping station where it would stop, and
    # their bounding boxes: made once, all boats at once (hundreds a tick).
    flies = [m.moving or m.yielding for m in order]
    if batched:
        stops = tracks(order, False, horizon_s)
        if moving is None:
            mines = tracks(order, flies, horizon_s)
        else:
            mines = np.zeros((count, n, 2))
            for k, m in enumerate(order):
                if flies[k]:
                    mines[k] = moving(m)
    else:
        stops = np.stack([track(m, False, horizon_s) for m in order]) if order else np.zeros(0)
        mines = np.zeros((count, n, 2))
        for k, m in enumerate(order):
            if flies[k]:
                mines[k] = moving(m) if moving is not None else track(m, True, horizon_s)
    if count == 0:
        return Decision({}, {})
    stop_lo, stop_hi = boxes(stops)
    mine_lo, mine_hi = boxes(mines)
    # What either of a boat's predictions spans: what the prefilter compares it by.
    both_lo, both_hi = np.minimum(mine_lo, stop_lo), np.maximum(mine_hi, stop_hi)
    in_way_m = min_separation_m + KEEP_MARGIN_M
    limits = [min_separation_m + (RESUME_MARGIN_M if m.yielding else START_MARGIN_M) for m in order]
    # Which prediction each boat is planned by (flying on, or where it stops), and its box:
    # the prefilter before the exact comparisons (which decide).
    plan_mine = [False] * count
    planned = np.zeros((count, n, 2)) if not batched else None
    lo = np.zeros((count, 2))
    hi = np.zeros((count, 2))
    table: _Pairs | None = None
    if batched:
        table = _Pairs(order, flies, mines, stops, both_lo=both_lo, both_hi=both_hi,
                       limits=limits, in_way_m=in_way_m, prefilter=prefilter)  # fmt: skip
    live = [False] * count  # flying as planned: someone to wait for
    # Keeping station on our word: still there, and to be kept clear of, until it goes on.
    kept = [False] * count
    wait: dict[str, str] = {}
    gaps: dict[tuple[str, str], float] = {}

    # Whom each boat waits for on our word so far (a boat not in the fleet: nobody).
    before = {m.id: m.waits_for for m in order}
    # Where each boat standing comes to rest (parked, or keeping station on our word: a
    # boat still braking, at its stop): no stop is to end within the separation of one.
    # A boat keeping station is planned only after those flying, so it is looked up here.
    standing = [o for o in order if o.yielding or (o.parked and not o.moving)]
    rests = np.asarray([rest_point(o) for o in standing], dtype=float).reshape(-1, 2)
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
            x = wait[x] if x in wait else before.get(x)
            if x == b:
                return True
        return False

    def planned_of(j: int) -> np.ndarray:
        out: np.ndarray = mines[j] if plan_mine[j] else stops[j]
        return out

    def plan(j: int, flying: bool) -> None:
        plan_mine[j] = flying
        if planned is not None:
            planned[j] = mines[j] if flying else stops[j]
            lo[j], hi[j] = (mine_lo[j], mine_hi[j]) if flying else (stop_lo[j], stop_hi[j])

    def stop_for(j: int, bid: str) -> None:
        wait[order[j].id] = bid
        plan(j, False)
        live[j], kept[j] = False, True

    def compared(k: int) -> tuple[list[int], list[float], list[float]]:
        """The boats before k that may come near it, and the least distance of each, as
        planned now, to k flying on (gap) and to k stopped (blocks)."""
        if table is not None:
            return table.of(k, plan_mine)
        assert planned is not None
        # Only the boats whose box comes within what either is compared with: the others
        # are farther, so (left out) they decide nothing, as exactly compared they would not.
        near = (
            np.arange(k)
            if not prefilter
            else may_come_within(
                lo[:k], hi[:k], both_lo[k], both_hi[k], max(limits[k], in_way_m)
            ).nonzero()[0]
        )
        if not near.size:
            return [], [], []
        return (
            near.tolist(),
            least(planned[near], mines[k]).tolist(),
            least(planned[near], stops[k]).tolist(),
        )

    for k, m in enumerate(order):
        if not flies[k]:
            plan(k, False)  # stopped for its own reasons
            # Still coasting to that stop: kept clear of, as a boat keeping station is.
            kept[k] = coasting(m)
            continue
        mine = mines[k]
        limit = limits[k]
        # Every boat before it at once: the least distance over the horizon to each, with
        # m flying on, and with m keeping station where it would stop.
        near, gap, blocks = compared(k)
        moves = True
        hard = False  # a reason to stop that is the separation itself, not its margin
        # A boat keeping station on our word is passed by nobody: m waits for it (unless
        # it waits for m: then it is let go, or not, when its own turn comes, below).
        for j, g in zip(near, gap, strict=True):
            if not (kept[j] and g < limit) or waits_on(order[j].id, m.id):
                continue
            gaps[(order[j].id, m.id)] = g
            moves = False
            hard |= g < min_separation_m
            wait.setdefault(m.id, order[j].id)
        # Those flying as planned now (a boat let go below is no longer, the others stay).
        for j, g, b in [
            x for x in zip(near, gap, blocks, strict=True) if live[x[0]] and x[1] < limit
        ]:
            other = order[j]
            gaps[(other.id, m.id)] = g
            # m waits for the other to pass where it stops, unless it would be in the
            # other's way there and the other, stopped, would keep clearer of m flying on
            # (each in the other's way: the one that keeps them farther apart waits). A
            # boat waiting already stays so unless that is clearly better (no swapping).
            if b < min_separation_m and moves:
                swap = closest(mine, stops[j])
                keep = KEEP_MARGIN_M if m.yielding else 0.0
                # Swapping keeps the separation where staying would not: always better.
                if swap >= min_separation_m or swap > b + keep:
                    stop_for(j, m.id)  # the other waits for m instead
                    continue
            moves = False
            hard |= g < min_separation_m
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
        if not moves and not hard and stops_near(m.id, stops[k][0]):
            # Stopping here would leave it within the separation of a boat standing, for
            # a margin only (it flies on clear of every boat it would wait for): it flies
            # on past, and keeps station once its stop is clear (the three-boat flight,
            # 15 m: two boats keeping station 14.9 m apart, settling to 14.6 m).
            moves = True
            wait.pop(m.id, None)
        if moves:
            plan(k, True)
            live[k] = True
            continue
        plan(k, False)
        kept[k] = True
        # m keeps station: a boat flying by where it stops waits for it (it used to fly on
        # past a waiting boat, measured 6.5 m off one in the three-boat flight), except the
        # boat m waits for (chosen above as the one that passes it clearest).
        for j, b in [x for x in zip(near, blocks, strict=True) if live[x[0]] and x[1] < in_way_m]:
            # Not a boat m waits for, through others perhaps: three waiting in a ring
            # stood for minutes in the three-boat flight (b1 for b3, b3 for b2, b2 for b1).
            # But one m waits for only through others (m for b2, b2 for it) is not the one
            # chosen to pass m: it waits too if, stopped, it keeps the separation from m
            # (the three-boat flight at 15 m: b1 passed b3, waiting for b2, at 9.0 m).
            if waits_on(m.id, order[j].id) and (
                wait.get(m.id, m.waits_for) == order[j].id
                or closest(stops[j], planned_of(k)) < min_separation_m
            ):
                continue
            gaps[(order[j].id, m.id)] = b
            stop_for(j, m.id)
    return Decision(wait, gaps)


# Pairs of boats compared at once, at most this many a pass (the memory: 4 distances of
# 51 steps each, about 3 kB a pair).
PAIRS_CHUNK = 4096


class _Pairs:
    """Every pair of boats that may come near (the box prefilter, once for all), with the
    least distance of each of the earlier boat's two predictions to each of the later's:
    what `decide` compares, all at once instead of boat by boat (the same numbers)."""

    def __init__(
        self,
        order: Sequence[Mover],
        flies: Sequence[bool],
        mines: np.ndarray,
        stops: np.ndarray,
        *,
        both_lo: np.ndarray,
        both_hi: np.ndarray,
        limits: Sequence[float],
        in_way_m: float,
        prefilter: bool,
    ) -> None:
        count = len(order)
        # Boat k against each boat j before it: only a boat k that flies compares; each
        # within its reach of where either of j's predictions goes (a box holding the one
        # j is planned by, whichever it is: more pairs than the planned box, never fewer).
        near = np.tril(np.ones((count, count), dtype=bool), -1)
        near &= np.asarray(flies, dtype=bool)[:, None]
        if prefilter:
            reach = np.maximum(np.asarray(limits, dtype=float), in_way_m) + 1e-6
            # [k, j]: the boxes' gap on each axis (as `may_come_within`, k the one compared).
            for ax in (0, 1):
                lo, hi = both_lo[:, ax], both_hi[:, ax]
                near &= (
                    np.maximum(lo[None, :] - hi[:, None], lo[:, None] - hi[None, :])
                    < reach[:, None]
                )
        later, earlier = near.nonzero()
        self.start = np.searchsorted(later, np.arange(count + 1)).tolist()
        self.earlier: list[int] = earlier.tolist()
        pairs = np.stack([mines, stops], axis=1)  # (boats, 2, steps, 2)
        out = np.empty((later.size, 2, 2))
        for c in range(0, later.size, PAIRS_CHUNK):
            e, lt = earlier[c : c + PAIRS_CHUNK], later[c : c + PAIRS_CHUNK]
            d = pairs[e][:, :, None] - pairs[lt][:, None, :]  # j's minus k's, as `least`
            # `least`'s sum of two squares (its einsum's, the same number: two terms).
            sq = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]
            out[c : c + PAIRS_CHUNK] = np.sqrt(np.min(sq, axis=3))
        # By pair: [j flying, j stopped] x [k flying, k stopped].
        self.d: list[list[list[float]]] = out.tolist()

    def of(self, k: int, plan_mine: Sequence[bool]) -> tuple[list[int], list[float], list[float]]:
        """The boats before k that may come near it, and the least distance of each, as
        planned now, to k flying on and to k stopped."""
        a, b = self.start[k], self.start[k + 1]
        near = self.earlier[a:b]
        gap, blocks = [], []
        for j, d in zip(near, self.d[a:b], strict=True):
            row = d[0] if plan_mine[j] else d[1]
            gap.append(row[0])
            blocks.append(row[1])
        return near, gap, blocks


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
