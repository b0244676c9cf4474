"""The survey's product end to end on the simulated lake bed: plan, fly, grid, gaps, re-fly.

The survey is planned by `companiond plan lake` (full coverage for the 25° beam), flown
kinematically along the plan over the sim's bed (`sim.sounder`: sideways wander, GNSS
error, sonar noise, a few spikes), and judged against the bed's truth at points the grid
was not made from, and against the footprints the pings truly swept.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rasterio
from shapely.geometry import mapping

from companiond import geo
from companiond.analysis.demo import DEFAULT_ORIGIN, FULL_POND, pond_water
from companiond.cli import main
from companiond.coverage.geometry import LocalFrame
from companiond.sim.environment import SHOAL, Bathymetry
from companiond.sim.sounder import Flown, fly_route
from companiond.survey import gaps as gp
from companiond.survey import grid as gr
from companiond.survey.footprint import densify, radius_m, stamp
from companiond.survey.soundings import load

ORIGIN = geo.Origin(*DEFAULT_ORIGIN)
BED = Bathymetry(seed=1)


def plan_route(plan_path: Path) -> np.ndarray:
    """A .plan's waypoints as sim NED (north, east)."""
    doc = json.loads(plan_path.read_text())
    pts = [it["params"][4:6] for it in doc["mission"]["items"] if it.get("command") == 16]
    return np.array([ORIGIN.to_ned(lat, lon) for lat, lon in pts])


@pytest.fixture(scope="module")
def survey(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Plan the pond for full coverage, fly all of it, and fly half of it again apart."""
    d = tmp_path_factory.mktemp("survey")
    water = pond_water(FULL_POND)
    wpath = d / "water.geojson"
    wpath.write_text(json.dumps({"type": "Feature", "properties": {}, "geometry": mapping(water)}))
    plan = d / "survey.plan"
    # No overshoot: `sim.sounder` flies the waypoints as drawn (wander, no heading lag), so
    # the plan's turns are held to the water at the radius only (`plan lake`'s default, the
    # speed times the turn lag, pulls lane ends back for a boat that runs on past corners).
    rc = main(
        [
            "plan", "lake", str(wpath), "--beam-deg", "25", "--depth", "5", "--full-coverage",
            "--margin", "1", "--turn-radius", "3", "--overshoot", "0", "-o", str(plan),
        ]
    )  # fmt: skip
    assert rc == 0
    route = plan_route(plan)
    full = fly_route(route, ORIGIN, BED, d / "full" / "a.jsonl", seed=3, spikes=20)
    half = fly_route(route, ORIGIN, BED, d / "half" / "a.jsonl", seed=4, fraction=0.5)
    return {"dir": d, "water": water, "wpath": wpath, "plan": plan, "full": full, "half": half}


def _truth_swept(cov: gp.Coverage, flights: list[Flown]) -> np.ndarray:
    """The raster the pings truly swept: true positions, true depths (an independent judge)."""
    mask = np.zeros_like(cov.swept)
    for f in flights:
        lat, lon = ORIGIN.to_geodetic_many(f.n, f.e)
        n, e = cov.frame.origin.to_ned_many(lat, lon)
        x, y, r = densify(np.asarray(e), np.asarray(n), radius_m(f.depth, 25.0), f.t, 1.5)
        stamp(mask, x, y, r, cov.x0, cov.y0, cov.cell)
    return mask


def test_grid_matches_the_bed_at_held_out_points_and_finds_the_shoal(
    survey: dict[str, Any],
) -> None:
    s = load([survey["full"].path.parent])
    assert s.flag_counts()["spike"] >= 15  # the injected spikes are caught
    grid = gr.make_grid(s, gr.GridParams(cell_m=1.0))
    # Held out: random points inside nodes with data, not the soundings' own positions.
    rng = np.random.default_rng(0)
    rows, cols = np.nonzero(np.isfinite(grid.depth))
    pick = rng.choice(rows.size, 2000, replace=False)
    x, y = grid.xy_of(rows[pick], cols[pick])
    x = x + rng.uniform(-0.5, 0.5, x.size) * grid.cell
    y = y + rng.uniform(-0.5, 0.5, y.size) * grid.cell
    lat, lon = gr.from_utm(x, y, grid.epsg)
    n, e = ORIGIN.to_ned_many(lat, lon)
    err = grid.sample(x, y) - BED.depth_many(n, e)
    rms = float(np.sqrt(np.nanmean(err**2)))
    print(f"grid vs the bed at 2000 held-out points: RMS {rms:.3f} m")  # -s shows the figures
    assert rms <= 0.15, rms
    # The shoal: where the grid is within 0.25 m of its shallowest (the cone's flat top),
    # within 2 m of the true position.
    doc = gr.summary(s, grid)
    top = np.isfinite(grid.depth) & (grid.depth <= doc["depth_min_m"] + 0.25)
    rows, cols = np.nonzero(top)
    tx, ty = grid.xy_of(rows, cols)
    lat, lon = gr.from_utm(np.array([tx.mean()]), np.array([ty.mean()]), grid.epsg)
    sn, se = ORIGIN.to_ned(float(lat[0]), float(lon[0]))
    off = math.hypot(sn - SHOAL.n, se - SHOAL.e)
    print(f"shoal top {doc['depth_min_m']} m, found {off:.2f} m from its true position")
    assert off <= 2.0
    assert doc["shoalest"]["depth_m"] == pytest.approx(SHOAL.top_m, abs=0.3)


def test_cut_off_survey_holidays_hold_the_unswept_water_and_the_refly_covers_it(
    survey: dict[str, Any],
) -> None:
    half: Flown = survey["half"]
    s = load([half.path.parent])
    p = gp.GapParams(margin_m=1.0, turn_radius_m=3.0)
    res = gp.plan_refly(s, survey["water"], p)
    cov = res.coverage
    truth = _truth_swept(cov, [half])
    unswept = cov.water_mask & ~truth
    holidays = cov.water_mask & ~cov.swept
    contained = np.count_nonzero(unswept & holidays) / np.count_nonzero(unswept)
    assert contained >= 0.95, contained
    # The polygons hold the same water as the raster they were drawn from.
    area = sum(h.area_m2 for h in res.holidays)
    assert area == pytest.approx(np.count_nonzero(holidays) * cov.cell**2, rel=0.01)
    assert res.plan is not None
    # Fly the re-fly plan after the cut-off survey and judge both by their true footprints.
    frame: LocalFrame = res.plan.frame
    xy = res.plan.boats[0].route.waypoints()
    ne = np.array([ORIGIN.to_ned(*frame.origin.to_geodetic(float(y), float(x))) for x, y in xy])
    refly = fly_route(
        ne, ORIGIN, BED, survey["dir"] / "refly" / "b.jsonl", seed=5, t0=half.end_t + 600.0
    )
    both = _truth_swept(cov, [half, refly])
    reach = cov.water_mask & cov.reach
    before = np.count_nonzero(truth & reach) / np.count_nonzero(reach)
    after = np.count_nonzero(both & reach) / np.count_nonzero(reach)
    print(
        f"holidays hold {100 * contained:.1f} % of the truly unswept water; swept (truth) "
        f"{100 * before:.1f} % cut off, {100 * after:.2f} % after the re-fly"
    )
    assert before < 0.9  # cut off: the headland loops flew first, the lanes half
    assert after >= 0.99, after
    # The product's own judgement, from accepted soundings only (the turns' are rejected by
    # the turning flag, which the truth above does not know about), sees nearly as much.
    s2 = load([half.path.parent, refly.path.parent])
    assert gp.swept_coverage(s2, survey["water"], p).reachable_fraction >= 0.97


def test_geotiff_reads_back_with_its_crs_geotransform_and_depths(
    survey: dict[str, Any], capsys: pytest.CaptureFixture[str]
) -> None:
    d = survey["dir"]
    out = d / "grid.tif"
    rc = main(
        [
            "survey", "grid", str(survey["full"].path.parent), "--cell", "1", "-o", str(out),
            "--water", str(survey["wpath"]), "--contours", "1", "--xyz", str(d / "s.csv"),
            "--png", str(d / "map.png"), "--json",
        ]
    )  # fmt: skip
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["epsg"] == gr.utm_epsg(*DEFAULT_ORIGIN) == 32617
    with rasterio.open(out) as ds:
        assert ds.crs.to_epsg() == 32617
        assert list(ds.transform.to_gdal()) == pytest.approx(doc["geotransform"])
        assert ds.count == 4
        assert ds.descriptions == gr.BANDS
        assert ds.nodata == gr.NODATA
        sh = doc["shoalest"]
        (value,) = next(ds.sample([(sh["x"], sh["y"])], indexes=1))
        assert value == pytest.approx(sh["depth_m"], abs=1e-3)
        band = ds.read(1, masked=True)
        assert band.mask.any()
        assert (~band.mask).sum() == doc["nodes_with_data"]
        count = ds.read(3, masked=True)
        assert float(count.min()) >= 1.0  # a node with data has at least one sounding
    assert doc["iho_s44"]["2"]["fraction"] > 0.9
    assert set(doc["iho_s44"]) == {"2", "1b", "1a", "special"}
    assert 0.8 < doc["water_covered"] <= 1.0
    iso = json.loads((d / "grid.contours.geojson").read_text())
    assert iso["features"]
    assert all(f["geometry"]["type"] == "MultiLineString" for f in iso["features"])
    assert (d / "map.png").stat().st_size > 10_000
    assert (d / "s.csv").read_text().splitlines()[0].startswith("x_m,y_m,depth_m")


def test_gaps_command_writes_holidays_and_a_plan(
    survey: dict[str, Any], capsys: pytest.CaptureFixture[str]
) -> None:
    d = survey["dir"]
    rc = main(
        [
            "survey", "gaps", str(survey["half"].path.parent), "--water", str(survey["wpath"]),
            "--plan", str(survey["plan"]), "--margin", "1", "--turn-radius", "3",
            "-o", str(d / "refly.plan"), "--holidays", str(d / "holidays.geojson"), "--json",
        ]
    )  # fmt: skip
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    hol = json.loads((d / "holidays.geojson").read_text())
    assert len(hol["features"]) == doc["holidays"] > 0
    assert any(f["properties"]["planned"] for f in hol["features"])
    assert doc["listed_only"] == [] or all(h["area_m2"] < 2.0 for h in doc["listed_only"])
    plan = json.loads((d / "refly.plan").read_text())
    assert plan["fileType"] == "Plan"
    assert len(plan["mission"]["items"]) > 2


def test_gaps_reads_the_configs_smallest_holiday_and_the_flag_wins(
    survey: dict[str, Any], capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    cfg = tmp_path / "boat.toml"
    cfg.write_text("[survey]\nmin_holiday_m2 = 1e9\n")
    base = [
        "survey", "gaps", str(survey["half"].path.parent), "--water", str(survey["wpath"]),
        "--config", str(cfg), "-o", str(tmp_path / "refly.plan"), "--json",
    ]  # fmt: skip
    assert main(base) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["planned"] == 0  # every holiday is under 1e9 m²: listed, none re-flown
    assert len(doc["listed_only"]) == doc["holidays"] > 0
    assert main([*base, "--min-area", "2"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["planned"] > 0
