"""The bathymetric grid: accepted soundings binned by footprint in the survey's UTM zone.

A node (a cell's centre) takes every accepted sounding whose footprint (radius d·tan(θ/2),
at least half the cell's diagonal) contains it: its depth is their mean, with their standard
deviation, count and an estimated total vertical uncertainty (TVU, 95 %). Nodes no footprint
reaches are nodata. IHO S-44 (6th edition) orders are judged per node from the TVU and the
coverage; docs/survey.md says how.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pyproj import Transformer

from companiond.survey.footprint import DEFAULT_BEAM_DEG, radius_m, stamp_offsets
from companiond.survey.soundings import Soundings, SurveyError

NODATA = -9999.0
BANDS = ("depth", "std", "count", "tvu")
# IHO S-44 Ed. 6.0.0, Table 1: TVU = sqrt(a² + (b·d)²) at 95 %, and the bathymetric coverage.
IHO_ORDERS: dict[str, tuple[float, float, float]] = {
    "2": (1.0, 0.023, 0.05),
    "1b": (0.5, 0.013, 0.05),
    "1a": (0.5, 0.013, 1.0),
    "special": (0.25, 0.0075, 1.0),
}
MAX_NODES = 200_000_000  # 800 MB a float32 band: a wrong cell or a stray fix, not a survey


@dataclass(frozen=True, slots=True)
class GridParams:
    """How the grid is made."""

    cell_m: float = 1.0
    beam_deg: float = DEFAULT_BEAM_DEG
    sonar_sigma_m: float = 0.05  # the sounder's own 1σ noise
    sonar_sigma_rel: float = 0.005  # and its part that grows with depth (sound speed, 1σ)
    draft_sigma_m: float = 0.02  # the draft and the water level, 1σ


def utm_epsg(lat: float, lon: float) -> int:
    """The EPSG code of the WGS84 UTM zone of a point (326zz north, 327zz south)."""
    zone = int((lon + 180.0) // 6.0) % 60 + 1
    return (32600 if lat >= 0 else 32700) + zone


@dataclass(slots=True)
class Grid:
    """A north-up grid: row 0 is the northern edge (GeoTIFF order)."""

    epsg: int
    x0: float  # west edge, m
    y1: float  # north edge, m
    cell: float
    depth: np.ndarray  # float, NaN: nodata
    std: np.ndarray
    count: np.ndarray  # int
    tvu: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols)."""
        return (int(self.depth.shape[0]), int(self.depth.shape[1]))

    def transform(self) -> tuple[float, float, float, float, float, float]:
        """GDAL's geotransform: (x0, cell, 0, y1, 0, -cell)."""
        return (self.x0, self.cell, 0.0, self.y1, 0.0, -self.cell)

    def xy_of(self, row: np.ndarray, col: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The centres of nodes."""
        return self.x0 + (col + 0.5) * self.cell, self.y1 - (row + 0.5) * self.cell

    def node_of(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The (row, col) of points (may fall outside)."""
        col = np.floor((np.asarray(x) - self.x0) / self.cell).astype(np.int64)
        row = np.floor((self.y1 - np.asarray(y)) / self.cell).astype(np.int64)
        return row, col

    def sample(self, x: np.ndarray, y: np.ndarray, *, bilinear: bool = True) -> np.ndarray:
        """The grid's depth at points: bilinear between the four nearest nodes (the node's
        own value where one of them is nodata), NaN outside or at nodata."""
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        row, col = self.node_of(x, y)
        h, w = self.shape
        ok = (row >= 0) & (row < h) & (col >= 0) & (col < w)
        out = np.full(x.shape, math.nan)
        out[ok] = self.depth[row[ok], col[ok]]
        if not bilinear:
            return out
        fc = (x - self.x0) / self.cell - 0.5
        fr = (self.y1 - y) / self.cell - 0.5
        c0 = np.floor(fc).astype(np.int64)
        r0 = np.floor(fr).astype(np.int64)
        inside = ok & (c0 >= 0) & (c0 + 1 < w) & (r0 >= 0) & (r0 + 1 < h)
        i = np.flatnonzero(inside)
        a, b = fc[i] - c0[i], fr[i] - r0[i]
        z00 = self.depth[r0[i], c0[i]]
        z01 = self.depth[r0[i], c0[i] + 1]
        z10 = self.depth[r0[i] + 1, c0[i]]
        z11 = self.depth[r0[i] + 1, c0[i] + 1]
        z = (1 - b) * ((1 - a) * z00 + a * z01) + b * ((1 - a) * z10 + a * z11)
        good = np.isfinite(z)
        out[i[good]] = z[good]
        return out


def to_utm(lat: np.ndarray, lon: np.ndarray, epsg: int) -> tuple[np.ndarray, np.ndarray]:
    """WGS84 lat/lon to the UTM zone's easting, northing."""
    tr = Transformer.from_crs(4326, epsg, always_xy=True)
    x, y = tr.transform(np.asarray(lon, dtype=float), np.asarray(lat, dtype=float))
    return np.asarray(x, dtype=float), np.asarray(y, dtype=float)


def from_utm(x: np.ndarray, y: np.ndarray, epsg: int) -> tuple[np.ndarray, np.ndarray]:
    """UTM easting, northing back to (lat, lon)."""
    tr = Transformer.from_crs(epsg, 4326, always_xy=True)
    lon, lat = tr.transform(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
    return np.asarray(lat, dtype=float), np.asarray(lon, dtype=float)


def accepted_xyz(s: Soundings, epsg: int | None = None) -> tuple[int, np.ndarray, np.ndarray]:
    """The accepted soundings' UTM zone and positions; refuses a set with none."""
    ok = s.accepted
    if not ok.any():
        counts = {k: v for k, v in s.flag_counts().items() if v}
        raise SurveyError(f"no accepted sounding among {len(s)} (flags: {counts}): nothing to grid")
    if epsg is None:
        epsg = utm_epsg(float(np.median(s.lat[ok])), float(np.median(s.lon[ok])))
    x, y = to_utm(s.lat[ok], s.lon[ok], epsg)
    return epsg, x, y


def make_grid(s: Soundings, params: GridParams | None = None, epsg: int | None = None) -> Grid:
    """Grid the accepted soundings (mean, std, count, TVU per node)."""
    p = params or GridParams()
    if not (math.isfinite(p.cell_m) and p.cell_m > 0):
        raise SurveyError(f"the cell must be a positive number of metres, got {p.cell_m}")
    epsg, x, y = accepted_xyz(s, epsg)
    d = s.depth_m[s.accepted]
    r = radius_m(d, p.beam_deg)
    c = p.cell_m
    pad = float(r.max()) + c
    x0 = math.floor((float(x.min()) - pad) / c) * c
    y0 = math.floor((float(y.min()) - pad) / c) * c
    x1 = math.ceil((float(x.max()) + pad) / c) * c
    y1 = math.ceil((float(y.max()) + pad) / c) * c
    w, h = round((x1 - x0) / c), round((y1 - y0) / c)
    if w * h > MAX_NODES:
        raise SurveyError(
            f"the grid would be {w} x {h} nodes at {c:g} m (the soundings span "
            f"{x1 - x0:.0f} x {y1 - y0:.0f} m): a larger --cell, or logs of one survey"
        )
    total = np.zeros(h * w)
    total2 = np.zeros(h * w)
    count = np.zeros(h * w, dtype=np.int64)
    # Centred on the mean, so the sum of squares keeps its precision.
    mean_d = float(d.mean())
    dc = d - mean_d
    wsum = np.zeros(h * w)
    # A sounding weighs less the farther the node is from its centre (Gaussian, σ a third of
    # the footprint's radius, at least a third of the cell): the footprint says which nodes
    # a sounding may speak for, the weight keeps a slope or a shoal's flank from smearing.
    sigma = np.maximum(r, c) / 3.0
    for ii_all, jj_all, k_all in stamp_offsets(x, y, r, x0, y0, c):
        ok = (ii_all >= 0) & (ii_all < h) & (jj_all >= 0) & (jj_all < w)
        ii, jj, k = ii_all[ok], jj_all[ok], k_all[ok]
        flat = ii * w + jj
        v = dc[k]
        dist2 = (x0 + (jj + 0.5) * c - x[k]) ** 2 + (y0 + (ii + 0.5) * c - y[k]) ** 2
        wt = np.exp(-0.5 * dist2 / sigma[k] ** 2)
        wsum += np.bincount(flat, weights=wt, minlength=h * w)
        total += np.bincount(flat, weights=wt * v, minlength=h * w)
        total2 += np.bincount(flat, weights=wt * v * v, minlength=h * w)
        count += np.bincount(flat, minlength=h * w)
    with np.errstate(invalid="ignore", divide="ignore"):
        m = total / wsum
        var = np.maximum(total2 / wsum - m * m, 0.0) * count / np.maximum(count - 1, 1)
    has = count > 0
    depth = np.where(has, m + mean_d, math.nan)
    std = np.where(count > 1, np.sqrt(var), np.where(has, 0.0, math.nan))
    sonar = np.hypot(p.sonar_sigma_m, p.sonar_sigma_rel * depth)
    # 95 %: the sounder's and the reduction's noise, and the spread of the soundings in the
    # node's footprints (slope, heave, position error), each as a sounding's, not the mean's.
    tvu = np.where(has, 1.96 * np.sqrt(sonar**2 + p.draft_sigma_m**2 + std**2), math.nan)

    # Rows of the raster grow northwards from y0; GeoTIFF rows go southwards from y1.
    def north_up(a: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(a.reshape(h, w)[::-1])

    return Grid(epsg, x0, y1, c, north_up(depth), north_up(std), north_up(count), north_up(tvu))


def iho_fractions(grid: Grid, water_nodes: int | None = None) -> dict[str, dict[str, float]]:
    """Per S-44 order: the share of nodes meeting its TVU, the coverage, and both rules.

    Orders asking 100 % coverage (1a, special) count every water node (nodata ones fail);
    the 5 % orders count the sounded nodes, once the coverage reaches 5 %.
    """
    has = np.isfinite(grid.depth)
    sounded = int(has.sum())
    water = max(water_nodes if water_nodes is not None else sounded, sounded, 1)
    coverage = sounded / water
    out: dict[str, dict[str, float]] = {}
    for order, (a, b, need) in IHO_ORDERS.items():
        allowed = np.sqrt(a * a + (b * grid.depth[has]) ** 2)
        meets = int(np.count_nonzero(grid.tvu[has] <= allowed))
        if need >= 1.0:
            frac = meets / water
        else:
            frac = meets / max(sounded, 1) if coverage >= need else 0.0
        out[order] = {
            "tvu_ok": round(meets / max(sounded, 1), 4),
            "coverage_required": need,
            "fraction": round(frac, 4),
        }
    return out


def write_geotiff(grid: Grid, out: Path) -> None:
    """The grid as a four-band float32 GeoTIFF (depth, std, count, TVU), nodata -9999."""
    import rasterio
    from affine import Affine

    h, w = grid.shape
    bands = [grid.depth, grid.std, grid.count.astype(float), grid.tvu]
    nodata = ~np.isfinite(grid.depth)
    try:
        with rasterio.open(
            out,
            "w",
            driver="GTiff",
            width=w,
            height=h,
            count=len(BANDS),
            dtype="float32",
            crs=f"EPSG:{grid.epsg}",
            transform=Affine(grid.cell, 0.0, grid.x0, 0.0, -grid.cell, grid.y1),
            nodata=NODATA,
            compress="deflate",
            tiled=w >= 256 and h >= 256,
        ) as ds:
            for i, (name, a) in enumerate(zip(BANDS, bands, strict=True), start=1):
                v = np.where(nodata | ~np.isfinite(a), NODATA, a).astype(np.float32)
                ds.write(v, i)
                ds.set_band_description(i, name)
            ds.update_tags(
                depth="metres below the water surface (or the datum), positive down",
                tvu="estimated total vertical uncertainty, 95 %, metres",
                software="companiond survey grid",
            )
    except (OSError, rasterio.errors.RasterioError) as exc:
        raise SurveyError(f"{out}: cannot write the GeoTIFF: {exc}") from None


def contours(grid: Grid, step: float) -> dict[str, Any]:
    """Isobaths every `step` metres as a GeoJSON FeatureCollection (lon/lat)."""
    import contourpy

    if not (math.isfinite(step) and step > 0):
        raise SurveyError(f"the contour step must be a positive number of metres, got {step}")
    h, w = grid.shape
    xs = grid.x0 + (np.arange(w) + 0.5) * grid.cell
    ys = grid.y1 - (np.arange(h) + 0.5) * grid.cell
    z = np.ma.masked_invalid(grid.depth)
    feats: list[dict[str, Any]] = []
    if z.count() < 4:
        return {"type": "FeatureCollection", "features": feats}
    gen = contourpy.contour_generator(xs, ys, z, line_type="SeparateCode")
    lo = math.ceil(float(z.min()) / step) * step
    hi = float(z.max())
    for level in np.arange(lo, hi + 1e-9, step):
        lines: list[Any] = list(gen.lines(float(level))[0])
        coords = []
        for raw in lines:
            seg = np.asarray(raw, dtype=float)
            if len(seg) < 2:
                continue
            lat, lon = from_utm(seg[:, 0], seg[:, 1], grid.epsg)
            coords.append(
                [[round(float(a), 8), round(float(b), 8)] for a, b in zip(lon, lat, strict=True)]
            )
        if coords:
            feats.append(
                {
                    "type": "Feature",
                    "properties": {"depth_m": round(float(level), 3)},
                    "geometry": {"type": "MultiLineString", "coordinates": coords},
                }
            )
    return {"type": "FeatureCollection", "features": feats}


def write_xyz(s: Soundings, epsg: int, out: Path) -> int:
    """The accepted soundings as CSV (UTM x, y, depth, lat, lon, time); the rows written."""
    ok = s.accepted
    x, y = to_utm(s.lat[ok], s.lon[ok], epsg)
    a = np.column_stack([x, y, s.depth_m[ok], s.lat[ok], s.lon[ok], s.t[ok]])
    try:
        np.savetxt(
            out,
            a,
            fmt=["%.3f", "%.3f", "%.3f", "%.8f", "%.8f", "%.3f"],
            delimiter=",",
            header=f"x_m,y_m,depth_m,lat,lon,t  # EPSG:{epsg}",
            comments="",
        )
    except OSError as exc:
        raise SurveyError(f"{out}: cannot write: {exc.strerror or exc}") from None
    return int(a.shape[0])


def depth_range(grid: Grid) -> tuple[float, float]:
    """The shallowest and deepest node."""
    has = np.isfinite(grid.depth)
    if not has.any():
        return (math.nan, math.nan)
    return (float(grid.depth[has].min()), float(grid.depth[has].max()))


def summary(
    s: Soundings, grid: Grid, water_nodes: int | None = None, coverage: float | None = None
) -> dict[str, Any]:
    """The figures `survey grid --json` prints."""
    lo, hi = depth_range(grid)
    counts = s.flag_counts()
    shoalest = None
    if math.isfinite(lo):
        row, col = np.unravel_index(int(np.nanargmin(grid.depth)), grid.shape)
        x, y = grid.xy_of(np.array([row]), np.array([col]))
        lat, lon = from_utm(x, y, grid.epsg)
        shoalest = {
            "lat": round(float(lat[0]), 8),
            "lon": round(float(lon[0]), 8),
            "x": float(x[0]),
            "y": float(y[0]),
            "depth_m": round(float(grid.depth[row, col]), 3),
        }
    return {
        "soundings": len(s),
        "accepted": int(s.accepted.sum()),
        "rejected": int((~s.accepted).sum()),
        "rejected_by_flag": counts,
        "epsg": grid.epsg,
        "cell_m": grid.cell,
        "geotransform": list(grid.transform()),
        "nodes": int(grid.depth.size),
        "nodes_with_data": int(np.isfinite(grid.depth).sum()),
        "depth_min_m": round(lo, 3) if math.isfinite(lo) else None,
        "depth_max_m": round(hi, 3) if math.isfinite(hi) else None,
        "shoalest": shoalest,
        "water_covered": None if coverage is None else round(coverage, 5),
        "iho_s44": iho_fractions(grid, water_nodes),
    }


def write_json(doc: dict[str, Any], out: Path) -> None:
    """A JSON document to a file."""
    try:
        out.write_text(json.dumps(doc, allow_nan=False) + "\n", encoding="utf-8")
    except OSError as exc:
        raise SurveyError(f"{out}: cannot write: {exc.strerror or exc}") from None


def water_nodes(grid: Grid, water_utm: Any) -> int:
    """How many of the grid's nodes lie on the water (a shapely geometry in UTM)."""
    import shapely

    h, w = grid.shape
    rr, cc = np.mgrid[0:h, 0:w]
    x, y = grid.xy_of(rr.ravel(), cc.ravel())
    shapely.prepare(water_utm)
    return int(np.count_nonzero(shapely.contains_xy(water_utm, x, y)))


def grid_points(grid: Grid) -> Sequence[tuple[float, float, float]]:
    """(x, y, depth) of every node with data."""
    rr, cc = np.nonzero(np.isfinite(grid.depth))
    x, y = grid.xy_of(rr, cc)
    return list(zip(x.tolist(), y.tolist(), grid.depth[rr, cc].tolist(), strict=True))
