"""Missions: every refusal code, leg switching, and the life cycle."""

from __future__ import annotations

import itertools
import json
import math

import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from companiond import geo
from companiond.control.mission import (
    Mission,
    MissionError,
    MissionState,
    Waypoint,
)

LAT, LON = 47.0, 8.0
ORIGIN = geo.Origin(LAT, LON)


def wp(n: float, e: float) -> tuple[float, float]:
    """A waypoint n metres north and e metres east of the origin."""
    return ORIGIN.to_geodetic(n, e)


SQUARE = [wp(0, 0), wp(100, 0), wp(100, 100), wp(0, 100)]


def build(waypoints: object = SQUARE, **kw: object) -> Mission:
    args: dict[str, object] = {"speed_m_s": 3.0, "max_waypoints": 10} | kw
    return Mission.from_waypoints(waypoints, **args)  # type: ignore[arg-type]


def code_of(waypoints: object = SQUARE, **kw: object) -> str:
    with pytest.raises(MissionError) as info:
        build(waypoints, **kw)
    assert info.value.message
    assert info.value.as_dict()["code"] == info.value.code
    return info.value.code


def test_a_good_mission_has_legs_in_local_ned() -> None:
    m = build()
    assert len(m.legs) == 3
    assert m.origin == ORIGIN  # defaults to the first waypoint
    leg = m.legs[1]
    assert (leg.a_n, leg.a_e, leg.b_n, leg.b_e) == pytest.approx((100, 0, 100, 100), abs=1e-6)
    assert leg.length == pytest.approx(100.0)
    assert m.waypoints[0] == Waypoint(*SQUARE[0])
    assert m.state is MissionState.IDLE
    assert m.active_leg is None
    # Waypoint objects work as well as tuples, and a given origin is kept.
    other = geo.Origin(LAT - 0.001, LON)
    m2 = build([Waypoint(*w) for w in SQUARE], origin=other)
    assert m2.origin == other
    assert m2.legs[0].a_n == pytest.approx(111.2, abs=0.5)


@pytest.mark.parametrize(
    ("waypoints", "kw", "code"),
    [
        ([wp(0, 0)], {}, "too_few_waypoints"),
        ([], {}, "too_few_waypoints"),
        ([wp(0, 0), (math.nan, LON)], {}, "invalid_coordinate"),
        ([wp(0, 0), (LAT, math.inf)], {}, "invalid_coordinate"),
        ([wp(0, 0), (91.0, LON)], {}, "invalid_coordinate"),
        ([wp(0, 0), (LAT, -180.5)], {}, "invalid_coordinate"),
        ([wp(0, 0), ("47", "x")], {}, "invalid_coordinate"),
        ([wp(0, 0), (LAT, LON, 3.0)], {}, "invalid_coordinate"),
        ([wp(0, 0), wp(50, 0), wp(50, 0.2)], {}, "zero_length_leg"),
        ([wp(0, 0), wp(0, 0)], {}, "zero_length_leg"),
        ([wp(0, 0), wp(0, 5)], {"min_leg_m": 10.0}, "zero_length_leg"),
        ([wp(i * 10, 0) for i in range(11)], {}, "too_many_waypoints"),
        (SQUARE, {"speed_m_s": 0.0}, "invalid_speed"),
        (SQUARE, {"speed_m_s": -1.0}, "invalid_speed"),
        (SQUARE, {"speed_m_s": math.nan}, "invalid_speed"),
        (SQUARE, {"speed_m_s": math.inf}, "invalid_speed"),
        (SQUARE, {"speed_m_s": "3"}, "invalid_speed"),
    ],
)
def test_each_refusal_has_its_code(waypoints: object, kw: dict[str, object], code: str) -> None:
    assert code_of(waypoints, **kw) == code


FENCE = [wp(-10, -10), wp(110, -10), wp(110, 110), wp(-10, 110)]
# A U-shaped fence: the notch between its arms (east 40..60, north 30..120) is outside.
U_FENCE = [
    wp(-10, -10),
    wp(-10, 110),
    wp(120, 110),
    wp(120, 60),
    wp(30, 60),
    wp(30, 40),
    wp(120, 40),
    wp(120, -10),
]


def test_geofence_keeps_waypoints_and_legs_inside() -> None:
    assert len(build(geofence=FENCE).legs) == 3
    assert code_of([*SQUARE, wp(200, 0)], geofence=FENCE, max_waypoints=10) == "outside_geofence"
    # Both ends inside the U, but the leg crosses the notch.
    assert code_of([wp(100, 0), wp(100, 100)], geofence=U_FENCE) == "outside_geofence"
    assert len(build([wp(0, 0), wp(100, 0)], geofence=U_FENCE).legs) == 1


def test_a_bad_geofence_is_refused() -> None:
    bow_tie = [wp(0, 0), wp(100, 100), wp(100, 0), wp(0, 100)]
    assert code_of(geofence=bow_tie) == "invalid_geofence"
    assert code_of(geofence=[wp(0, 0), wp(1, 1)]) == "invalid_geofence"
    assert code_of(geofence=[wp(0, 0), (math.nan, LON), wp(1, 1)]) == "invalid_geofence"


def test_leg_switches_at_the_acceptance_radius() -> None:
    m = build(acceptance_radius_m=3.0)
    m.start()
    assert m.state is MissionState.RUNNING
    assert m.active_leg == 0
    p = m.update(50.0, 1.0)
    assert p.leg == 0
    assert not p.leg_changed
    assert p.progress == pytest.approx(0.5)
    assert p.xte_m == pytest.approx(1.0, abs=1e-6)
    assert p.distance_to_end_m == pytest.approx(math.hypot(50, 1), abs=1e-6)
    assert not p.final_leg
    p = m.update(97.5, 1.0)  # 2.7 m from B
    assert p.leg_changed
    assert p.leg == 1
    assert m.active_leg == 1
    assert (p.a_n, p.a_e, p.b_n, p.b_e) == pytest.approx((100, 0, 100, 100), abs=1e-6)
    # Leg 1 runs east: a boat 2.5 m south of it is to its right.
    assert p.xte_m == pytest.approx(2.5, abs=1e-6)
    assert not m.update(99.0, 5.0).leg_changed


def test_leg_switches_when_the_boat_passes_the_end() -> None:
    m = build(acceptance_radius_m=3.0)
    m.start()
    p = m.update(101.0, -8.0)  # wide of B, but past it along the leg
    assert p.leg_changed
    assert p.leg == 1


def test_several_legs_in_one_update_and_done_at_the_end() -> None:
    m = build(acceptance_radius_m=3.0)
    m.start()
    p = m.update(101.0, 101.0)  # past the ends of legs 0 and 1 at once
    assert p.leg == 2
    assert p.final_leg
    p = m.update(1.0, 100.5)
    assert p.leg_changed
    assert m.state is MissionState.DONE
    assert p.state is MissionState.DONE
    assert m.active_leg is None
    assert m.finished
    assert not m.update(0.0, 100.0).leg_changed


def test_paused_missions_do_not_switch_legs() -> None:
    m = build()
    m.start()
    m.pause()
    assert m.state is MissionState.PAUSED
    assert m.active_leg == 0
    p = m.update(100.0, 0.0)
    assert not p.leg_changed
    assert p.leg == 0
    m.resume()
    assert m.update(100.0, 0.0).leg_changed


def test_transitions() -> None:
    m = build()
    for illegal in (m.pause, m.resume):
        with pytest.raises(MissionError) as info:
            illegal()
        assert info.value.code == "invalid_state"
    m.start()
    with pytest.raises(MissionError, match="invalid_state"):
        m.start()
    with pytest.raises(MissionError, match="invalid_state"):
        m.resume()
    m.pause()
    with pytest.raises(MissionError, match="invalid_state"):
        m.pause()
    m.resume()
    m.abort()
    assert m.state is MissionState.ABORTED
    assert m.finished
    for illegal in (m.start, m.pause, m.resume, m.abort):
        with pytest.raises(MissionError, match="invalid_state"):
            illegal()
    idle = build()
    idle.abort()
    assert idle.state is MissionState.ABORTED


def test_update_refuses_non_finite_positions() -> None:
    m = build()
    m.start()
    with pytest.raises(ValueError, match="non-finite"):
        m.update(math.nan, 0.0)


def test_as_dict_is_json() -> None:
    m = build()
    assert m.as_dict()["progress"] is None
    m.start()
    m.update(25.0, -1.0)
    d = json.loads(json.dumps(m.as_dict()))
    assert d["state"] == "running"
    assert d["leg"] == 0
    assert d["n_legs"] == 3
    assert d["progress"] == pytest.approx(0.25)
    assert d["xte_m"] == pytest.approx(-1.0, abs=1e-6)
    assert d["waypoints"][1] == {"lat": SQUARE[1][0], "lon": SQUARE[1][1]}


@given(st.lists(st.tuples(st.floats(-500, 500), st.floats(-500, 500)), min_size=2, max_size=8))
def test_any_polyline_is_either_refused_with_a_code_or_flyable(
    points: list[tuple[float, float]],
) -> None:
    lengths = [math.dist(p, q) for p, q in itertools.pairwise(points)]
    # Away from the 0.5 m minimum, where the lat/lon round trip could tip either way.
    assume(not 0.49 < min(lengths) < 0.51)
    if min(lengths) < 0.5:
        with pytest.raises(MissionError, match="zero_length_leg"):
            build([wp(n, e) for n, e in points], origin=ORIGIN)
        return
    m = build([wp(n, e) for n, e in points], origin=ORIGIN)
    m.start()
    # Flying through every waypoint in order finishes the mission.
    for n, e in points[1:]:
        m.update(n, e)
    assert m.state is MissionState.DONE


def test_advance_leg_ends_the_active_leg_on_request() -> None:
    m = build()
    with pytest.raises(MissionError, match="invalid_state"):
        m.advance_leg()
    m.start()
    m.update(90.0, 5.0)
    m.advance_leg()  # e.g. the corner was cut by turn anticipation
    assert m.active_leg == 1
    p = m.update(99.0, 10.0)
    assert p.leg == 1
    assert p.leg_changed
    assert not m.update(99.0, 12.0).leg_changed
    m.advance_leg()
    m.advance_leg()
    assert m.state is MissionState.DONE
    assert m.update(0.0, 100.0).leg_changed


def test_leg_speeds_follow_the_active_leg() -> None:
    m = build()
    m.set_leg_speeds([2.0, 4.0, 1.5])
    assert m.as_dict()["leg_speeds_m_s"] == [2.0, 4.0, 1.5]
    m.start()
    assert m.speed_m_s == 2.0
    m.update(*ORIGIN.to_ned(*wp(100, 0)))  # at the end of leg 0
    assert m.active_leg == 1
    assert m.speed_m_s == 4.0
    m.advance_leg()
    assert m.speed_m_s == 1.5
    m.advance_leg()
    assert m.state is MissionState.DONE
    assert m.speed_m_s == 1.5  # the last leg's, once done
    assert build().speed_m_s == 3.0  # without leg speeds: the mission's


@pytest.mark.parametrize(
    ("speeds", "code"),
    [([2.0, 4.0], "invalid_speed"), ([2.0, 0.0, 1.0], "invalid_speed"),
     ([2.0, math.nan, 1.0], "invalid_speed"), ([2.0, True, 1.0], "invalid_speed")],
)  # fmt: skip
def test_bad_leg_speeds_are_refused(speeds: list[float], code: str) -> None:
    with pytest.raises(MissionError) as info:
        build().set_leg_speeds(speeds)
    assert info.value.code == code
    started = build()
    started.start()
    with pytest.raises(MissionError) as late:
        started.set_leg_speeds([1.0, 1.0, 1.0])
    assert late.value.code == "invalid_state"


def test_a_leg_passed_far_off_is_not_done_but_one_passed_close_by_is() -> None:
    m = build(acceptance_radius_m=3.0, pass_distance_m=10.0)
    m.start()
    # 52 m wide of B and past it along the leg: not reached, so still leg 0.
    p = m.update(105.0, -52.0)
    assert not p.leg_changed
    assert p.leg == 0
    # Passed 8 m from B: done.
    p = m.update(101.0, -8.0)
    assert p.leg_changed
    assert p.leg == 1


def test_a_leg_behind_the_boat_at_the_start_is_flown_not_skipped() -> None:
    m = build(acceptance_radius_m=3.0, pass_distance_m=10.0)
    m.start()
    # The boat starts beyond leg 0's end, far east of it.
    assert m.update(150.0, 60.0).leg == 0
    assert m.state is MissionState.RUNNING


def test_advance_leg_still_ends_a_leg_passed_far_off() -> None:
    # The loop's corner rounding ends a leg itself, whatever the distance to its end.
    m = build(acceptance_radius_m=3.0, pass_distance_m=10.0)
    m.start()
    m.update(80.0, -30.0)
    m.advance_leg()
    p = m.update(90.0, 20.0)
    assert p.leg_changed
    assert p.leg == 1


def _loop(radius: float = 10.0, step_deg: float = 12.0) -> list[tuple[float, float]]:
    """A circle of short legs (about 2 m), counter-clockwise from due east of its centre."""
    angles = [math.radians(a) for a in range(0, 361, int(step_deg))]
    return [wp(radius * math.sin(a), radius * math.cos(a)) for a in angles]


def test_legs_passed_off_the_line_while_paused_are_flown_after_the_resume() -> None:
    # A boat paused on a tight loop braked round it and came to rest 4 m inside it, past
    # three legs' ends: after the resume those legs are not done (it never swept them).
    m = build(_loop(), acceptance_radius_m=1.0, pass_distance_m=10.0, max_waypoints=40)

    def at(radius: float, deg: float) -> tuple[float, float]:
        r = math.radians(deg)
        return m.origin.to_ned(*wp(radius * math.sin(r), radius * math.cos(r)))

    m.start()
    for a in (0.0, 6.0, 14.0):
        m.update(*at(10.0, a))
    leg = m.active_leg
    assert leg == 1
    m.pause()
    rest = at(6.0, 12.0 * (leg + 3))
    m.update(*rest)
    m.resume()
    p = m.update(*rest)
    assert p.leg == leg
    assert not p.leg_changed
    # Back on the loop at its leg, the legs switch as before.
    m.update(*at(10.0, 12.0 * leg + 6.0))
    p = m.update(*at(10.0, 12.0 * leg + 14.0))
    assert p.leg == leg + 1


def test_legs_passed_on_the_line_while_paused_are_done_after_the_resume() -> None:
    # On a straight line of short legs the boat braked 5 m on along it: those are flown.
    line = [wp(2.0 * i, 0.0) for i in range(10)]
    m = build(line, acceptance_radius_m=1.0, pass_distance_m=10.0, max_waypoints=20)
    m.start()
    m.update(0.5, 0.0)
    m.pause()
    m.update(5.0, 0.2)
    m.resume()
    p = m.update(5.0, 0.2)
    assert p.leg_changed
    assert p.leg == 2  # the leg from 4 to 6 m, the boat on it


def test_the_pass_distance_is_never_below_the_acceptance_radius() -> None:
    assert build(acceptance_radius_m=5.0, pass_distance_m=1.0).pass_distance_m == 5.0


@pytest.mark.parametrize(
    ("waypoints", "limits", "code", "words"),
    [
        ([wp(0, 0), wp(6000, 0)], {"max_leg_m": 5000.0}, "leg_too_long", "leg 0"),
        (
            [wp(0, 0), wp(3000, 0), wp(0, 0), wp(3000, 0)],
            {"max_leg_m": 5000.0, "max_total_m": 8000.0},
            "mission_too_long",
            "9.000 km",
        ),
        # 10 000 km: refused with a code, not an error after arming.
        ([(0.0, 0.0), (89.0, 0.0)], {"max_leg_m": 5000.0}, "leg_too_long", "mission.max_leg_m"),
    ],
)
def test_legs_and_missions_longer_than_configured_are_refused(
    waypoints: list[tuple[float, float]], limits: dict[str, float], code: str, words: str
) -> None:
    with pytest.raises(MissionError) as info:
        build(waypoints, **limits)
    assert info.value.code == code
    assert words in info.value.message


def test_start_distance_is_from_the_boat_to_the_first_waypoint() -> None:
    m = build()
    assert m.start_distance_m(0.0, 0.0) == pytest.approx(0.0)
    assert m.start_distance_m(-300.0, 400.0) == pytest.approx(500.0)


def test_a_turn_tighter_than_the_boat_is_refused_when_asked() -> None:
    # A hairpin 10 m out and back, and a right angle between 4 m legs (an arc of 2 m).
    hairpin = [wp(0, 0), wp(10, 0), wp(0, 0)]
    square = [wp(0, 0), wp(4, 0), wp(4, 4)]
    assert build(hairpin).legs  # off by default: the daemon slows for it
    for pts, radius in ((hairpin, 0.0), (square, 2.0)):
        with pytest.raises(MissionError) as info:
            build(pts, min_turn_radius_m=6.0)
        assert info.value.code == "turn_too_tight"
        assert "waypoint 1" in info.value.message
        assert f"radius of {radius:.2f} m" in info.value.message
    assert build(square, min_turn_radius_m=1.95).legs  # 2 m, less the lat/lon round trip


def test_a_survey_planned_at_the_radius_passes_the_turn_check() -> None:
    from companiond.analysis.demo import DEFAULT_ORIGIN, MARGIN_M, QUICK_POND, pond_water
    from companiond.coverage.export import boat_lat_lon
    from companiond.coverage.plan import plan_lake

    plan = plan_lake(
        pond_water(QUICK_POND),
        spacing=QUICK_POND.spacing_m,
        margin=MARGIN_M,
        turn_radius=6.0,
        starts=[DEFAULT_ORIGIN],
    )
    wps = boat_lat_lon(plan, 0)
    assert Mission.from_waypoints(wps, speed_m_s=3.0, max_waypoints=500, min_turn_radius_m=5.4)
    with pytest.raises(MissionError, match="turn_too_tight"):
        Mission.from_waypoints(wps, speed_m_s=3.0, max_waypoints=500, min_turn_radius_m=8.0)
