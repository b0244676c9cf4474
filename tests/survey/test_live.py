"""Live coverage on the boat: soundings recorded, the swept corridor, holidays, the re-fly."""

from __future__ import annotations

import asyncio
import math
from typing import Any

import numpy as np
import pytest
import shapely

from companiond import geo
from companiond.config import SurveyConfig
from companiond.control.mission import Mission, MissionState
from companiond.sensors.readings import Depth
from companiond.state import VehicleState
from companiond.survey.live import LiveCoverage, LiveSurvey, lane_spacing_m

ORIGIN = geo.Origin(34.05, -81.21)


class Sink:
    def __init__(self) -> None:
        self.records: list[dict[str, Any]] = []

    def write(self, record: Any) -> None:
        self.records.append(dict(record))


class Boat:
    """A boat whose snapshot the test moves along a route."""

    def __init__(self) -> None:
        self.t = 100.0
        self.n = 0.0
        self.e = 0.0
        self.psi = 0.0
        self.speed = 2.0

    def snapshot(self) -> VehicleState:
        lat, lon = ORIGIN.to_geodetic(self.n, self.e)
        vn, ve = geo.vector_from_bearing(self.speed, self.psi)
        return VehicleState(
            t=self.t, lat=lat, lon=lon, v_north_m_s=vn, v_east_m_s=ve, heading_rad=self.psi,
            flight_mode="OFFBOARD", armed=True, position_t=self.t,
        )  # fmt: skip


def lanes(n_lanes: int, length: float, spacing: float) -> list[tuple[float, float]]:
    """A boustrophedon of north-going lanes (NED)."""
    pts: list[tuple[float, float]] = []
    for k in range(n_lanes):
        a, b = (0.0, length) if k % 2 == 0 else (length, 0.0)
        pts += [(a, k * spacing), (b, k * spacing)]
    return pts


def mission_of(pts: list[tuple[float, float]]) -> Mission:
    wps = [ORIGIN.to_geodetic(n, e) for n, e in pts]
    return Mission.from_waypoints(wps, speed_m_s=2.0, max_waypoints=500, origin=ORIGIN)


def fly(survey: LiveSurvey, boat: Boat, pts: list[tuple[float, float]], *, upto: float = 1.0,
        depth: float = 4.7, skip: tuple[float, float] | None = None,
        mission: Mission | None = None) -> None:  # fmt: skip
    """Move the boat along the points at its speed, a 10 Hz sounding each 0.1 s."""
    xy = np.asarray(pts)
    seg = np.hypot(*np.diff(xy, axis=0).T)
    total = seg.sum() * upto
    s = 0.0
    while s < total:
        k = min(int(np.searchsorted(np.cumsum(seg), s, side="right")), len(seg) - 1)
        f = (s - seg[:k].sum()) / seg[k]
        boat.n, boat.e = xy[k] + f * (xy[k + 1] - xy[k])
        d = xy[k + 1] - xy[k]
        boat.psi = math.atan2(d[1], d[0])
        boat.t += 0.1
        if mission is not None and mission.state is MissionState.RUNNING:
            mission.update(boat.n, boat.e)
        if skip is None or not (skip[0] <= s <= skip[1]):
            survey.on_reading(Depth(depth, boat.t, "sonar", 0.3, sentence="DPT"))
        s += boat.speed * 0.1


def make(cfg: SurveyConfig | None = None) -> tuple[LiveSurvey, Boat, Sink]:
    boat = Boat()
    sink = Sink()
    survey = LiveSurvey(cfg or SurveyConfig(), boat.snapshot, clock=lambda: boat.t,
                        wall=lambda: 1.8e9 + boat.t)  # fmt: skip
    survey.recorder = sink
    return survey, boat, sink


def test_lane_spacing_is_read_off_the_route() -> None:
    assert lane_spacing_m(np.asarray(lanes(6, 40.0, 2.0))) == pytest.approx(2.0)
    assert lane_spacing_m(np.asarray([(0.0, 0.0), (10.0, 0.0)])) == 10.0


def test_every_reading_is_recorded_and_sweeps_the_corridor() -> None:
    survey, boat, sink = make()
    pts = lanes(6, 40.0, 2.0)
    m = mission_of(pts)
    m.start()
    asyncio.run(survey.begin(m, "m1"))
    fly(survey, boat, pts)
    rec = [r for r in sink.records if r["type"] == "sounding"]
    assert len(rec) == survey.soundings > 500
    assert rec[0]["depth_m"] == 4.7
    assert rec[0]["offset_m"] == 0.3
    assert rec[0]["sentence"] == "DPT"
    assert rec[0]["t"] == pytest.approx(1.8e9 + rec[0]["mono"])
    cov = survey.coverage
    assert cov is not None
    # 5 m deep, a 25° beam: 2.2 m wide on 2 m lanes covers the corridor but its corners.
    assert cov.fraction() > 0.9


def test_a_gap_in_the_soundings_is_a_holiday_behind_the_boat() -> None:
    survey, boat, _ = make(SurveyConfig(min_holiday_m2=2.0))
    pts = lanes(6, 40.0, 2.0)
    m = mission_of(pts)
    m.start()
    asyncio.run(survey.begin(m, "m1"))
    # The sonar drops out for 10 m of the second lane (40 m + 15-25 m along the route).
    fly(survey, boat, pts, skip=(55.0, 65.0), upto=0.6, mission=m)
    cov = survey.coverage
    assert cov is not None
    holes = cov.holidays(None, 2.0)
    assert holes
    assert holes[0]["area_m2"] > 5.0
    n, _ = ORIGIN.to_ned(holes[0]["lat"], holes[0]["lon"])
    assert 12.0 < n < 28.0  # on the second lane, flown south from 40 m
    assert cov.holidays(1, 2.0) == []  # not behind the boat on the first lane
    assert m.active_leg is not None
    assert m.active_leg >= 3
    summary = asyncio.run(survey.update())
    assert summary["holidays_behind"] >= 1
    assert summary["covered"] < 0.95
    assert summary["soundings"] == survey.soundings
    assert summary["mission"] == "m1"


def test_bad_readings_and_a_lost_fix_sweep_nothing() -> None:
    survey, boat, _ = make()
    pts = lanes(2, 20.0, 2.0)
    m = mission_of(pts)
    m.start()
    asyncio.run(survey.begin(m, "m1"))
    for depth in (0.0, math.nan, 150.0):
        survey.on_reading(Depth(depth, boat.t, "sonar", 0.3, sentence="DPT"))
    boat.speed = 0.0
    survey.on_reading(Depth(4.0, boat.t, "sonar", 0.3, sentence="DPT"))  # stopped: speed flag
    boat.speed = 2.0
    cov = survey.coverage
    assert cov is not None
    assert not cov.swept.any()
    assert survey.soundings == 4
    assert survey.accepted == 0
    survey._snapshot = lambda: None  # the vehicle gives no position
    survey.on_reading(Depth(4.0, boat.t, "sonar", 0.3, sentence="DPT"))
    assert not cov.swept.any()


def test_other_configured_sentences_are_recorded() -> None:
    survey, _, sink = make(SurveyConfig(sentences=["MTW"]))
    survey.on_line("sonar", 1.8e9, b"$YXMTW,17.5,C*10\r\n")
    survey.on_line("sonar", 1.8e9, b"$YXXDR,C,17.5,C,T*00\r\n")  # not asked for
    (rec,) = sink.records
    assert rec["type"] == "sentence"
    assert rec["sentence"] == "MTW"
    assert rec["line"] == "$YXMTW,17.5,C*10"


def test_the_refly_is_flown_on_at_the_missions_end() -> None:
    survey, boat, _ = make(SurveyConfig(min_holiday_m2=2.0))
    pts = lanes(6, 40.0, 2.0)
    m = mission_of(pts)
    m.start()
    asyncio.run(survey.begin(m, "m1", refly=True))
    fly(survey, boat, pts, skip=(55.0, 65.0), upto=0.97, mission=m)
    assert m.active_leg == len(m.legs) - 1

    # On the last leg the update plans the re-fly in a thread.
    async def plan() -> None:
        await survey.update()
        assert survey._refly_task is not None
        await survey._refly_task

    asyncio.run(plan())
    wps = survey._refly
    assert wps is not None
    assert len(wps) >= 2
    assert survey.summary()["refly_waypoints"] is None  # the summary before the plan came
    n_before = len(m.legs)
    # At the last leg's end the mission flies on to the re-fly instead of ending.
    last = m.legs[-1]
    m.update(last.b_n, last.b_e)
    assert m.state is MissionState.RUNNING
    assert len(m.legs) > n_before
    assert m.appended_legs == len(m.legs) - n_before
    # The re-fly passes over the holiday.
    hole = np.asarray([ORIGIN.to_ned(lat, lon) for lat, lon in wps])
    assert np.any((hole[:, 0] > 12) & (hole[:, 0] < 28) & (np.abs(hole[:, 1] - 2.0) < 2.0))
    # Once: the end of the re-fly ends the mission.
    while m.state is MissionState.RUNNING:
        m.advance_leg()
    assert m.state is MissionState.DONE


def test_no_refly_plan_at_the_end_ends_the_mission() -> None:
    m = mission_of([(0.0, 0.0), (20.0, 0.0)])
    m.start()
    survey, _, _ = make()
    asyncio.run(survey.begin(m, "m1", refly=True))
    m.advance_leg()
    assert m.state is MissionState.DONE


def test_live_coverage_grows_its_cell_for_a_huge_corridor() -> None:
    pts = np.asarray([(0.0, 0.0), (5000.0, 0.0), (5000.0, 5000.0)])
    cov = LiveCoverage.for_route(ORIGIN, pts, 1.0)
    assert cov.cell > 1.0
    assert cov.target.size <= 4_000_000


def test_mission_start_takes_refly() -> None:
    from companiond.messages import CommandError, MissionStart, parse_command

    wps = '{"waypoints": [{"lat": 34.05, "lon": -81.21}, {"lat": 34.051, "lon": -81.21}]}'
    cmd = parse_command(
        f'{{"id": "a", "command": "mission.start", "mission": {wps}, "refly": true}}'.encode()
    )
    assert isinstance(cmd, MissionStart)
    assert cmd.refly
    plain = parse_command(f'{{"id": "b", "command": "mission.start", "mission": {wps}}}'.encode())
    assert isinstance(plain, MissionStart)
    assert not plain.refly
    with pytest.raises(CommandError, match="refly"):
        parse_command(
            f'{{"id": "c", "command": "mission.start", "mission": {wps}, "refly": "yes"}}'.encode()
        )


def test_the_refly_plans_the_last_lanes_holidays_behind_the_boat() -> None:
    """The re-fly is planned while the last lane flies: a holiday already behind the boat on
    that lane is in the plan (it was not: only the legs before the active one were, and the
    last plan is made on the last long lane, so its holidays were never re-flown)."""
    survey, boat, _ = make(SurveyConfig(min_holiday_m2=2.0))
    pts = lanes(6, 40.0, 2.0)  # 250 m: the last lane flies south at e 10 from 210 m on
    m = mission_of(pts)
    m.start()
    asyncio.run(survey.begin(m, "m1", refly=True))
    # The sonar drops out 10-20 m along the last lane (n 30-20); the boat flies on to n 10.
    fly(survey, boat, pts, skip=(220.0, 230.0), upto=0.96, mission=m)
    cov = survey.coverage
    assert cov is not None
    assert m.active_leg == len(m.legs) - 1
    assert cov.holiday_polygons(2.0, m.active_leg) == []  # the legs before it: swept
    here = (boat.n, boat.e)
    (hole,) = cov.holiday_polygons(2.0, m.active_leg, here, 2.0)
    assert hole.area > 10.0
    assert 20.0 <= hole.centroid.y <= 30.0
    # Ahead of the boat, or within the margin of it, is not behind it.
    assert cov.holiday_polygons(2.0, m.active_leg, (31.0, 10.0), 2.0) == []
    wps = survey.plan_refly()
    assert wps
    ne = np.array([ORIGIN.to_ned(lat, lon) for lat, lon in wps])
    line = shapely.LineString(ne[:, ::-1])
    assert line.distance(shapely.Point(10.2, 25.0)) < 0.6  # a lane through the holiday


def test_a_holiday_against_the_shore_the_boat_cannot_turn_at_is_left_unreachable() -> None:
    """With the water given, the re-fly's legs and the turns the boat overshoots must stay on
    it less the margin: a holiday at a lane's end by the shore is not flown, and is counted."""
    pts = lanes(6, 40.0, 2.0)

    def plan(water: shapely.Polygon) -> tuple[LiveSurvey, list[tuple[float, float]]]:
        survey, boat, _ = make(SurveyConfig(min_holiday_m2=2.0))
        survey.turn_radius_m = 3.0
        m = mission_of(pts)
        m.start()
        asyncio.run(survey.begin(m, "m1", refly=True, water=water))
        # The sonar drops out at the north end of the first lane (n 34-40, e 0).
        fly(survey, boat, pts, skip=(34.0, 40.0), upto=0.96, mission=m)
        return survey, survey.plan_refly()

    roomy = shapely.box(-60.0, -60.0, 70.0, 100.0)  # local (e, n)
    survey, wps = plan(roomy)
    assert wps
    assert survey.unreachable == 0
    summary = asyncio.run(survey.update())
    assert (summary["refly_unreachable"], summary["refly_unreachable_m2"]) == (0, 0.0)
    ne = np.array([ORIGIN.to_ned(lat, lon) for lat, lon in wps])
    assert np.any((ne[:, 0] > 30.0) & (np.abs(ne[:, 1]) < 1.5))  # through the holiday
    # The shore 1.5 m past the lanes' north end: no turn there fits at a 1 m margin.
    shore = shapely.box(-60.0, -60.0, 70.0, 41.5)
    survey, wps = plan(shore)
    assert survey.unreachable >= 1
    # The `soundings` summary says so: how many tiles, and their area.
    summary = asyncio.run(survey.update())
    assert summary["refly_unreachable"] == survey.unreachable
    assert summary["refly_unreachable_m2"] == pytest.approx(survey.unreachable_m2, abs=0.05)
    assert summary["refly_unreachable_m2"] > 0.0
    ne = np.array([ORIGIN.to_ned(lat, lon) for lat, lon in wps]).reshape(-1, 2)
    assert not np.any((ne[:, 0] > 30.0) & (np.abs(ne[:, 1]) < 1.5))
    assert all(shore.buffer(-1.0).covers(shapely.Point(e, n)) for n, e in ne[1:])


def test_the_refly_lanes_follow_the_depths_sounded_not_a_spike() -> None:
    """The re-fly's lane spacing is the footprint at a low quantile of the depths sounded:
    a few spurious shallow soundings (a fish, a weed bed's echo) do not pull its lanes
    together (they did: it used the shallowest single sounding)."""

    def plan(spikes: int) -> tuple[LiveSurvey, list[tuple[float, float]]]:
        survey, boat, _ = make(SurveyConfig(min_holiday_m2=2.0))
        pts = lanes(6, 40.0, 2.0)
        m = mission_of(pts)
        m.start()
        asyncio.run(survey.begin(m, "m1", refly=True))
        fly(survey, boat, pts, skip=(220.0, 230.0), upto=0.96, mission=m)
        for _ in range(spikes):
            survey.on_reading(Depth(0.4, boat.t, "sonar", 0.3, sentence="DPT"))
        return survey, survey.plan_refly()

    clean, wps = plan(0)
    spiked, wps_spiked = plan(5)
    assert spiked.min_depth_m == pytest.approx(0.7)  # 0.4 m below the 0.3 m transducer
    assert spiked.refly_depth_m() == pytest.approx(5.0, abs=0.011)  # 4.7 m + 0.3 m
    assert clean.refly_depth_m() == pytest.approx(spiked.refly_depth_m())
    assert wps
    assert wps_spiked == wps


def test_the_refly_depth_is_a_low_quantile_of_the_soundings() -> None:
    survey, boat, _ = make()
    assert survey.refly_depth_m() == 1.0  # nothing sounded yet
    pts = lanes(2, 40.0, 2.0)
    m = mission_of(pts)
    m.start()
    asyncio.run(survey.begin(m, "m1"))
    depths = iter(np.linspace(2.0, 12.0, 10_000))
    xy = np.asarray(pts)
    for k in range(400):
        boat.n, boat.e = xy[0] + (xy[1] - xy[0]) * k / 400
        boat.t += 0.1
        for _ in range(3):
            survey.on_reading(Depth(float(next(depths)), boat.t, "sonar", 0.0, sentence="DPT"))
    # 1200 depths evenly from 2.0 m to ~3.2 m (and the draft): the 10 % one, not the least.
    assert survey.accepted == 1200
    lo, hi = survey.min_depth_m, survey.max_depth_m
    assert survey.refly_depth_m() == pytest.approx(lo + 0.1 * (hi - lo), abs=0.011)
