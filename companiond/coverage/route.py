"""A coverage route in local metres: its pieces (lanes, turns, loops, transits) and figures."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import shapely
from shapely.geometry import LineString
from shapely.geometry.base import BaseGeometry

PieceKind = Literal["lane", "turn", "loop", "transit"]
# Points closer than this are one waypoint (the daemon refuses legs under 0.5 m).
MIN_WAYPOINT_GAP_M = 1.0
# How far the waypoints may cut the planned path: small, so that a planned arc stays an arc
# of its radius (a chord of a sampled arc of R asks R·cos(half its angle) of the boat;
# 0.3 m merged a 6 m arc into 36° chords, 5 % tighter; merging unevenly is worse).
WAYPOINT_TOLERANCE_M = 0.01


@dataclass(frozen=True, slots=True)
class Piece:
    """One stretch of a route: an (N, 2) polyline of (east, north) metres and what it is."""

    kind: PieceKind
    xy: np.ndarray

    @property
    def length(self) -> float:
        """Length in metres."""
        return float(np.hypot(*np.diff(self.xy, axis=0).T).sum()) if len(self.xy) > 1 else 0.0


@dataclass(slots=True)
class Route:
    """The path one boat flies, piece by piece, in local (east, north) metres."""

    pieces: list[Piece] = field(default_factory=list)

    def add(self, kind: PieceKind, xy: np.ndarray | list[tuple[float, float]]) -> None:
        """Append a piece; it must start where the route ends (a gap is a bug)."""
        arr = np.asarray(xy, dtype=float).reshape(-1, 2)
        if len(arr) == 0:
            return
        if self.pieces:
            end = self.pieces[-1].xy[-1]
            gap = float(np.hypot(*(arr[0] - end)))
            if gap > 1e-6:
                raise AssertionError(f"route gap of {gap:.3f} m before a {kind}")
        if len(arr) >= 2 or not self.pieces:
            self.pieces.append(Piece(kind, arr))

    def extend(self, other: Route) -> None:
        """Append another route's pieces."""
        for p in other.pieces:
            self.add(p.kind, p.xy)

    @property
    def xy(self) -> np.ndarray:
        """Every point of the route, consecutive duplicates removed."""
        if not self.pieces:
            return np.zeros((0, 2))
        pts = np.concatenate([p.xy for p in self.pieces])
        keep = np.ones(len(pts), dtype=bool)
        keep[1:] = np.hypot(*np.diff(pts, axis=0).T) > 1e-9
        return pts[keep]

    @property
    def start(self) -> tuple[float, float]:
        """The first point."""
        x, y = self.pieces[0].xy[0]
        return float(x), float(y)

    @property
    def end(self) -> tuple[float, float]:
        """The last point."""
        x, y = self.pieces[-1].xy[-1]
        return float(x), float(y)

    def length(self, kind: PieceKind | None = None) -> float:
        """Length of the route, or of its pieces of one kind, in metres."""
        return sum(p.length for p in self.pieces if kind is None or p.kind == kind)

    def count(self, kind: PieceKind) -> int:
        """How many pieces of a kind."""
        return sum(1 for p in self.pieces if p.kind == kind)

    def line(self) -> LineString:
        """The route as one LineString."""
        return LineString(self.xy)

    def waypoints(self, tolerance_m: float = WAYPOINT_TOLERANCE_M) -> np.ndarray:
        """The corners a boat must pass: the path simplified, no two closer than 1 m."""
        xy = self.xy
        if len(xy) < 2:
            return xy
        simple = shapely.get_coordinates(shapely.simplify(LineString(xy), tolerance_m))
        out = [simple[0]]
        for p in simple[1:-1]:
            if np.hypot(*(p - out[-1])) >= MIN_WAYPOINT_GAP_M:
                out.append(p)
        if np.hypot(*(simple[-1] - out[-1])) < MIN_WAYPOINT_GAP_M and len(out) > 1:
            out.pop()
        out.append(simple[-1])
        return np.asarray(out)


def turn_radii(xy: np.ndarray, min_turn_deg: float = 0.5) -> np.ndarray:
    """The circumradius at each interior vertex that turns (inf where it goes straight)."""
    if len(xy) < 3:
        return np.full(0, math.inf)
    a, b, c = xy[:-2], xy[1:-1], xy[2:]
    ab = np.hypot(*(b - a).T)
    bc = np.hypot(*(c - b).T)
    ca = np.hypot(*(a - c).T)
    cross = (b - a)[:, 0] * (c - b)[:, 1] - (b - a)[:, 1] * (c - b)[:, 0]
    dot = ((b - a) * (c - b)).sum(axis=1)
    turn = np.abs(np.degrees(np.arctan2(cross, dot)))
    with np.errstate(divide="ignore", invalid="ignore"):
        r = ab * bc * ca / (2.0 * np.abs(cross))
    r[(turn < min_turn_deg) | ~np.isfinite(r)] = math.inf
    return np.asarray(r)


def min_turn_radius(route: Route, kinds: tuple[PieceKind, ...] = ("lane", "turn", "loop")) -> float:
    """The tightest radius inside and between consecutive pieces of the given kinds."""
    best = math.inf
    run: list[np.ndarray] = []

    def flush() -> None:
        nonlocal best
        if run:
            pts = np.concatenate(run)
            keep = np.ones(len(pts), dtype=bool)
            keep[1:] = np.hypot(*np.diff(pts, axis=0).T) > 1e-6
            radii = turn_radii(pts[keep])
            if radii.size:
                best = min(best, float(radii.min()))
            run.clear()

    for p in route.pieces:
        if p.kind in kinds:
            run.append(p.xy)
        else:
            flush()
    flush()
    return best


def raster_coverage(
    paths: list[LineString], target: BaseGeometry, swath_m: float, cell_m: float | None = None
) -> float:
    """Share of the target's raster cells whose centre lies within swath/2 of a path."""
    if target.is_empty or target.area == 0.0:
        return 0.0
    if cell_m is None:
        # About 200 000 cells: fine enough to see a missed lane, quick enough for 1 km².
        cell_m = max(swath_m / 4.0, math.sqrt(target.area / 2.0e5))
    x0, y0, x1, y1 = target.bounds
    xs = np.arange(x0 + cell_m / 2, x1, cell_m)
    ys = np.arange(y0 + cell_m / 2, y1, cell_m)
    mx, my = np.meshgrid(xs, ys)
    gx, gy = mx.ravel(), my.ravel()
    shapely.prepare(target)
    inside = shapely.contains_xy(target, gx, gy)
    px, py = gx[inside], gy[inside]
    if px.size == 0:
        return 0.0
    segs: list[BaseGeometry] = []
    for path in paths:
        xy = shapely.get_coordinates(path)
        if len(xy) >= 2:
            segs.extend(shapely.linestrings(np.stack([xy[:-1], xy[1:]], axis=1)))
        elif len(xy) == 1:
            segs.append(shapely.points(xy[0]))
    if not segs:
        return 0.0
    tree = shapely.STRtree(segs)
    pts = shapely.points(px, py)
    hit = tree.query(pts, predicate="dwithin", distance=swath_m / 2.0 + 1e-6)
    covered = np.zeros(px.size, dtype=bool)
    covered[hit[0]] = True
    return float(covered.mean())


def on_water_share(route: Route, water: BaseGeometry, tolerance_m: float = 1e-3) -> float:
    """Share of the route's length that lies on the water (with a numerical tolerance)."""
    xy = route.xy
    if len(xy) < 2:
        return 1.0
    # Segment by segment: a route crosses and retraces itself, which one LineString's
    # intersection would dissolve.
    segs = shapely.linestrings(np.stack([xy[:-1], xy[1:]], axis=1))
    total = float(shapely.length(segs).sum())
    if total == 0.0:
        return 1.0
    wet = shapely.length(shapely.intersection(segs, water.buffer(tolerance_m))).sum()
    return float(wet / total)


@dataclass(frozen=True, slots=True)
class RouteStats:
    """The figures of one boat's route."""

    length_m: float
    lane_m: float
    turns: int
    transits: int
    transit_m: float
    waypoints: int
    time_s: float

    def as_dict(self) -> dict[str, Any]:
        """A JSON-ready dict."""
        return {
            "length_m": round(self.length_m, 1),
            "lane_m": round(self.lane_m, 1),
            "turns": self.turns,
            "transits": self.transits,
            "transit_m": round(self.transit_m, 1),
            "waypoints": self.waypoints,
            "time_s": round(self.time_s, 1),
        }


def route_stats(route: Route, speed_m_s: float) -> RouteStats:
    """Length, turns, transits, waypoint count and time at a speed."""
    length = route.length()
    return RouteStats(
        length_m=length,
        lane_m=route.length("lane"),
        turns=route.count("turn"),
        transits=route.count("transit"),
        transit_m=route.length("transit"),
        waypoints=len(route.waypoints()),
        time_s=length / speed_m_s,
    )
