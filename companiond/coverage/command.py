"""`companiond plan lake|river|calibration`: read the inputs, plan, write, print the figures."""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from shapely.geometry import LineString, Point
from shapely.geometry.base import BaseGeometry

from companiond.coverage.calibration import calibration_route
from companiond.coverage.export import output_paths, plot_plan, write_plan
from companiond.coverage.geometry import (
    CoverageError,
    LocalFrame,
    line_from_geojson,
    lines_from_geojson,
    read_geojson,
    water_from_geojson,
)
from companiond.coverage.plan import CoveragePlan, LatLon, Zone, finish, plan_lake, plan_lake_zones
from companiond.coverage.transit import Transits


def _progress(msg: str) -> None:
    print(f"plan: {msg}", file=sys.stderr, flush=True)


def _emit(plan: CoveragePlan, out: Path, plot: Path | None, as_json: bool, t0: float) -> int:
    paths = write_plan(plan, out)
    if plot is not None:
        plot_plan(plan, plot)
    elapsed = time.perf_counter() - t0
    if as_json:
        summary = {**plan.summary(), "files": [str(p) for p in paths], "planning_s": elapsed}
        print(json.dumps(summary, allow_nan=False))
    else:
        print(plan.text())
        print(f"wrote {', '.join(str(p) for p in paths)} ({elapsed:.2f} s)")
    return 0


def _fail(exc: Exception) -> int:
    print(f"plan: {exc}", file=sys.stderr)
    return 2


@dataclass(frozen=True, slots=True)
class SurveyRun:
    """What every `plan lake` and `plan river` run is given besides its own options."""

    water: Path
    out: Path
    spacing: float | None
    margin: float
    starts: Sequence[LatLon]
    speed: float
    swath: float | None
    plot: Path | None
    as_json: bool


def config_turn_radius(config: Path, speed_m_s: float) -> float:
    """The boat's turning radius at the survey speed from a daemon config: speed over
    `[autopilot] yaw_rate_max_deg_s` (PX4's RO_YAW_RATE_LIM), as `control/tuning.py`
    derives the one guidance flies with."""
    from companiond.config import ConfigError, load_settings

    try:
        settings = load_settings(config)
    except ConfigError as exc:
        raise CoverageError(f"--config {config}: {exc}") from None
    yaw = settings.autopilot.yaw_rate_max_deg_s
    radius = speed_m_s / math.radians(yaw)
    _progress(
        f"turn radius {radius:.2f} m: {speed_m_s:g} m/s over [autopilot] yaw_rate_max_deg_s "
        f"= {yaw:g} of {config}"
    )
    return radius


def config_overshoot(config: Path | None, speed_m_s: float) -> float:
    """How far the boat runs on past a sharp corner: the speed times `[autopilot]
    turn_lag_s` (the heading's lag the daemon's corners lead by), the config's or its
    default."""
    from companiond.config import AutopilotConfig, ConfigError, load_settings

    lag = AutopilotConfig().turn_lag_s
    if config is not None:
        try:
            lag = load_settings(config).autopilot.turn_lag_s
        except ConfigError as exc:
            raise CoverageError(f"--config {config}: {exc}") from None
    return speed_m_s * lag


@dataclass(frozen=True, slots=True)
class BeamSpacing:
    """`plan lake --beam-deg B --depth D | --depth-map GRID [--full-coverage]`."""

    beam_deg: float
    depth_m: float | None
    depth_map: Path | None
    full_coverage: bool
    overlap: float


def depth_map_depths(path: Path, water: BaseGeometry) -> tuple[float, float]:
    """A survey grid's (10th percentile, mean) depth over the water (band 1, nodata skipped)."""
    import numpy as np

    try:
        import rasterio
        from pyproj import Transformer
    except ImportError as exc:  # pragma: no cover - both are dependencies
        raise CoverageError(f"--depth-map needs rasterio and pyproj: {exc}") from None
    try:
        with rasterio.open(path) as ds:
            band = ds.read(1, masked=True)
            crs, transform = ds.crs, ds.transform
    except (OSError, rasterio.errors.RasterioError) as exc:
        raise CoverageError(f"--depth-map {path}: cannot read the grid: {exc}") from None
    rows, cols = np.nonzero(~np.ma.getmaskarray(band))
    if rows.size == 0:
        raise CoverageError(f"--depth-map {path}: no depth in the grid")
    xs, ys = rasterio.transform.xy(transform, rows, cols)
    lon, lat = Transformer.from_crs(crs, 4326, always_xy=True).transform(xs, ys)
    import shapely

    on = shapely.contains_xy(water, np.asarray(lon), np.asarray(lat))
    d = np.asarray(band[rows, cols], dtype=float)[on]
    if d.size == 0:
        raise CoverageError(f"--depth-map {path}: the grid does not overlap the water")
    return float(np.percentile(d, 10)), float(d.mean())


ZONE_STEP = 1.5  # the spacing grows by this factor from one depth zone to the next


def depth_zones(path: Path, water: BaseGeometry, beam_deg: float, overlap: float) -> list[Zone]:
    """Depth zones of a survey grid over the water, for full coverage: nodes binned by the
    footprint's spacing in steps of ZONE_STEP from the shallowest, each zone flown at its
    shallowest bin's spacing (so the footprint is at least as wide anywhere in it), the bins
    smoothed (a 5-node median) and pieces under ten lanes square left to the shallowest zone,
    which also takes the water the grid does not cover."""
    import numpy as np
    import shapely
    from pyproj import Transformer
    from scipy import ndimage

    try:
        import rasterio
        from rasterio import features
    except ImportError as exc:  # pragma: no cover - a dependency
        raise CoverageError(f"--depth-map needs rasterio: {exc}") from None
    from companiond.coverage.plan import Zone, footprint_diameter_m

    try:
        with rasterio.open(path) as ds:
            band = ds.read(1, masked=True)
            crs, transform = ds.crs, ds.transform
    except (OSError, rasterio.errors.RasterioError) as exc:
        raise CoverageError(f"--depth-map {path}: cannot read the grid: {exc}") from None
    valid = ~np.ma.getmaskarray(band) & np.isfinite(band.filled(np.nan))
    if not valid.any():
        raise CoverageError(f"--depth-map {path}: no depth in the grid")
    depth = np.where(valid, band.filled(np.nan), np.nan)
    shallow = float(np.nanpercentile(depth, 2))
    if not shallow > 0:
        raise CoverageError(f"--depth-map {path}: depths must be positive, got {shallow:.2f} m")
    ratio = np.where(valid, np.maximum(depth, shallow) / shallow, 1.0)
    cls = np.floor(np.log(ratio) / np.log(ZONE_STEP) + 1e-9).astype(np.int32)
    cls = ndimage.median_filter(np.where(valid, cls, 0), size=5).astype(np.int32)
    to_ll = Transformer.from_crs(crs, 4326, always_xy=True)

    def lon_lat(g: BaseGeometry) -> BaseGeometry:
        def f(xy: np.ndarray) -> np.ndarray:
            lon, lat = to_ll.transform(xy[:, 0], xy[:, 1])
            return np.column_stack([lon, lat])

        return shapely.transform(g, f)

    zones: list[Zone] = []
    taken: list[BaseGeometry] = []
    for k in range(int(cls.max()), 0, -1):
        d = shallow * ZONE_STEP**k
        swath = footprint_diameter_m(beam_deg, d)
        spacing = round(max(0.25, swath * (1.0 - overlap)), 2)
        mask = (cls == k) & valid
        if not mask.any():
            continue
        polys = [
            shapely.geometry.shape(g)
            for g, v in features.shapes(mask.astype(np.uint8), mask=mask, transform=transform)
            if v
        ]
        big = [p.buffer(0) for p in polys if p.area >= (10.0 * spacing) ** 2]
        if not big:
            continue
        area = lon_lat(shapely.union_all(big)).intersection(water)
        for t in taken:
            area = area.difference(t)
        if area.is_empty:
            continue
        taken.append(area)
        zones.append(Zone(area, round(d, 2), spacing, round(swath, 2)))
    swath0 = footprint_diameter_m(beam_deg, shallow)
    rest = water.difference(shapely.union_all(taken)) if taken else water
    zones.append(
        Zone(rest, round(shallow, 2), round(max(0.25, swath0 * (1 - overlap)), 2), round(swath0, 2))
    )
    return zones[::-1]


def _beam_spacing(run: SurveyRun, beam: BeamSpacing, water: BaseGeometry) -> tuple[float, float]:
    from companiond.coverage.plan import survey_spacing

    if beam.depth_map is not None:
        shallow, mean = depth_map_depths(beam.depth_map, water)
        # Full coverage at the shallow end of the map: 90 % of the water is at least this deep.
        sp = survey_spacing(
            beam.beam_deg,
            shallow if beam.full_coverage else mean,
            full_coverage=beam.full_coverage,
            overlap=beam.overlap,
            mean_depth_m=mean,
        )
    elif beam.depth_m is not None:
        sp = survey_spacing(
            beam.beam_deg, beam.depth_m, full_coverage=beam.full_coverage, overlap=beam.overlap
        )
    else:
        raise CoverageError("--beam-deg needs --depth D or --depth-map GRID")
    _progress(sp.note)
    return sp.spacing_m, sp.swath_m


def _lake_spacing(
    run: SurveyRun, beam: BeamSpacing | None, geom: BaseGeometry
) -> tuple[float, float | None]:
    """The spacing and swath: given, or from the beam and the depth."""
    if beam is None:
        if run.spacing is None:
            raise CoverageError("give --spacing, or --beam-deg with --depth or --depth-map")
        return run.spacing, run.swath
    spacing, swath = _beam_spacing(run, beam, geom)
    if run.spacing is not None:
        spacing = run.spacing  # a spacing given outright wins; the swath is the beam's
    # Below full coverage the footprint is narrower than the lanes: the plan's figure is then
    # of the lanes' width (the note printed says what the footprint sweeps).
    return spacing, max(swath, spacing)


def run_lake(
    run: SurveyRun,
    *,
    angle: float | None,
    turn_radius: float | None,
    boats: int,
    split: str,
    config: Path | None = None,
    beam: BeamSpacing | None = None,
    overshoot: float | None = None,
) -> int:
    """`companiond plan lake`; the turn radius given, or the config's, or none (0); the
    overshoot given, or the speed times the config's turn lag (its default without one)."""
    t0 = time.perf_counter()
    try:
        output_paths(run.out, boats)  # a wrong extension fails before the planning
        if turn_radius is None:
            turn_radius = config_turn_radius(config, run.speed) if config is not None else 0.0
        if overshoot is None:
            overshoot = config_overshoot(config, run.speed)
        geom = water_from_geojson(read_geojson(run.water), str(run.water))
        if beam is not None and beam.depth_map is not None and beam.full_coverage and boats == 1:
            # Full coverage from an earlier survey's grid: the spacing follows the depth.
            zones = depth_zones(beam.depth_map, geom, beam.beam_deg, beam.overlap)
            for z in zones:
                _progress(
                    f"zone {z.depth_m:g} m: lanes {z.spacing_m:g} m ({z.swath_m:g} m footprint)"
                )
            plan = plan_lake_zones(
                geom,
                zones,
                margin=run.margin,
                turn_radius=turn_radius,
                starts=run.starts,
                speed=run.speed,
                progress=_progress,
                overshoot=overshoot,
            )
            plan.extra["beam_deg"] = beam.beam_deg
            return _emit(plan, run.out, run.plot, run.as_json, t0)
        spacing, swath = _lake_spacing(run, beam, geom)
        plan = plan_lake(
            geom,
            spacing=spacing,
            margin=run.margin,
            angle=angle,
            turn_radius=turn_radius,
            starts=run.starts,
            boats=boats,
            split="area" if split == "area" else "path",
            speed=run.speed,
            swath=swath,
            progress=_progress,
            shore_pass=beam is not None,
            overshoot=overshoot,
        )
        if beam is not None:
            plan.extra["beam_deg"] = beam.beam_deg
        return _emit(plan, run.out, run.plot, run.as_json, t0)
    except CoverageError as exc:
        return _fail(exc)


def _river_line(centreline: Path | None, banks: Path | None) -> LineString:
    from companiond.coverage.river import centreline_from_banks

    if centreline is not None:
        return line_from_geojson(read_geojson(centreline), str(centreline))
    if banks is not None:
        left, right = lines_from_geojson(read_geojson(banks), str(banks), 2)
        return centreline_from_banks(left, right)
    raise CoverageError("a river needs --centreline LINE or --banks TWO_LINES")


def run_river(
    run: SurveyRun,
    *,
    centreline: Path | None,
    banks: Path | None,
    pattern: str,
    zigzag_step: float | None,
    current_to: float | None,
    current: float,
    turn_radius: float | None = None,
    config: Path | None = None,
    overshoot: float | None = None,
) -> int:
    """`companiond plan river`; with a turn radius (given, or the config's) its route is
    flown at it, running on the overshoot given or the speed times the turn lag."""
    from companiond.coverage.river import plan_river

    t0 = time.perf_counter()
    if run.spacing is None:
        return _fail(CoverageError("a river plan needs --spacing"))
    try:
        output_paths(run.out, 1)
        if turn_radius is None:
            turn_radius = config_turn_radius(config, run.speed) if config is not None else 0.0
        if overshoot is None:
            overshoot = config_overshoot(config, run.speed)
        geom = water_from_geojson(read_geojson(run.water), str(run.water))
        plan = plan_river(
            geom,
            _river_line(centreline, banks),
            pattern=pattern,
            spacing=run.spacing,
            margin=run.margin,
            zigzag_step=zigzag_step,
            current_to_deg=current_to,
            current_m_s=current,
            starts=run.starts,
            speed=run.speed,
            swath=run.swath,
            progress=_progress,
            turn_radius=turn_radius,
            overshoot=overshoot,
        )
        return _emit(plan, run.out, run.plot, run.as_json, t0)
    except CoverageError as exc:
        return _fail(exc)


def calibration_plan(
    at: LatLon, leg_m: float, force_from_deg: float, speed: float
) -> tuple[CoveragePlan, list[float]]:
    """The calibration star at a point, as a one-boat plan, and its legs' true headings."""
    lat, lon = at
    if not (abs(lat) <= 90 and abs(lon) <= 180):
        raise CoverageError(f"--at ({lat}, {lon}) is not a latitude, longitude pair")
    from companiond.geo import Origin

    frame = LocalFrame(Origin(lat, lon))
    route, headings = calibration_route(leg_m, force_from_deg)
    disc = Point(0, 0).buffer(leg_m / 2 + 1.0)
    plan = finish(
        "calibration",
        frame,
        disc,
        disc,
        [route],
        starts=[None],
        spacing=leg_m,
        swath=leg_m,
        speed=speed,
        transits=Transits(disc),
    )
    plan.coverage = float("nan")
    plan.survey = False
    return plan, headings


def run_calibration(
    *, at: LatLon, leg_m: float, force_from: float, speed: float, out: Path, as_json: bool
) -> int:
    """`companiond plan calibration`."""
    t0 = time.perf_counter()
    try:
        output_paths(out, 1)
        plan, headings = calibration_plan(at, leg_m, force_from, speed)
        plan.extra["leg_headings_deg"] = [round(h, 1) for h in headings]
        return _emit(plan, out, None, as_json, t0)
    except CoverageError as exc:
        return _fail(exc)
