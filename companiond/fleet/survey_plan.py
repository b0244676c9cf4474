"""From a coverage plan (or a plan file) to the boats' pieces, with the work unit of each leg."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np

from companiond.coverage.plan import CoveragePlan
from companiond.coverage.route import Route
from companiond.fleet.model import CONNECTOR, FleetError, LatLon, PlannedPiece


def route_units(route: Route, first_unit: int) -> tuple[np.ndarray, list[int], int]:
    """A route's waypoints (local east, north) and each leg's unit; the units it used.

    A leg is the unit of the lane or loop that makes most of its length, else a connector.
    """
    segs: list[tuple[np.ndarray, np.ndarray, int]] = []
    for i, p in enumerate(route.pieces):
        for a, b in zip(p.xy[:-1], p.xy[1:], strict=True):
            if float(np.hypot(*(b - a))) > 1e-9:
                segs.append((a, b, i))
    unit_of: dict[int, int] = {}
    n = first_unit
    for i, p in enumerate(route.pieces):
        if p.kind in ("lane", "loop"):
            unit_of[i] = n
            n += 1
    wps = route.waypoints()
    if not segs or len(wps) < 2:
        raise FleetError("a boat's route has no legs")
    verts = [segs[0][0]] + [s[1] for s in segs]
    index: list[int] = []
    k = 0
    for w in wps:
        while k < len(verts) and float(np.hypot(*(verts[k] - w))) > 1e-6:
            k += 1
        if k == len(verts):
            raise FleetError("a waypoint is not on its route (a planner bug)")
        index.append(k)
    units = []
    for i, j in itertools.pairwise(index):
        share: dict[int, float] = {}
        for a, b, piece in segs[i:j]:
            share[piece] = share.get(piece, 0.0) + float(np.hypot(*(b - a)))
        best = max(share, key=lambda p: share[p]) if share else -1
        units.append(unit_of.get(best, CONNECTOR))
    return wps, units, n - first_unit


def pieces_from_plan(plan: CoveragePlan) -> list[PlannedPiece]:
    """One piece per boat of a coverage plan, units numbered across the whole survey."""
    out = []
    first = 0
    for b in plan.boats:
        wps, units, used = route_units(b.route, first)
        first += used
        out.append(PlannedPiece(plan.frame.to_lat_lon(wps), units))
    return out


def pieces_from_file(path: Path) -> list[PlannedPiece]:
    """The pieces of `companiond plan lake -o OUT.geojson` (one LineString per boat); every
    leg is its own unit (the file does not say which are lanes)."""
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise FleetError(f"{path}: cannot read the plan: {exc}") from None
    feats = doc.get("features") if isinstance(doc, dict) else None
    if not isinstance(feats, list) or not feats:
        raise FleetError(
            f"{path}: not a plan: expected the GeoJSON FeatureCollection of `companiond plan "
            "lake --boats K -o OUT.geojson` (one LineString per boat)"
        )
    out: list[PlannedPiece] = []
    unit = 0
    for i, f in enumerate(feats):
        geom = f.get("geometry") if isinstance(f, dict) else None
        coords = geom.get("coordinates") if isinstance(geom, dict) else None
        if not (isinstance(geom, dict) and geom.get("type") == "LineString" and coords):
            raise FleetError(f"{path}: feature {i + 1} is not a LineString")
        wps: list[LatLon] = []
        for c in coords:
            lon, lat = float(c[0]), float(c[1])
            if not (math.isfinite(lat) and math.isfinite(lon) and abs(lat) <= 90):
                raise FleetError(f"{path}: feature {i + 1} has a bad coordinate {c}")
            wps.append((lat, lon))
        if len(wps) < 2:
            raise FleetError(f"{path}: feature {i + 1} has fewer than two points")
        units = list(range(unit, unit + len(wps) - 1))
        unit += len(units)
        out.append(PlannedPiece(wps, units))
    return out
