"""River patterns along a centreline: L (lanes along), T (transects across), Z (zig-zag).

Everything hangs on *transects*: at a station s along the centreline, the stretch of the
normal that lies on the water (inside the margin) around the centreline, from the left
bank to the right one. Transects are trimmed where they would cross the one before (the
inner side of a tight bend), so that neither transects nor the lanes laid along them ever
cross.

- ``L``: ⌈W_max / d⌉ lanes, lane i at the fraction (i + ½) / n of each transect, so that
  neighbours are never more than W / n <= d apart; flown in alternating directions, joined
  across the river at its ends.
- ``T``: transects at stations no more than d apart on either bank (closer on the outside
  of bends), joined along the banks.
- ``Z``: one pass from bank to bank and back every Δ along the river: a partial survey; its
  coverage is reported.

Current-aware order (``current_to_deg``, ``current_m_s``): the end the current flows to is
downstream. The current is modelled faster on the outside of bends, ``u = U (1 + ½ o k)``
with o = +1 on the outer bank, -1 on the inner one, and k = min(1, W |κ|) the bend's
strength; a leg's time is its length over the boat's speed plus the current along it. Of
the orders the pattern allows (which lanes go upstream, which bank starts), the fastest
is flown: for L, upstream lanes on the slow inner side of the bends the river turns most.
"""

from __future__ import annotations

import itertools
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import LineString, Point
from shapely.geometry.base import BaseGeometry

from companiond.coverage.geometry import CoverageError, LocalFrame, check_spacing, safe_water
from companiond.coverage.lake import flown_off
from companiond.coverage.plan import (
    CoveragePlan,
    LatLon,
    check_speed,
    finish,
    flown_figures,
    local_starts,
    swath_for,
)
from companiond.coverage.route import Route
from companiond.coverage.transit import Transits
from companiond.geo import current_vector

log = logging.getLogger(__name__)

PATTERNS = ("L", "T", "Z")
# Share of the centreline that may lie outside the water (its ends may touch the banks).
CENTRELINE_OUTSIDE_MAX = 0.02


@dataclass(frozen=True, slots=True)
class Transect:
    """The water across the river at one station: left bank to right bank (local metres)."""

    s: float
    center: np.ndarray
    tangent: np.ndarray
    left: np.ndarray
    right: np.ndarray

    @property
    def width(self) -> float:
        """Bank-to-bank width, m."""
        return float(np.hypot(*(self.right - self.left)))

    def at(self, fraction: float) -> np.ndarray:
        """The point at a fraction of the width from the left bank."""
        return np.asarray(self.left + fraction * (self.right - self.left))

    def line(self) -> LineString:
        """The transect as a line."""
        return LineString([self.left, self.right])


def check_centreline(line: LineString, water: BaseGeometry) -> None:
    """Refuse a centreline that leaves the river, naming where."""
    outside = line.difference(water)
    if line.length > 0 and outside.length > CENTRELINE_OUTSIDE_MAX * line.length:
        pts = shapely.get_coordinates(outside)
        raise CoverageError(
            f"the centreline leaves the river: {outside.length:.0f} m of its "
            f"{line.length:.0f} m lie outside the water, first near local "
            f"({pts[0][0]:.0f} E, {pts[0][1]:.0f} N) m"
        )


def centreline_from_banks(left: LineString, right: LineString, samples: int = 200) -> LineString:
    """The line halfway between two bank lines (either may be drawn either way)."""
    a0, a1 = left.coords[0], left.coords[-1]
    if math.dist(a0, right.coords[0]) + math.dist(a1, right.coords[-1]) > math.dist(
        a0, right.coords[-1]
    ) + math.dist(a1, right.coords[0]):
        right = LineString(list(right.coords)[::-1])
    t = np.linspace(0.0, 1.0, samples)
    pa = np.array([left.interpolate(x, normalized=True).coords[0] for x in t])
    pb = np.array([right.interpolate(x, normalized=True).coords[0] for x in t])
    mid = (pa + pb) / 2
    # Banks of unequal length (a bend's inside and outside) pull the pairing off; move each
    # point halfway between its nearest points on the two banks, twice.
    for _ in range(2):
        pts = shapely.points(mid)
        na = shapely.get_coordinates(shapely.shortest_line(pts, left))[1::2]
        nb = shapely.get_coordinates(shapely.shortest_line(pts, right))[1::2]
        mid = (na + nb) / 2
    return LineString(mid)


def _tangent(line: LineString, s: float) -> np.ndarray:
    h = min(2.0, line.length / 100)
    a = np.asarray(line.interpolate(max(0.0, s - h)).coords[0])
    b = np.asarray(line.interpolate(min(line.length, s + h)).coords[0])
    t = b - a
    return np.asarray(t / np.hypot(*t))


def transect(line: LineString, safe: BaseGeometry, s: float) -> Transect | None:
    """The transect at station s, or None where the normal finds no water."""
    c = np.asarray(line.interpolate(s).coords[0])
    t = _tangent(line, s)
    n = np.array([-t[1], t[0]])  # left of the flow along the line
    x0, y0, x1, y1 = safe.bounds
    reach = math.hypot(x1 - x0, y1 - y0)
    cut = LineString([c + reach * n, c - reach * n]).intersection(safe)
    best = None
    for part in shapely.get_parts(cut):
        if isinstance(part, LineString) and part.length > 0:
            d = part.distance(Point(c))
            if best is None or d < best[0]:
                best = (d, part)
    if best is None:
        return None
    xy = shapely.get_coordinates(best[1])
    a, b = xy[0], xy[-1]
    if (a - c) @ n < (b - c) @ n:
        a, b = b, a
    # A hair inside the banks, so that every end is on the water, not on its edge.
    u = (b - a) / max(1e-9, float(np.hypot(*(b - a))))
    inset = min(0.01, float(np.hypot(*(b - a))) / 4)
    return Transect(s, c, t, a + u * inset, b - u * inset)


def _trim(tr: Transect, earlier: Sequence[Transect], gap: float) -> Transect:
    # Where this transect meets an earlier one (the inside of a tight bend), cut it back.
    left, right = tr.left, tr.right
    for prev in earlier:
        hit = LineString([left, right]).intersection(prev.line())
        if hit.is_empty:
            continue
        x = np.asarray(shapely.get_coordinates(hit)[0])
        side = (x - tr.center) @ np.array([-tr.tangent[1], tr.tangent[0]])
        u = (right - left) / max(1e-9, float(np.hypot(*(right - left))))
        if side >= 0:
            left = x + u * gap
        else:
            right = x - u * gap
    return Transect(tr.s, tr.center, tr.tangent, left, right)


def _wet_stretch(line: LineString, safe: BaseGeometry) -> tuple[float, float]:
    # The first and last stations whose normal finds water: with a margin the river's
    # ends lie a little inside the centreline's, and the first transect belongs there.
    probe = np.arange(0.0, line.length + 0.25, 0.25)
    first = next((float(s) for s in probe if transect(line, safe, float(s))), None)
    last = next((float(s) for s in probe[::-1] if transect(line, safe, float(s))), None)
    if first is None or last is None:
        return 0.0, line.length
    return first, min(line.length, last)


def transects(
    line: LineString, safe: BaseGeometry, spacing: float | None, step: float
) -> list[Transect]:
    """Non-crossing transects along the line: every ``step`` m, or, with ``spacing``, at
    stations chosen so that neighbouring transects are nowhere more than ``spacing`` apart."""
    out: list[Transect] = []
    s, length = _wet_stretch(line, safe)
    while s <= length + 1e-9:
        tr = transect(line, safe, min(s, length))
        if tr is not None:
            out.append(_trim(tr, out[-3:], 0.05))
        if spacing is None:
            s += step
            continue
        # The next station: as far as d, less where the outer bank fans the transects out.
        ds = spacing
        for _ in range(8):
            nxt = transect(line, safe, min(s + ds, length))
            if nxt is None or not out:
                break
            prev = out[-1]
            apart = max(
                prev.line().distance(Point(nxt.left)), prev.line().distance(Point(nxt.right))
            )
            if apart <= spacing:
                break
            ds *= 0.8
        if s >= length:
            break
        s = min(s + ds, length) if s + ds < length else length
    return out


def _banks_connect(route: Route, a: np.ndarray, transits: Transits) -> None:
    end = route.end
    if math.dist(end, (float(a[0]), float(a[1]))) < 1e-6:
        return
    seg = LineString([end, a])
    if transits.water.covers(seg):
        route.add("turn", np.array([end, a]))
    else:
        route.add("turn", transits.path(end, (float(a[0]), float(a[1]))))


@dataclass(frozen=True, slots=True)
class Current:
    """The river's current: the direction it flows along the line, and speed on the axis."""

    downstream: int  # +1: towards the line's end, -1: towards its start
    speed_m_s: float


def current_along(line: LineString, to_deg: float | None, speed: float) -> Current | None:
    """Which way the current flows along the line, from a set (degrees) and a speed."""
    if to_deg is None or speed <= 0:
        return None
    if not math.isfinite(to_deg) or not math.isfinite(speed):
        raise CoverageError("the current's direction and speed must be numbers")
    vn, ve = current_vector(1.0, to_deg)
    xy = shapely.get_coordinates(line)
    chord = xy[-1] - xy[0]
    return Current(1 if chord @ np.array([ve, vn]) >= 0 else -1, speed)


def _curvature(line: LineString, s: float) -> float:
    h = max(2.0, min(10.0, line.length / 50))
    t0, t1 = _tangent(line, max(0.0, s - h)), _tangent(line, min(line.length, s + h))
    cross = t0[0] * t1[1] - t0[1] * t1[0]
    return float(math.asin(max(-1.0, min(1.0, cross))) / (2 * h))  # + turning left


def leg_time(
    xy: np.ndarray, line: LineString, current: Current | None, boat_m_s: float, width: float
) -> float:
    """Seconds to fly a polyline at ``boat_m_s`` through the modelled current."""
    if len(xy) < 2:
        return 0.0
    seg = np.diff(xy, axis=0)
    lengths = np.hypot(*seg.T)
    if current is None:
        return float(lengths.sum() / boat_m_s)
    total = 0.0
    for p, v, ln in zip(xy[:-1], seg, lengths, strict=True):
        if ln < 1e-9:
            continue
        s = line.project(Point(p))
        t = _tangent(line, s) * current.downstream
        kappa = _curvature(line, s) * current.downstream
        normal = np.array([-t[1], t[0]])
        offset = float((p - np.asarray(line.interpolate(s).coords[0])) @ normal)
        # Outer bank: the side away from the turn (turning left → the right bank is outer).
        o = -math.copysign(1.0, kappa) * max(-1.0, min(1.0, 2 * offset / width)) if kappa else 0.0
        strength = min(1.0, width * abs(kappa))
        u = current.speed_m_s * (1 + 0.5 * o * strength)
        along = float(v @ t) / ln * u
        ground = boat_m_s + along
        if ground <= 0.05:
            raise CoverageError(
                f"the boat ({boat_m_s:g} m/s) cannot make way upstream against {u:.2f} m/s"
            )
        total += ln / ground
    return total


def _lanes_l(trs: Sequence[Transect], n: int) -> list[np.ndarray]:
    lanes = []
    for i in range(n):
        f = (i + 0.5) / n
        lanes.append(np.array([tr.at(f) for tr in trs]))
    return lanes


def _route_l(lanes: list[np.ndarray], first_forward: bool, first_lane_left: bool) -> Route:
    order = list(range(len(lanes))) if first_lane_left else list(range(len(lanes)))[::-1]
    route = Route()
    forward = first_forward
    for i in order:
        xy = lanes[i] if forward else lanes[i][::-1]
        if route.pieces:
            route.add("turn", np.array([route.end, xy[0]]))
        route.add("lane", xy)
        forward = not forward
    return route


def _route_t(trs: Sequence[Transect], first_left: bool, transits: Transits) -> Route:
    route = Route()
    from_left = first_left
    for tr in trs:
        a, b = (tr.left, tr.right) if from_left else (tr.right, tr.left)
        if route.pieces:
            _banks_connect(route, a, transits)
        route.add("lane", np.array([a, b]))
        from_left = not from_left
    return route


def _route_z(line: LineString, safe: BaseGeometry, step: float, transits: Transits) -> Route:
    route = Route()
    s, left = 0.0, True
    while True:
        tr = transect(line, safe, min(s, line.length))
        if tr is not None:
            p = tr.left if left else tr.right
            if not route.pieces:
                route.add("transit", [tuple(p)])
            else:
                seg = LineString([route.end, p])
                leg = (
                    np.array([route.end, p])
                    if safe.covers(seg)
                    else transits.path(route.end, (float(p[0]), float(p[1])))
                )
                route.add("lane", leg)
            left = not left
        if s >= line.length:
            break
        s = min(s + step / 2, line.length)
    return route


def plan_river(
    water_lon_lat: BaseGeometry,
    centreline_lon_lat: LineString,
    *,
    pattern: str,
    spacing: float,
    margin: float = 0.0,
    zigzag_step: float | None = None,
    current_to_deg: float | None = None,
    current_m_s: float = 0.0,
    starts: Sequence[LatLon] = (),
    speed: float = 3.0,
    swath: float | None = None,
    progress: Callable[[str], None] | None = None,
    turn_radius: float = 0.0,
    overshoot: float | None = None,
) -> CoveragePlan:
    """One boat's river survey in pattern L, T or Z.

    ``turn_radius`` and ``overshoot``: the route is flown by the kinematic boat of that
    radius running on that far past sharp corners (`lake.flown_off`), and how far it leaves
    the water less the margin is the plan's `flown_off_margin_m` (noted when it does); the
    route itself is as without them. None (the default): not flown."""
    check_spacing(spacing)
    check_speed(speed)
    if not (math.isfinite(turn_radius) and turn_radius >= 0):
        raise CoverageError(f"the turn radius must be finite and >= 0 m, got {turn_radius}")
    if overshoot is not None and not (math.isfinite(overshoot) and overshoot >= 0):
        raise CoverageError(f"the overshoot must be finite and >= 0 m, got {overshoot}")
    if pattern not in PATTERNS:
        raise CoverageError(f"the pattern is one of L, T, Z, got {pattern!r}")
    say = progress or (lambda msg: log.info("%s", msg))
    sw = swath_for(spacing, swath)
    frame = LocalFrame.around(water_lon_lat)
    water = frame.to_local(water_lon_lat)
    line = frame.to_local(centreline_lon_lat)
    assert isinstance(line, LineString)
    check_centreline(line, water)
    safe = safe_water(water, margin)
    pts = local_starts(frame, starts, 1)
    current = current_along(line, current_to_deg, current_m_s)
    transits = Transits(safe)
    # Widths come from transects every couple of metres.
    dense = transects(line, safe, None, max(1.0, min(spacing / 2, line.length / 400)))
    if len(dense) < 2:
        raise CoverageError("the centreline finds no water across the river")
    w_max = max(tr.width for tr in dense)
    mean_w = float(np.mean([tr.width for tr in dense]))
    if w_max < 1.0:
        raise CoverageError(f"the river is too narrow for a lane: {w_max:.1f} m inside the margin")
    say(f"river {line.length:.0f} m long, {mean_w:.0f} m wide on average ({w_max:.0f} m at most)")
    candidates: list[Route] = []
    extra: dict[str, object] = {"pattern": pattern, "max_width_m": round(w_max, 1)}
    if pattern == "L":
        n = max(1, math.ceil(w_max / spacing - 1e-9))
        lanes = _lanes_l(dense, n)
        candidates = [_route_l(lanes, f, s) for f, s in itertools.product((True, False), repeat=2)]
        extra["lanes"] = n
    elif pattern == "T":
        trs = transects(line, safe, spacing, spacing)
        candidates = [_route_t(trs, first, transits) for first in (True, False)]
        candidates += [_route_t(trs[::-1], first, transits) for first in (True, False)]
        extra["transects"] = len(trs)
    else:
        step = zigzag_step if zigzag_step is not None else 4 * spacing
        if not (math.isfinite(step) and step > 0):
            raise CoverageError(f"--zigzag-step must be a positive number of metres, got {step}")
        candidates = [_route_z(line, safe, step, transits)]
        extra["zigzag_step_m"] = step

    def cost(route: Route) -> float:
        t = sum(leg_time(p.xy, line, current, speed, mean_w) for p in route.pieces)
        if pts[0] is not None:
            t += math.dist(pts[0], route.start) / speed
        return t

    times = [cost(r) for r in candidates]
    best = int(np.argmin(times))
    route = candidates[best]
    plan = finish(
        f"river {pattern}",
        frame,
        water,
        safe,
        [route],
        starts=pts,
        spacing=spacing,
        swath=sw,
        speed=speed,
        transits=transits,
    )
    if current is not None:
        extra["time_in_current_s"] = round(times[best], 1)
        extra["time_worst_order_s"] = round(max(times), 1)
        extra["current_note"] = (
            f"in the current: {times[best] / 60:.1f} min in the order chosen, "
            f"{max(times) / 60:.1f} min in the worst"
        )
    if pattern == "Z":
        extra["coverage_note"] = (
            f"zig-zag: a partial survey sweeping {100 * plan.coverage:.1f}% of the water"
        )
    plan.extra.update(extra)
    off, off_len = flown_off(route, safe, turn_radius, overshoot)
    flown_figures(
        plan, (off, off_len, 0), turn_radius, overshoot, margin,
        why="the river's turns and corners are drawn without the turning radius (a wider "
        "margin gives the boat the room)",
    )  # fmt: skip
    return plan
