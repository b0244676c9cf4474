"""Test water bodies, drawn in local metres and written as lon/lat GeoJSON."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from shapely.geometry import LineString, Point, Polygon, box, mapping
from shapely.geometry.base import BaseGeometry

from companiond.geo import Origin

ORIGIN = Origin(34.05, -81.21)  # the sim's default start


def to_lon_lat(geom: BaseGeometry, origin: Origin = ORIGIN) -> BaseGeometry:
    """A local (east, north) geometry in lon/lat."""

    def f(xy: np.ndarray) -> np.ndarray:
        out = [origin.to_geodetic(float(n), float(e)) for e, n in xy]
        return np.array([[lon, lat] for lat, lon in out])

    return shapely.transform(geom, f)


def write_geojson(path: Path, geom: BaseGeometry, *, feature: bool = True) -> Path:
    """Write a local geometry as lon/lat GeoJSON (a FeatureCollection, or bare)."""
    g: dict[str, Any] = dict(mapping(to_lon_lat(geom)))
    doc: dict[str, Any] = (
        {
            "type": "FeatureCollection",
            "features": [{"type": "Feature", "geometry": g, "properties": {}}],
        }
        if feature
        else g
    )
    path.write_text(json.dumps(doc))
    return path


def convex() -> Polygon:
    """A convex pentagon, about 2.6 ha."""
    return Polygon([(0, 0), (200, -20), (240, 100), (120, 180), (-20, 120)])


def concave() -> Polygon:
    """A U-shaped bay: two arms joined at the bottom."""
    return Polygon(
        [(0, 0), (200, 0), (200, 160), (140, 160), (140, 60), (60, 60), (60, 160), (0, 160)]
    )


def islands() -> Polygon:
    """A 200 m × 150 m pond with two islands."""
    return (
        box(0, 0, 200, 150).difference(Point(60, 70).buffer(20)).difference(box(120, 40, 160, 110))
    )


def meander() -> tuple[Polygon, LineString]:
    """A river 40 m wide meandering over 400 m, and its centreline."""
    t = np.linspace(0, 400, 161)
    line = LineString(np.column_stack([t, 60 * np.sin(t / 400 * 2 * np.pi)]))
    return line.buffer(20, cap_style="flat"), line
