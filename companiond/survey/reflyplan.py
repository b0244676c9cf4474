"""Lanes that re-fly holidays: pure geometry on the coverage planner, shared by boat and shore.

A holiday (water no footprint swept) is flown in tiles, each along its own long axis, with
lanes `2r(1 - overlap)` apart for the footprint's radius r there, run on by the turning
radius past the holiday so the turns fall on swept water, split into cells where an island
or a shore cuts them (`coverage.lake.decompose`), joined by the planner's U or Ω turns where
the water has room for them; where a holiday meets the margin, a pass along the margin.
`survey.gaps` plans the offline re-fly with it, `survey.live` the boat's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely
import shapely.ops
from shapely import affinity
from shapely.geometry import LineString
from shapely.geometry.base import BaseGeometry

from companiond.coverage.geometry import CoverageError, parts
from companiond.coverage.lake import decompose
from companiond.coverage.route import Route
from companiond.coverage.transit import Transits
from companiond.coverage.turns import lane_turn


@dataclass(frozen=True, slots=True)
class LaneParams:
    """How a holiday's lanes are laid."""

    turn_radius_m: float = 0.0
    overlap: float = 0.4  # of the footprint's diameter, between lanes (wander, shoaling)
    tile_m: float = 20.0  # larger holidays are flown in tiles of this size
    margin_pass: bool = True  # a pass along the margin where the holiday meets it


def tiles(poly: BaseGeometry, tile: float) -> list[BaseGeometry]:
    """A polygon cut by a square grid of `tile` metres (itself when it fits in one)."""
    x0, y0, x1, y1 = poly.bounds
    if x1 - x0 <= tile and y1 - y0 <= tile:
        return [poly]
    out: list[BaseGeometry] = []
    for gx in np.arange(x0, x1, tile):
        for gy in np.arange(y0, y1, tile):
            part = poly.intersection(shapely.box(gx, gy, gx + tile, gy + tile))
            out.extend(q for q in parts(part) if q.area > 0.5)
    return out


def _axis_deg(poly: BaseGeometry) -> float:
    """The direction (degrees from +x) of a polygon's minimum rotated rectangle's long side."""
    xy = np.asarray(poly.minimum_rotated_rectangle.exterior.coords)[:3]
    e0, e1 = xy[1] - xy[0], xy[2] - xy[1]
    e = e0 if np.hypot(*e0) >= np.hypot(*e1) else e1
    return math.degrees(math.atan2(e[1], e[0]))


def _spans(
    rot: BaseGeometry, safe_rot: BaseGeometry, y: float, r: float, ext: float
) -> list[tuple[float, float]]:
    """A lane's stretches at height y: where it passes within r of the holiday, run on by
    `ext` on the water, merged where they meet."""
    x0, _, x1, _ = rot.bounds
    band = rot.intersection(shapely.box(x0 - 1, y - 0.9 * r, x1 + 1, y + 0.9 * r))
    water_line = LineString([(x0 - ext - 1, y), (x1 + ext + 1, y)]).intersection(safe_rot)
    wet = [g.bounds for g in getattr(water_line, "geoms", [water_line]) if g.length > 0]
    out: list[tuple[float, float]] = []
    for piece in parts(band):
        a, _, b, _ = piece.bounds
        # The stretches of water the piece lies on (the lane may not cross an island).
        for wa, _, wb, _ in wet:
            if wa < b and a < wb:
                out.append((max(wa, a - ext), min(wb, b + ext)))
    out.sort()
    merged: list[tuple[float, float]] = []
    for a, b in out:
        if merged and a <= merged[-1][1]:
            merged[-1] = (merged[-1][0], max(merged[-1][1], b))
        else:
            merged.append((a, b))
    return merged


def holiday_route(  # noqa: PLR0917 (the holiday, the water, then how to fly it)
    polygon: BaseGeometry,
    safe: BaseGeometry,
    r: float,
    p: LaneParams,
    start: tuple[float, float] | None,
    transits: Transits,
    start_heading: float | None = None,
) -> Route | None:
    """Lanes across one holiday along its long axis, `2r(1 - overlap)` apart, each run on by
    the turning radius past the holiday (so the turns, whose soundings the turning flag may
    reject, fall on swept water); the lanes split into cells where an island or a shore cuts
    them (`coverage.lake.decompose`), each cell flown back and forth with the planner's U or
    Ω turns where the water has room for them, else by a transit on the water."""
    spacing = max(0.25, 2.0 * r * (1.0 - p.overlap))
    target = polygon.intersection(safe.buffer(r))
    if target.is_empty or target.area <= 0:
        return None
    ang = _axis_deg(target)
    rot = affinity.rotate(target, -ang, origin=(0.0, 0.0))
    safe_rot = affinity.rotate(safe, -ang, origin=(0.0, 0.0))
    _, y0, _, y1 = rot.bounds
    # The outer lanes 0.8 r inside the holiday's edge, but on the water the boat may use.
    lanes_on = affinity.rotate(target.buffer(0.8 * r).intersection(safe), -ang, origin=(0.0, 0.0))
    if lanes_on.is_empty:
        return None
    lo = max(y0 + 0.8 * r, lanes_on.bounds[1] + 0.01)
    hi = min(y1 - 0.8 * r, lanes_on.bounds[3] - 0.01)
    if hi <= lo:
        ys = np.array([(lo + hi) / 2.0])
    else:
        n = math.ceil((hi - lo) / spacing - 1e-9) + 1
        ys = np.linspace(lo, hi, n)
    ext = max(r, p.turn_radius_m, 1.0)
    levels = [_spans(rot, safe_rot, float(y), r, ext) for y in ys]
    cells = [c for c in decompose(levels, ys) if c.lanes]

    def back(xy: list[tuple[float, float]]) -> list[tuple[float, float]]:
        line = affinity.rotate(LineString(xy), ang, origin=(0.0, 0.0))
        return [(float(u), float(v)) for u, v in line.coords]

    route = Route()
    here = start
    todo = list(cells)
    while todo:
        # The cell next whose entry (a corner, along its lane) the shortest flyable transit
        # reaches from here; one no transit can turn onto within the radius costs a loop
        # more than its straight distance, as the boat will fly it.
        h0 = heading_out(route) if route.pieces else start_heading
        entries = []
        for ci, cell in enumerate(todo):
            first, last = cell.lanes[0], cell.lanes[-1]
            for flip, lane in ((False, first), (True, last)):
                for direction, x in ((1, lane.x0), (-1, lane.x1)):
                    q = back([(x, lane.y), (x, lane.y)])[0]
                    straight = 0.0 if here is None else math.dist(here, q)
                    entries.append((straight, ci, flip, direction, q))
        entries.sort(key=lambda en: en[0])
        best: tuple[float, int, bool, int] | None = None
        for straight, ci, flip, direction, q in entries:
            if best is not None and straight >= best[0]:
                break  # no transit is shorter than the straight line: none further can win
            cost = 0.0 if here is None else _entry_cost(
                here, h0, q, math.radians(ang) + (0.0 if direction > 0 else math.pi), transits
            )  # fmt: skip
            if best is None or cost < best[0]:
                best = (cost, ci, flip, direction)
        assert best is not None
        _, ci, flip, direction = best
        cell = todo.pop(ci)
        lanes = cell.lanes[::-1] if flip else cell.lanes
        prev: tuple[float, float] | None = None
        for lane in lanes:
            seg = [(lane.x0, lane.y), (lane.x1, lane.y)]
            if direction < 0:
                seg.reverse()
            # The lane's heading on the water: the transit onto it arrives along it.
            lane_heading = math.radians(ang) + (0.0 if direction > 0 else math.pi)
            turn: list[tuple[float, float]] | None = None
            if prev is not None:
                if p.turn_radius_m > 0 and abs(seg[0][1] - prev[1]) > 1e-6:
                    xy = lane_turn(prev, seg[0], -direction, p.turn_radius_m)
                    if LineString(xy).within(safe_rot.buffer(0.05)):
                        turn = [(float(u), float(v)) for u, v in xy]
                elif LineString([prev, seg[0]]).within(safe_rot.buffer(0.05)):
                    turn = [prev, seg[0]]
            if turn is None:
                # Entered by a transit, which may end in a corner sharper than the boat can
                # turn: a turning radius more of run-in, so it is on the line at the holiday.
                seg[0] = _run_in(seg, p.turn_radius_m, safe_rot)
            if turn is not None:
                route.add("turn", back(turn))
            elif route.pieces:
                join(route, back([seg[0], seg[0]])[0], transits, lane_heading)
            route.add("lane", back(seg))
            prev = seg[1]
            direction = -direction
        here = route.end
    # Where the holiday reaches the margin (a shore, an island), lanes across it end in turns
    # there: a pass along the margin itself sweeps that strip, as the plan's headland loop.
    edge = safe.buffer(-0.05).boundary.intersection(target.buffer(0.5 * r))
    if not p.margin_pass:
        edge = shapely.geometry.LineString()
    here = route.end if route.pieces else start
    for line in sorted(
        (g for g in getattr(edge, "geoms", [edge]) if g.length >= 0.3),
        key=lambda g: 0.0 if here is None else g.distance(shapely.geometry.Point(here)),
    ):
        # Run on a footprint past each end, along the margin, so the strip's ends are swept.
        run = _run_on(line, safe.buffer(-0.05).boundary, r)
        exy = [(float(u), float(v)) for u, v in run.coords]
        if here is not None and math.dist(here, exy[-1]) < math.dist(here, exy[0]):
            exy.reverse()
        if route.pieces:
            d = np.subtract(exy[1], exy[0])
            join(route, exy[0], transits, math.atan2(float(d[1]), float(d[0])))
        route.add("lane", exy)
        here = route.end
    return route if route.pieces else None


def _run_in(seg: list[tuple[float, float]], by: float, water: BaseGeometry) -> tuple[float, float]:
    """The lane's start moved back along it by up to `by`, as far as it stays on the water."""
    (xs, y), (xe, _) = seg
    if by <= 0 or xe == xs:
        return seg[0]
    back_x = xs - math.copysign(1.0, xe - xs) * np.linspace(0.0, by, max(2, math.ceil(by / 0.25)))
    inside = shapely.contains_xy(water, back_x, np.full(back_x.shape, y))
    inside[0] = True
    k = int(np.argmin(inside)) - 1 if not inside.all() else len(inside) - 1
    return (float(back_x[k]), y)


def _entry_cost(
    here: tuple[float, float],
    h0: float | None,
    q: tuple[float, float],
    h1: float,
    transits: Transits,
) -> float:
    """The length of the transit from `here` (heading `h0`) onto a lane at `q` heading `h1`:
    the flyable one's, else the straight distance and the loop the boat flies to make the
    turn (a lane entered off a sharp corner is flown off its line for that loop)."""
    dist = math.dist(here, q)
    if transits.radius <= 0 or dist < 1e-6:
        return dist
    xy = transits.flyable(here, h0, q, h1)
    if xy is not None:
        return float(np.hypot(*np.diff(xy, axis=0).T).sum())
    return dist + 2.0 * math.pi * transits.radius


def _run_on(line: LineString, ring: BaseGeometry, r: float) -> LineString:
    """A piece of the margin's ring grown by r along the ring at both ends (where it can)."""
    rings = [g for g in getattr(ring, "geoms", [ring]) if g.distance(line) < 1e-6]
    if not rings:
        return line
    host = rings[0]
    a = host.project(shapely.geometry.Point(line.coords[0]))
    b = host.project(shapely.geometry.Point(line.coords[-1]))
    lo, hi = min(a, b), max(a, b)
    if hi - lo > host.length / 2:  # the piece wraps past the ring's start: leave it
        return line
    sub = shapely.ops.substring(host, max(0.0, lo - r), min(host.length, hi + r))
    return sub if isinstance(sub, LineString) and sub.length > 0 else line


def heading_out(route: Route) -> float | None:
    """Where the route heads at its end (radians from +x); None before it moves."""
    xy = route.pieces[-1].xy if route.pieces else np.zeros((0, 2))
    if len(xy) < 2:
        return None
    d = xy[-1] - xy[-2]
    return math.atan2(float(d[1]), float(d[0]))


def heading_in(route: Route) -> float | None:
    """Where the route heads at its start (radians from +x); None for a point."""
    xy = route.pieces[0].xy if route.pieces else np.zeros((0, 2))
    if len(xy) < 2:
        return None
    d = xy[1] - xy[0]
    return math.atan2(float(d[1]), float(d[0]))


def join(
    route: Route, to: tuple[float, float], transits: Transits, heading: float | None = None
) -> None:
    """A transit on the water from the route's end to `to`, arriving on `heading` (radians
    from +x) and turning no tighter than the transits' radius where the water allows: a
    re-fly lane entered from a sharp corner is flown off its line for the turn's length,
    and its holiday with it (straight, then the taut path, where no such path is found)."""
    xy: np.ndarray | None = None
    if transits.radius > 0 and heading is not None and math.dist(route.end, to) > 1e-6:
        xy = transits.flyable(route.end, heading_out(route), to, heading)
    if xy is None:
        try:
            xy = transits.path(route.end, to)
        except CoverageError:
            xy = np.array([route.end, to])
    if len(xy) > 1:
        route.add("transit", xy)
