"""`companiond survey grid|gaps`: read the logs, make the product, write it, print the figures."""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

from companiond.coverage.geometry import CoverageError, read_geojson, water_from_geojson
from companiond.survey.soundings import (
    SoundingParams,
    Soundings,
    SurveyError,
    load,
    write_sentences,
)


def _say(msg: str) -> None:
    print(f"survey: {msg}", file=sys.stderr, flush=True)


def _fail(exc: Exception) -> int:
    print(f"survey: {exc}", file=sys.stderr)
    return 2


@dataclass(frozen=True, slots=True)
class Inputs:
    """What both commands read: the logs, how soundings are judged, and the water."""

    logs: list[Path]
    params: SoundingParams
    beam_deg: float
    water: Path | None
    min_holiday_m2: float = 2.0  # [survey] min_holiday_m2: smaller holidays are only listed


def _water(path: Path) -> BaseGeometry:
    try:
        return water_from_geojson(read_geojson(path), str(path))
    except CoverageError as exc:
        raise SurveyError(str(exc)) from None


def _water_utm(water_lon_lat: BaseGeometry, epsg: int) -> BaseGeometry:
    from companiond.survey.grid import to_utm

    def f(xy: np.ndarray) -> np.ndarray:
        x, y = to_utm(xy[:, 1], xy[:, 0], epsg)
        return np.column_stack([x, y])

    return shapely.transform(water_lon_lat, f)


def run_grid(
    inputs: Inputs,
    *,
    cell: float,
    out: Path,
    contours: float | None,
    xyz: Path | None,
    png: Path | None,
    as_json: bool,
    sentences: Path | None = None,
) -> int:
    """`companiond survey grid`."""
    from companiond.survey import grid as gr

    t0 = time.perf_counter()
    if out.suffix.lower() not in (".tif", ".tiff"):
        return _fail(SurveyError(f"{out}: the grid is a GeoTIFF: name it .tif"))
    try:
        water = _water(inputs.water) if inputs.water is not None else None
        s = load(inputs.logs, inputs.params)
        _say(f"{len(s)} soundings, {int(s.accepted.sum())} accepted")
        grid = gr.make_grid(s, gr.GridParams(cell_m=cell, beam_deg=inputs.beam_deg))
        gr.write_geotiff(grid, out)
        files = [str(out)]
        wn = cov = None
        holidays: list[BaseGeometry] = []
        if water is not None:
            from companiond.survey.gaps import GapParams, holiday_polygons, swept_coverage

            c = swept_coverage(s, water, GapParams(beam_deg=inputs.beam_deg, cell_m=cell))
            cov = c.fraction
            wn = gr.water_nodes(grid, _water_utm(water, grid.epsg))
            holidays = [_to_utm_from_local(c, h, grid.epsg) for h in holiday_polygons(c)]
        doc = gr.summary(s, grid, wn, cov)
        if contours is not None:
            cpath = out.with_suffix(".contours.geojson")
            gr.write_json(gr.contours(grid, contours), cpath)
            files.append(str(cpath))
        if xyz is not None:
            gr.write_xyz(s, grid.epsg, xyz)
            files.append(str(xyz))
        if png is not None:
            plot_map(s, grid, png, water, holidays, contours)
            files.append(str(png))
        if sentences is not None:
            doc["sentences"] = write_sentences(inputs.logs, sentences, inputs.params)
            files.append(str(sentences))
        doc["files"] = files
        doc["seconds"] = round(time.perf_counter() - t0, 2)
    except SurveyError as exc:
        return _fail(exc)
    if as_json:
        print(json.dumps(doc, allow_nan=False))
    else:
        lo, hi = doc["depth_min_m"], doc["depth_max_m"]
        print(
            f"{doc['soundings']} soundings, {doc['accepted']} accepted; "
            f"rejected: {_flags_text(doc['rejected_by_flag'])}"
        )
        print(
            f"grid {grid.shape[1]} x {grid.shape[0]} at {cell:g} m, EPSG:{grid.epsg}, "
            f"{doc['nodes_with_data']} nodes with data, depth {lo} - {hi} m"
            + ("" if cov is None else f", {100 * cov:.1f} % of the water covered")
        )
        for order, v in doc["iho_s44"].items():
            print(f"IHO S-44 order {order}: {100 * v['fraction']:.1f} % of nodes")
        print(f"wrote {', '.join(files)} ({doc['seconds']:.1f} s)")
    return 0


def _flags_text(counts: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in counts.items() if v) or "none"


def _to_utm_from_local(cov: Any, geom: BaseGeometry, epsg: int) -> BaseGeometry:
    from companiond.survey.grid import to_utm

    def f(xy: np.ndarray) -> np.ndarray:
        lat, lon = cov.frame.origin.to_geodetic_many(xy[:, 1], xy[:, 0])
        x, y = to_utm(lat, lon, epsg)
        return np.column_stack([x, y])

    return shapely.transform(geom, f)


def plot_map(  # noqa: PLR0917 (one map, its layers in drawing order)
    s: Soundings,
    grid: Any,
    out: Path,
    water: BaseGeometry | None,
    holidays: list[BaseGeometry],
    step: float | None,
) -> None:
    """The map: depth colours, contours, track, shore, holidays, scale bar, north arrow."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from companiond.survey.grid import to_utm

    h, w = grid.shape
    extent = (grid.x0, grid.x0 + w * grid.cell, grid.y1 - h * grid.cell, grid.y1)
    fig, ax = plt.subplots(figsize=(9, 9 * max(0.4, min(2.0, h / max(w, 1)))))
    im = ax.imshow(np.ma.masked_invalid(grid.depth), extent=extent, cmap="viridis_r")
    fig.colorbar(im, ax=ax, label="depth below the surface, m", shrink=0.7)
    if step is not None and np.isfinite(grid.depth).sum() > 4:
        xs = grid.x0 + (np.arange(w) + 0.5) * grid.cell
        ys = grid.y1 - (np.arange(h) + 0.5) * grid.cell
        lo, hi = np.nanmin(grid.depth), np.nanmax(grid.depth)
        levels = np.arange(math.ceil(lo / step) * step, hi + 1e-9, step)
        if levels.size:
            cs = ax.contour(
                xs, ys, np.ma.masked_invalid(grid.depth), levels, colors="k", linewidths=0.5
            )
            ax.clabel(cs, fmt="%g", fontsize=7)
    ok = np.isfinite(s.lat)
    x, y = to_utm(s.lat[ok], s.lon[ok], grid.epsg)
    ax.plot(x, y, color="w", linewidth=0.3, alpha=0.7, label="track")
    if water is not None:
        wu = _water_utm(water, grid.epsg)
        for poly in getattr(wu, "geoms", [wu]):
            for ring in [poly.exterior, *poly.interiors]:
                rx, ry = ring.xy
                ax.plot(rx, ry, color="saddlebrown", linewidth=1.2)
    from matplotlib.patches import PathPatch
    from matplotlib.path import Path as MplPath

    for hd in holidays:
        for poly in getattr(hd, "geoms", [hd]):
            # One compound path per polygon, so the swept islands inside a holiday stay holes.
            rings = [np.asarray(r.coords)[:, :2] for r in [poly.exterior, *poly.interiors]]
            path = MplPath.make_compound_path(*(MplPath(r, closed=True) for r in rings))
            ax.add_patch(PathPatch(path, facecolor="red", alpha=0.5, linewidth=0))
    # Scale bar: a round length near a fifth of the width; north arrow: UTM north is up.
    width = extent[1] - extent[0]
    bar = 10 ** math.floor(math.log10(max(width / 5, 1e-3)))
    bar *= 5 if width / 5 >= 5 * bar else 2 if width / 5 >= 2 * bar else 1
    bx, by = extent[0] + 0.05 * width, extent[2] + 0.05 * (extent[3] - extent[2])
    ax.plot([bx, bx + bar], [by, by], color="k", linewidth=3)
    ax.text(bx + bar / 2, by, f"{bar:g} m", ha="center", va="bottom")
    ax.annotate(
        "N",
        xy=(0.95, 0.95),
        xytext=(0.95, 0.85),
        xycoords="axes fraction",
        ha="center",
        arrowprops={"arrowstyle": "-|>", "color": "k"},
    )
    ax.set_xlabel(f"easting, m (EPSG:{grid.epsg})")
    ax.set_ylabel("northing, m")
    ax.set_aspect("equal")
    ax.ticklabel_format(useOffset=False, style="plain")
    fig.tight_layout()
    try:
        fig.savefig(out, dpi=120)
    except OSError as exc:
        raise SurveyError(f"{out}: cannot write: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)


def run_gaps(
    inputs: Inputs,
    *,
    out: Path,
    holidays_out: Path | None,
    flown_plan: Path | None,
    cell: float,
    min_area: float | None,
    min_count: int,
    margin: float,
    turn_radius: float,
    speed: float,
    start: tuple[float, float] | None,
    as_json: bool,
) -> int:
    """`companiond survey gaps`."""
    from companiond.coverage.export import output_paths, write_plan
    from companiond.survey.gaps import GapParams, holidays_geojson, plan_refly
    from companiond.survey.grid import write_json

    t0 = time.perf_counter()
    if inputs.water is None:
        return _fail(SurveyError("--water WATER.geojson is needed to know what the survey missed"))
    try:
        output_paths(out, 1)
        water = _water(inputs.water)
        if flown_plan is not None:
            _check_plan(flown_plan, water)
        s = load(inputs.logs, inputs.params)
        p = GapParams(
            beam_deg=inputs.beam_deg,
            cell_m=cell,
            min_area_m2=inputs.min_holiday_m2 if min_area is None else min_area,
            min_count=min_count,
            margin_m=margin,
            turn_radius_m=turn_radius,
            speed_m_s=speed,
        )
        res = plan_refly(s, water, p, start_lat_lon=start, progress=_say)
        files: list[str] = []
        if holidays_out is not None:
            write_json(holidays_geojson(res), holidays_out)
            files.append(str(holidays_out))
        if res.plan is not None:
            files += [str(x) for x in write_plan(res.plan, out)]
        doc = {**res.summary(), "files": files, "seconds": round(time.perf_counter() - t0, 2)}
    except (SurveyError, CoverageError) as exc:
        return _fail(exc)
    if as_json:
        print(json.dumps(doc, allow_nan=False))
    else:
        print(
            f"swept {100 * doc['swept_fraction']:.2f} % of {doc['water_m2']:.0f} m² of water "
            f"({100 * doc['reachable_swept_fraction']:.2f} % of what a footprint can reach); "
            f"{doc['holidays']} holidays, {doc['holidays_m2']:.0f} m²; {doc['planned']} re-flown"
            + ("" if doc["refly_m"] is None else f" in {doc['refly_m']:.0f} m")
        )
        for h in doc["listed_only"][:20]:
            print(f"  small holiday {h['area_m2']:.1f} m² at {h['lat']:.7f},{h['lon']:.7f}")
        for n in doc["notes"]:
            print(f"note: {n}")
        if res.plan is None:
            print("nothing to re-fly: no plan written")
        print(f"wrote {', '.join(files) or 'nothing'} ({doc['seconds']:.1f} s)")
    return 0


def _check_plan(path: Path, water: BaseGeometry) -> None:
    """The flown plan must be a readable plan over this water (else the wrong files)."""
    from companiond.plans import PlanError, read_plan

    try:
        wps = read_plan(json.loads(path.read_text(encoding="utf-8"))).waypoints
    except (OSError, ValueError, PlanError) as exc:
        raise SurveyError(f"--plan {path}: {exc}") from None
    if not wps:
        raise SurveyError(f"--plan {path}: no waypoints")
    pts = shapely.points([lon for _, lon in wps], [lat for lat, _ in wps])
    if not shapely.intersects(pts, water.buffer(0.001)).any():
        raise SurveyError(f"--plan {path}: none of its waypoints is on the water of --water")
