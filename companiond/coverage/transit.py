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
from companiond.coverage.turns import fillet

log = logging.getLogger(__name__)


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
        xy = np.array([pa if n == "a" else pb if n == "b" else self.nodes[n] for n in names])
        return self.rounded(xy)

    def rounded(self, xy: np.ndarray) -> np.ndarray:
        """The polyline with its corners filleted, as far as the water allows."""
        r = self.radius
        while r > 0.05:
            smooth = fillet(xy, r)
            if self.water.covers(LineString(smooth)):
                return smooth
            r /= 2
        return xy
