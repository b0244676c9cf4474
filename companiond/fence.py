"""The geofence: an inclusion polygon in lat/lon, tested and clipped in local metres.

The fence is projected once onto a local tangent plane around its own centroid, so tests
and distances are in metres and a fence that straddles a meridian or the equator behaves
(the planar lon/lat test it replaces did not). `Fence` answers: is a point inside, is a
segment inside, how far is a point from the edge, and where is the nearest point that is
inside by a margin (to clip a setpoint that would leave it).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from companiond import geo


class FenceError(ValueError):
    """A fence that is not a simple polygon of valid lat/lon vertices."""


@dataclass(frozen=True, slots=True)
class Clip:
    """A point moved inside the fence, or left where it was."""

    lat: float
    lon: float
    clipped: bool
    moved_m: float


class Fence:
    """An inclusion polygon; every method takes and returns WGS84 degrees."""

    def __init__(self, vertices: Sequence[tuple[float, float]]) -> None:
        from shapely.geometry import Polygon
        from shapely.validation import explain_validity

        if len(vertices) < 3:
            raise FenceError("a geofence needs at least 3 [lat, lon] vertices")
        for i, (lat, lon) in enumerate(vertices):
            if not geo.valid_lat_lon(lat, lon):
                raise FenceError(f"geofence vertex {i} ({lat}, {lon}) is not a valid lat/lon")
        self.vertices: tuple[tuple[float, float], ...] = tuple(
            (float(a), float(b)) for a, b in vertices
        )
        lat0 = sum(v[0] for v in self.vertices) / len(self.vertices)
        lon0 = sum(v[1] for v in self.vertices) / len(self.vertices)
        self.origin = geo.Origin(lat0, lon0)
        # shapely's (x, y) is (east, north) here.
        pts = [self._xy(lat, lon) for lat, lon in self.vertices]
        poly = Polygon(pts)
        if not poly.is_valid or poly.area <= 0.0:
            raise FenceError(f"the geofence is not a simple polygon: {explain_validity(poly)}")
        self._poly: Any = poly

    def _xy(self, lat: float, lon: float) -> tuple[float, float]:
        n, e = self.origin.to_ned(lat, lon)
        return e, n

    def _ll(self, x: float, y: float) -> tuple[float, float]:
        return self.origin.to_geodetic(y, x)

    def contains(self, lat: float, lon: float) -> bool:
        """True for a point inside or on the edge."""
        from shapely.geometry import Point

        if not geo.valid_lat_lon(lat, lon):
            return False
        return bool(self._poly.covers(Point(self._xy(lat, lon))))

    def covers_segment(self, a: tuple[float, float], b: tuple[float, float]) -> bool:
        """True when the straight segment a→b (lat, lon) stays inside."""
        from shapely.geometry import LineString

        if not (geo.valid_lat_lon(*a) and geo.valid_lat_lon(*b)):
            return False
        return bool(self._poly.covers(LineString([self._xy(*a), self._xy(*b)])))

    def depth_m(self, lat: float, lon: float) -> float:
        """Distance to the edge: positive inside, negative outside."""
        from shapely.geometry import Point

        p = Point(self._xy(lat, lon))
        d = float(self._poly.exterior.distance(p))
        return d if self._poly.covers(p) else -d

    def clip(self, lat: float, lon: float, margin_m: float = 0.0) -> Clip:
        """The point itself when it is inside by `margin_m`, else the nearest one that is."""
        from shapely.geometry import Point
        from shapely.ops import nearest_points

        p = Point(self._xy(lat, lon))
        inner = self._poly.buffer(-margin_m) if margin_m > 0 else self._poly
        if inner.is_empty:
            # A fence narrower than twice the margin: its middle is the best there is.
            inner = self._poly.buffer(0).centroid
        if inner.covers(p):
            return Clip(lat, lon, False, 0.0)
        q = nearest_points(inner, p)[0]
        nlat, nlon = self._ll(float(q.x), float(q.y))
        return Clip(nlat, nlon, True, float(p.distance(q)))

    def as_latlon(self) -> list[list[float]]:
        """The vertices as [[lat, lon], ...] (JSON-ready)."""
        return [[lat, lon] for lat, lon in self.vertices]


def build_fence(vertices: Sequence[tuple[float, float]]) -> Fence | None:
    """A Fence, or None for an empty vertex list (no fence)."""
    if not vertices:
        return None
    return Fence(vertices)
