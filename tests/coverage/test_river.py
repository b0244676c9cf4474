"""River patterns on a meandering river and a tight bend: spacing, crossing, coverage, water."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, Point

from companiond.coverage.flown import flown_track
from companiond.coverage.geometry import CoverageError, safe_water
from companiond.coverage.plan import CoveragePlan
from companiond.coverage.river import plan_river
from companiond.coverage.route import raster_coverage
from tests.coverage.shapes import meander, to_lon_lat

SPACING = 8.0


def _river(pattern: str, **kw: object) -> CoveragePlan:
    poly, line = meander()
    return plan_river(
        to_lon_lat(poly),
        to_lon_lat(line),
        pattern=pattern,
        spacing=SPACING,
        margin=2.0,
        **kw,  # type: ignore[arg-type]
    )


def _tight_bend() -> tuple[LineString, LineString]:
    # A hairpin: the centreline turns 180° on a 25 m radius in a river 40 m wide, so the
    # normals on the inside meet 5 m from the inner bank.
    t = np.linspace(-np.pi / 2, np.pi / 2, 61)
    arc = np.column_stack([25 * np.cos(t), 25 * np.sin(t)])
    xy = np.vstack([[[-80.0, -25.0]], arc, [[-80.0, 25.0]]])
    line = LineString(xy)
    return line.buffer(20, cap_style="flat"), line


def _lanes(plan: CoveragePlan) -> list[LineString]:
    return [LineString(p.xy) for p in plan.boats[0].route.pieces if p.kind == "lane"]


def _on_water(plan: CoveragePlan) -> None:
    wet = plan.region.buffer(1e-6)
    for p in plan.boats[0].route.pieces:
        if len(p.xy) > 1:
            assert wet.covers(LineString(p.xy)), f"a {p.kind} leaves the water"


def test_l_lanes_never_cross_are_at_most_d_apart_and_cover_the_river() -> None:
    plan = _river("L")
    lanes = _lanes(plan)
    n = plan.extra["lanes"]
    assert len(lanes) == n == int(np.ceil(plan.extra["max_width_m"] / SPACING))
    for a, b in itertools.combinations(lanes, 2):
        assert not a.intersects(b)
    # Neighbours (in fraction order) are within d everywhere: sample one lane, measure.
    by_offset = sorted(lanes, key=lambda ln: ln.interpolate(0.5, normalized=True).y)
    for a, b in itertools.pairwise(by_offset):
        pts = [a.interpolate(f, normalized=True) for f in np.linspace(0, 1, 50)]
        assert max(b.distance(p) for p in pts) <= SPACING + 1e-6
    assert plan.boats[0].route.count("turn") == n - 1
    assert plan.coverage >= 0.995
    _on_water(plan)


def test_t_transects_never_cross_are_at_most_d_apart_and_cover_the_river() -> None:
    plan = _river("T")
    lanes = _lanes(plan)
    assert len(lanes) == plan.extra["transects"]
    for a, b in itertools.combinations(lanes, 2):
        assert not a.intersects(b)
    for a, b in itertools.pairwise(lanes):
        # From the shorter of the two: a transect clipped by the river's end is a stub, and
        # the far end of the full one beside it is farther than D from the stub's line.
        short, full = sorted((a, b), key=lambda g: g.length)
        assert max(full.distance(Point(c)) for c in short.coords) <= SPACING + 1e-6
    assert plan.boats[0].route.count("turn") == len(lanes) - 1
    assert plan.coverage >= 0.995
    _on_water(plan)


def test_t_transects_never_cross_in_a_tight_bend() -> None:
    poly, line = _tight_bend()
    plan = plan_river(to_lon_lat(poly), to_lon_lat(line), pattern="T", spacing=6.0, margin=1.0)
    lanes = _lanes(plan)
    assert len(lanes) > 20
    for a, b in itertools.combinations(lanes, 2):
        assert not a.intersects(b)
    assert plan.coverage >= 0.99
    _on_water(plan)


@pytest.mark.parametrize("pattern", ["L", "T"])
def test_a_river_plan_is_flown_at_the_turn_radius_and_says_how_far_it_strays(
    pattern: str,
) -> None:
    """With a turn radius and an overshoot the route is flown by the kinematic boat
    (`lake.flown_off`): how far past the margin it goes is the plan's, the same as the
    boat's own track says, and noted; the route is the one planned without them."""
    radius, overshoot = 4.0, 3.0
    plain = _river(pattern)
    plan = _river(pattern, turn_radius=radius, overshoot=overshoot)
    assert "flown_off_margin_m" not in plain.extra
    wps = plan.boats[0].route.waypoints()
    assert np.array_equal(wps, plain.boats[0].route.waypoints())
    flown = flown_track(wps, radius, 0.0, None, overshoot)
    assert flown is not None
    pts = shapely.points(flown[0][:, 0], flown[0][:, 1])
    safe = safe_water(plan.water, 2.0)
    past = np.where(shapely.covers(safe.buffer(0.05), pts), 0.0, shapely.distance(safe, pts))
    assert past.max() > 1.0  # its turns at the ends (L) and banks (T) leave the water
    assert plan.extra["flown_off_margin_m"] == pytest.approx(past.max(), abs=0.01)
    assert plan.extra["overshoot_m"] == overshoot
    assert any("strays" in n for n in plan.notes)
    with pytest.raises(CoverageError, match="overshoot"):
        _river(pattern, turn_radius=radius, overshoot=-1.0)


def test_z_is_a_partial_survey_and_says_how_much_it_covers() -> None:
    plan = _river("Z", zigzag_step=40.0)
    assert 0.2 < plan.coverage < 0.9
    assert "partial" in str(plan.extra["coverage_note"])
    full = _river("L")
    assert plan.total_m < 0.6 * full.total_m
    _on_water(plan)
    assert raster_coverage([plan.boats[0].route.line()], plan.region, SPACING) == pytest.approx(
        plan.coverage
    )


def test_the_current_aware_order_is_the_fastest_of_the_orders() -> None:
    plan = _river("L", current_to_deg=90.0, current_m_s=0.8, speed=2.0)
    assert plan.extra["time_in_current_s"] <= plan.extra["time_worst_order_s"]
    with pytest.raises(CoverageError, match="cannot make way"):
        _river("L", current_to_deg=90.0, current_m_s=2.5, speed=2.0)


def test_a_centreline_outside_the_river_is_refused() -> None:
    poly, line = meander()
    from shapely import affinity

    away = affinity.translate(line, 0, 300)
    with pytest.raises(CoverageError, match="centreline leaves the river"):
        plan_river(to_lon_lat(poly), to_lon_lat(away), pattern="L", spacing=8.0)


def test_bad_pattern_and_step_are_refused() -> None:
    with pytest.raises(CoverageError, match="pattern"):
        _river("X")
    with pytest.raises(CoverageError, match="zigzag-step"):
        _river("Z", zigzag_step=-1.0)


def test_two_bank_lines_give_the_centreline(tmp_path: Path) -> None:
    from shapely.geometry import mapping

    from companiond.cli import main
    from companiond.coverage.river import centreline_from_banks
    from tests.coverage.shapes import write_geojson

    poly, line = meander()
    left, right = line.parallel_offset(20, "left"), line.parallel_offset(20, "right")
    mid = centreline_from_banks(left, LineString(list(right.coords)[::-1]))
    assert mid.hausdorff_distance(line) < 2.0
    water = write_geojson(tmp_path / "river.geojson", poly)
    both = tmp_path / "banks.geojson"
    feats = [
        {"type": "Feature", "properties": {}, "geometry": mapping(to_lon_lat(bank))}
        for bank in (left, right)
    ]
    both.write_text(json.dumps({"type": "FeatureCollection", "features": feats}))
    argv = ["plan", "river", str(water), "--banks", str(both), "--pattern", "T",
            "--spacing", "10", "--margin", "2", "-o", str(tmp_path / "r.json")]  # fmt: skip
    assert main(argv) == 0
