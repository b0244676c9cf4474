"""Coverage plans from lon/lat inputs: one route per boat, and the figures every run prints."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from shapely.geometry import LineString
from shapely.geometry import Point as ShapelyPoint
from shapely.geometry.base import BaseGeometry

from companiond.coverage.geometry import (
    CoverageError,
    LocalFrame,
    check_spacing,
    parts,
    safe_water,
)
from companiond.coverage.lake import LakePlan, flown_off, plan_region
from companiond.coverage.route import Route, RouteStats, raster_coverage, route_stats
from companiond.coverage.split import split_area, split_route
from companiond.coverage.transit import Transits
from companiond.coverage.turns import corner_radii

log = logging.getLogger(__name__)

LatLon = tuple[float, float]
Point = tuple[float, float]
Split = Literal["path", "area"]
# The daemon's default `mission.max_waypoints`; a longer plan needs a higher limit there.
DAEMON_MAX_WAYPOINTS = 500
# Below this share of the water inside the margin, the plan says how little it sweeps.
LOW_COVERAGE = 0.9


@dataclass(frozen=True, slots=True)
class Boat:
    """One boat's share: its route (local metres), figures and approach from its start."""

    route: Route
    stats: RouteStats
    start: Point | None
    approach_m: float
    time_s: float  # approach plus route at the planned speed


@dataclass(slots=True)
class CoveragePlan:
    """A planned survey: the boats' routes in one local frame, and what they achieve."""

    kind: str
    frame: LocalFrame
    water: BaseGeometry  # the whole water body, local metres
    region: BaseGeometry  # what the routes are meant to sweep (inside the margin)
    boats: list[Boat]
    spacing_m: float
    swath_m: float
    speed_m_s: float
    angle_deg: float | None = None
    coverage: float = math.nan
    notes: list[str] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)
    survey: bool = True  # False for a pattern that sweeps no area (calibration)

    @property
    def bound_m(self) -> float:
        """Area / spacing: the least length that sweeps the region at that spacing."""
        return float(self.region.area / self.spacing_m)

    @property
    def total_m(self) -> float:
        """Length of every route together."""
        return sum(b.stats.length_m for b in self.boats)

    def summary(self) -> dict[str, Any]:
        """The figures as a JSON-ready dict."""
        lengths = [b.stats.length_m + b.approach_m for b in self.boats]
        return {
            "kind": self.kind,
            "boats": [
                {
                    "boat": i + 1,
                    **b.stats.as_dict(),
                    "approach_m": round(b.approach_m, 1),
                    "time_s": round(b.time_s, 1),
                }
                for i, b in enumerate(self.boats)
            ],
            "total_m": round(self.total_m, 1),
            "longest_m": round(max(lengths), 1),
            "shortest_m": round(min(lengths), 1),
            "longest_time_s": round(max(b.time_s for b in self.boats), 1),
            "area_m2": round(float(self.region.area), 1),
            "spacing_m": self.spacing_m,
            "swath_m": self.swath_m,
            "bound_m": round(self.bound_m, 1),
            "length_over_bound": round(self.total_m / self.bound_m, 4) if self.bound_m else None,
            "coverage": round(self.coverage, 5) if math.isfinite(self.coverage) else None,
            "angle_deg": self.angle_deg,
            "speed_m_s": self.speed_m_s,
            **self.extra,
            "notes": self.notes,
        }

    def text(self) -> str:
        """The figures for people."""
        s = self.summary()
        rows = [
            f"boat {b['boat']}: {b['length_m'] / 1000:.2f} km, {b['turns']} turns, "
            f"{b['transits']} transits ({b['transit_m']:.0f} m), {b['waypoints']} waypoints, "
            f"approach {b['approach_m']:.0f} m, {b['time_s'] / 60:.1f} min"
            for b in s["boats"]
        ]
        if not self.survey:
            rows.append(f"{self.kind}: {s['total_m'] / 1000:.2f} km at {self.speed_m_s:g} m/s")
            rows += [f"{k}: {v}" for k, v in self.extra.items()]
            return "\n".join(rows)
        angle = "" if self.angle_deg is None else f", lanes at {self.angle_deg:g}°"
        cov = "n/a" if s["coverage"] is None else f"{100 * s['coverage']:.2f}%"
        rows.append(
            f"{self.kind}: total {s['total_m'] / 1000:.2f} km (longest {s['longest_m'] / 1000:.2f}"
            f", shortest {s['shortest_m'] / 1000:.2f}), coverage {cov} at {self.swath_m:g} m "
            f"swath{angle}; bound {s['area_m2'] / 1e4:.2f} ha / {self.spacing_m:g} m = "
            f"{s['bound_m'] / 1000:.2f} km (×{s['length_over_bound'] or 0:.3f}); "
            f"{s['longest_time_s'] / 60:.1f} min at {self.speed_m_s:g} m/s"
        )
        for key in ("coverage_note", "current_note"):
            if key in self.extra:
                rows.append(str(self.extra[key]))
        if self.extra.get("tightest_turn_m") is not None:
            rows.append(
                f"tightest turn {self.extra['tightest_turn_m']:g} m (the radius an arc through "
                "the waypoints' sharpest corner may have, using half of each leg)"
            )
        rows += [f"note: {n}" for n in self.notes]
        return "\n".join(rows)


# IHO S-44 (6th ed.) for surveys below 100 % coverage: lines no farther apart than 3 × the
# mean depth, and at most 25 m.
IHO_LINE_FACTOR = 3.0
IHO_MAX_SPACING_M = 25.0


@dataclass(frozen=True, slots=True)
class Spacing:
    """Lane spacing and swath chosen from the sonar's beam and the depth, and why."""

    spacing_m: float
    swath_m: float
    note: str


def footprint_diameter_m(beam_deg: float, depth_m: float) -> float:
    """The single beam's footprint on the bed: 2·d·tan(θ/2)."""
    if not (math.isfinite(beam_deg) and 0 < beam_deg < 180):
        raise CoverageError(f"--beam-deg must be in (0, 180), got {beam_deg}")
    if not (math.isfinite(depth_m) and depth_m > 0):
        raise CoverageError(f"the depth must be a positive number of metres, got {depth_m}")
    return 2.0 * depth_m * math.tan(math.radians(beam_deg) / 2.0)


def survey_spacing(
    beam_deg: float,
    depth_m: float,
    *,
    full_coverage: bool,
    overlap: float = 0.1,
    mean_depth_m: float | None = None,
) -> Spacing:
    """Full coverage: the footprint at `depth_m` less the overlap; otherwise IHO S-44's
    3 × the mean depth (at most 25 m), scored at the footprint's width."""
    if not (0.0 <= overlap < 1.0):
        raise CoverageError(f"--overlap must be in [0, 1), got {overlap}")
    swath = footprint_diameter_m(beam_deg, depth_m)
    if full_coverage:
        sp = max(0.25, swath * (1.0 - overlap))
        return Spacing(
            round(sp, 2),
            round(swath, 2),
            f"spacing {sp:.2f} m: the {beam_deg:g}° beam's footprint at {depth_m:.2f} m is "
            f"{swath:.2f} m wide, less {100 * overlap:g} % overlap (full coverage)",
        )
    mean = depth_m if mean_depth_m is None else mean_depth_m
    sp = min(IHO_LINE_FACTOR * mean, IHO_MAX_SPACING_M)
    return Spacing(
        round(sp, 2),
        round(min(swath, sp), 2),
        f"spacing {sp:.2f} m: IHO S-44's 3 × the mean depth {mean:.2f} m, at most 25 m "
        f"(not full coverage: the {swath:.2f} m footprint sweeps part of the water)",
    )


def check_speed(speed_m_s: float) -> None:
    """Refuse a planning speed that is not positive."""
    if not (math.isfinite(speed_m_s) and speed_m_s > 0):
        raise CoverageError(f"the speed must be a positive number of m/s, got {speed_m_s}")


def swath_for(spacing: float, swath: float | None) -> float:
    """The swath the coverage is scored at: the spacing, or a wider one given."""
    sw = spacing if swath is None else swath
    if not (math.isfinite(sw) and sw >= spacing):
        raise CoverageError(f"the swath ({sw}) must be at least the spacing ({spacing})")
    return sw


def local_starts(frame: LocalFrame, starts: Sequence[LatLon], boats: int) -> list[Point | None]:
    """One local start per boat: none, one for all, or one each."""
    if boats < 1:
        raise CoverageError(f"the number of boats must be at least 1, got {boats}")
    pts: list[Point] = []
    for lat, lon in starts:
        if not (math.isfinite(lat) and math.isfinite(lon) and abs(lat) <= 90 and abs(lon) <= 180):
            raise CoverageError(f"the start ({lat}, {lon}) is not a latitude, longitude pair")
        pts.append(frame.point_to_local(lat, lon))
    if not pts:
        return [None] * boats
    if len(pts) == 1:
        return [pts[0]] * boats
    if len(pts) != boats:
        raise CoverageError(f"give --start once, or once per boat ({boats}); got {len(pts)}")
    return list(pts)


def approach(transits: Transits, start: Point | None, route: Route) -> float:
    """Distance from a start to the route's first point, on the water where possible."""
    if start is None or not route.pieces:
        return 0.0
    try:
        xy = transits.path(start, route.start)
        return float(LineString(xy).length) if len(xy) > 1 else 0.0
    except CoverageError:
        return math.dist(start, route.start)  # the start is on the shore (a launch ramp)


def finish(
    kind: str,
    frame: LocalFrame,
    water: BaseGeometry,
    region: BaseGeometry,
    routes: Sequence[Route],
    *,
    starts: Sequence[Point | None],
    spacing: float,
    swath: float,
    speed: float,
    transits: Transits,
    angle: float | None = None,
) -> CoveragePlan:
    """Figures of the routes: stats, approach, coverage of the region, and notes."""
    boats = []
    for route, s in zip(routes, starts, strict=True):
        st = route_stats(route, speed)
        a = approach(transits, s, route)
        boats.append(Boat(route, st, s, a, st.time_s + a / speed))
    cov = raster_coverage([r.line() for r in routes if r.pieces], region, swath)
    plan = CoveragePlan(kind, frame, water, region, boats, spacing, swath, speed, angle, cov)
    for i, b in enumerate(boats):
        if b.stats.waypoints > DAEMON_MAX_WAYPOINTS:
            plan.notes.append(
                f"boat {i + 1} has {b.stats.waypoints} waypoints, more than the daemon's default "
                f"[mission] max_waypoints = {DAEMON_MAX_WAYPOINTS}: raise it, or use more boats"
            )
    return plan


def plan_lake(
    water_lon_lat: BaseGeometry,
    *,
    spacing: float,
    margin: float = 0.0,
    angle: float | None = None,
    turn_radius: float = 0.0,
    starts: Sequence[LatLon] = (),
    boats: int = 1,
    split: Split = "path",
    speed: float = 3.0,
    swath: float | None = None,
    progress: Callable[[str], None] | None = None,
    shore_pass: bool = False,
    overshoot: float | None = None,
) -> CoveragePlan:
    """Boustrophedon coverage of a lake (lon/lat polygon with islands) by one or more boats.

    ``shore_pass``: the outer loop flies at the margin (its footprint reaching toward the
    shore), the coverage is of the whole water, and the water no swath can reach from a path
    that keeps the margin is reported as unreachable.

    ``overshoot``: the turns are flown first by a boat of the turning radius that runs on
    this far past sharp corners, and kept on the water less the margin
    (`lake.plan_region`); None, the default, plans as before that check.
    """
    check_spacing(spacing)
    check_speed(speed)
    sw = swath_for(spacing, swath)
    if split not in ("path", "area"):
        raise CoverageError(f"--split is path or area, got {split!r}")
    say = progress or (lambda msg: log.info("%s", msg))
    frame = LocalFrame.around(water_lon_lat)
    water = frame.to_local(water_lon_lat)
    safe = safe_water(water, margin)
    pieces = parts(safe)
    if len(pieces) > 1:
        areas = ", ".join(f"{p.area / 1e4:.2f} ha" for p in sorted(pieces, key=lambda p: -p.area))
        raise CoverageError(
            f"the water, less the {margin:g} m margin, is {len(pieces)} separate pieces "
            f"({areas}): a boat cannot go between them; plan each on its own or narrow the margin"
        )
    pts = local_starts(frame, starts, boats)
    say(f"water {water.area / 1e4:.2f} ha, {safe.area / 1e4:.2f} ha inside the {margin:g} m margin")
    transits = Transits(safe, radius=turn_radius, clearance=min(turn_radius, spacing / 2))
    tight: list[tuple[float, float]] = []
    lakes: list[LakePlan] = []
    if boats == 1 or split == "path":
        lake = plan_region(
            safe,
            spacing,
            angle_deg=angle,
            turn_radius=turn_radius,
            margin=margin,
            start=pts[0],
            swath=sw,
            progress=say,
            outer_offset=0.0 if shore_pass else None,
            overshoot=overshoot,
        )
        routes = split_route(lake.route, pts) if boats > 1 else [lake.route]
        plan_angle: float | None = lake.angle_deg
        tight += lake.tight
        lakes.append(lake)
    else:
        regions = split_area(safe, pts, spacing)
        routes = []
        for i, (reg, s) in enumerate(zip(regions, pts, strict=True)):
            say(f"boat {i + 1} of {boats}: {reg.area / 1e4:.2f} ha")
            sub = plan_region(
                reg,
                spacing,
                angle_deg=angle,
                turn_radius=turn_radius,
                margin=margin,
                start=s,
                water=safe,
                swath=sw,
                progress=say,
                outer_offset=0.0 if shore_pass else None,
                overshoot=overshoot,
            )
            routes.append(sub.route)
            tight += sub.tight
            lakes.append(sub)
        plan_angle = angle
    kind = "lake" if boats == 1 else f"lake, {boats} boats ({split} split)"
    plan = finish(
        kind,
        frame,
        water,
        safe,
        routes,
        starts=pts,
        spacing=spacing,
        swath=sw,
        speed=speed,
        transits=transits,
        angle=plan_angle,
    )
    if shore_pass:
        # The figure is of the whole water; what no swath reaches from inside the margin is
        # named, not left out.
        inside = plan.coverage
        plan.coverage = raster_coverage([r.line() for r in routes if r.pieces], water, sw)
        reach = safe.buffer(sw / 2.0) if margin > 0 else water
        unreachable = float(water.difference(reach).area)
        plan.extra["coverage_inside_margin"] = round(inside, 5)
        plan.extra["unreachable_m2"] = round(unreachable, 1)
        plan.extra["unreachable_share"] = round(unreachable / water.area, 5)
        plan.extra["coverage_note"] = (
            f"coverage of the whole water {100 * plan.coverage:.2f} % ({100 * inside:.2f} % "
            f"inside the {margin:g} m margin); {unreachable:.0f} m² "
            f"({100 * unreachable / water.area:.2f} %) no {sw:g} m swath reaches from a path "
            "that keeps the margin"
        )
    if plan.coverage < LOW_COVERAGE and not shore_pass:
        plan.notes.append(
            f"the route sweeps only {100 * plan.coverage:.1f} % of the water inside the margin: "
            f"the {turn_radius:g} m turning radius leaves no room for loops or lanes elsewhere"
        )
    if tight:
        where = ", ".join(f"{lat:.6f},{lon:.6f}" for lat, lon in frame.to_lat_lon(tight[:5]))
        plan.notes.append(
            f"{len(tight)} transit(s) turn tighter than the {turn_radius:g} m radius (the "
            f"water leaves no room for a wider one), at {where}" + (" …" if len(tight) > 5 else "")
        )
    tightest = tightest_turn_m(routes)
    plan.extra["tightest_turn_m"] = round(tightest, 2) if math.isfinite(tightest) else None
    off = max((lp.flown_off_m for lp in lakes), default=0.0)
    off_len = sum(lp.flown_off_len_m for lp in lakes)
    shortened = int(sum(lp.shortened for lp in lakes))
    flown_figures(plan, (off, off_len, shortened), turn_radius, overshoot, margin)
    return plan


def flown_figures(
    plan: CoveragePlan,
    figures: tuple[float, float, int],
    turn_radius: float,
    overshoot: float | None,
    margin: float,
    *,
    why: str = "transits or loops the water leaves no wider room for",
) -> None:
    """The plan's figures of its route flown by the boat (`lake.flown_off`: how far past the
    margin at most, metres of track there; lane ends pulled back for it), and a note where
    that track leaves the water inside the margin."""
    if turn_radius <= 0 or overshoot is None:
        return
    off, off_len, shortened = figures
    plan.extra["overshoot_m"] = overshoot
    plan.extra["flown_off_margin_m"] = round(off, 2) if math.isfinite(off) else None
    plan.extra["flown_off_length_m"] = round(off_len, 1) if math.isfinite(off_len) else None
    plan.extra["lane_ends_shortened"] = shortened
    if off > 0:
        plan.notes.append(
            f"flown at the {turn_radius:g} m radius, running on {overshoot:g} m past sharp "
            f"corners, the route strays up to {off:.2f} m past the {margin:g} m margin "
            f"({plan.extra['flown_off_length_m']} m of track): {why}"
        )


def _heading(route: Route, *, end: bool) -> float | None:
    """Where the route heads at its end (or start), radians from +x; None: it never moves."""
    pieces = route.pieces[::-1] if end else route.pieces
    for piece in pieces:
        if len(piece.xy) >= 2:
            d = piece.xy[-1] - piece.xy[-2] if end else piece.xy[1] - piece.xy[0]
            return math.atan2(float(d[1]), float(d[0]))
    return None


def tightest_turn_m(routes: Sequence[Route]) -> float:
    """The tightest turn the boats' waypoints ask for (`turns.corner_radii`; inf: none)."""
    radii = [corner_radii(r.waypoints()) for r in routes if r.pieces]
    mins = [float(x.min()) for x in radii if x.size]
    return min(mins, default=math.inf)


@dataclass(frozen=True, slots=True)
class Zone:
    """Water flown at one spacing (lon/lat polygon): the depth it is planned for, and why."""

    area_lon_lat: BaseGeometry
    depth_m: float
    spacing_m: float
    swath_m: float


def plan_lake_zones(
    water_lon_lat: BaseGeometry,
    zones: Sequence[Zone],
    *,
    margin: float = 0.0,
    turn_radius: float = 0.0,
    starts: Sequence[LatLon] = (),
    speed: float = 3.0,
    progress: Callable[[str], None] | None = None,
    overshoot: float | None = None,
) -> CoveragePlan:
    """One boat's survey whose spacing follows the depth: each zone flown at its own
    spacing (the lake planner inside it, its outer pass at its edge), nearest zone next,
    every transit on the water; the coverage is each zone's at its own swath.

    ``overshoot``: each zone's turns are flown first on the water less the margin (as
    `plan_lake`'s), and the whole route, the transits between zones too, is flown for the
    plan's figures (`flown_off_margin_m`); None, the default, plans as before that check."""
    check_speed(speed)
    if not zones:
        raise CoverageError("no depth zone to plan")
    say = progress or (lambda msg: log.info("%s", msg))
    frame = LocalFrame.around(water_lon_lat)
    water = frame.to_local(water_lon_lat)
    safe = safe_water(water, margin)
    if len(parts(safe)) > 1:
        raise CoverageError(
            f"the water, less the {margin:g} m margin, is several separate pieces: a boat "
            "cannot go between them; plan each on its own or narrow the margin"
        )
    pts = local_starts(frame, starts, 1)
    least = min(z.spacing_m for z in zones)
    transits = Transits(safe, radius=turn_radius, clearance=min(turn_radius, least / 2))
    tasks: list[tuple[BaseGeometry, Zone]] = []
    for z in zones:
        region = frame.to_local(z.area_lon_lat).intersection(safe)
        tasks += [(p, z) for p in parts(region) if p.area >= 4.0 * z.spacing_m**2]
    route = Route()
    here = pts[0]
    notes: list[str] = []
    shortened = 0
    while tasks:
        if here is not None:
            hx, hy = here
            tasks.sort(key=lambda t: t[0].distance(ShapelyPoint(hx, hy)))
        region, z = tasks.pop(0)
        try:
            lp = plan_region(
                region,
                z.spacing_m,
                turn_radius=turn_radius,
                margin=max(margin, turn_radius),
                start=here,
                water=safe,
                swath=z.swath_m,
                outer_offset=0.0,
                overshoot=overshoot,
            )
            shortened += lp.shortened
        except CoverageError as exc:
            notes.append(f"a {region.area:.0f} m² zone at {z.depth_m:.1f} m was not planned: {exc}")
            continue
        if not lp.route.pieces:
            continue
        if route.pieces:
            # Off the last zone's heading onto the next one's, turning no tighter than the
            # radius where the water allows; else the taut path (its corners are in the
            # plan's flown figures: a hop from a lane's end at the shore turned 95° there).
            xy = (
                transits.flyable(
                    route.end,
                    _heading(route, end=True),
                    lp.route.start,
                    _heading(lp.route, end=False),
                )
                if turn_radius > 0
                else None
            )
            try:
                xy = transits.path(route.end, lp.route.start) if xy is None else xy
            except CoverageError:
                xy = np.array([route.end, lp.route.start])
            if len(xy) > 1:
                route.add("transit", xy)
        route.extend(lp.route)
        here = route.end
        say(f"zone at {z.depth_m:.1f} m: {z.spacing_m:g} m lanes over {region.area / 1e4:.2f} ha")
    if not route.pieces:
        raise CoverageError("no depth zone leaves room for a lane")
    plan = finish(
        "lake, depth zones",
        frame,
        water,
        safe,
        [route],
        starts=pts,
        spacing=least,
        swath=min(z.swath_m for z in zones),
        speed=speed,
        transits=transits,
    )
    line = [route.line()]
    covered = total = 0.0
    for z in zones:
        area = frame.to_local(z.area_lon_lat).intersection(water)
        if area.is_empty or area.area <= 0:
            continue
        covered += raster_coverage(line, area, z.swath_m) * area.area
        total += area.area
    plan.coverage = covered / total if total else math.nan
    plan.extra["zones"] = [
        {"depth_m": round(z.depth_m, 2), "spacing_m": z.spacing_m, "swath_m": z.swath_m,
         "area_m2": round(float(frame.to_local(z.area_lon_lat).intersection(water).area), 1)}
        for z in zones
    ]  # fmt: skip
    plan.extra["coverage_note"] = (
        f"coverage of the whole water {100 * plan.coverage:.2f} %, each depth zone at its own "
        f"swath ({len(zones)} zones, lanes {least:g}-{max(z.spacing_m for z in zones):g} m)"
    )
    plan.notes.extend(notes)
    tightest = tightest_turn_m([route])
    plan.extra["tightest_turn_m"] = round(tightest, 2) if math.isfinite(tightest) else None
    off, off_len = flown_off(route, safe, turn_radius, overshoot)
    flown_figures(
        plan, (off, off_len, shortened), turn_radius, overshoot, margin,
        why="transits between zones or loops the water leaves no wider room for",
    )  # fmt: skip
    return plan
