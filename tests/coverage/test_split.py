"""Several boats: the MinMax path split against brute force, and the area split's balance."""

from __future__ import annotations

import numpy as np
import pytest
from shapely.ops import unary_union

from companiond.coverage.geometry import CoverageError, safe_water
from companiond.coverage.lake import plan_region
from companiond.coverage.plan import plan_lake
from companiond.coverage.route import Route
from companiond.coverage.split import (
    Units,
    brute_force_cuts,
    minmax_cuts,
    piece_cost,
    split_area,
    split_route,
    work_units,
)
from tests.coverage.shapes import concave, islands, to_lon_lat


def _units(rng: np.random.Generator, n: int) -> Units:
    lengths = rng.uniform(5, 100, n)
    gaps = rng.uniform(1, 30, n)
    begin = np.concatenate([[0.0], np.cumsum(lengths + gaps)[:-1]])
    return Units(np.arange(n), begin, begin + lengths, rng.uniform(-100, 100, (n, 2)))


@pytest.mark.parametrize("seed", range(12))
def test_minmax_matches_brute_force_on_small_cases(seed: int) -> None:
    rng = np.random.default_rng(seed)
    units = _units(rng, int(rng.integers(4, 10)))
    k = int(rng.integers(2, 4))
    starts = [None] * k if seed % 2 else [tuple(rng.uniform(-100, 100, 2)) for _ in range(k)]
    cuts, best = minmax_cuts(units, starts)
    optimum = brute_force_cuts(units, starts)
    assert best <= optimum * 1.05
    assert best == pytest.approx(optimum)
    assert max(piece_cost(units, starts, cuts)) == pytest.approx(best)


def test_too_many_boats_for_the_lanes_is_an_error() -> None:
    units = _units(np.random.default_rng(0), 2)
    with pytest.raises(CoverageError, match="3 boats"):
        minmax_cuts(units, [None, None, None])


def test_the_split_route_flies_every_lane_once_and_balances_the_pieces() -> None:
    safe = safe_water(islands(), 3.0)
    route = plan_region(safe, 5.0, margin=3.0).route
    pieces = split_route(route, [None, None, None])
    assert len(pieces) == 3
    lanes = [tuple(map(tuple, p.xy)) for p in route.pieces if p.kind == "lane"]
    split_lanes = [tuple(map(tuple, p.xy)) for r in pieces for p in r.pieces if p.kind == "lane"]
    assert split_lanes == lanes
    lengths = [r.length() for r in pieces]
    assert max(lengths) <= 1.10 * float(np.mean(lengths))
    for r in pieces:
        assert r.pieces[0].kind in ("lane", "loop")
        assert r.pieces[-1].kind in ("lane", "loop")


def test_the_area_split_shares_the_water_by_area_and_distance() -> None:
    safe = safe_water(concave(), 2.0)
    regions = split_area(safe, [None, None, None], 5.0)
    assert unary_union(regions).symmetric_difference(safe).area < 1e-6 * safe.area
    areas = [r.area for r in regions]
    assert max(areas) <= 1.02 * min(areas)
    # A boat far from the water gets less of it to make up for the way there.
    far = split_area(safe, [(-400.0, 80.0), None], 5.0)
    assert far[0].area < far[1].area


def test_plan_lake_with_area_split_covers_the_lake() -> None:
    plan = plan_lake(to_lon_lat(islands()), spacing=10.0, margin=3.0, boats=2, split="area")
    assert len(plan.boats) == 2
    assert plan.coverage >= 0.99
    summary = plan.summary()
    assert summary["longest_m"] >= summary["shortest_m"] > 0


def test_an_empty_route_has_no_units() -> None:
    assert len(work_units(Route()).begin_m) == 0
