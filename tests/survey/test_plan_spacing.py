"""`plan lake --beam-deg B --depth D | --depth-map GRID`: spacing from physics, to the shore."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon, mapping

from companiond.cli import main
from companiond.coverage.command import depth_zones
from companiond.coverage.flown import flown_track
from companiond.coverage.geometry import (
    CoverageError,
    read_geojson,
    safe_water,
    water_from_geojson,
)
from companiond.coverage.plan import footprint_diameter_m, plan_lake_zones, survey_spacing
from companiond.geo import Origin
from companiond.survey import grid as gr

ORIGIN = Origin(34.05, -81.21)


def test_footprint_and_spacing_rules() -> None:
    assert footprint_diameter_m(25.0, 5.0) == pytest.approx(2 * 5 * math.tan(math.radians(12.5)))
    full = survey_spacing(25.0, 5.0, full_coverage=True, overlap=0.1)
    assert full.spacing_m == pytest.approx(round(0.9 * 2.217, 2), abs=0.01)
    iho = survey_spacing(25.0, 5.0, full_coverage=False)
    assert iho.spacing_m == 15.0
    assert "IHO" in iho.note
    assert survey_spacing(25.0, 12.0, full_coverage=False).spacing_m == 25.0  # at most 25 m
    with pytest.raises(CoverageError, match="beam"):
        survey_spacing(0.0, 5.0, full_coverage=True)
    with pytest.raises(CoverageError, match="depth"):
        survey_spacing(25.0, math.nan, full_coverage=True)


def _square(tmp_path: Path, side: float = 60.0) -> Path:
    ring = [ORIGIN.to_geodetic(n, e) for n, e in [(0, 0), (side, 0), (side, side), (0, side)]]
    poly = Polygon([(lon, lat) for lat, lon in ring])
    path = tmp_path / "square.geojson"
    path.write_text(json.dumps(mapping(poly)))
    return path


def test_plan_lake_by_beam_covers_the_whole_water_and_reports_the_unreachable(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    water = _square(tmp_path)
    out = tmp_path / "p.plan"
    args = ["plan", "lake", str(water), "--beam-deg", "25", "--depth", "8", "--full-coverage"]
    assert main([*args, "--margin", "1", "-o", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["spacing_m"] == pytest.approx(0.9 * 2 * 8 * math.tan(math.radians(12.5)), abs=0.01)
    assert doc["coverage"] > 0.99  # of the whole water: the outer pass flies at the margin
    assert doc["unreachable_m2"] == pytest.approx(0.0, abs=1.0)
    # A margin wider than the footprint's reach leaves a band no pass can sweep: named.
    assert main([*args, "--margin", "3", "-o", str(out), "--json"]) == 0
    wide = json.loads(capsys.readouterr().out)
    band = 60 * 60 - (60 - 2 * (3 - wide["swath_m"] / 2)) ** 2
    assert wide["unreachable_m2"] == pytest.approx(band, rel=0.05)
    assert wide["coverage"] == pytest.approx(1 - wide["unreachable_share"], abs=0.02)
    # Without --full-coverage: IHO S-44's 3 x depth.
    assert main(["plan", "lake", str(water), "--depth", "4", "-o", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["spacing_m"] == 12.0
    assert main(["plan", "lake", str(water), "--beam-deg", "25", "-o", str(out)]) == 2
    assert "--depth" in capsys.readouterr().err
    assert main(["plan", "lake", str(water), "-o", str(out)]) == 2
    assert "--spacing" in capsys.readouterr().err


def _grid(tmp_path: Path) -> Path:
    """A grid of the square: 4 m deep in the west half, 8 m in the east."""
    epsg = gr.utm_epsg(ORIGIN.lat, ORIGIN.lon)
    lat0, lon0 = ORIGIN.to_geodetic(-5, -5)
    x0, y0 = gr.to_utm(np.array([lat0]), np.array([lon0]), epsg)
    lat1, lon1 = ORIGIN.to_geodetic(65, 65)
    x1, y1 = gr.to_utm(np.array([lat1]), np.array([lon1]), epsg)
    w, h = int(x1[0] - x0[0]), int(y1[0] - y0[0])
    depth = np.where(np.arange(w)[None, :] < w / 2, 4.0, 8.0) * np.ones((h, 1))
    z = np.zeros((h, w))
    grid = gr.Grid(epsg, float(x0[0]), float(y1[0]), 1.0, depth, z, z.astype(int) + 1, z + 0.1)
    tif = tmp_path / "earlier.tif"
    gr.write_geotiff(grid, tif)
    return tif


def test_plan_lake_spacing_from_an_earlier_surveys_grid(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    water = _square(tmp_path)
    tif = _grid(tmp_path)
    out = tmp_path / "p.plan"
    rc = main(["plan", "lake", str(water), "--depth-map", str(tif), "--full-coverage",
               "-o", str(out), "--json"])  # fmt: skip
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    # The spacing follows the depth: 90 % of the footprint at 4 m in the west, and at
    # 4 x 1.5 = 6 m (the next zone's shallowest) in the 8 m deep east.
    foot = 2 * math.tan(math.radians(12.5))
    assert doc["kind"] == "lake, depth zones"
    by_depth = {z["depth_m"]: z for z in doc["zones"]}
    assert set(by_depth) == {4.0, 6.0}
    assert by_depth[4.0]["spacing_m"] == pytest.approx(0.9 * 4 * foot, abs=0.02)
    assert by_depth[6.0]["spacing_m"] == pytest.approx(0.9 * 6 * foot, abs=0.02)
    assert by_depth[4.0]["area_m2"] == pytest.approx(1800, rel=0.1)
    assert by_depth[6.0]["area_m2"] == pytest.approx(1800, rel=0.1)
    assert doc["coverage"] > 0.95
    assert doc["spacing_m"] == pytest.approx(0.9 * 4 * foot, abs=0.02)
    # Below full coverage: IHO's 3 x the map's mean depth (6 m), one spacing.
    rc = main(["plan", "lake", str(water), "--depth-map", str(tif), "-o", str(out), "--json"])
    assert rc == 0
    assert json.loads(capsys.readouterr().out)["spacing_m"] == pytest.approx(18.0, abs=0.5)
    rc = main(["plan", "lake", str(water), "--depth-map", str(tmp_path / "none.tif"),
               "-o", str(out)])  # fmt: skip
    assert rc == 2
    assert "cannot read the grid" in capsys.readouterr().err


def test_a_depth_zone_plan_is_flown_and_says_how_far_it_strays(tmp_path: Path) -> None:
    """With a turn radius and an overshoot, each zone's turns are flown first (as a lake's)
    and the whole route, its hops between zones too, is flown for the plan's figures: here
    a hop from a lane's end at the shore (no room to turn) still strays, and says so."""
    water = _square(tmp_path)
    geom = water_from_geojson(read_geojson(water), str(water))
    zones = depth_zones(_grid(tmp_path), geom, 25.0, 0.1)
    kw: dict[str, Any] = {"margin": 1.0, "turn_radius": 3.0}
    plain = plan_lake_zones(geom, zones, **kw)
    assert "flown_off_margin_m" not in plain.extra  # the library's default: not flown
    plan = plan_lake_zones(geom, zones, **kw, overshoot=4.5)
    flown = flown_track(plan.boats[0].route.waypoints(), 3.0, 0.0, None, 4.5)
    assert flown is not None
    pts = shapely.points(flown[0][:, 0], flown[0][:, 1])
    safe = safe_water(plan.water, 1.0)
    past = np.where(shapely.covers(safe.buffer(0.05), pts), 0.0, shapely.distance(safe, pts))
    assert past.max() > 1.0
    assert plan.extra["flown_off_margin_m"] == pytest.approx(past.max(), abs=0.01)
    assert plan.extra["lane_ends_shortened"] > 0  # the zones' own turns were held to it
    assert any("strays" in n for n in plan.notes)
    assert plan.coverage > 0.95
