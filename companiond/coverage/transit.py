"""Shortest paths on the water between two points: a visibility graph over the shore's corners.

The graph's nodes are the reflex corners of the water (where a taut rope would bend round
an island or a headland), its edges the pairs that see each other across the water. A
transit is the shortest path in that graph, its corners rounded to the turning radius
where the water leaves room.
"""

from __future__ import annotations

import itertools
import logging
import math

import networkx as nx
import numpy as np
import shapely
from shapely.geometry import LineString, Point
from shapely.geometry.base import BaseGeometry
from shapely.geometry.polygon import orient

from companiond.coverage.geometry import CoverageError, parts
from companiond.coverage.turns import corner_radii, dubins_paths, fillet, turn_towards

log = logging.getLogger(__name__)

# Arcs are sampled polylines: a sampled arc of R asks R·cos(half its step) of the boat.
RADIUS_SLACK = 0.97


def _reflex_corners(domain: BaseGeometry) -> np.ndarray:
    out: list[np.ndarray] = []
    for poly in parts(domain):
        p = orient(poly, 1.0)  # exterior counter-clockwise: the water is on the left
        for ring in (p.exterior, *p.interiors):
            xy = np.asarray(ring.coords)[:-1]
            if len(xy) < 3:
                continue
            prev, nxt = np.roll(xy, 1, axis=0), np.roll(xy, -1, axis=0)
            a, b = xy - prev, nxt - xy
            cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
            out.append(xy[cross < 0])
    return np.concatenate(out) if out else np.zeros((0, 2))


class Transits:
    """Shortest on-water paths inside ``water`` (local metres), rounded to ``radius``."""

    def __init__(self, water: BaseGeometry, radius: float = 0.0, clearance: float = 0.0) -> None:
        self.water = water
        self.radius = radius
        shapely.prepare(water)
        # The graph lives a little inside the water, so that its edges never graze the
        # shore and the fillets have room; fall back to the water itself where that
        # would cut a channel.
        inner = water.buffer(-clearance) if clearance > 0 else water
        if clearance > 0 and len(parts(inner)) != len(parts(water)):
            inner = water.buffer(-min(clearance, 0.05))
        tol = max(0.05, 0.002 * math.sqrt(water.area))
        self.domain: BaseGeometry = inner.buffer(-tol).simplify(tol / 2)
        if self.domain.is_empty:
            self.domain = inner
        shapely.prepare(self.domain)
        nodes = _reflex_corners(self.domain)
        self.nodes = nodes
        self.graph: nx.Graph = nx.Graph()
        for i, (x, y) in enumerate(nodes):
            self.graph.add_node(i, xy=(float(x), float(y)))
        if len(nodes) >= 2:
            pairs = np.array(list(itertools.combinations(range(len(nodes)), 2)))
            segs = shapely.linestrings(np.stack([nodes[pairs[:, 0]], nodes[pairs[:, 1]]], axis=1))
            ok = shapely.covers(self.domain, segs)
            lengths = np.hypot(*(nodes[pairs[:, 0]] - nodes[pairs[:, 1]]).T)
            for (i, j), good, length in zip(pairs, ok, lengths, strict=True):
                if good:
                    self.graph.add_edge(int(i), int(j), weight=float(length))
        log.debug("transit graph: %d corners, %d edges", len(nodes), self.graph.number_of_edges())

    def _sees(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if len(self.nodes) == 0:
            return np.zeros(0, dtype=int), np.zeros(0)
        segs = shapely.linestrings(
            np.stack([np.broadcast_to(p, self.nodes.shape), self.nodes], axis=1)
        )
        ok = shapely.covers(self.water, segs)
        idx = np.nonzero(ok)[0]
        return idx, np.hypot(*(self.nodes[idx] - p).T)

    def path(self, a: tuple[float, float], b: tuple[float, float]) -> np.ndarray:
        """The shortest on-water polyline from a to b; CoverageError if there is none."""
        xy = self._taut(a, b)
        return xy if len(xy) <= 2 else self.rounded(xy)

    def flyable(
        self,
        a: tuple[float, float],
        h0: float | None,
        b: tuple[float, float],
        h1: float | None,
    ) -> np.ndarray | None:
        """The shortest path found on the water from ``a`` heading ``h0`` to ``b`` heading
        ``h1`` (radians from +x; None: any) that turns nowhere tighter than the radius
        (`turns.corner_radii`); None when none is found (the caller flies `path`).

        Candidates: Dubins' turn-straight-turn words, then the taut path round the shore
        with a turn of the radius onto its first leg and off its last, its corners
        filleted at the radius."""
        r = self.radius
        if r <= 0:
            return self.path(a, b)
        cands: list[np.ndarray] = []
        if h0 is not None and h1 is not None:
            cands += dubins_paths(a, h0, b, h1, r)
        try:
            taut = self._taut(a, b)
        except CoverageError:
            taut = np.array([a, b], dtype=float)
        heads = turn_towards(a, h0, tuple(taut[1]), r) if h0 is not None else [taut[:2]]
        inner = taut[1:-1]
        for head in heads:
            mid_a = head[-2] if len(head) > 2 else head[0]
            last = tuple(inner[-1]) if len(inner) else tuple(mid_a)
            tails = (
                [t[::-1] for t in turn_towards(b, h1 + math.pi, last, r)]
                if h1 is not None
                else [np.array([last, b], dtype=float)]
            )
            for tail in tails:
                mid_b = tail[1] if len(tail) > 2 else tail[-1]
                if len(inner):
                    mid = fillet(np.concatenate([[mid_a], inner, [mid_b]]), r)
                else:
                    mid = np.array([mid_a, mid_b])
                xy = np.concatenate([head[:-2] if len(head) > 2 else head[:1], mid, tail[2:]])
                keep = np.ones(len(xy), dtype=bool)
                keep[1:] = np.hypot(*np.diff(xy, axis=0).T) > 1e-6
                cands.append(xy[keep])
        best: tuple[float, np.ndarray] | None = None
        for xy in cands:
            length = float(np.hypot(*np.diff(xy, axis=0).T).sum())
            if best is not None and length >= best[0]:
                continue
            if not self._fits(xy, h0, h1):
                continue
            best = (length, xy)
        return None if best is None else best[1]

    def _fits(self, xy: np.ndarray, h0: float | None, h1: float | None) -> bool:
        """On the water, and every turn (the joins with the headings included) wide enough."""
        if len(xy) < 2 or not self.water.covers(LineString(xy)):
            return False
        pts = xy
        if h0 is not None:
            pts = np.concatenate([[xy[0] - 1e3 * np.array([math.cos(h0), math.sin(h0)])], pts])
        if h1 is not None:
            pts = np.concatenate([pts, [xy[-1] + 1e3 * np.array([math.cos(h1), math.sin(h1)])]])
        radii = corner_radii(pts)
        return bool(radii.size == 0 or radii.min() >= self.radius * RADIUS_SLACK)

    def _taut(self, a: tuple[float, float], b: tuple[float, float]) -> np.ndarray:
        """The shortest on-water polyline from a to b, corners sharp; CoverageError if none."""
        pa, pb = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
        direct = LineString([a, b]) if math.dist(a, b) > 1e-9 else Point(a)
        if self.water.covers(direct):
            return np.array([pa, pb])
        g = self.graph.copy()
        for name, p in (("a", pa), ("b", pb)):
            g.add_node(name)
            for i, dist in zip(*self._sees(p), strict=True):
                g.add_edge(name, int(i), weight=float(dist))
        try:
            names = nx.shortest_path(g, "a", "b", weight="weight")
        except (nx.NetworkXNoPath, nx.NodeNotFound):
            raise CoverageError(
                f"no path on the water from ({a[0]:.1f}, {a[1]:.1f}) to ({b[0]:.1f}, "
                f"{b[1]:.1f}) m: the water is in separate pieces"
            ) from None
        return np.array([pa if n == "a" else pb if n == "b" else self.nodes[n] for n in names])

    def rounded(self, xy: np.ndarray) -> np.ndarray:
        """The polyline with its corners filleted, as far as the water allows."""
        r = self.radius
        while r > 0.05:
            smooth = fillet(xy, r)
            if self.water.covers(LineString(smooth)):
                return smooth
            r /= 2
        return xy
