"""Boustrophedon coverage of a lake with islands, in local metres.

The design, in order:
1. *Headland loops*: one or more passes round every shore and island at ``x``, ``x + d``, …
   inside the safe water (``x = d/2``, or more where the turning radius needs it). They
   sweep the band along the shore, where lanes end, and leave room for the turns.
2. *Lanes*: the water less that band, cut by parallel lines ``d`` apart at the lane angle
   (given, or searched at 5° then 1° steps for the fewest turns and least length).
3. *Cells*: a boustrophedon decomposition on the lanes themselves: a lane joins the cell
   of the lane below when each is the other's only overlapping neighbour, so that islands
   and concave shores split the water into cells each flown as one back-and-forth.
4. *Turns*: where lanes are at least ``2R`` apart, flat U turns; otherwise the lanes of a
   cell are flown in a skip order (every ``s``-th lane, ``s·d >= 2R``) and the few hops
   closer than ``2R`` become loop (Ω) turns beyond the lane ends.
5. *Route*: from the entry nearest the start, the nearest unflown cell or loop next;
   every transit between them is a shortest path on the water (`transit.Transits`).
"""

from __future__ import annotations

import itertools
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely import affinity
from shapely.geometry import LineString, Point, Polygon, box
from shapely.geometry.base import BaseGeometry

from companiond.coverage.flown import WIDE_TURN_FACTOR, flown_track
from companiond.coverage.geometry import QUAD_SEGS, CoverageError, check_spacing, parts
from companiond.coverage.route import Piece, PieceKind, Route, raster_coverage, turn_radii
from companiond.coverage.transit import Transits
from companiond.coverage.turns import chord_m, lane_turn, omega_reach, u_reach

log = logging.getLogger(__name__)

Point2 = tuple[float, float]

# Seconds a turn costs beyond its length, in the angle search (a boat slows into it).
TURN_PENALTY_S = 5.0
MIN_LANE_M = 0.5
LOOP_STRETCH_M = 100.0
# Entry points tried on a headland loop for a transit of turns the boat can fly.
ENTRY_CANDIDATES = 24
# A lane's ends are pulled back in these steps, as far as FLOWN_CUT_RADII turning radii (and
# the overshoot), until the turn between them, flown by a boat that overshoots, fits.
FLOWN_CUT_STEP_M = 1.0
FLOWN_CUT_RADII = 2.0
# The flown checks turn this much wider than the planned radius too (`flown.WIDE_TURN_FACTOR`).
FLOWN_RADIUS_FACTOR = WIDE_TURN_FACTOR
# Tried in turn: that wider turn, then the planned radius itself where the water leaves no
# room for the wider one.
FLOWN_FACTORS = (FLOWN_RADIUS_FACTOR, 1.0)
# The kinematic boat's step in these checks (coarser passes its waypoints early, less wide).
FLOWN_STEP_M = 0.25
# A flown check begins this many contexts back at most (`_Builder._behind`).
BEHIND_CONTEXTS = 3.0
# How far past the water a flown track may stray and still count as on it (the sampled
# arcs and the kinematic boat's 0.25 m steps).
FLOWN_SLACK_M = 0.05


@dataclass(frozen=True, slots=True)
class Lane:
    """One lane of a cell, from x0 to x1 at height y (lane frame)."""

    x0: float
    x1: float
    y: float
    level: int
    # How far the lane may run on so that its swath's flat end leaves no gap where the
    # lane region widens within half a lane of the line (a slanted shore).
    x0_ext: float
    x1_ext: float

    def ends(self, direction: int, extended: bool) -> tuple[Point2, Point2]:
        """Start and end of the lane flown in a direction (+1: towards +x)."""
        a, b = (self.x0_ext, self.x1_ext) if extended else (self.x0, self.x1)
        return ((a, self.y), (b, self.y)) if direction > 0 else ((b, self.y), (a, self.y))


@dataclass(slots=True)
class Cell:
    """Lanes flown as one back-and-forth, bottom to top."""

    lanes: list[Lane] = field(default_factory=list)


@dataclass(frozen=True, slots=True)
class LakePlan:
    """A planned route and how it was made."""

    route: Route
    angle_deg: float  # lane heading, degrees clockwise from north, 0-180
    cells: int
    lanes: int
    loops: int
    skip: int  # lanes skipped per turn (1 = plain boustrophedon)
    region: BaseGeometry  # what the route covers (local metres)
    # Where a transit had to turn tighter than the radius (local metres): the water left
    # no room for a flyable one.
    tight: tuple[Point2, ...] = ()
    # The route flown by a boat of the turning radius that overshoots its sharp corners
    # (`flown.flown_track`): how far at most it leaves the water the plan keeps to (m), and
    # how many metres of its track lie off it; how many lane ends were pulled back for it.
    flown_off_m: float = 0.0
    flown_off_len_m: float = 0.0
    shortened: int = 0


def _rotation_deg(angle_deg: float) -> float:
    # A lane heading θ (clockwise from north) points at (sin θ, cos θ) in (east, north):
    # mathematically 90° - θ from the x axis; rotating the world by θ - 90° lays it on x.
    return angle_deg - 90.0


def skip_order(n: int, s: int) -> list[int]:
    """Lane indices 0..n-1 so that most hops are s lanes: class 0 up, class 1 down, …"""
    if s <= 1:
        return list(range(n))
    order: list[int] = []
    for r in range(min(s, n)):
        cls = list(range(r, n, s))
        order += cls if r % 2 == 0 else cls[::-1]
    return order


def skip_for(spacing: float, radius: float) -> int:
    """How many lanes apart consecutive lanes must be for a U turn of ``radius``."""
    if radius <= 0 or spacing >= 2 * radius:
        return 1
    return math.ceil(2 * radius / spacing - 1e-9)


def _levels(region: BaseGeometry, spacing: float) -> np.ndarray:
    _, y0, _, y1 = region.bounds
    h = y1 - y0
    n = max(1, math.ceil(h / spacing - 1e-9))
    return np.asarray(y0 + (h - (n - 1) * spacing) / 2 + spacing * np.arange(n), dtype=float)


def _cut(
    region: BaseGeometry, ys: np.ndarray, bridge: BaseGeometry | None = None
) -> list[list[tuple[float, float]]]:
    """The lane segments at each level; with ``bridge``, neighbours on one level are joined
    where the line between them lies on that water (a gap made by the headland band
    only, as in a corridor between an island and the shore: the loops there cannot reach)."""
    x0, _, x1, _ = region.bounds
    lines = shapely.linestrings(
        np.stack(
            [
                np.column_stack([np.full_like(ys, x0 - 1), ys]),
                np.column_stack([np.full_like(ys, x1 + 1), ys]),
            ],
            axis=1,
        )
    )
    out: list[list[tuple[float, float]]] = []
    for geom, y in zip(shapely.intersection(lines, region), ys, strict=True):
        segs: list[tuple[float, float]] = []
        for part in shapely.get_parts(geom):
            if isinstance(part, LineString) and part.length >= MIN_LANE_M:
                xs = shapely.get_coordinates(part)[:, 0]
                segs.append((float(xs.min()), float(xs.max())))
        segs.sort()
        if bridge is not None:
            joined: list[tuple[float, float]] = []
            for seg in segs:
                if joined and bridge.covers(LineString([(joined[-1][1], y), (seg[0], y)])):
                    joined[-1] = (joined[-1][0], seg[1])
                else:
                    joined.append(seg)
            segs = joined
        out.append(segs)
    return out


def lane_cost(lane_region: BaseGeometry, angle_deg: float, spacing: float, turn_m: float) -> float:
    """Lane length plus a cost per lane end, for the lanes at one angle.

    Each lane is counted as long as its strip (the lane ± d/2) reaches into the lane
    region, which is how far `extend_lanes` runs it: lanes nearly parallel to a shore
    run long and are charged for it. Over 100 lanes, every k-th strip stands for k.
    """
    rot = affinity.rotate(lane_region, _rotation_deg(angle_deg), origin=(0, 0))
    ys = _levels(rot, spacing)
    stride = max(1, len(ys) // 100)
    ys = ys[::stride]
    x0, _, x1, _ = rot.bounds
    strips = shapely.box(x0 - 1, ys - spacing / 2, x1 + 1, ys + spacing / 2)
    pieces = shapely.get_parts(shapely.intersection(strips, rot))
    pieces = pieces[shapely.area(pieces) > 0]
    b = shapely.bounds(pieces)
    return stride * (float((b[:, 2] - b[:, 0]).sum()) + turn_m * len(pieces))


def _edge_angles(region: BaseGeometry) -> list[float]:
    # Headings (0-180) of the sides of the region's minimum rotated rectangle.
    xy = np.asarray(region.minimum_rotated_rectangle.exterior.coords)
    return [
        math.degrees(math.atan2(x1 - x0, y1 - y0)) % 180.0
        for (x0, y0), (x1, y1) in itertools.pairwise(xy[:3])
    ]


def search_angle(
    lane_region: BaseGeometry,
    spacing: float,
    turn_m: float,
    progress: Callable[[str], None] | None = None,
) -> float:
    """The lane heading (degrees, 0-180) of least lane-plus-turn cost: 5° steps, then 1°.

    Costs within 1% of the least are a tie, broken towards the sides of the region's
    minimum rotated rectangle (lanes square to a rectangular lake, not 1° off).
    """
    edges = _edge_angles(lane_region)
    lane_region = lane_region.simplify(spacing / 10)
    costs: dict[float, float] = {
        float(a): lane_cost(lane_region, a, spacing, turn_m) for a in range(0, 180, 5)
    }
    costs.update({round(e, 1): lane_cost(lane_region, round(e, 1), spacing, turn_m) for e in edges})
    best = min(costs, key=lambda a: costs[a])
    for a in range(int(best) - 4, int(best) + 5):
        if a % 180 not in costs:
            costs[a % 180] = lane_cost(lane_region, a % 180, spacing, turn_m)
    least = min(costs.values())

    def off_edge(a: float) -> float:
        return min(min(abs(a - e) % 180, 180 - abs(a - e) % 180) for e in edges)

    ties = [a for a, c in costs.items() if c <= least * 1.01]
    angle = float(min(ties, key=lambda a: (off_edge(a), costs[a])))
    if progress:
        progress(f"angle search: {len(costs)} angles, best {angle:g}°")
    return angle


def decompose(levels: list[list[tuple[float, float]]], ys: np.ndarray) -> list[Cell]:
    """Cells of lanes: a lane continues the cell below when their overlap is one-to-one."""
    cells: list[Cell] = []
    prev: list[tuple[tuple[float, float], int]] = []  # (segment, cell index) one level down
    for k, segs in enumerate(levels):
        cur: list[tuple[tuple[float, float], int]] = []
        for seg in segs:
            below = [(s, c) for s, c in prev if s[0] < seg[1] and seg[0] < s[1]]
            cell_id = -1
            if len(below) == 1:
                s_below = below[0][0]
                above = [t for t in segs if t[0] < s_below[1] and s_below[0] < t[1]]
                if len(above) == 1:
                    cell_id = below[0][1]
            if cell_id < 0:
                cells.append(Cell())
                cell_id = len(cells) - 1
            cells[cell_id].lanes.append(Lane(seg[0], seg[1], float(ys[k]), k, seg[0], seg[1]))
            cur.append((seg, cell_id))
        prev = cur
    return cells


def extend_lanes(
    cells: list[Cell], lane_region: BaseGeometry, water: BaseGeometry, d: float
) -> None:
    """Run each lane on to where the lane region ends within half a lane of it."""
    x_lo, _, x_hi, _ = lane_region.bounds
    for cell in cells:
        for i, lane in enumerate(cell.lanes):
            strip = box(x_lo - 1, lane.y - d / 2, x_hi + 1, lane.y + d / 2)
            lo, hi = lane.x0, lane.x1
            for part in parts(lane_region.intersection(strip)):
                px0, _, px1, _ = part.bounds
                if px0 < lane.x1 and lane.x0 < px1:
                    lo, hi = min(lo, px0), max(hi, px1)
            x0e, x1e = lane.x0, lane.x1
            if lo < lane.x0 - 1e-6 and water.covers(LineString([(lo, lane.y), (lane.x0, lane.y)])):
                x0e = lo
            if hi > lane.x1 + 1e-6 and water.covers(LineString([(lane.x1, lane.y), (hi, lane.y)])):
                x1e = hi
            cell.lanes[i] = Lane(lane.x0, lane.x1, lane.y, lane.level, x0e, x1e)


def _loop_rings(region: BaseGeometry, offset: float, radius: float) -> list[np.ndarray]:
    """The rings ``offset`` inside the region's shores, each rounded to ``radius``.

    Ring by ring: the outer shore's ring opened by R (its corners rounded), each island's
    closed by R (its notches filled). An opening of the whole water at once would also
    close every passage narrower than 2·(offset + R), as between an island and the shore
    of a small pond, and leave that island without a loop.
    """
    if radius <= 0:
        inner = region.buffer(-offset, quad_segs=QUAD_SEGS, join_style="mitre")
        return [
            np.asarray(ring.coords)
            for poly in parts(inner)
            for ring in (poly.exterior, *poly.interiors)
            if ring.length > 1.0
        ]
    out: list[np.ndarray] = []
    wet = region.buffer(1e-6)
    for poly in parts(region.buffer(-offset, quad_segs=QUAD_SEGS)):
        shore = Polygon(poly.exterior).buffer(-radius, quad_segs=QUAD_SEGS)
        rings = [p.exterior for p in parts(shore.buffer(radius, quad_segs=QUAD_SEGS))]
        for hole in poly.interiors:
            # Closed (its notches filled) and opened (its corners rounded) by R: sides
            # ``offset`` off the island, corners of R that stay off it where it is big
            # enough (`wet` refuses a ring that cuts into it; the far ring stands in).
            island = Polygon(hole).buffer(radius, quad_segs=QUAD_SEGS)
            island = island.buffer(-2 * radius, quad_segs=QUAD_SEGS)
            rings += [p.exterior for p in parts(island.buffer(radius, quad_segs=QUAD_SEGS))]
        out += [np.asarray(r.coords) for r in rings if r.length > 1.0 and wet.covers(r)]
    return out


def _even(ring: np.ndarray, step: float) -> np.ndarray:
    """A closed ring resampled at even steps of about ``step``: its arcs keep their
    radius through the waypoints' 1 m gap, which would drop buffer vertices unevenly.
    (Only once the rings are chosen: three points of a resampled arc of R lie on a circle
    up to ~4 % smaller where it meets a straight, which `_ring_radius` would refuse.)"""
    line = LineString(ring)
    n = max(4, math.ceil(line.length / step))
    pts = shapely.get_coordinates(
        shapely.line_interpolate_point(line, np.linspace(0.0, line.length, n + 1))
    )
    pts[-1] = pts[0]
    return np.asarray(pts)


def _ring_radius(ring: np.ndarray) -> float:
    closed = np.concatenate([ring, ring[1:3]]) if np.allclose(ring[0], ring[-1]) else ring
    radii = turn_radii(closed)
    return float(radii.min()) if radii.size else math.inf


def _headland(region: BaseGeometry, near: float, far: float, radius: float) -> list[np.ndarray]:
    """Loops at ``near`` from the shore, or at ``far`` round a shore whose corners there
    would be tighter than the turning radius (an island's corners rounded by the margin)."""
    rings = _loop_rings(region, near, radius)
    if far <= near + 1e-9 or radius <= 0:
        return rings
    good = [g for g in rings if _ring_radius(g) >= radius * 0.995]
    if len(good) == len(rings):
        return rings
    bad = [LineString(g) for g in rings if _ring_radius(g) < radius * 0.995]
    reach = far - near + 1e-6
    out = list(good)
    for g in _loop_rings(region, far, radius):
        line = LineString(g)
        if any(line.distance(b) <= reach for b in bad):
            out.append(g)
    return out


@dataclass(slots=True)
class _Task:
    kind: str  # "cell" or "loop"
    cell: Cell | None = None
    ring: np.ndarray | None = None


def _cell_entries(cell: Cell, s: int) -> list[tuple[list[int], int, tuple[float, float]]]:
    n = len(cell.lanes)
    base = skip_order(n, s)
    out = []
    for order in (base, [n - 1 - i for i in base]):
        for d0 in (1, -1):
            lane = cell.lanes[order[0]]
            out.append((order, d0, lane.ends(d0, True)[0]))
    return out


def _cell_exit(cell: Cell, order: list[int], d0: int) -> tuple[float, float]:
    last = cell.lanes[order[-1]]
    dl = d0 if (len(order) - 1) % 2 == 0 else -d0
    return last.ends(dl, True)[1]


def _ring_from(ring: np.ndarray, p: tuple[float, float]) -> np.ndarray:
    # Start at the ring's vertex nearest p: a new vertex on a chord would kink the arc.
    closed = ring[:-1] if np.allclose(ring[0], ring[-1]) else ring
    i = int(np.argmin(np.hypot(*(closed - np.asarray(p)).T)))
    rolled = np.roll(closed, -i, axis=0)
    return np.concatenate([rolled, rolled[:1]])


class _Builder:
    def __init__(
        self,
        water: BaseGeometry,
        transits: Transits,
        radius: float,
        overshoot: float | None = None,
    ) -> None:
        self.water = water
        self.transits = transits
        self.radius = radius
        # None: the turns are not flown first (the planner as it was before the check).
        self.checked = overshoot is not None and radius > 0
        self.overshoot = overshoot or 0.0
        self.route = Route()
        self.tight: list[Point2] = []  # where a transit had to turn tighter than the radius
        self.shortened = 0  # lane ends pulled back so that the turn between them is flown
        self._slack = water.buffer(FLOWN_SLACK_M)
        shapely.prepare(self._slack)

    def flies(self, xy: np.ndarray, factor: float = FLOWN_RADIUS_FACTOR) -> bool:
        """Whether a boat flying ``xy`` (a lane's end, its turn, the next lane's start) keeps
        on the water, running on ``overshoot`` past its sharp corners (`flown.flown_track`),
        turning at the planned radius and at ``factor`` times it; always, for a boat that
        turns on the spot."""
        return all(self.strays(xy, f) == 0.0 for f in {1.0, factor})

    def strays(self, xy: np.ndarray, factor: float = 1.0) -> float:
        """How far (m) the boat flying ``xy`` at ``factor`` times the radius leaves the water
        (`flies`): 0 on it, inf where it never reaches a waypoint."""
        if not self.checked:
            return 0.0
        # As the boat is given them: the waypoints, no two closer than 1 m (which can merge
        # an arc's first chords into a corner sharp enough for the overshoot to bite).
        wps = Route([Piece("lane", np.asarray(xy, dtype=float))]).waypoints()
        flown = flown_track(wps, self.radius * factor, 0.0, None, self.overshoot, step=FLOWN_STEP_M)
        if flown is None:
            return math.inf
        pts = shapely.points(flown[0][:, 0], flown[0][:, 1])
        off = ~shapely.covers(self._slack, pts)
        return float(shapely.distance(self.water, pts[off]).max()) if off.any() else 0.0

    def _context(self) -> float:
        # How much of a lane either side of a turn its flown check includes: the boat
        # arrives on the lane and settles back on the next one.
        return 2.0 * self.radius + self.overshoot + 2.0

    def _behind(self, a: Point2, far: float) -> np.ndarray:
        """The route's last ``far`` metres up to ``a`` (where it ends), and the turns,
        transits or loops before them back onto a lane (up to BEHIND_CONTEXTS times
        ``far``): how the boat arrives. Begun inside the turn before a short lane, the boat
        would fly that turn's end as drawn, not as it overshoots, and judge the next turn
        from a place it is not in (a 19 m lane's turn passed here, strayed 0.06 m flown
        with the whole route)."""
        xy = self.route.xy if self.route.pieces else np.zeros((0, 2))
        if not len(xy) or math.dist((float(xy[-1][0]), float(xy[-1][1])), a) > 1e-6:
            return np.asarray([a], dtype=float)
        bends = 0.0
        for piece in reversed(self.route.pieces):
            if piece.kind == "lane" or bends > (BEHIND_CONTEXTS - 1) * far:
                break
            bends += float(np.hypot(*np.diff(piece.xy, axis=0).T).sum())
        far += min(bends, (BEHIND_CONTEXTS - 1) * far)
        run = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy[::-1], axis=0).T))])
        k = int(np.searchsorted(run, far)) + 1
        return np.asarray(xy[::-1][:k][::-1], dtype=float)

    def heading(self) -> float | None:
        """Where the route heads at its end (radians from +x); None before it moves."""
        xy = self.route.pieces[-1].xy if self.route.pieces else np.zeros((0, 2))
        if len(xy) < 2:
            return None
        d = xy[-1] - xy[-2]
        return math.atan2(float(d[1]), float(d[0]))

    def goto(self, p: tuple[float, float], heading: float | None = None) -> None:
        """A transit to p, arriving on ``heading``, that turns no tighter than the radius
        where the water allows (else the taut path, its turn noted in `tight`)."""
        if not self.route.pieces:
            self.route.add("transit", [p])
            return
        here = self.route.end
        if math.dist(here, p) <= 1e-6:
            return
        xy = self.transits.flyable(here, self.heading(), p, heading)
        if xy is None:
            xy = self.transits.path(here, p)
            if self.radius > 0:
                self.tight.append(here)
                log.debug("no transit from (%.1f, %.1f) turns within the radius", *here)
        self.route.add("transit", xy)

    def cell(self, cell: Cell, order: list[int], d0: int, s: int = 1) -> None:
        path = None
        if self.route.pieces and self.radius > 0:
            # Of the cell's four entries, the one the shortest flyable transit reaches that
            # the boat flies on the water (else the shortest flyable).
            found: list[tuple[float, list[int], int, np.ndarray, Point2]] = []
            for o, d, p in _cell_entries(cell, s):
                xy = self.transits.flyable(
                    self.route.end, self.heading(), p, 0.0 if d > 0 else math.pi
                )
                if xy is not None:
                    length = float(np.hypot(*np.diff(xy, axis=0).T).sum())
                    lane = cell.lanes[o[0]]
                    run = min(self._context(), lane.x1_ext - lane.x0_ext)
                    found.append((length, o, d, xy, (p[0] + d * run, p[1])))
            found.sort(key=lambda f: f[0])
            behind = self._behind(self.route.end, self._context())
            best = next(
                (
                    f
                    for factor in FLOWN_FACTORS
                    for f in found
                    if self.flies(np.concatenate([behind, f[3], [f[4]]]), factor)
                ),
                None,
            )
            strays = best is None
            best = best or (found[0] if found else None)
            if best is not None:
                _, order, d0, path, _ = best
        else:
            strays = False
        direction = d0
        a = cell.lanes[order[0]].ends(direction, True)[0]
        if (path is None or strays) and self.route.pieces and self.checked:
            # No transit the boat flies on the water (or none at all): the lanes pulled back.
            pulled = self._pulled_entry(cell, s)
            if pulled is not None:
                order, direction, path, a = pulled
        if path is not None:
            self.route.add("transit", path)
        else:
            self.goto(a, 0.0 if direction > 0 else math.pi)
        for j, idx in enumerate(order):
            lane = cell.lanes[idx]
            if j + 1 == len(order):
                self.route.add("lane", [a, lane.ends(direction, True)[1]])
                break
            nxt = cell.lanes[order[j + 1]]
            a = self._lane_and_turn(a, lane, nxt, direction)
            direction = -direction

    def _last_lane(self) -> tuple[Point2, Point2, Point2, np.ndarray] | None:
        """The route's last lane (start, end, unit direction) and how far its end may be
        pulled back (1 m steps, up to FLOWN_CUT_RADII radii and the overshoot); None when the
        route does not end on a plain lane."""
        last = self.route.pieces[-1]
        if last.kind != "lane" or len(last.xy) != 2:
            return None
        (x0, y0), (x1, y1) = last.xy
        length = math.hypot(x1 - x0, y1 - y0)
        top = min(FLOWN_CUT_RADII * self.radius + self.overshoot, length - MIN_LANE_M)
        steps = np.arange(FLOWN_CUT_STEP_M, top + 1e-9, FLOWN_CUT_STEP_M)
        unit = ((x1 - x0) / length, (y1 - y0) / length)
        return (float(x0), float(y0)), (float(x1), float(y1)), unit, steps

    def _pulled_entry(self, cell: Cell, s: int) -> tuple[list[int], int, np.ndarray, Point2] | None:
        """Where no transit the boat can fly reaches the cell (a hop between lane ends too
        close to the shore to turn in), the route's last lane and the cell's first pulled
        back together until one does; the last lane is cut here (lane order, direction,
        transit, where the first lane now starts), or None."""
        last = self._last_lane()
        if last is None:
            return None
        (x0, y0), (x1, y1), (ux, uy), steps = last
        far = self._context()
        paths: dict[tuple[float, int], np.ndarray | None] = {}  # the same for both factors
        for factor, cut in itertools.product(FLOWN_FACTORS, steps):
            end = (x1 - ux * cut, y1 - uy * cut)
            behind = np.array([(x0, y0), end])
            for k, (o, d, p) in enumerate(_cell_entries(cell, s)):
                lane = cell.lanes[o[0]]
                if lane.x1_ext - lane.x0_ext <= cut + MIN_LANE_M:
                    continue
                q = (p[0] + d * cut, p[1])
                h1 = 0.0 if d > 0 else math.pi
                if (cut, k) not in paths:
                    paths[cut, k] = self.transits.flyable(end, math.atan2(uy, ux), q, h1)
                xy = paths[cut, k]
                if xy is None:
                    continue
                head = (q[0] + d * min(far, lane.x1_ext - lane.x0_ext - cut), q[1])
                if self.flies(np.concatenate([behind, xy, [head]]), factor):
                    self.route.pieces[-1] = Piece("lane", np.array([(x0, y0), end]))
                    self.shortened += 1
                    return o, d, xy, q
        return None

    def _lane_and_turn(self, a: Point2, lane: Lane, nxt: Lane, direction: int) -> Point2:
        """Fly the lane from a and turn into the next; where the next lane starts.

        The turn (or the transit that stands in for it) must be flown on the water by a boat
        that overshoots (`flies`): where it is not, both lane ends are pulled back together
        (the turn keeps its shape) until it is; failing that, the old turn is flown."""
        far = self._context()
        behind = self._behind(a, far)
        cut_max = 0.0
        if self.checked:
            room = min(abs(lane.ends(direction, False)[1][0] - a[0]), nxt.x1 - nxt.x0) - MIN_LANE_M
            cut_max = max(0.0, min(FLOWN_CUT_RADII * self.radius + self.overshoot, room))
        cuts = [0.0, *np.arange(FLOWN_CUT_STEP_M, cut_max + 1e-9, FLOWN_CUT_STEP_M)]
        # Where nothing flies on the water: the turn or transit that strays least.
        fallback: tuple[float, PieceKind, Point2, Point2, np.ndarray] | None = None

        def keep(kind: PieceKind, b: Point2, c: Point2, xy: np.ndarray, flown: np.ndarray) -> None:
            nonlocal fallback
            off = self.strays(flown)
            if fallback is None or off < fallback[0]:
                fallback = (off, kind, b, c, xy)

        paths: dict[float, np.ndarray | None] = {}  # the transits, the same for both factors
        for factor, cut in itertools.product(FLOWN_FACTORS, cuts):
            for ext_end, ext_next in ((True, True), (True, False), (False, True), (False, False)):
                b = lane.ends(direction, ext_end)[1]
                c = nxt.ends(-direction, ext_next)[0]
                if cut > 0:
                    if not (ext_end or ext_next):
                        b = (b[0] - direction * cut, b[1])
                        c = (c[0] - direction * cut, c[1])
                    else:
                        continue  # cut from the unextended ends only
                xy = lane_turn(b, c, direction, self.radius)
                if not self.water.covers(LineString(xy)):
                    continue
                head = (c[0] - direction * min(far, nxt.x1 - nxt.x0 - cut), c[1])
                flown = np.concatenate([behind, xy, [head]])
                if self.flies(flown, factor):
                    if cut > 0:
                        self.shortened += 1
                    self.route.add("lane", [a, b])
                    self.route.add("turn", xy)
                    return c
                if factor == 1.0:
                    keep("turn", b, c, xy, flown)
            if self.radius > 0:
                # A transit of turns the boat can fly, between the lanes pulled back.
                b = lane.ends(direction, False)[1]
                c = nxt.ends(-direction, False)[0]
                b = (b[0] - direction * cut, b[1])
                c = (c[0] - direction * cut, c[1])
                h_in = 0.0 if direction > 0 else math.pi
                if cut not in paths:
                    paths[cut] = self.transits.flyable(b, h_in, c, math.pi - h_in)
                path = paths[cut]
                if path is not None:
                    head = (c[0] - direction * min(far, nxt.x1 - nxt.x0 - cut), c[1])
                    flown = np.concatenate([behind, path, [head]])
                    if self.flies(flown, factor):
                        self.shortened += int(cut > 0)
                        self.route.add("lane", [a, b])
                        self.route.add("transit", path)
                        return c
                    if factor == 1.0:
                        keep("transit", b, c, path, flown)
        if fallback is not None:
            off, kind, b, c, xy = fallback
            log.debug("the turn at (%.1f, %.1f) is flown %.2f m off the water", b[0], b[1], off)
            self.route.add("lane", [a, b])
            self.route.add(kind, xy)
            return c
        b = lane.ends(direction, False)[1]
        c = nxt.ends(-direction, False)[0]
        log.debug("turn at (%.1f, %.1f) leaves the water; a transit instead", *b)
        self.route.add("lane", [a, b])
        self.goto(c, math.pi if direction > 0 else 0.0)
        return c

    def loop(self, ring: np.ndarray, near: Point2 | None) -> None:
        here = self.route.end if self.route.pieces else near
        xy = _ring_from(ring, here) if here is not None else ring
        entry = self._loop_entry(xy) if self.route.pieces and self.radius > 0 else None
        if entry is not None:
            xy, path = entry
            self.route.add("transit", path)
        else:
            d = xy[1] - xy[0]
            self.goto((float(xy[0][0]), float(xy[0][1])), math.atan2(float(d[1]), float(d[0])))
        xy = np.asarray(xy)
        # In stretches, so that a split between boats may fall inside a long shore loop.
        run = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
        cuts = np.searchsorted(run, np.arange(LOOP_STRETCH_M, run[-1], LOOP_STRETCH_M))
        bounds = [0, *sorted({int(c) for c in cuts if 0 < c < len(xy) - 1}), len(xy) - 1]
        for a, b in itertools.pairwise(bounds):
            self.route.add("loop", xy[a : b + 1])

    def _loop_entry(self, ring: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The ring (rolled, either way round) and the shortest flyable transit onto it,
        among its points within a few turning radii of the nearest; None if none fits."""
        here, h0 = self.route.end, self.heading()
        closed = ring[:-1] if np.allclose(ring[0], ring[-1]) else ring
        dist = np.hypot(*(closed - np.asarray(here)).T)
        near = np.nonzero(dist <= dist.min() + 4 * self.radius)[0]
        step = max(1, len(near) // ENTRY_CANDIDATES)
        found: list[tuple[float, np.ndarray, np.ndarray]] = []
        for i in near[::step]:
            for way in (1, -1):
                rolled = np.roll(closed[::way], -(i if way > 0 else len(closed) - 1 - i), axis=0)
                xy = np.concatenate([rolled, rolled[:1]])
                d = xy[1] - xy[0]
                path = self.transits.flyable(
                    here, h0, (float(xy[0][0]), float(xy[0][1])), math.atan2(d[1], d[0])
                )
                if path is None:
                    continue
                found.append((float(np.hypot(*np.diff(path, axis=0).T).sum()), xy, path))
        if not found:
            return None
        # The shortest the boat flies on the water onto the ring's first stretch, else the
        # shortest.
        found.sort(key=lambda f: f[0])
        behind = self._behind(here, self._context())
        for factor, (_, xy, path) in itertools.product(FLOWN_FACTORS, found):
            if self.flies(np.concatenate([behind, path, self._ring_head(xy)]), factor):
                return xy, path
        pulled = self._pulled_loop_entry([f[1] for f in found]) if self.checked else None
        return pulled or (found[0][1], found[0][2])

    def _ring_head(self, xy: np.ndarray) -> np.ndarray:
        # The ring's first stretch after its entry, as far as a flown check looks ahead.
        run = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
        return np.asarray(xy[1 : int(np.searchsorted(run, self._context())) + 1])

    def _pulled_loop_entry(self, rings: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray] | None:
        """Where no transit onto the loop that the boat can fly keeps on the water (a lane
        ending at the shore leaves no room to turn), the route's last lane pulled back in
        1 m steps (up to FLOWN_CUT_RADII radii and the overshoot) until one does, the lane
        cut there: the ring rolled to its entry and the transit; or None."""
        last = self._last_lane()
        if last is None:
            return None
        (x0, y0), (x1, y1), (ux, uy), steps = last
        for factor, cut in itertools.product(FLOWN_FACTORS, steps):
            end = (x1 - ux * cut, y1 - uy * cut)
            for xy in rings:
                d = xy[1] - xy[0]
                start = (float(xy[0][0]), float(xy[0][1]))
                path = self.transits.flyable(end, math.atan2(uy, ux), start, math.atan2(d[1], d[0]))
                if path is None:
                    continue
                flown = np.concatenate([[(x0, y0), end], path, self._ring_head(xy)])
                if self.flies(flown, factor):
                    self.route.pieces[-1] = Piece("lane", np.array([(x0, y0), end]))
                    self.shortened += 1
                    return xy, path
        return None


def _fly(
    builder: _Builder,
    tasks: list[_Task],
    here: Point2 | None,
    s: int,
    say: Callable[[str], None],
) -> Point2 | None:
    # Nearest task next, until none is left; where the route ends.
    done = 0
    while tasks:
        i, order, d0 = _nearest_task(tasks, here, s)
        task = tasks.pop(i)
        if task.cell is not None:
            builder.cell(task.cell, order, d0, s)
        elif task.ring is not None:
            builder.loop(task.ring, here)
        here = builder.route.end
        done += 1
        if done % 10 == 0 or not tasks:
            say(f"route: {done} of {done + len(tasks)} cells and loops")
    return here


def fill_lanes(
    route: Route, region: BaseGeometry, base_y: float, d: float, swath: float | None = None
) -> list[Lane]:
    """Lanes on the lane grid (``base_y`` + k·d) over what the route's swath misses (the
    swath given, default the spacing)."""
    sweep = max(d, swath or d)
    gaps = region.difference(route.line().buffer(sweep / 2, quad_segs=4))
    if gaps.is_empty:
        return []
    x0, y0, x1, y1 = gaps.bounds
    k0, k1 = math.floor((y0 - base_y) / d), math.ceil((y1 - base_y) / d)
    out: list[Lane] = []
    for k in range(k0, k1 + 1):
        y = base_y + k * d
        strip = box(x0 - 1, y - d / 2, x1 + 1, y + d / 2)
        for part in parts(gaps.intersection(strip)):
            if part.area < d * d / 8:
                continue
            px0, _, px1, _ = part.bounds
            line = LineString([(px0 - d / 2, y), (px1 + d / 2, y)]).intersection(region)
            for seg in shapely.get_parts(line):
                if isinstance(seg, LineString) and seg.length >= MIN_LANE_M:
                    xs = shapely.get_coordinates(seg)[:, 0]
                    # A hair inside the shore, so that transits can reach the ends.
                    a, b = float(xs.min()) + 0.01, float(xs.max()) - 0.01
                    if a < px1 and px0 < b:
                        out.append(Lane(a, b, y, k, a, b))
    return out


def _nearest_task(tasks: list[_Task], here: Point2 | None, s: int) -> tuple[int, list[int], int]:
    # The task whose entry is nearest: (index, lane order, first direction) for a cell.
    best: tuple[float, int, list[int], int] | None = None
    for i, t in enumerate(tasks):
        if t.cell is not None:
            for order, d0, p in _cell_entries(t.cell, s):
                dist = 0.0 if here is None else math.dist(here, p)
                if best is None or dist < best[0]:
                    best = (dist, i, order, d0)
        elif t.ring is not None:
            q = _ring_from(t.ring, here)[0] if here is not None else t.ring[0]
            dist = 0.0 if here is None else math.dist(here, (float(q[0]), float(q[1])))
            if best is None or dist < best[0]:
                best = (dist, i, [], 0)
    assert best is not None
    return best[1], best[2], best[3]


def plan_region(
    region: BaseGeometry,
    spacing: float,
    *,
    angle_deg: float | None = None,
    turn_radius: float = 0.0,
    margin: float = 0.0,
    start: tuple[float, float] | None = None,
    water: BaseGeometry | None = None,
    swath: float | None = None,
    progress: Callable[[str], None] | None = None,
    outer_offset: float | None = None,
    overshoot: float | None = None,
) -> LakePlan:
    """Cover ``region`` (local metres, already inside the shore margin) with one route.

    ``overshoot``: how far the boat runs on past a sharp corner before it turns (its
    heading's lag at the survey speed); every turn between lanes, flown so by a boat of the
    turning radius (`flown.flown_track`), keeps on ``water``, the lanes' ends pulled back
    where it would not (`LakePlan.shortened`); what the whole route's flown track still
    leaves of it is in `LakePlan.flown_off_m`. None: no turn is flown first.

    ``outer_offset``: fly the outer headland loop this far inside the region (0: at the
    margin itself, so its footprint reaches toward the shore) instead of half a lane.

    ``water`` is where the boat may go (default: the region itself); ``margin`` is the
    shore margin the region was cut with, whose rounding of concave corners the headland
    loops count on for their turning radius; ``swath`` the sensor's (default the spacing),
    which the lanes that fill what the loops miss are laid for.
    """
    check_spacing(spacing)
    if not (math.isfinite(turn_radius) and turn_radius >= 0):
        raise CoverageError(f"the turn radius must be finite and >= 0 m, got {turn_radius}")
    if overshoot is not None and not (math.isfinite(overshoot) and overshoot >= 0):
        raise CoverageError(f"the overshoot must be finite and >= 0 m, got {overshoot}")
    if region.is_empty:
        raise CoverageError("nothing to cover: the region is empty")
    water = region if water is None else water
    say = progress or (lambda _msg: None)
    d, r = spacing, turn_radius
    s = skip_for(d, r)
    # Headland offset: half a lane; less where a loop rounded to R must still sweep a
    # right-angled shore corner ((x + R)·√2 - R <= d/2); more where the shore's concave
    # corners (rounded by the margin) would be tighter than R.
    x_near = max(min(d / 2, (d / 2 + r) * math.sqrt(0.5) - r), min(d / 2, 0.25))
    if outer_offset is not None:
        x_near = max(0.02, min(outer_offset, x_near))
    x = max(1.02 * r - margin, x_near)
    # The lane ends leave room for the skip order's loop (Ω) turns, which also gives its U
    # turns room on a slanted shore; or for the U turns only, where a transit of turns of
    # the radius (`Transits.flyable`) joins the lanes an Ω the water refuses would have
    # (in a small pond the Ω's room eats every lane). Both are planned where they differ,
    # and the plan with the fewer turns too tight for the boat, then the shorter, is kept.
    e_u = max(u_reach(s * d, r) + 0.05, x + d / 2)
    reaches = [e_u]
    if s > 1:
        e_omega = max(omega_reach(d, r) + 0.05, e_u)
        if not region.buffer(-e_omega, quad_segs=QUAD_SEGS).is_empty:
            reaches.insert(0, e_omega)
    # Loops near the shore where their turns allow, else at the far offset; or every loop at
    # the far offset (its strip then swept by fill lanes, which may need tighter transits).
    nears = [x_near, x] if x > x_near + 1e-9 else [x_near]
    plans: list[LakePlan] = []
    cases = list(itertools.product(reaches, nears))
    for i, (e, near) in enumerate(cases):
        try:
            plans.append(
                _plan_at(
                    region, water, (d, r, swath, overshoot), s, (near, x, e), angle_deg, start, say
                )
            )
        except CoverageError:
            if i + 1 == len(cases) and not plans:
                raise
    if len(plans) == 1:
        return plans[0]
    # Scored on the water the swath should sweep, the margin included: a loop held off an
    # island sweeps the safe water whole and leaves the island's shore.
    shore = region.buffer(margin, quad_segs=QUAD_SEGS) if margin > 0 else region
    sweep = max(spacing, swath or spacing)

    def score(p: LakePlan) -> tuple[int, float, float, float]:
        # Fewest tight transits, then the least flown off the water, then coverage, length.
        cov = raster_coverage([p.route.line()], shore, sweep)
        return len(p.tight), round(p.flown_off_m, 1), -round(cov, 3), p.route.length()

    return min(plans, key=score)


def flown_off(
    route: Route, water: BaseGeometry, radius: float, overshoot: float | None
) -> tuple[float, float]:
    """How far at most (m) the route's waypoints, flown by a boat of ``radius`` that runs on
    ``overshoot`` past its sharp corners (`flown.flown_track`), leave ``water``, and how many
    metres of that track lie off it; (0, 0) for a boat that turns on the spot, or unchecked
    (``overshoot`` None)."""
    xy = route.waypoints()
    if overshoot is None or radius <= 0 or len(xy) < 2:
        return 0.0, 0.0
    flown = flown_track(xy, radius, 0.0, None, overshoot)
    if flown is None:
        return math.inf, math.inf
    track = flown[0]
    pts = shapely.points(track[:, 0], track[:, 1])
    off = ~shapely.covers(water.buffer(FLOWN_SLACK_M), pts)
    if not off.any():
        return 0.0, 0.0
    far = shapely.distance(water.boundary, pts[off])
    steps = np.hypot(*np.diff(track, axis=0).T)
    return float(far.max()), float(steps[off[1:]].sum())


def _plan_at(  # noqa: PLR0917 (one private step of plan_region, called once)
    region: BaseGeometry,
    water: BaseGeometry,
    sizes: tuple[float, float, float | None, float | None],
    s: int,
    offsets: tuple[float, float, float],
    angle_deg: float | None,
    start: tuple[float, float] | None,
    say: Callable[[str], None],
) -> LakePlan:
    """The plan with headland loops at ``x_near``/``x`` and lanes ``e`` inside the region."""
    x_near, x, e = offsets
    d, r, swath, overshoot = sizes
    n_loops = max(1, math.ceil((e - x_near) / d + 0.5 - 1e-9))
    lane_region = region.buffer(-e, quad_segs=QUAD_SEGS)
    if lane_region.is_empty and not _loop_rings(region, x_near, r):
        raise CoverageError(
            f"the water is too narrow for a single lane: nothing is left {x:.1f} m inside "
            f"the margin (spacing {d:g} m, turn radius {r:g} m)"
        )
    turn_m = math.pi * r + s * d + TURN_PENALTY_S * 2.0
    if angle_deg is None:
        angle = search_angle(lane_region, d, turn_m, say) if not lane_region.is_empty else 0.0
    else:
        if not math.isfinite(angle_deg):
            raise CoverageError(f"the lane angle must be a number of degrees, got {angle_deg}")
        angle = angle_deg % 180.0
    rot = _rotation_deg(angle)
    region_r = affinity.rotate(region, rot, origin=(0, 0))
    water_r = affinity.rotate(water, rot, origin=(0, 0))
    lane_r = affinity.rotate(lane_region, rot, origin=(0, 0))
    shapely.prepare(water_r)

    cells: list[Cell] = []
    n_lanes = 0
    if not lane_r.is_empty:
        ys = _levels(lane_r, d)
        levels = _cut(lane_r, ys, bridge=region_r)
        cells = [c for c in decompose(levels, ys) if c.lanes]
        extend_lanes(cells, lane_r, region_r, d)
        n_lanes = sum(len(c.lanes) for c in cells)
    rings = [
        _even(ring, chord_m(r))
        for j in range(n_loops)
        for ring in _headland(region_r, x_near + j * d, x + j * d, r)
    ]
    say(f"{n_lanes} lanes in {len(cells)} cells, {len(rings)} headland loops, skip {s}")
    if not cells and not rings:
        raise CoverageError(
            f"the water is too narrow for a loop of the {r:g} m turning radius: no lane and "
            f"no loop {x_near:.1f} m inside the margin fits (spacing {d:g} m)"
        )

    transits = Transits(water_r, radius=r, clearance=min(r, x))
    tasks = [_Task("cell", cell=c) for c in cells] + [_Task("loop", ring=g) for g in rings]
    here: Point2 | None = None
    if start is not None:
        hx, hy = affinity.rotate(Point(start), rot, origin=(0, 0)).coords[0]
        here = (float(hx), float(hy))
    builder = _Builder(water_r, transits, r, overshoot)
    here = _fly(builder, tasks, here, s, say)
    fills: list[Cell] = []
    if n_loops > 1 or x > x_near + 1e-9:
        # Loops far from the shore vanish where the water narrows, loops held off it by the
        # turning radius leave a strip: sweep what is left with lanes of their own.
        base = float(cells[0].lanes[0].y) if cells else region_r.bounds[1] + d / 2
        fills = [Cell([lane]) for lane in fill_lanes(builder.route, region_r, base, d, swath)]
        if fills:
            say(f"{len(fills)} lanes more for what the loops could not reach")
            _fly(builder, [_Task("cell", cell=c) for c in fills], here, s, say)

    back = Route()
    for piece in builder.route.pieces:
        geom = LineString(piece.xy) if len(piece.xy) > 1 else Point(piece.xy[0])
        xy = shapely.get_coordinates(affinity.rotate(geom, -rot, origin=(0, 0)))
        back.pieces.append(Piece(piece.kind, xy))
    _stitch(back)
    tight = (
        tuple(
            (float(p[0]), float(p[1]))
            for p in shapely.get_coordinates(
                affinity.rotate(shapely.multipoints(builder.tight), -rot, origin=(0, 0))
            )
        )
        if builder.tight
        else ()
    )
    off_m, off_len = flown_off(builder.route, water_r, r, overshoot)
    if builder.shortened:
        say(f"{builder.shortened} lane ends pulled back so that their turns keep on the water")
    return LakePlan(
        back,
        angle,
        len(cells) + len(fills),
        n_lanes + len(fills),
        len(rings),
        s,
        region,
        tight,
        off_m,
        off_len,
        builder.shortened,
    )


def _stitch(route: Route) -> None:
    # Rotating back moves shared end points by rounding only; make them identical again.
    for a, b in itertools.pairwise(route.pieces):
        b.xy[0] = a.xy[-1]
