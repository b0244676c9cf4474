"""Coverage planning benchmark: companiond's lake planner against a naive shapely boustrophedon.

    python bench/coverage.py [--spacing 5] [--margin 5] [--turn-radius 2] [--repeats 3]

The lake: about 1 km² of water with two round islands, in lon/lat (as a user gives it).
The baseline, in the same run: lines every d across the water less its margin, cut by
shapely, flown in order as a snake and joined by straight lines (across islands too).
For each: planning time (best of ``--repeats``), length, turns, raster coverage of the
water inside the margin at a swath of d, the share of the path on that water, and the
length against the bound (area / d). Then the same lake split across 3 boats (path and
area splits): the longest piece against the mean.

Targets: planning <= 1 s; coverage >= 99.5%; 100% of the path on the water; total length
<= 1.06 × the bound and below the baseline's; with 3 boats, longest piece <= 1.10 × mean.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable
from typing import TypeVar

import numpy as np
import shapely
from shapely.geometry import LineString, Point, box
from shapely.geometry.base import BaseGeometry

from companiond.coverage.geometry import LocalFrame, safe_water
from companiond.coverage.plan import CoveragePlan, plan_lake
from companiond.coverage.route import Route, on_water_share, raster_coverage
from companiond.geo import Origin

T = TypeVar("T")
ORIGIN = Origin(34.05, -81.21)


def lake_local() -> BaseGeometry:
    """About 1 km² of water with two islands (2.5 and 3.8 ha), local metres."""
    outer = box(-515, -515, 515, 515)
    return outer.difference(Point(-190, -130).buffer(90)).difference(Point(190, 170).buffer(110))


def to_lon_lat(geom: BaseGeometry) -> BaseGeometry:
    """Local (east, north) metres to lon/lat through `companiond.geo.Origin`."""

    def f(xy: np.ndarray) -> np.ndarray:
        return np.array([[lon, lat] for lat, lon in (ORIGIN.to_geodetic(n, e) for e, n in xy)])

    return shapely.transform(geom, f)


def naive_boustrophedon(water: BaseGeometry, spacing: float) -> tuple[Route, int]:
    """The baseline: shapely lines every d, a snake through their pieces, straight joins."""
    x0, y0, x1, y1 = water.bounds
    route = Route()
    turns = 0
    flip = False
    for y in np.arange(y0 + spacing / 2, y1, spacing):
        cut = LineString([(x0 - 1, y), (x1 + 1, y)]).intersection(water)
        segs = sorted(
            (tuple(shapely.get_coordinates(g)[[0, -1], 0]) for g in shapely.get_parts(cut)),
            key=min,
        )
        if flip:
            segs = segs[::-1]
        for a, b in segs:
            lo, hi = min(a, b), max(a, b)
            xy = [(lo, y), (hi, y)] if not flip else [(hi, y), (lo, y)]
            if route.pieces:
                route.add("turn", [route.end, xy[0]])
                turns += 1
            route.add("lane", xy)
        flip = not flip
    return route, turns


def best_of(repeats: int, fn: Callable[[], T]) -> tuple[float, T]:
    """The least wall time of a few runs, and the last result."""
    best, out = math.inf, None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    assert out is not None
    return best, out


def row(
    name: str, secs: float, length: float, turns: int, cov: float, wet: float, bound: float
) -> str:
    """One line of the table."""
    return (
        f"{name:<26} {secs:>7.3f} {length / 1000:>9.2f} {turns:>6d} {100 * cov:>8.2f}% "
        f"{100 * wet:>8.2f}% {length / bound:>8.3f}"
    )


def main() -> None:
    """Run the benchmark and print its table and targets."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--spacing", type=float, default=5.0)
    ap.add_argument("--margin", type=float, default=5.0)
    ap.add_argument("--turn-radius", type=float, default=2.0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    d, m, r = args.spacing, args.margin, args.turn_radius
    water_ll = to_lon_lat(lake_local())
    frame = LocalFrame.around(water_ll)
    safe = safe_water(frame.to_local(water_ll), m)
    bound = safe.area / d
    print(
        f"lake: {frame.to_local(water_ll).area / 1e6:.3f} km² of water, two islands; "
        f"{safe.area / 1e6:.3f} km² inside the {m:g} m margin; spacing {d:g} m, turn radius "
        f"{r:g} m; bound area/d = {bound / 1000:.2f} km"
    )
    head = ("plan s", 7), ("length km", 9), ("turns", 6), ("coverage", 9), ("on water", 9)
    print(f"{'':<26} " + " ".join(f"{h:>{w}}" for h, w in head) + f" {'×bound':>8}")

    t_base, (base, base_turns) = best_of(args.repeats, lambda: naive_boustrophedon(safe, d))
    base_cov = raster_coverage([base.line()], safe, d)
    base_wet = on_water_share(base, safe)
    print(
        row("naive shapely baseline", t_base, base.length(), base_turns, base_cov, base_wet, bound)
    )

    def ours(boats: int = 1, split: str = "path", radius: float = r) -> CoveragePlan:
        return plan_lake(
            water_ll, spacing=d, margin=m, turn_radius=radius, boats=boats,
            split="area" if split == "area" else "path", progress=lambda _m: None,
        )  # fmt: skip

    t_ours, plan = best_of(args.repeats, ours)
    route = plan.boats[0].route
    wet = on_water_share(route, safe)
    name = f"companiond (lanes {plan.angle_deg:g}°)"
    turns = route.count("turn")
    print(row(name, t_ours, route.length(), turns, plan.coverage, wet, bound))
    t_skip, skip = best_of(1, lambda: ours(radius=4.0))
    sr = skip.boats[0].route
    print(row("companiond, R 4 m (skip)", t_skip, sr.length(), sr.count("turn"), skip.coverage,
              on_water_share(sr, safe), bound))  # fmt: skip
    print(
        f"\nvs baseline: length ×{route.length() / base.length():.3f}, turns "
        f"×{route.count('turn') / base_turns:.3f}, planning time ×{t_ours / t_base:.1f}"
    )
    for split in ("path", "area"):
        t3, p3 = best_of(1, lambda split=split: ours(boats=3, split=split))  # type: ignore[misc]
        lengths = [b.stats.length_m + b.approach_m for b in p3.boats]
        mean = float(np.mean(lengths))
        print(
            f"3 boats, {split} split: {t3:.2f} s, pieces "
            + ", ".join(f"{x / 1000:.2f}" for x in lengths)
            + f" km; longest ×{max(lengths) / mean:.3f} the mean; coverage "
            f"{100 * p3.coverage:.2f}%; total ×{p3.total_m / bound:.3f} the bound"
        )
        if split == "path":
            path_ratio = max(lengths) / mean
    checks = [
        ("planning <= 1 s", t_ours <= 1.0),
        ("coverage >= 99.5%", plan.coverage >= 0.995),
        ("100% of the path on the water", wet >= 1 - 1e-9),
        ("length <= 1.06 × bound", route.length() <= 1.06 * bound),
        ("length below the baseline's", route.length() < base.length()),
        ("3 boats (path): longest <= 1.10 × mean", path_ratio <= 1.10),
    ]
    print()
    for name, ok in checks:
        print(f"{'PASS' if ok else 'MISS'}  {name}")


if __name__ == "__main__":
    main()
