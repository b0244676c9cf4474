"""Invariants of the lake planner on several shapes: spacing, coverage, turns, water, radius."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from shapely import affinity
from shapely.geometry import LineString, Point, Polygon, box
from shapely.geometry.base import BaseGeometry

from companiond.coverage.flown import flown_track
from companiond.coverage.geometry import CoverageError, safe_water
from companiond.coverage.lake import LakePlan, plan_region, skip_order
from companiond.coverage.plan import plan_lake, survey_spacing
from companiond.coverage.route import min_turn_radius, raster_coverage
from tests.coverage.shapes import concave, convex, islands, to_lon_lat

SHAPES = {"convex": convex, "concave": concave, "islands": islands}
MARGIN = 3.0
LOOP_SLACK = 0.95  # an evenly resampled loop's arc of R, as three points see it


def _plan(shape: str, spacing: float, radius: float, **kw: object) -> tuple[LakePlan, BaseGeometry]:
    safe = safe_water(SHAPES[shape](), MARGIN)
    return plan_region(safe, spacing, turn_radius=radius, margin=MARGIN, **kw), safe  # type: ignore[arg-type]


def _lane_offsets(plan: LakePlan) -> np.ndarray:
    # Each lane's offset across the lane direction (the lanes are straight, all parallel).
    theta = math.radians(plan.angle_deg)
    normal = np.array([math.cos(theta), -math.sin(theta)])  # (east, north) ⟂ heading
    return np.array([p.xy[0] @ normal for p in plan.route.pieces if p.kind == "lane"])


CASES = [(s, d, r) for s in SHAPES for d, r in ((10.0, 0.0), (10.0, 4.0), (6.0, 4.0))]
CASES.append(("islands", 5.0, 6.0))  # a radius above the spacing: skip 3, loop turns, fills


@pytest.mark.parametrize(("shape", "spacing", "radius"), CASES)
def test_invariants(shape: str, spacing: float, radius: float) -> None:
    plan, safe = _plan(shape, spacing, radius, angle_deg=None)
    route = plan.route
    # Every piece stays on the water inside the margin.
    wet = safe.buffer(1e-6)
    for p in route.pieces:
        geom = LineString(p.xy) if len(p.xy) > 1 else Point(p.xy[0])
        assert wet.covers(geom), f"a {p.kind} leaves the water"
    # Neighbouring lanes are never more than one spacing apart, and lie on one grid.
    offsets = np.unique(np.round(_lane_offsets(plan), 6))
    gaps = np.diff(offsets)
    assert gaps.max() <= spacing + 1e-6
    assert np.allclose(gaps / spacing, np.round(gaps / spacing), atol=1e-6)
    # The sweep is complete.
    assert raster_coverage([route.line()], safe, spacing) >= 0.995
    # One turn between consecutive lanes of a cell (a turn the water refuses is a transit).
    lane_changes = plan.lanes - plan.cells
    fallback = sum(
        1
        for a, b, c in zip(route.pieces, route.pieces[1:], route.pieces[2:], strict=False)
        if a.kind == "lane" and b.kind == "transit" and c.kind == "lane"
    )
    assert route.count("turn") + fallback >= lane_changes
    assert route.count("turn") <= lane_changes
    assert route.count("lane") == plan.lanes
    if radius > 0:
        # Arcs are sampled polylines; loops are resampled evenly (1.1 m), which puts three
        # points of an arc of R on a circle up to ~5 % smaller where it meets a straight.
        assert min_turn_radius(route) >= radius * LOOP_SLACK


def test_a_convex_lake_is_one_cell_with_a_turn_between_every_two_lanes() -> None:
    plan, _ = _plan("convex", 10.0, 0.0, angle_deg=30.0)
    assert plan.cells == 1
    assert plan.route.count("turn") == plan.lanes - 1
    assert plan.loops == 1


def test_islands_split_the_lake_into_cells_and_each_island_gets_a_loop() -> None:
    plan, _ = _plan("islands", 10.0, 0.0, angle_deg=90.0)
    assert plan.cells >= 4
    assert plan.loops == 3  # the shore and two islands


def test_lanes_closer_than_twice_the_radius_are_flown_in_skip_order() -> None:
    plan, _ = _plan("convex", 5.0, 6.0, angle_deg=0.0)
    assert plan.skip == 3
    assert min_turn_radius(plan.route) >= 6.0 * LOOP_SLACK
    offsets = _lane_offsets(plan)
    hops = np.abs(np.diff(offsets)) / 5.0
    # Most hops are the skip; a few (class changes) are loop turns across fewer lanes.
    assert np.mean(np.isclose(hops, 3.0)) > 0.7


def test_skip_order_visits_every_lane_once() -> None:
    for n in range(1, 12):
        for s in range(1, 5):
            order = skip_order(n, s)
            assert sorted(order) == list(range(n))


def test_auto_angle_lays_lanes_along_a_long_lake() -> None:
    long_lake = affinity.rotate(box(0, 0, 400, 60), 30, origin=(0, 0))  # long axis 30° N of E
    plan = plan_region(long_lake, 10.0, angle_deg=None)
    # Heading 60° is 30° north of east; a few degrees off can fit the lanes better.
    assert plan.angle_deg == pytest.approx(60.0, abs=5.0)
    across = plan_region(long_lake, 10.0, angle_deg=150.0)
    assert plan.route.count("turn") * 5 < across.route.count("turn")
    assert plan.route.length() < across.route.length()


@pytest.mark.parametrize("corner", [(-30.0, -40.0), (260.0, -40.0), (260.0, 200.0), (-30.0, 200.0)])
def test_the_route_enters_at_the_end_nearest_the_start(corner: tuple[float, float]) -> None:
    plan, _ = _plan("convex", 10.0, 0.0, angle_deg=0.0, start=corner)
    assert plan.cells == 1
    # The possible entries: either end of the first or the last lane, or any loop vertex.
    lanes = [p.xy for p in plan.route.pieces if p.kind == "lane"]
    offsets = _lane_offsets(plan)
    outer = [lanes[int(np.argmin(offsets))], lanes[int(np.argmax(offsets))]]
    candidates = [tuple(xy[k]) for xy in outer for k in (0, -1)]
    candidates += [tuple(v) for p in plan.route.pieces if p.kind == "loop" for v in p.xy]
    best = min(math.dist(corner, c) for c in candidates)
    assert math.dist(corner, plan.route.start) == pytest.approx(best, abs=1e-6)


def test_transits_go_round_an_island_not_across_it() -> None:
    # A lake whose middle is one long island: the two sides are separate cells.
    lake = box(0, 0, 300, 100).difference(box(20, 30, 280, 70))
    safe = safe_water(lake, 2.0)
    plan = plan_region(safe, 10.0, angle_deg=90.0, margin=2.0, start=(0.0, 0.0))
    island = box(20, 30, 280, 70).buffer(2.0 - 1e-6)
    for p in plan.route.pieces:
        if len(p.xy) > 1:
            assert not LineString(p.xy).intersects(island), p.kind


def test_a_lake_too_narrow_for_the_margin_is_refused() -> None:
    with pytest.raises(CoverageError, match="too narrow"):
        safe_water(box(0, 0, 100, 8), 5.0)


def test_zero_or_negative_spacing_and_radius_are_refused() -> None:
    safe = safe_water(convex(), 2.0)
    with pytest.raises(CoverageError, match="spacing"):
        plan_region(safe, 0.0)
    with pytest.raises(CoverageError, match="spacing"):
        plan_region(safe, -5.0)
    with pytest.raises(CoverageError, match="turn radius"):
        plan_region(safe, 5.0, turn_radius=-1.0)
    with pytest.raises(CoverageError, match="angle"):
        plan_region(safe, 5.0, angle_deg=math.nan)


def test_a_thin_channel_gets_a_loop_but_no_lanes() -> None:
    channel = Polygon([(0, 0), (300, 0), (300, 12), (0, 12)])
    plan = plan_region(safe_water(channel, 1.0), 10.0, margin=1.0, angle_deg=0.0)
    assert plan.route.length() > 0
    assert raster_coverage([plan.route.line()], safe_water(channel, 1.0), 10.0) >= 0.99


def test_water_narrower_than_a_lane_is_refused_with_the_figures() -> None:
    sliver = box(0, 0, 200, 3)
    with pytest.raises(CoverageError, match=r"too narrow for a single lane.*spacing 10"):
        plan_region(sliver, 10.0, angle_deg=0.0)


FLOWN_WATERS = {
    "narrow": box(0, 0, 24, 70),  # 24 m across: lanes end in turns the boat swings out of
    "island": box(0, 0, 40, 60).difference(box(14, 22, 26, 38)),  # lanes end at the island
}


@pytest.mark.parametrize("name", sorted(FLOWN_WATERS))
def test_the_turns_flown_by_a_boat_that_overshoots_keep_inside_the_margin(name: str) -> None:
    """Every turn, flown by the kinematic boat the re-fly is held to (radius R, running on
    3 m where a turn starts), keeps near the water less the margin: the old planner's turns
    between 2 m lanes at R 3.8 m swung 4.39 m (narrow) and 4.11 m (island) past a 1 m
    margin here, 3.4 m and 3.1 m onto the shore."""
    radius, overshoot, margin = 3.8, 3.0, 1.0
    plan = plan_lake(
        to_lon_lat(FLOWN_WATERS[name]), spacing=2.0, margin=margin, turn_radius=radius,
        overshoot=overshoot,
    )  # fmt: skip
    safe = safe_water(plan.water, margin)
    flown = flown_track(plan.boats[0].route.waypoints(), radius, 0.0, None, overshoot)
    assert flown is not None
    track = flown[0]
    pts = shapely.points(track[:, 0], track[:, 1])
    past = np.where(shapely.covers(safe, pts), 0.0, shapely.distance(safe.boundary, pts))
    # What still strays is counted by the plan itself: turns no pulling back helps (the
    # lanes beside the island are too short to pull back 2 R + the overshoot), flown by a
    # boat whose lag bites at each turn's start (0.47 m narrow, 1.20 m island; 0.28 m and
    # 0.32 m when it bit at the corners only, which the simulated hull showed too kind).
    assert past.max() <= {"narrow": 0.6, "island": 1.3}[name]
    assert plan.extra["flown_off_margin_m"] == pytest.approx(past.max(), abs=0.06)
    shortened = plan.extra["lane_ends_shortened"]
    assert shortened > 0  # lanes were pulled back for it
    assert type(shortened) is int  # `plan lake --json` writes it (a numpy int it cannot)
    # What it costs: lane ends pulled back up to 2 R + the overshoot, unswept (the turns are
    # also flown at 1.3 R): 77 % (narrow) and 86 % of the water inside the margin here,
    # against 81 % and 87 % unchecked.
    assert plan.coverage >= 0.77


def test_the_docs_pond_at_the_default_overshoot_keeps_its_coverage_and_the_water() -> None:
    """docs/survey.md's example (`plan lake --beam-deg 25 --depth 5 --full-coverage --margin 1
    --turn-radius 3`: 3 m/s, so the default overshoot 4.5 m) sweeps within 3 % of the plan
    for a boat with no overshoot (84.2 % against 86.5 %), and its route flown at R keeps
    inside the margin. Before: 81.4 % against 85.0 % and 4.76 m past the margin (the chords
    of its headland loops were read as corners and run on 4.5 m)."""
    from companiond.analysis.demo import FULL_POND, pond_water

    water = pond_water(FULL_POND)
    sp = survey_spacing(25.0, 5.0, full_coverage=True)
    default, still = (
        plan_lake(water, spacing=sp.spacing_m, margin=1.0, turn_radius=3.0, swath=sp.swath_m,
                  speed=3.0, shore_pass=True, overshoot=ov)
        for ov in (4.5, 0.0)
    )  # fmt: skip
    assert default.coverage >= still.coverage - 0.03
    assert default.coverage >= 0.835
    assert default.extra["flown_off_margin_m"] == 0.0
    # The whole route, flown at R running on 4.5 m, judged here on its own.
    safe = safe_water(default.water, 1.0).buffer(0.05)
    flown = flown_track(default.boats[0].route.waypoints(), 3.0, 0.0, None, 4.5)
    assert flown is not None
    assert shapely.covers(safe, shapely.points(flown[0][:, 0], flown[0][:, 1])).all()


def test_a_negative_overshoot_is_refused() -> None:
    with pytest.raises(CoverageError, match="overshoot"):
        plan_region(box(0, 0, 40, 40), 4.0, turn_radius=2.0, overshoot=-1.0)
