"""Several boats: one route cut into K pieces (MinMax), or the water cut into K regions.

A piece's cost is the distance from its boat's start to the piece's first point (straight,
a lower bound of the transit) plus the piece's own length. The path split is exact for
that cost: a dynamic programme over the cut points, which lie between the route's work
units (lanes and loops), so that no lane is cut in two.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from shapely import affinity
from shapely.geometry import Point as ShapelyPoint
from shapely.geometry import box
from shapely.geometry.base import BaseGeometry

from companiond.coverage.geometry import CoverageError
from companiond.coverage.route import Route

Point = tuple[float, float]


@dataclass(frozen=True, slots=True)
class Units:
    """Where the work units of a route start and end, along it and on the map."""

    first_piece: np.ndarray  # index of each unit's piece
    begin_m: np.ndarray  # distance along the route where each unit starts
    end_m: np.ndarray  # … and ends
    begin_xy: np.ndarray  # (n, 2) first point of each unit


def work_units(route: Route) -> Units:
    """The lanes and loops of a route, in order."""
    idx, begin, end, xy = [], [], [], []
    pos = 0.0
    for i, p in enumerate(route.pieces):
        length = p.length
        if p.kind in ("lane", "loop"):
            idx.append(i)
            begin.append(pos)
            end.append(pos + length)
            xy.append(p.xy[0])
        pos += length
    return Units(np.array(idx), np.array(begin), np.array(end), np.array(xy).reshape(-1, 2))


def minmax_cuts(units: Units, starts: Sequence[Point | None]) -> tuple[list[int], float]:
    """Cut indices (unit where each boat's piece begins) minimising the longest piece's cost.

    ``starts[k]`` is boat k's start, or None for no approach cost; boat k flies the k-th
    piece along the route. Returns the K start indices (the first is 0) and the optimum.
    """
    n, k_boats = len(units.begin_m), len(starts)
    if k_boats < 1:
        raise CoverageError("the number of boats must be at least 1")
    if n < k_boats:
        raise CoverageError(f"{k_boats} boats but only {n} lanes and loops to share")
    approach = np.zeros((k_boats, n))
    for k, s in enumerate(starts):
        if s is not None:
            approach[k] = np.hypot(*(units.begin_xy - np.asarray(s)).T)
    inf = math.inf
    # best[k][j]: the least longest cost when boats 0..k-1 fly units 0..j-1.
    best = np.full((k_boats + 1, n + 1), inf)
    arg = np.zeros((k_boats + 1, n + 1), dtype=int)
    best[0][0] = 0.0
    for k in range(1, k_boats + 1):
        for j in range(k, n - (k_boats - k) + 1):
            i = np.arange(k - 1, j)
            cost = approach[k - 1, i] + units.end_m[j - 1] - units.begin_m[i]
            worst = np.maximum(best[k - 1, i], cost)
            m = int(np.argmin(worst))
            best[k][j], arg[k][j] = worst[m], i[m]
    cuts = [0] * k_boats
    j = n
    for k in range(k_boats, 0, -1):
        cuts[k - 1] = int(arg[k][j])
        j = cuts[k - 1]
    return cuts, float(best[k_boats][n])


def piece_cost(units: Units, starts: Sequence[Point | None], cuts: Sequence[int]) -> list[float]:
    """The cost of each boat's piece for given cuts (as `minmax_cuts` counts it)."""
    n = len(units.begin_m)
    out = []
    for k, i in enumerate(cuts):
        j = cuts[k + 1] if k + 1 < len(cuts) else n
        s = starts[k]
        a = 0.0 if s is None else float(np.hypot(*(units.begin_xy[i] - np.asarray(s))))
        out.append(a + float(units.end_m[j - 1] - units.begin_m[i]))
    return out


def brute_force_cuts(units: Units, starts: Sequence[Point | None]) -> float:
    """The optimum by trying every cut (for checking `minmax_cuts` on small cases)."""
    n, k = len(units.begin_m), len(starts)
    best = math.inf
    for inner in itertools.combinations(range(1, n), k - 1):
        best = min(best, max(piece_cost(units, starts, [0, *inner])))
    return best


def split_route(route: Route, starts: Sequence[Point | None]) -> list[Route]:
    """The route cut into len(starts) pieces by `minmax_cuts`, boat k's piece k-th."""
    units = work_units(route)
    cuts, _ = minmax_cuts(units, starts)
    out = []
    for k, i in enumerate(cuts):
        first = int(units.first_piece[i])
        last = (
            int(units.first_piece[cuts[k + 1]]) - 1 if k + 1 < len(cuts) else len(route.pieces) - 1
        )
        while route.pieces[last].kind not in ("lane", "loop"):
            last -= 1  # a piece ends with its last lane, not with the turn after it
        piece = Route()
        for p in route.pieces[first : last + 1]:
            piece.add(p.kind, p.xy)
        out.append(piece)
    return out


def _long_axis_deg(region: BaseGeometry) -> float:
    rect = region.minimum_rotated_rectangle
    xy = np.asarray(rect.exterior.coords)
    edges = np.diff(xy[:3], axis=0)
    e = edges[int(np.argmax(np.hypot(*edges.T)))]
    return math.degrees(math.atan2(e[1], e[0]))


def split_area(
    region: BaseGeometry, starts: Sequence[Point | None], spacing: float
) -> list[BaseGeometry]:
    """K regions of the water, cut across its long axis, each about as much work.

    Work is area / spacing plus the distance from the boat's start to its strip along the
    axis; boats are matched to strips in the order of their starts along the axis.
    """
    k = len(starts)
    if k == 1:
        return [region]
    theta = _long_axis_deg(region)
    rot = affinity.rotate(region, -theta, origin=(0, 0))  # the long axis along x
    x0, y0, x1, y1 = rot.bounds
    samples = np.linspace(x0, x1, 257)
    area_left = np.array([rot.intersection(box(x0 - 1, y0 - 1, x, y1 + 1)).area for x in samples])
    proj: list[float | None] = []
    for s in starts:
        if s is None:
            proj.append(None)
        else:
            p = affinity.rotate(ShapelyPoint(s), -theta, origin=(0, 0)).coords[0]
            proj.append(p[0])
    order = sorted(range(k), key=lambda i: p if (p := proj[i]) is not None else -math.inf)

    def area_to(x: float) -> float:
        return float(np.interp(x, samples, area_left))

    def cost(boat: int, a: float, b: float) -> float:
        p = proj[boat]
        reach = 0.0 if p is None else max(0.0, a - p, p - b)
        return (area_to(b) - area_to(a)) / spacing + reach

    def cuts_for(target: float) -> list[float] | None:
        cuts, a = [x0], x0
        for boat in order[:-1]:
            lo, hi = a, x1
            for _ in range(50):
                mid = (lo + hi) / 2
                lo, hi = (mid, hi) if cost(boat, a, mid) <= target else (lo, mid)
            cuts.append(lo)
            a = lo
        return cuts if cost(order[-1], a, x1) <= target else None

    lo, hi = 0.0, cost(order[0], x0, x1) + (x1 - x0)
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (lo, mid) if cuts_for(mid) is not None else (mid, hi)
    cuts = cuts_for(hi)
    assert cuts is not None
    cuts.append(x1)
    regions: list[BaseGeometry] = [region] * k
    for pos, boat in enumerate(order):
        a = cuts[pos] - (1.0 if pos == 0 else 0.0)
        b = cuts[pos + 1] + (1.0 if pos == k - 1 else 0.0)
        strip = rot.intersection(box(a, y0 - 1, b, y1 + 1))
        regions[boat] = affinity.rotate(strip, theta, origin=(0, 0))
    return regions
