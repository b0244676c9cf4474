"""The geofence: an inclusion polygon in lat/lon, tested and clipped in local metres; with a
plan's zones (QGroundControl inclusion and exclusion polygons and circles) on top.

The fence is projected once onto a local tangent plane around its own centroid, so tests
and distances are in metres and a fence that straddles a meridian or the equator behaves
(the planar lon/lat test it replaces did not). `Fence` answers: is a point inside, is a
segment inside, how far is a point from the edge, and where is the nearest point that is
inside by a margin (to clip a setpoint that would leave it).

With a plan's zones (`Fence.with_zones`) the region the boat may be in is the config's
polygon, within the plan's inclusions (inside at least one, when it has any), outside every
exclusion: the same questions are asked of that region, so a setpoint is never put inside
an exclusion. PX4's own reading of several inclusions has not been checked here; this is
the daemon's.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from companiond import geo


class FenceError(ValueError):
    """A fence that is not a simple polygon of valid lat/lon vertices."""


@dataclass(frozen=True, slots=True)
class Zone:
    """One of a plan's geofence shapes: a polygon, or a circle (center and radius)."""

    inclusion: bool
    polygon: tuple[tuple[float, float], ...] = ()
    center: tuple[float, float] | None = None
    radius_m: float = 0.0

    def describe(self) -> str:
        """A few words for notes and errors."""
        kind = "inclusion" if self.inclusion else "exclusion"
        if self.center is not None:
            return f"{kind} circle of {self.radius_m:g} m"
        return f"{kind} polygon of {len(self.polygon)} vertices"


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
        self.zones: tuple[Zone, ...] = ()  # a plan's, applied on top (`with_zones`)

    @classmethod
    def with_zones(cls, base: Fence | None, zones: Sequence[Zone]) -> Fence | None:
        """The region of `base` (None: anywhere) within `zones`' inclusions and outside their
        exclusions; `base` itself without zones. FenceError when nothing is left."""
        from shapely.geometry import Point, Polygon
        from shapely.ops import unary_union

        if not zones:
            return base
        pts = [p for z in zones for p in (z.polygon or ((z.center,) if z.center else ()))]
        vertices = base.vertices if base is not None else _around(pts)
        fence = cls(vertices)  # the same local plane and upload vertices as the base

        def shape(z: Zone) -> Any:
            if z.center is not None:
                return Point(fence._xy(*z.center)).buffer(z.radius_m, 64)
            poly = Polygon([fence._xy(lat, lon) for lat, lon in z.polygon])
            if not poly.is_valid or poly.area <= 0.0:
                raise FenceError(f"the plan's {z.describe()} is not a simple polygon")
            return poly

        region = fence._poly
        inclusions = [shape(z) for z in zones if z.inclusion]
        if inclusions:
            region = region.intersection(unary_union(inclusions))
        exclusions = [shape(z) for z in zones if not z.inclusion]
        if exclusions:
            region = region.difference(unary_union(exclusions))
        if region.is_empty or region.area <= 0.0:
            raise FenceError("the plan's geofence leaves no water to fly in")
        fence._poly = region
        fence.zones = tuple(zones)
        return fence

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
        d = float(self._poly.boundary.distance(p))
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

    def region_en(self, origin: geo.Origin) -> Any:
        """The region (zones applied) as a shapely shape in east/north metres around `origin`."""
        import numpy as np
        import shapely

        def move(en: Any) -> Any:
            lat, lon = self.origin.to_geodetic_many(en[:, 1], en[:, 0])
            north, east = origin.to_ned_many(lat, lon)
            return np.column_stack([east, north])

        return shapely.transform(self._poly, move)

    def as_latlon(self) -> list[list[float]]:
        """The vertices as [[lat, lon], ...] (JSON-ready)."""
        return [[lat, lon] for lat, lon in self.vertices]


# Without a fence of its own, a plan's exclusions are cut out of a square this far around
# its zones (m): further than any boat surveys.
UNBOUNDED_M = 50_000.0


def _around(points: Sequence[tuple[float, float]]) -> list[tuple[float, float]]:
    """A square UNBOUNDED_M around the points' mean: the world, for a fence of zones only."""
    lat0 = sum(p[0] for p in points) / len(points)
    lon0 = sum(p[1] for p in points) / len(points)
    o = geo.Origin(lat0, lon0)
    r = UNBOUNDED_M
    return [o.to_geodetic(n, e) for n, e in ((-r, -r), (-r, r), (r, r), (r, -r))]


def build_fence(vertices: Sequence[tuple[float, float]]) -> Fence | None:
    """A Fence, or None for an empty vertex list (no fence)."""
    if not vertices:
        return None
    return Fence(vertices)
