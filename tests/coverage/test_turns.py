"""Turns the boat can fly: the corner measure, Dubins transits, and the demo's ponds."""

from __future__ import annotations

import math

import numpy as np
import pytest
from shapely.geometry import LineString, Point, box

from companiond.analysis.demo import (
    DEFAULT_ORIGIN,
    FULL_POND,
    MARGIN_M,
    QUICK_POND,
    pond_water,
    sim_turn_radius_m,
)
from companiond.coverage.geometry import safe_water
from companiond.coverage.lake import plan_region
from companiond.coverage.plan import plan_lake, tightest_turn_m
from companiond.coverage.route import raster_coverage
from companiond.coverage.transit import RADIUS_SLACK, Transits
from companiond.coverage.turns import arc, corner_radii, dubins_paths, turn_towards


def test_corner_radii_is_the_arc_that_fits_in_half_of_each_leg() -> None:
    # A right angle between legs of 10 and 4 m: an arc using 2 m of each, R = 2 / tan 45°.
    r = corner_radii(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 4.0]]))
    assert r == pytest.approx([2.0])
    assert corner_radii(np.array([[0.0, 0.0], [5.0, 0.0], [9.0, 0.0]]))[0] == math.inf
    assert corner_radii(np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 0.0]]))[0] == pytest.approx(0.0)
    # A sampled arc of R asks R·cos(half its step) of the boat.
    xy = arc((0.0, 0.0), 6.0, 0.0, math.pi, ccw=True)
    step = math.pi / (len(xy) - 1)
    assert corner_radii(xy).min() == pytest.approx(6.0 * math.cos(step / 2), rel=1e-6)


@pytest.mark.parametrize(("b", "h1"), [((20.0, 0.0), 0.0), ((0.0, 8.0), math.pi), ((5, -30), 2.0)])
def test_dubins_paths_join_the_poses_with_turns_of_the_radius(
    b: tuple[float, float], h1: float
) -> None:
    paths = dubins_paths((0.0, 0.0), 0.0, b, h1, 6.0)
    assert paths
    lengths = [LineString(p).length for p in paths]
    assert lengths == sorted(lengths)
    for xy in paths:
        assert np.allclose(xy[0], (0.0, 0.0))
        assert np.allclose(xy[-1], b)
        # Leaves along h0 and arrives along h1, within a sampled arc's chord.
        d0, d1 = xy[1] - xy[0], xy[-1] - xy[-2]
        assert abs(math.remainder(math.atan2(d0[1], d0[0]), 2 * math.pi)) < 0.2
        assert abs(math.remainder(math.atan2(d1[1], d1[0]) - h1, 2 * math.pi)) < 0.2
        assert corner_radii(xy).min(initial=math.inf) >= 6.0 * RADIUS_SLACK


def test_a_target_inside_the_turning_circle_has_no_turn_towards_it() -> None:
    # 2 m to port of a boat heading east: inside the port circle of 6 m, so only starboard.
    paths = turn_towards((0.0, 0.0), 0.0, (0.0, 2.0), 6.0)
    assert len(paths) == 1
    assert np.allclose(paths[0][-1], (0.0, 2.0))


def test_a_flyable_transit_turns_round_instead_of_reversing_on_the_spot() -> None:
    water = box(-30, -30, 30, 30)
    t = Transits(water, radius=6.0)
    xy = t.flyable((0.0, 0.0), 0.0, (0.0, 8.0), math.pi)  # a U turn 8 m across (< 2R)
    assert xy is not None
    assert water.covers(LineString(xy))
    ends = np.concatenate([[[-1000.0, 0.0]], xy, [[-1000.0, 8.0]]])
    assert corner_radii(ends).min() >= 6.0 * RADIUS_SLACK
    # Where the water leaves no room for the turn, there is none (the planner notes it).
    narrow = box(-3, -1, 3, 9)
    assert Transits(narrow, radius=6.0).flyable((0.0, 0.0), 0.0, (0.0, 8.0), math.pi) is None


@pytest.mark.parametrize("pond", [QUICK_POND, FULL_POND], ids=["quick", "full"])
def test_the_demo_ponds_turn_nowhere_tighter_than_the_sim_boat(pond: object) -> None:
    r = sim_turn_radius_m(3.0)
    assert r == pytest.approx(6.0)  # 3 m/s over the sim's 0.5 rad/s
    water = pond_water(pond)  # type: ignore[arg-type]
    plan = plan_lake(
        water,
        spacing=pond.spacing_m,  # type: ignore[attr-defined]
        margin=MARGIN_M,
        turn_radius=r,
        swath=pond.swath_m,  # type: ignore[attr-defined]
        starts=[DEFAULT_ORIGIN],
    )
    assert not plan.notes, plan.notes
    tightest = tightest_turn_m([b.route for b in plan.boats])
    assert tightest >= r * 0.94  # the waypoints are sampled arcs of R (5.70 m of 6)
    assert plan.summary()["tightest_turn_m"] == pytest.approx(tightest, abs=0.01)
    assert plan.coverage >= 0.99


def test_a_transit_the_water_cannot_fit_is_noted() -> None:
    # A 28 m × 20 m pond at R = 4: one loop and a fill lane, joined where no turn of 4 m fits.
    safe = safe_water(box(0, 0, 28, 20), 3.0)
    plan = plan_region(safe, 8.0, turn_radius=4.0, margin=3.0)
    assert plan.tight
    assert all(safe.buffer(1e-6).covers(Point(p)) for p in plan.tight)


@pytest.mark.parametrize(("length", "width"), [(36.0, 24.0), (32.0, 24.0)])
def test_a_small_pond_with_an_island_is_covered(length: float, width: float) -> None:
    # Below ~36 m × 24 m the loops were made from an opening of the whole water, which
    # closed the passages beside the island: the planner refused these ponds.
    shore = box(0, 0, length, width)
    island = Point(length / 2, width / 2).buffer(2.0, quad_segs=4)
    safe = safe_water(shore.difference(island), 3.0)
    plan = plan_region(safe, 8.0, turn_radius=4.0, margin=3.0)
    assert raster_coverage([plan.route.line()], safe, 11.0) >= 0.97
    assert plan.loops >= 2  # the shore's and the island's
    assert not plan.tight
