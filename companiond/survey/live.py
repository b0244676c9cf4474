"""Live coverage on the boat: every sounding recorded, the swept footprint, holidays behind.

`LiveSurvey` listens to the instruments: each depth reading is written to the sample log as
a ``sounding`` record at its receipt time (and each configured other sentence, e.g. MTW, as
a ``sentence`` record), and stamped into a raster of the mission's corridor (the planned
route, as wide as its lanes are apart) at the boat's latest position, dragged from the
previous sounding's. The summary (soundings, depth, the fraction of the corridor swept and
the holidays behind the boat) is what the retained ``soundings`` topic carries. With
``refly``, the holidays are planned (`survey.reflyplan`, in a worker thread, while the last
leg flies) and flown on at the mission's end (`Mission.on_end`) before station keeping.

The only module of `companiond.survey` the boat's runtime imports (with `footprint` and
`reflyplan`): the offline grid and gaps never run on the boat.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import shapely
from shapely.geometry import LineString

from companiond import geo
from companiond.config import SurveyConfig
from companiond.control.mission import Mission
from companiond.coverage.flown import WIDE_TURN_FACTOR, flown_track, path_fits
from companiond.coverage.route import Route
from companiond.coverage.transit import Transits
from companiond.sensors.readings import Depth, Reading
from companiond.state import VehicleState
from companiond.survey.footprint import radius_m
from companiond.survey.reflyplan import (
    LaneParams,
    heading_in,
    heading_out,
    holiday_route,
    join,
    tiles,
)

log = logging.getLogger(__name__)

MAX_CELLS = 4_000_000  # a 2 km × 2 km corridor box at 1 m: beyond, the cell grows
PAD_M = 30.0
MAX_GAP_S = 1.5  # pings further apart sweep nothing between them
HOLIDAYS_LISTED = 20
# The re-fly's lanes are laid for the footprint at this low quantile of the depths sounded
# (as `survey gaps` lays its fallback): the shallowest single sounding is a spike as often
# as the shore, and laid lanes closer than needed. Counted in bins of DEPTH_BIN_M.
REFLY_DEPTH_QUANTILE = 0.1
DEPTH_BIN_M = 0.01


class RecordSink(Protocol):
    """Where records go (the recorder)."""

    def write(self, record: Mapping[str, Any]) -> None:
        """Queue one record."""
        ...


def lane_spacing_m(legs_ne: np.ndarray) -> float:
    """The route's lane spacing: the median distance from a leg's middle to the nearest leg
    that is not its neighbour (1-50 m; 10 m for a route too short to tell)."""
    if len(legs_ne) < 3:
        return 10.0
    segs = shapely.linestrings(np.stack([legs_ne[:-1], legs_ne[1:]], axis=1))
    mids = shapely.points((legs_ne[:-1] + legs_ne[1:]) / 2.0)
    tree = shapely.STRtree(segs)
    out: list[float] = []
    for i, m in enumerate(mids):
        near = tree.query(m, predicate="dwithin", distance=60.0)
        d = [float(shapely.distance(m, segs[j])) for j in near if abs(int(j) - i) > 1]
        d = [x for x in d if x > 0.3]
        if d:
            out.append(min(d))
    return float(np.clip(np.median(out), 1.0, 50.0)) if out else 10.0


@dataclass(slots=True)
class LiveCoverage:
    """A boolean raster of what the footprint swept, over the mission's corridor (local N/E)."""

    origin: geo.Origin
    n0: float
    e0: float
    cell: float
    target: np.ndarray  # the corridor the route is meant to sweep
    leg_of: np.ndarray  # the last leg whose corridor holds the cell (-1: none)
    swept: np.ndarray = field(init=False)
    spacing_m: float = 10.0
    corridor: Any = None  # shapely geometry: where the boat may fly the re-fly (local e, n)
    legs_ne: np.ndarray | None = None  # the route's waypoints (N, 2), NED: leg k is k -> k+1
    _last: tuple[float, float, float, float] | None = None  # n, e, r, t of the last ping

    def __post_init__(self) -> None:
        self.swept = np.zeros_like(self.target)

    @classmethod
    def for_route(cls, origin: geo.Origin, route_ne: np.ndarray, cell: float) -> LiveCoverage:
        """The corridor of a route of waypoints (N, 2) in NED around `origin`."""
        spacing = lane_spacing_m(route_ne)
        half = spacing / 2.0 + 0.5
        n0, e0 = route_ne.min(axis=0) - half - PAD_M
        n1, e1 = route_ne.max(axis=0) + half + PAD_M
        while (n1 - n0) * (e1 - e0) / cell**2 > MAX_CELLS:
            cell *= 2.0
        h, w = math.ceil((n1 - n0) / cell), math.ceil((e1 - e0) / cell)
        target = np.zeros((h, w), dtype=bool)
        leg_of = np.full((h, w), -1, dtype=np.int32)
        for k in range(len(route_ne) - 1):
            rows, cols = _capsule(route_ne[k], route_ne[k + 1], half, n0, e0, cell, (h, w))
            target[rows, cols] = True
            leg_of[rows, cols] = k
        line = LineString(route_ne[:, ::-1]) if len(route_ne) > 1 else None
        corridor = line.buffer(half) if line is not None else None
        return cls(
            origin, n0, e0, cell, target, leg_of, spacing_m=spacing, corridor=corridor,
            legs_ne=np.asarray(route_ne, dtype=float),
        )  # fmt: skip

    def add(self, n: float, e: float, r: float, t: float) -> None:
        """Stamp one sounding's footprint, dragged from the previous one's when close in time."""
        prev = self._last
        self._last = (n, e, r, t)
        a = (n, e) if prev is None or t - prev[3] > MAX_GAP_S else (prev[0], prev[1])
        rr = r if prev is None else min(r, prev[2])
        rows, cols = _capsule(
            np.asarray(a), np.asarray((n, e)), max(rr, self.cell * 0.71), self.n0, self.e0,
            self.cell, self.swept.shape,
        )  # fmt: skip
        self.swept[rows, cols] = True

    def break_track(self) -> None:
        """The next sounding starts afresh (no fix in between)."""
        self._last = None

    def fraction(self) -> float:
        """Share of the corridor swept."""
        total = int(self.target.sum())
        return float(np.count_nonzero(self.swept & self.target)) / total if total else 0.0

    def behind(
        self,
        behind_leg: int | None,
        here_ne: tuple[float, float] | None = None,
        margin_m: float = 0.0,
    ) -> np.ndarray:
        """The corridor's cells behind the boat: of legs before `behind_leg` (None: every
        leg) and, with the boat at `here_ne`, of `behind_leg` itself more than `margin_m`
        back along it (the last long lane's holidays, which the re-fly planned while the boat
        flew it would otherwise never see: the re-fly's last plan is made on that lane)."""
        if behind_leg is None:
            return self.target.copy()
        mask: np.ndarray = self.target & (self.leg_of >= 0) & (self.leg_of < behind_leg)
        legs = self.legs_ne
        if here_ne is None or legs is None or not 0 <= behind_leg < len(legs) - 1:
            return mask
        a, b = legs[behind_leg], legs[behind_leg + 1]
        d = b - a
        length = float(np.hypot(*d))
        if length <= 0:
            return mask
        u = d / length
        ii, jj = np.nonzero(self.target & (self.leg_of == behind_leg))
        cn = self.n0 + (ii + 0.5) * self.cell
        ce = self.e0 + (jj + 0.5) * self.cell
        along = (cn - a[0]) * u[0] + (ce - a[1]) * u[1]
        boat = (here_ne[0] - a[0]) * u[0] + (here_ne[1] - a[1]) * u[1]
        done = along < boat - margin_m
        mask[ii[done], jj[done]] = True
        return mask

    def holidays(
        self,
        behind_leg: int | None,
        min_area_m2: float,
        here_ne: tuple[float, float] | None = None,
        margin_m: float = 0.0,
    ) -> list[dict[str, Any]]:
        """Unswept patches of the corridor behind the boat (`behind`)."""
        from scipy import ndimage

        mask = self.behind(behind_leg, here_ne, margin_m) & ~self.swept
        labels, count = ndimage.label(mask, structure=np.ones((3, 3), dtype=bool))
        if not count:
            return []
        sizes = np.bincount(labels.ravel())[1:] * self.cell**2
        keep = np.flatnonzero(sizes >= min_area_m2)
        if not keep.size:
            return []
        centres = ndimage.center_of_mass(mask, labels, keep + 1)
        out = []
        for k, (ci, cj) in zip(keep, centres, strict=True):
            n = self.n0 + (ci + 0.5) * self.cell
            e = self.e0 + (cj + 0.5) * self.cell
            lat, lon = self.origin.to_geodetic(n, e)
            out.append(
                {"lat": round(lat, 7), "lon": round(lon, 7), "area_m2": round(float(sizes[k]), 1),
                 "label": int(k + 1)}
            )  # fmt: skip
        out.sort(key=lambda h: -h["area_m2"])
        return out

    def holiday_polygons(
        self,
        min_area_m2: float,
        behind_leg: int | None = None,
        here_ne: tuple[float, float] | None = None,
        margin_m: float = 0.0,
    ) -> list[Any]:
        """The unswept patches of the corridor behind the boat (`behind`) as polygons in
        local (east, north)."""
        from scipy import ndimage

        mask = self.behind(behind_leg, here_ne, margin_m) & ~self.swept
        labels, _ = ndimage.label(mask, structure=np.ones((3, 3), dtype=bool))
        polys = []
        for k, sl in enumerate(ndimage.find_objects(labels), start=1):
            if sl is None:
                continue
            sub = labels[sl] == k
            if sub.sum() * self.cell**2 < min_area_m2:
                continue
            ii, jj = np.nonzero(sub)
            n = self.n0 + (ii + sl[0].start) * self.cell
            e = self.e0 + (jj + sl[1].start) * self.cell
            boxes = shapely.box(e, n, e + self.cell, n + self.cell)
            polys.append(shapely.union_all(boxes))
        return polys


def _capsule(  # noqa: PLR0917 (the segment, radius, then the raster's origin, cell, shape)
    a: np.ndarray,
    b: np.ndarray,
    r: float,
    n0: float,
    e0: float,
    cell: float,
    shape: tuple[int, ...],
) -> tuple[np.ndarray, np.ndarray]:
    """The cells whose centres lie within r of the segment a-b (NED), clipped to the raster."""
    lo = np.minimum(a, b) - r
    hi = np.maximum(a, b) + r
    i0 = max(0, math.floor((lo[0] - n0) / cell))
    j0 = max(0, math.floor((lo[1] - e0) / cell))
    i1 = min(shape[0], math.ceil((hi[0] - n0) / cell) + 1)
    j1 = min(shape[1], math.ceil((hi[1] - e0) / cell) + 1)
    if i1 <= i0 or j1 <= j0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty
    cn = n0 + (np.arange(i0, i1) + 0.5) * cell
    ce = e0 + (np.arange(j0, j1) + 0.5) * cell
    d = b - a
    len2 = float(d @ d)
    pn = cn[:, None] - a[0]
    pe = ce[None, :] - a[1]
    if len2 > 0:
        u = np.clip((pn * d[0] + pe * d[1]) / len2, 0.0, 1.0)
        pn = pn - u * d[0]
        pe = pe - u * d[1]
    ii, jj = np.nonzero(pn * pn + pe * pe <= r * r)
    return ii + i0, jj + j0


class LiveSurvey:
    """The boat's survey: records every sounding, keeps the coverage, plans the re-fly."""

    def __init__(
        self,
        cfg: SurveyConfig,
        snapshot: Callable[[], VehicleState | None],
        *,
        turn_radius_m: float = 0.0,
        shore_margin_m: float = 1.0,
        overshoot_m: float = 3.0,
        clock: Callable[[], float] = time.monotonic,
        wall: Callable[[], float] = time.time,
    ) -> None:
        self.cfg = cfg
        self._snapshot = snapshot
        self._clock, self._wall = clock, wall
        self.turn_radius_m = turn_radius_m
        # How far inside the water the re-fly's legs and the arcs of its corners must keep
        # (the boat's overshoot off its planned path: its cross-track wander, GNSS error).
        self.shore_margin_m = shore_margin_m
        # How far past a corner the boat runs on before its turn bites (heading lag at
        # survey speed: ~3 m at 2 m/s on the hull, measured in tests/survey/test_hull_survey).
        self.overshoot_m = overshoot_m
        self.water: Any = None  # shapely geometry, local (e, n): the water the boat may use
        self.unreachable = 0  # holiday tiles of the last re-fly plan left out as unsafe
        self.unreachable_m2 = 0.0  # and their area
        self._start_water: Any = None
        self.recorder: RecordSink | None = None
        self._sentences = {s.upper() for s in cfg.sentences}
        self._tan_half = math.tan(math.radians(cfg.beam_deg) / 2.0)  # the footprint per metre
        self.coverage: LiveCoverage | None = None
        self.mission_id: str | None = None
        self._mission: Mission | None = None
        self.soundings = 0
        self.accepted = 0
        self.last_depth_m: float | None = None
        self.min_depth_m = math.inf
        self.max_depth_m = -math.inf
        self._depth_bins: Counter[int] = Counter()  # accepted depths, DEPTH_BIN_M bins
        self._refly_wanted = False
        self._refly: list[tuple[float, float]] | None = None
        self._refly_task: asyncio.Task[None] | None = None
        self._summary: dict[str, Any] = self._make_summary([])
        self._last_heading: tuple[float, float] | None = None

    # -- readings in (on the event loop: quick) ------------------------------------------

    def on_reading(self, reading: Reading) -> None:
        """A sensor hub listener: record and stamp every depth reading."""
        if not isinstance(reading, Depth) or not self.cfg.enabled:
            return
        age = self._clock() - reading.t
        t_unix = self._wall() - age
        self.soundings += 1
        if self.recorder is not None:
            self.recorder.write(
                {
                    "type": "sounding",
                    "t": t_unix,
                    "mono": reading.t,
                    "depth_m": reading.depth_m,
                    "offset_m": reading.offset_m,
                    "datum": reading.datum,
                    "sentence": reading.sentence,
                    "port": reading.port,
                }
            )
        self._stamp(reading)

    def on_line(self, port: str, t_unix: float, line: bytes) -> None:
        """A raw-line listener: record the configured other sentences (MTW …) as they come."""
        if not self._sentences or self.recorder is None or len(line) < 7:
            return
        name = line[3:6].decode("ascii", "replace")
        if name not in self._sentences:
            return
        self.recorder.write(
            {
                "type": "sentence",
                "t": t_unix,
                "mono": self._clock(),
                "port": port,
                "sentence": name,
                "line": line.decode("ascii", "replace").strip(),
            }
        )

    def _depth_below_surface(self, r: Depth) -> float:
        if r.datum == "surface":
            return r.depth_m
        return r.depth_m + (r.offset_m if r.offset_m > 0 else self.cfg.draft_m)

    def _stamp(self, reading: Depth) -> None:
        cov = self.coverage
        if cov is None:
            return
        snap = self._snapshot()
        now = self._clock()
        if snap is None or not geo.valid_lat_lon(snap.lat, snap.lon):
            cov.break_track()
            return
        if snap.position_t and now - snap.position_t > self.cfg.max_fix_gap_s:
            cov.break_track()
            return
        d = self._depth_below_surface(reading)
        c = self.cfg
        raw_ok = (
            math.isfinite(reading.depth_m) and c.min_range_m <= reading.depth_m <= c.max_range_m
        )
        sog = snap.sog_m_s
        turning = False
        if self._last_heading is not None:
            t0, h0 = self._last_heading
            if now - t0 > 0.05:
                rate = math.degrees(abs(geo.wrap_pi(snap.heading_rad - h0))) / (now - t0)
                turning = rate > c.max_yaw_rate_deg_s
        self._last_heading = (now, snap.heading_rad)
        if not (raw_ok and d > 0 and c.min_speed_m_s <= sog <= c.max_speed_m_s and not turning):
            cov.break_track()
            return
        self.accepted += 1
        self.last_depth_m = d
        self.min_depth_m = min(self.min_depth_m, d)
        self.max_depth_m = max(self.max_depth_m, d)
        self._depth_bins[math.floor(d / DEPTH_BIN_M)] += 1
        n, e = cov.origin.to_ned(snap.lat, snap.lon)
        cov.add(n, e, d * self._tan_half, now)

    # -- the mission -----------------------------------------------------------------------

    async def begin(
        self, mission: Mission, mission_id: str, *, refly: bool = False, water: Any = None
    ) -> None:
        """A survey mission starts: the corridor of its route (laid in a thread: a large
        survey's takes a second); with `refly`, its end re-flies the holidays, on `water`
        (shapely, local east/north metres around the mission's origin) where it is given."""
        self.coverage = None
        self.water = water
        self.mission_id = mission_id
        self._mission = mission
        self._refly_wanted = refly
        self._refly = None
        if refly:
            mission.on_end = self.refly_waypoints
        pts = np.array([mission.origin.to_ned(w.lat, w.lon) for w in mission.waypoints])
        cov = await asyncio.to_thread(
            LiveCoverage.for_route, mission.origin, pts, self.cfg.coverage_cell_m
        )
        if self._mission is not mission:
            return  # another mission began meanwhile
        self.coverage = cov
        log.info(
            "survey: live coverage of mission %s, lanes %.1f m apart, %s",
            mission_id,
            self.coverage.spacing_m,
            "re-fly at the end" if refly else "no re-fly",
        )

    def refly_waypoints(self) -> list[tuple[float, float]] | None:
        """The re-fly planned while the last leg flew (quick: called from the loop's tick)."""
        if self._refly is None:
            log.warning("survey: no re-fly plan was ready at the mission's end")
            return None
        log.info("survey: re-flying the holidays, %d waypoints", len(self._refly))
        return self._refly

    def _footprint_now_m(self) -> float:
        """The footprint's radius at the latest depth (what the boat is sweeping now)."""
        return 0.0 if self.last_depth_m is None else self.last_depth_m * self._tan_half

    def plan_refly(self) -> list[tuple[float, float]]:
        """Waypoints that re-fly the corridor's holidays now (slow: run it in a thread)."""
        cov = self.coverage
        if cov is None or cov.corridor is None:
            self.unreachable, self.unreachable_m2 = 0, 0.0  # this plan's: none left out
            return []
        m = self._mission
        leg = m.active_leg if m is not None and not m.finished else None
        snap = self._snapshot()
        here: tuple[float, float] | None = None
        boat_heading: float | None = None  # radians from east, anticlockwise (local e, n)
        if snap is not None and geo.valid_lat_lon(snap.lat, snap.lon):
            n, e = cov.origin.to_ned(snap.lat, snap.lon)
            here = (e, n)
            boat_heading = math.pi / 2.0 - snap.heading_rad
        polys = cov.holiday_polygons(
            self.cfg.min_holiday_m2, leg, None if here is None else (here[1], here[0]),
            self._footprint_now_m() + cov.cell,
        )  # fmt: skip
        if not polys:
            self.unreachable, self.unreachable_m2 = 0, 0.0
            return []
        depth = self.refly_depth_m()
        r = max(float(radius_m(depth, self.cfg.beam_deg)), cov.cell)
        # Where the boat may go: the water less the margin, where the boat has it (else the
        # corridor, the route's own lanes, which reach its margin from the shore: not the
        # water, so the track is not judged on it).
        keep = cov.corridor
        if self.water is not None:
            keep = shapely.make_valid(self.water.buffer(-self.shore_margin_m))
        safe = shapely.make_valid(cov.corridor.intersection(keep))
        tight = shapely.make_valid(safe.buffer(-self.turn_radius_m))
        transits = Transits(safe, radius=self.turn_radius_m)
        lanes = LaneParams(turn_radius_m=self.turn_radius_m)
        bare = LaneParams(turn_radius_m=self.turn_radius_m, margin_pass=False)
        # The re-fly is flown on from the mission's last waypoint, along its last leg.
        start, start_heading = here, boat_heading
        if m is not None and cov.legs_ne is not None and len(cov.legs_ne) >= 2:
            (pn, pe), (ln, le) = cov.legs_ne[-2], cov.legs_ne[-1]
            start = (float(le), float(ln))
            if math.hypot(ln - pn, le - pe) > 1e-6:
                start_heading = math.atan2(ln - pn, le - pe)
        self._start_water = self._end_turn_water(start, start_heading)
        route = Route()
        if start is not None:
            # From there on the water (a transit around the island, not across it).
            route.add("transit", [start])
            here = start
        flown = 0
        pieces = [t for p in polys for t in tiles(p, lanes.tile_m)]
        left, left_m2 = 0, 0.0  # published once the plan is whole, not tile by tile
        while pieces:
            if here is not None:
                hx, hy = here
                pieces.sort(key=lambda g: g.distance(shapely.geometry.Point(hx, hy)))
            poly = pieces.pop(0)
            h0 = heading_out(route) if flown else start_heading
            trial: Route | None = None
            # Without its pass along the margin where that does not fit, then shortened: its
            # lanes end a turning radius further in.
            for water, how in ((safe, lanes), (safe, bare), (tight, bare)):
                sub = holiday_route(poly, water, r, how, here, transits, h0)
                if sub is None or not sub.pieces:
                    continue
                cand = Route()
                cand.extend(route)
                xy = None
                if not flown and start is not None and start_heading is not None:
                    # Off the mission's end, heading along its last leg.
                    xy = transits.flyable(start, start_heading, sub.start, heading_in(sub))
                if xy is not None:
                    cand.add("transit", xy)
                elif cand.pieces:
                    join(cand, sub.start, transits, heading_in(sub))
                cand.extend(sub)
                if self.water is None or self._fits(cand, start, start_heading, keep):
                    trial = cand
                    break
            if trial is None:
                # A tile whose lanes, joins or turns leave the water is not flown.
                left += 1
                left_m2 += float(poly.area)
                log.warning(
                    "survey: a holiday of %.0f m² near (%.0f, %.0f) m cannot be re-flown on "
                    "the water at a %.1f m margin: left unreachable",
                    poly.area, poly.centroid.x, poly.centroid.y, self.shore_margin_m,
                )  # fmt: skip
                continue
            route = trial
            here = route.end
            flown += 1
        self.unreachable, self.unreachable_m2 = left, left_m2
        if not flown:
            return []
        return [cov.origin.to_geodetic(float(y), float(x)) for x, y in route.waypoints()]

    def refly_depth_m(self) -> float:
        """The depth the re-fly's lanes are laid for: REFLY_DEPTH_QUANTILE of the accepted
        soundings (the lower edge of its bin), 1 m before any."""
        total = sum(self._depth_bins.values())
        if not total:
            return 1.0
        want = REFLY_DEPTH_QUANTILE * total
        seen = 0
        for b in sorted(self._depth_bins):
            seen += self._depth_bins[b]
            if seen >= want:
                return max(b * DEPTH_BIN_M, DEPTH_BIN_M)
        return self.max_depth_m  # not reached: the counts add up to the total

    def _end_turn_water(self, start: tuple[float, float] | None, heading: float | None) -> Any:
        """The water the turn off the mission's end may use: the water grown by as far as
        the better way round (a left or a right turn back) leaves it, the boat overshooting."""
        if self.water is None or start is None or heading is None:
            return None
        worst = []
        for side in (1.0, -1.0):
            h = heading + side * math.radians(150.0)
            aim = (start[0] + 30.0 * math.cos(h), start[1] + 30.0 * math.sin(h))
            flown = flown_track(
                np.array([start, aim]), self.turn_radius_m, 0.0, heading, self.overshoot_m
            )
            if flown is None:
                continue
            pts = shapely.points(flown[0][:, 0], flown[0][:, 1])
            worst.append(float(shapely.distance(self.water, pts).max()))
        if not worst or min(worst) <= 0.0:
            return self.water
        return self.water.buffer(min(worst) + 0.25)

    def _fits(
        self,
        route: Route,
        start: tuple[float, float] | None,
        start_heading: float | None,
        keep: Any,
    ) -> bool:
        """Whether the re-fly's waypoints, flown on from `start`, keep on `keep` with the
        arcs the boat swings through at its corners (`coverage.flown.path_fits`)."""
        xy = route.waypoints()
        if start is not None and len(xy) and math.dist(start, (xy[0][0], xy[0][1])) > 1e-6:
            xy = np.vstack([[start], xy])
        # The boat turns for the next waypoint once it has passed one (a leg is done abeam
        # its end, `Mission`), and only after its overshoot. The turn at `start` is the
        # mission's own end (its plan's margin): the boat makes it with or without a re-fly,
        # so it is held only to the better way round (`_end_turn_water`).
        # At the radius and wider (`flown.WIDE_TURN_FACTOR`): the hull flies an arc of R wide.
        return all(
            path_fits(
                xy,
                keep,
                self.turn_radius_m * f,
                0.0,
                start_heading,
                start_water=self._start_water,
                run_on=self.overshoot_m,
            )
            for f in (1.0, WIDE_TURN_FACTOR)
        )

    # -- publication (every publish interval, from `run`) ----------------------------------

    def _make_summary(self, holidays: Sequence[dict[str, Any]]) -> dict[str, Any]:
        cov = self.coverage
        return {
            "t": round(self._wall(), 3),
            "mission": self.mission_id,
            "soundings": self.soundings,
            "accepted": self.accepted,
            "depth_m": None if self.last_depth_m is None else round(self.last_depth_m, 2),
            "min_depth_m": round(self.min_depth_m, 2) if math.isfinite(self.min_depth_m) else None,
            "max_depth_m": round(self.max_depth_m, 2) if math.isfinite(self.max_depth_m) else None,
            "beam_deg": self.cfg.beam_deg,
            "covered": None if cov is None else round(cov.fraction(), 4),
            "lane_spacing_m": None if cov is None else round(cov.spacing_m, 2),
            "holidays_behind": len(holidays),
            "holidays_m2": round(sum(h["area_m2"] for h in holidays), 1),
            "holidays": [
                {k: h[k] for k in ("lat", "lon", "area_m2")} for h in holidays[:HOLIDAYS_LISTED]
            ],
            "refly": self._refly_wanted,
            "refly_waypoints": None if self._refly is None else len(self._refly),
            # Holiday tiles the last re-fly plan left out: no route to them keeps the water.
            "refly_unreachable": self.unreachable,
            "refly_unreachable_m2": round(self.unreachable_m2, 1),
        }

    def summary(self) -> dict[str, Any]:
        """The latest `soundings` summary (JSON-ready)."""
        return self._summary

    async def update(self) -> dict[str, Any]:
        """Recompute the holidays behind the boat (in a thread) and the summary."""
        cov = self.coverage
        holidays: list[dict[str, Any]] = []
        m = self._mission
        if cov is not None:
            leg = m.active_leg if m is not None else None
            if m is not None and m.finished:
                leg = None  # all of it is behind
            holidays = await asyncio.to_thread(cov.holidays, leg, self.cfg.min_holiday_m2)
            # Through the survey's last tenth the re-fly is planned again at every update (the
            # latest wins), so the plan at the end is at most one interval old.
            n = len(m.legs) - m.appended_legs if m is not None else 0
            if (
                self._refly_wanted
                and m is not None
                and m.appended_legs == 0
                and leg is not None
                and leg >= min(n - 1, 0.9 * n)
                and (self._refly_task is None or self._refly_task.done())
            ):
                self._refly_task = asyncio.create_task(self._plan_refly_task())
        self._summary = self._make_summary(holidays)
        return self._summary

    async def _plan_refly_task(self) -> None:
        try:
            self._refly = await asyncio.to_thread(self.plan_refly)
        except Exception:
            log.exception("survey: the re-fly plan failed; the mission ends without it")
            self._refly = []

    async def run(self, publish: Callable[[dict[str, Any]], None] | None = None) -> None:
        """Every publish interval: update, and hand the summary on."""
        while True:
            await asyncio.sleep(self.cfg.publish_interval_s)
            try:
                s = await self.update()
            except Exception:
                log.exception("survey: the coverage update failed")
                continue
            if publish is not None:
                publish(s)
