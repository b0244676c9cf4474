"""Holidays (water no accepted sounding's footprint swept) and the re-fly plan that covers them.

The swept area is every accepted sounding's footprint dragged along the track to the next
one (`footprint.densify`), rastered at ``cell_m`` over the water. What is left of the water
is the holidays, polygonised; the part of them no footprint can reach from a path that keeps
the shore margin is reported as unreachable. Each holiday larger than ``min_area_m2`` gets
lanes from the coverage planner (`coverage.lake.plan_region`) inside it, spaced for the
footprint at its depth; the holidays are visited nearest first from the start point, every
transit on the water.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import shapely
import shapely.ops
from shapely.geometry import Polygon, mapping
from shapely.geometry.base import BaseGeometry

from companiond.coverage.geometry import LocalFrame, safe_water
from companiond.coverage.plan import CoveragePlan, finish
from companiond.coverage.route import Route
from companiond.coverage.transit import Transits
from companiond.survey.footprint import (
    DEFAULT_BEAM_DEG,
    densify,
    radius_m,
    stamp,
    stamp_offsets,
)
from companiond.survey.reflyplan import (
    LaneParams,
    heading_in,
    heading_out,
    holiday_route,
    join,
    tiles,
)
from companiond.survey.soundings import Soundings, SurveyError

MAX_CELLS = 50_000_000


@dataclass(frozen=True, slots=True)
class GapParams:
    """How holidays are found and re-flown."""

    beam_deg: float = DEFAULT_BEAM_DEG
    cell_m: float = 0.5
    max_gap_s: float = 1.5  # consecutive pings further apart in time sweep nothing between
    min_count: int = 1  # soundings a cell needs under their footprints to count as swept
    min_area_m2: float = 2.0  # smaller holidays are listed, not planned (a footprint or two)
    margin_m: float = 0.0  # the shore margin the boat keeps
    turn_radius_m: float = 0.0
    speed_m_s: float = 3.0
    tile_m: float = 20.0  # larger holidays are flown in tiles of this size
    overlap: float = 0.4  # of the footprint's diameter, between re-fly lanes (wander, shoaling)


@dataclass(slots=True)
class Holiday:
    """One unswept patch (local metres)."""

    polygon: BaseGeometry
    area_m2: float
    reachable_m2: float
    depth_m: float  # the nearby soundings' median, for the lane spacing
    planned: bool = False

    def as_feature(self, frame: LocalFrame) -> dict[str, Any]:
        """A GeoJSON Feature in lon/lat."""
        geom = _to_lon_lat(frame, self.polygon)
        c = self.polygon.representative_point()
        lat, lon = frame.origin.to_geodetic(c.y, c.x)
        return {
            "type": "Feature",
            "properties": {
                "area_m2": round(self.area_m2, 1),
                "reachable_m2": round(self.reachable_m2, 1),
                "depth_m": round(self.depth_m, 2) if math.isfinite(self.depth_m) else None,
                "planned": self.planned,
                "lat": round(lat, 7),
                "lon": round(lon, 7),
            },
            "geometry": mapping(geom),
        }


@dataclass(slots=True)
class Coverage:
    """The swept raster over the water, and what it says."""

    frame: LocalFrame
    water: BaseGeometry  # local metres
    x0: float
    y0: float
    cell: float
    water_mask: np.ndarray
    swept: np.ndarray
    reach: np.ndarray  # water a footprint can reach from inside the margin

    @property
    def fraction(self) -> float:
        """Share of the water swept."""
        return float(np.count_nonzero(self.swept & self.water_mask)) / max(
            1, int(self.water_mask.sum())
        )

    @property
    def reachable_fraction(self) -> float:
        """Share of the reachable water swept."""
        m = self.water_mask & self.reach
        return float(np.count_nonzero(self.swept & m)) / max(1, int(m.sum()))

    @property
    def unreachable_m2(self) -> float:
        """Water no footprint reaches from a path that keeps the margin."""
        return float(np.count_nonzero(self.water_mask & ~self.reach)) * self.cell**2


@dataclass(slots=True)
class GapsResult:
    """Holidays and what the re-fly covers."""

    coverage: Coverage
    holidays: list[Holiday]
    plan: CoveragePlan | None
    notes: list[str] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """The figures `survey gaps --json` prints."""
        cov = self.coverage
        planned = [h for h in self.holidays if h.planned]
        return {
            "water_m2": round(float(cov.water_mask.sum()) * cov.cell**2, 1),
            "swept_fraction": round(cov.fraction, 5),
            "reachable_swept_fraction": round(cov.reachable_fraction, 5),
            "unreachable_m2": round(cov.unreachable_m2, 1),
            "holidays": len(self.holidays),
            "holidays_m2": round(sum(h.area_m2 for h in self.holidays), 1),
            "planned": len(planned),
            "listed_only": [
                {"area_m2": round(h.area_m2, 1), **_centre(cov.frame, h.polygon)}
                for h in self.holidays
                if not h.planned
            ],
            "refly_m": None if self.plan is None else round(self.plan.total_m, 1),
            "notes": self.notes,
        }


def _centre(frame: LocalFrame, g: BaseGeometry) -> dict[str, float]:
    c = g.representative_point()
    lat, lon = frame.origin.to_geodetic(c.y, c.x)
    return {"lat": round(lat, 7), "lon": round(lon, 7)}


def _to_lon_lat(frame: LocalFrame, geom: BaseGeometry) -> BaseGeometry:
    def f(xy: np.ndarray) -> np.ndarray:
        lat, lon = frame.origin.to_geodetic_many(xy[:, 1], xy[:, 0])
        return np.column_stack([lon, lat])

    return shapely.transform(geom, f)


def soundings_local(s: Soundings, frame: LocalFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The accepted soundings' (east, north, depth) in the frame, in time order."""
    ok = s.accepted
    n, e = frame.origin.to_ned_many(s.lat[ok], s.lon[ok])
    return np.asarray(e), np.asarray(n), s.depth_m[ok]


def swept_coverage(
    s: Soundings, water_lon_lat: BaseGeometry, params: GapParams | None = None
) -> Coverage:
    """Rasterise the water and the footprints the accepted soundings swept over it."""
    p = params or GapParams()
    frame = LocalFrame.around(water_lon_lat)
    water = frame.to_local(water_lon_lat)
    if water.is_empty or water.area <= 0:
        raise SurveyError("the water polygon has no area")
    ok = s.accepted
    if not ok.any():
        raise SurveyError(f"no accepted sounding among {len(s)}: no coverage to judge")
    e, n, d = soundings_local(s, frame)
    r = radius_m(d, p.beam_deg)
    pts = shapely.points(e, n)
    near = shapely.dwithin(pts, water, r + p.cell_m)
    if not near.any():
        raise SurveyError(
            f"the water polygon does not overlap the track: none of the {ok.sum()} accepted "
            "soundings is on it (the wrong polygon, or the wrong logs?)"
        )
    c = p.cell_m
    x0, y0, x1, y1 = water.bounds
    w, h = math.ceil((x1 - x0) / c), math.ceil((y1 - y0) / c)
    if w * h > MAX_CELLS:
        raise SurveyError(f"the water at {c:g} m is {w} x {h} cells: use a larger --cell")
    xs = x0 + (np.arange(w) + 0.5) * c
    ys = y0 + (np.arange(h) + 0.5) * c
    gx, gy = np.meshgrid(xs, ys)
    shapely.prepare(water)
    water_mask = shapely.contains_xy(water, gx, gy)
    swept = np.zeros((h, w), dtype=bool)
    dx, dy, dr = densify(e, n, r, s.t[ok], p.max_gap_s)
    stamp(swept, dx, dy, dr, x0, y0, c)
    if p.min_count > 1:
        # A density asked: a cell counts as swept only under that many soundings' footprints
        # (the soundings themselves, not the track dragged between them).
        count = np.zeros(h * w, dtype=np.int64)
        for ii, jj, _ in stamp_offsets(e, n, r, x0, y0, c):
            keep = (ii >= 0) & (ii < h) & (jj >= 0) & (jj < w)
            count += np.bincount(ii[keep] * w + jj[keep], minlength=h * w)
        swept &= count.reshape(h, w) >= p.min_count
    # Reachable: within a footprint of the water inside the margin (at the shallow end of
    # the soundings' depths: the shore is shallow), or all of it with no margin.
    if p.margin_m > 0:
        safe = safe_water(water, p.margin_m)
        reach_r = float(np.percentile(r, 10)) if r.size else 0.0
        zone = safe.buffer(reach_r + c / 2) if not safe.is_empty else safe
        shapely.prepare(zone)
        reach = shapely.contains_xy(zone, gx, gy) if not zone.is_empty else np.zeros_like(swept)
    else:
        reach = np.ones_like(swept)
    return Coverage(frame, water, x0, y0, c, water_mask, swept, reach)


def holiday_polygons(cov: Coverage, mask: np.ndarray | None = None) -> list[BaseGeometry]:
    """The connected unswept water (or a given mask) as polygons, local metres."""
    from rasterio import features
    from rasterio.transform import Affine

    m = (cov.water_mask & ~cov.swept) if mask is None else mask
    if not m.any():
        return []
    # Raster rows grow northwards here: the transform flips them for rasterio.
    transform = Affine(cov.cell, 0.0, cov.x0, 0.0, cov.cell, cov.y0)
    out: list[BaseGeometry] = []
    for geom, value in features.shapes(m.astype(np.uint8), mask=m, transform=transform):
        if value:
            out.append(shapely.geometry.shape(geom))
    return out


def find_holidays(s: Soundings, cov: Coverage) -> list[Holiday]:
    """Every holiday, largest first, with its reachable area and the depth around it."""
    ok = s.accepted
    e, n, d = soundings_local(s, cov.frame)
    tree = shapely.STRtree(shapely.points(e, n))
    holidays: list[Holiday] = []
    reach_mask = cov.water_mask & ~cov.swept & cov.reach
    for poly in holiday_polygons(cov):
        # The reachable share: the holiday's cells inside the reach zone.
        j0 = max(0, math.floor((poly.bounds[0] - cov.x0) / cov.cell))
        i0 = max(0, math.floor((poly.bounds[1] - cov.y0) / cov.cell))
        j1 = math.ceil((poly.bounds[2] - cov.x0) / cov.cell)
        i1 = math.ceil((poly.bounds[3] - cov.y0) / cov.cell)
        sub = reach_mask[i0:i1, j0:j1]
        gy, gx = np.mgrid[i0 : i0 + sub.shape[0], j0 : j0 + sub.shape[1]]
        cx = cov.x0 + (gx + 0.5) * cov.cell
        cy = cov.y0 + (gy + 0.5) * cov.cell
        inside = shapely.contains_xy(poly, cx, cy) & sub
        reachable = float(inside.sum()) * cov.cell**2
        idx = tree.query(poly.buffer(10.0))
        # The shallow end of the depths around it: the footprint is smallest there.
        depth = float(np.percentile(d[idx], 20)) if idx.size and ok.any() else math.nan
        holidays.append(Holiday(poly, float(poly.area), reachable, depth))
    holidays.sort(key=lambda hd: -hd.area_m2)
    return holidays


def plan_refly(
    s: Soundings,
    water_lon_lat: BaseGeometry,
    params: GapParams | None = None,
    *,
    start_lat_lon: tuple[float, float] | None = None,
    progress: Callable[[str], None] | None = None,
) -> GapsResult:
    """The holidays of a survey and a plan that re-flies the ones worth it."""
    p = params or GapParams()
    say = progress or (lambda _m: None)
    cov = swept_coverage(s, water_lon_lat, p)
    holidays = find_holidays(s, cov)
    say(
        f"swept {100 * cov.fraction:.2f} % of the water ({100 * cov.reachable_fraction:.2f} % "
        f"of the reachable), {len(holidays)} holidays"
    )
    water = cov.water
    safe = safe_water(water, p.margin_m) if p.margin_m > 0 else water
    notes: list[str] = []
    if cov.unreachable_m2 > 0:
        notes.append(
            f"{cov.unreachable_m2:.0f} m² of water is out of reach of a footprint from a path "
            f"that keeps the {p.margin_m:g} m margin: reported, not planned"
        )
    ok = s.accepted
    if start_lat_lon is not None:
        here: tuple[float, float] | None = cov.frame.point_to_local(*start_lat_lon)
    else:
        last = np.flatnonzero(ok)[-1]
        here = cov.frame.point_to_local(float(s.lat[last]), float(s.lon[last]))
    start = here
    todo = [hd for hd in holidays if hd.reachable_m2 >= p.min_area_m2]
    small = len(holidays) - len(todo)
    # A large or ring-shaped holiday is flown in tiles, each along its own long axis: a strip
    # along a shore gets lanes along the shore, not across it to end in turns there.
    pieces: list[tuple[Holiday, Holiday]] = []
    for hd in todo:
        pieces.extend(
            (hd, Holiday(tile, float(tile.area), float(tile.area), hd.depth_m))
            for tile in tiles(hd.polygon, p.tile_m)
        )
    if small:
        notes.append(
            f"{small} holidays under {p.min_area_m2:g} m² reachable are listed, not planned"
        )
    all_depths = s.depth_m[ok]
    fallback_depth = float(np.percentile(all_depths, 10)) if all_depths.size else 1.0
    route = Route()
    transits = Transits(safe, radius=p.turn_radius_m)
    lanes = LaneParams(turn_radius_m=p.turn_radius_m, overlap=p.overlap, tile_m=p.tile_m)
    while pieces:
        # Nearest holiday first from where the boat is.
        assert here is not None
        px, py = here
        k = min(
            range(len(pieces)),
            key=lambda i: pieces[i][1].polygon.distance(shapely.geometry.Point(px, py)),
        )
        whole, hd = pieces.pop(k)
        depth = hd.depth_m if math.isfinite(hd.depth_m) else fallback_depth
        r = float(radius_m(depth, p.beam_deg))
        sub = holiday_route(
            hd.polygon, safe, max(r, p.cell_m), lanes, here, transits,
            heading_out(route) if route.pieces else None,
        )  # fmt: skip
        if sub is None or not sub.pieces:
            if hd.area_m2 >= p.min_area_m2:
                notes.append(f"a holiday of {hd.area_m2:.0f} m² leaves no room for a lane")
            continue
        whole.planned = True
        if route.pieces:
            join(route, sub.start, transits, heading_in(sub))
        route.extend(sub)
        here = route.end
    plan = None
    if route.pieces:
        starts = [start]
        plan = finish(
            "refly",
            cov.frame,
            water,
            safe,
            [route],
            starts=starts,
            spacing=max(0.5, 2.0 * float(radius_m(fallback_depth, p.beam_deg)) * (1 - p.overlap)),
            swath=max(0.5, 2.0 * float(radius_m(fallback_depth, p.beam_deg))),
            speed=p.speed_m_s,
            transits=transits,
        )
        plan.notes.extend(notes)
    return GapsResult(cov, holidays, plan, notes)


def holidays_geojson(result: GapsResult) -> dict[str, Any]:
    """Every holiday as a GeoJSON FeatureCollection (lon/lat)."""
    return {
        "type": "FeatureCollection",
        "features": [h.as_feature(result.coverage.frame) for h in result.holidays],
    }


def overlap_share(inner: BaseGeometry, outer: list[Polygon] | BaseGeometry) -> float:
    """Share of `inner`'s area inside `outer` (1 for an empty inner)."""
    if inner.is_empty or inner.area == 0:
        return 1.0
    o = shapely.union_all(outer) if isinstance(outer, list) else outer
    return float(inner.intersection(o).area / inner.area)
