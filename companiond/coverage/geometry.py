"""Water bodies and lines from GeoJSON (lon/lat), checked, and projected to local metres.

Local coordinates are shapely (x, y) = (east, north) metres around an `Origin` of
`companiond.geo`; every conversion goes through it. A water body is a Polygon or
MultiPolygon with holes (islands), given bare, as a Feature or as a FeatureCollection.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from shapely.geometry import LineString, MultiPolygon, Polygon, shape
from shapely.geometry.base import BaseGeometry
from shapely.ops import unary_union
from shapely.validation import explain_validity

from companiond.geo import Origin

# shapely's default of 8 segments a quarter circle bends arcs by ~11°; 16 keeps them true.
QUAD_SEGS = 16


class CoverageError(ValueError):
    """Input that cannot be planned; the message says what is wrong and where."""


@dataclass(frozen=True, slots=True)
class LocalFrame:
    """Lon/lat ⇄ local (east, north) metres around one origin."""

    origin: Origin

    @classmethod
    def around(cls, geom: BaseGeometry) -> LocalFrame:
        """A frame whose origin is the centre of the geometry's lon/lat bounds."""
        x0, y0, x1, y1 = geom.bounds
        return cls(Origin(lat=(y0 + y1) / 2, lon=(x0 + x1) / 2))

    def to_local(self, geom: BaseGeometry) -> BaseGeometry:
        """A lon/lat geometry in local (east, north) metres."""

        def f(xy: np.ndarray) -> np.ndarray:
            n, e = self.origin.to_ned_many(xy[:, 1], xy[:, 0])
            return np.column_stack([e, n])

        return shapely.transform(geom, f)

    def point_to_local(self, lat: float, lon: float) -> tuple[float, float]:
        """One lat/lon as local (east, north)."""
        n, e = self.origin.to_ned(lat, lon)
        return e, n

    def to_lat_lon(self, xy: Iterable[tuple[float, float]]) -> list[tuple[float, float]]:
        """Local (east, north) points as (lat, lon)."""
        return [self.origin.to_geodetic(float(y), float(x)) for x, y in xy]


def read_geojson(path: Path | str) -> dict[str, Any]:
    """The JSON object of a GeoJSON file; CoverageError if unreadable."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise CoverageError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CoverageError(f"{path}: not JSON ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(data, dict) or "type" not in data:
        raise CoverageError(f"{path}: not a GeoJSON object (no 'type')")
    return data


def _geometries(data: dict[str, Any], where: str) -> list[tuple[str, BaseGeometry]]:
    kind = data.get("type")
    if kind == "FeatureCollection":
        feats = data.get("features")
        if not isinstance(feats, list):
            raise CoverageError(f"{where}: a FeatureCollection needs a 'features' list")
        out: list[tuple[str, BaseGeometry]] = []
        for i, f in enumerate(feats):
            if not isinstance(f, dict):
                raise CoverageError(f"{where}: feature {i} is not an object")
            out += _geometries(f, f"{where} feature {i}")
        return out
    if kind == "Feature":
        geom = data.get("geometry")
        if not isinstance(geom, dict):
            raise CoverageError(f"{where}: the feature has no geometry")
        return _geometries(geom, where)
    try:
        return [(where, shape(data))]
    except (
        ValueError,
        TypeError,
        AttributeError,
        IndexError,
        KeyError,
        shapely.errors.ShapelyError,  # an unknown type, a GeometryCollection without members
    ) as exc:
        raise CoverageError(f"{where}: not a valid GeoJSON geometry ({kind!r}: {exc})") from None


def _check_lon_lat(geom: BaseGeometry, where: str) -> None:
    coords = shapely.get_coordinates(geom)
    if coords.size == 0:
        raise CoverageError(f"{where}: the geometry is empty")
    if not np.isfinite(coords).all():
        raise CoverageError(f"{where}: a coordinate is not a finite number")
    bad = (np.abs(coords[:, 0]) > 180.0) | (np.abs(coords[:, 1]) > 90.0)
    if bad.any():
        x, y = coords[int(np.argmax(bad))]
        raise CoverageError(
            f"{where}: the coordinate ({x:g}, {y:g}) is not lon/lat in degrees "
            "(GeoJSON is [longitude, latitude], WGS84; projected metres are not accepted)"
        )


def water_from_geojson(data: dict[str, Any], where: str = "water") -> BaseGeometry:
    """The union of the (Multi)Polygons of a GeoJSON object, in lon/lat, checked."""
    polys: list[BaseGeometry] = []
    for name, geom in _geometries(data, where):
        if isinstance(geom, Polygon | MultiPolygon):
            _check_lon_lat(geom, name)
            if not geom.is_valid:
                raise CoverageError(f"{name}: the polygon is not valid: {explain_validity(geom)}")
            if geom.is_empty or geom.area == 0.0:
                raise CoverageError(f"{name}: the polygon is empty (no area)")
            polys.append(geom)
    if not polys:
        raise CoverageError(f"{where}: no Polygon or MultiPolygon in it")
    return unary_union(polys)


def line_from_geojson(data: dict[str, Any], where: str = "centreline") -> LineString:
    """The one LineString of a GeoJSON object, in lon/lat, checked."""
    return lines_from_geojson(data, where, 1)[0]


def lines_from_geojson(data: dict[str, Any], where: str, count: int) -> list[LineString]:
    """Exactly ``count`` LineStrings of a GeoJSON object, in lon/lat, checked."""
    lines = [(n, g) for n, g in _geometries(data, where) if isinstance(g, LineString)]
    if len(lines) != count:
        raise CoverageError(f"{where}: expected {count} LineString(s), found {len(lines)}")
    for name, line in lines:
        _check_lon_lat(line, name)
        if line.length == 0.0:
            raise CoverageError(f"{name}: the line has zero length")
    return [line for _, line in lines]


def safe_water(water: BaseGeometry, margin_m: float) -> BaseGeometry:
    """The water less the shore margin (local metres), where a path may go."""
    if not (math.isfinite(margin_m) and margin_m >= 0):
        raise CoverageError(f"the margin must be finite and >= 0 m, got {margin_m}")
    safe = water.buffer(-margin_m, quad_segs=QUAD_SEGS) if margin_m > 0 else water
    if safe.is_empty:
        raise CoverageError(
            f"the water is too narrow: nothing is left inside a {margin_m:g} m shore margin"
        )
    return safe


def parts(geom: BaseGeometry) -> list[Polygon]:
    """The polygons of a geometry (empty, lines and points dropped)."""
    return [g for g in shapely.get_parts(geom) if isinstance(g, Polygon) and not g.is_empty]


def check_spacing(spacing_m: float) -> None:
    """Refuse a lane spacing that is not a positive finite number."""
    if not (math.isfinite(spacing_m) and spacing_m > 0):
        raise CoverageError(f"the spacing must be a positive number of metres, got {spacing_m}")
