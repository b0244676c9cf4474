"""QGroundControl plans: real ones (tests/data/plans, sources in tests/data/README.md) and
variants of them that must be refused, saying which item and why."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import pytest

from companiond.config import ControlConfig
from companiond.messages import CommandError, PlanMission, resolve_mission
from companiond.plans import PlanError, leg_speeds, read_plan

PLANS = Path(__file__).resolve().parent / "data" / "plans"

SURVEY_LANES = [
    (47.397705960554916, 8.546339694155481),
    (47.39770596118868, 8.546206836516207),
    (47.39770596219769, 8.545744326765641),
    (47.39770596214361, 8.54561146912636),
    (47.397481131760195, 8.545631605677352),
    (47.39748113179102, 8.545764462749732),
    (47.3974811307771, 8.54620924114824),
    (47.39748113014056, 8.546342098220613),
]
ARDUROVER = [
    (-35.3497863, 149.1817532),
    (-35.363261, 149.1982764),
    (-35.3902103, 149.1982764),  # the NAV_LOITER_TIME position, passed through
    (-35.3902103, 149.16523),
    (-35.3902103, 149.1321836),
    (-35.363261, 149.1321836),
]

# file -> (expected waypoints, speed changes, substrings the notes must hold, in order)
EXPECTED: dict[str, tuple[list[tuple[float, float]], list[tuple[int, float | None]], list[str]]] = {
    # PX4 (firmwareType 12) with a survey: a SET_CAMERA_MODE, then the lanes QGC stored.
    "mavsdk-px4-survey.plan": (
        SURVEY_LANES,
        [],
        ["plan item 0: MAV_CMD 530 skipped"]
        + ["plan item 1 (survey) stored item"] * 4,  # the four DO_SET_CAM_TRIGG_DIST (206)
    ),
    # PX4 rover, three waypoints, nothing else.
    "px4-rover-mission.plan": (
        [
            (47.3976553874599, 8.54927199587803),
            (47.39582242551285, 8.549123889123223),
            (47.39616801, 8.54515369),
        ],
        [],
        [],
    ),
    # ArduPilot (firmwareType 3) rover: DO_CHANGE_SPEED 5 m/s after the second waypoint, a
    # 20 s NAV_LOITER_TIME at a corner, and RTL at the end.
    "qgc-ardupilot-rover.plan": (
        ARDUROVER,
        [(1, 5.0)],
        ["plan item 3: NAV_LOITER_TIME (19) flown as a waypoint", "NAV_RETURN_TO_LAUNCH (20)"],
    ),
    # The older item format: "coordinate": [lat, lon, alt], with a leading NAV_TAKEOFF.
    "qgc-px4-old-format.plan": (
        [
            (47.63369112, -122.08925023),
            (47.63345253, -122.08725467),
            (47.63261386, -122.08661094),
        ],
        [],
        ["plan item 0: NAV_TAKEOFF (22) skipped", "plan item 3: MAV_CMD 205 skipped"],
    ),
    # ArduPilot boat plan on the Madeira river: 17 waypoints.
    "ardupilot-boat-zigzag.plan": (
        [
            (-8.8008496, -63.9599562), (-8.8015122, -63.9596397), (-8.8009595, -63.9589061),
            (-8.8014876, -63.9587401), (-8.8017583, -63.9592588), (-8.8020512, -63.9590928),
            (-8.8022473, -63.9596248), (-8.8022262, -63.959676599999995),
            (-8.8010536, -63.9602504), (-8.8018058, -63.959584299999996),
            (-8.8022344, -63.9586063), (-8.8018172, -63.958854599999995),
            (-8.8014689, -63.958167499999995), (-8.8006438, -63.9585735),
            (-8.8010897, -63.9596093), (-8.8014706, -63.9593487),
            (-8.8011874, -63.958574299999995),
        ],
        [],
        [],
    ),
}  # fmt: skip


def _load(name: str) -> dict[str, Any]:
    data = json.loads((PLANS / name).read_text())
    assert isinstance(data, dict)
    return data


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_real_plans_give_the_expected_waypoints(name: str) -> None:
    waypoints, changes, notes = EXPECTED[name]
    route = read_plan(_load(name))
    assert route.waypoints == waypoints
    assert route.speed_changes == changes
    assert len(route.notes) == len(notes)
    for got, want in zip(route.notes, notes, strict=True):
        assert want in got


def test_do_change_speed_applies_to_the_legs_after_it() -> None:
    control = ControlConfig(min_speed_m_s=0.5, cruise_speed_m_s=3.0, max_speed_m_s=5.0)
    req = resolve_mission(PlanMission(plan=_load("qgc-ardupilot-rover.plan")), control)
    assert req.speed_m_s == 3.0
    assert req.leg_speeds == [3.0, 5.0, 5.0, 5.0, 5.0]
    assert len(req.waypoints) == 6


def test_a_plan_speed_beyond_the_limits_is_limited_with_a_note() -> None:
    route = read_plan(_load("qgc-ardupilot-rover.plan"))
    speeds, notes = leg_speeds(route, 2.0, 0.5, 4.0)
    assert speeds == [2.0, 4.0, 4.0, 4.0, 4.0]
    assert len(notes) == 1
    assert "limited to 4.0 m/s" in notes[0]


def _survey_plan() -> dict[str, Any]:
    return _load("mavsdk-px4-survey.plan")


def _survey(plan: dict[str, Any]) -> dict[str, Any]:
    item = plan["mission"]["items"][1]
    assert isinstance(item, dict)
    return item


def test_a_corridor_scan_is_read_from_its_stored_items_too() -> None:
    plan = _survey_plan()
    _survey(plan)["complexItemType"] = "CorridorScan"
    assert read_plan(plan).waypoints == SURVEY_LANES


def test_speed_reset_and_climb_speeds_and_duplicates() -> None:
    plan = _load("qgc-ardupilot-rover.plan")
    items = plan["mission"]["items"]
    reset = {"type": "SimpleItem", "command": 178, "params": [1, -2, -1, 0, 0, 0, 0]}
    climb = {"type": "SimpleItem", "command": 178, "params": [2, 1.0, -1, 0, 0, 0, 0]}
    again = copy.deepcopy(items[4])  # the waypoint after the loiter, twice in a row
    plan["mission"]["items"] = [*items[:5], again, reset, climb, *items[5:]]
    route = read_plan(plan)
    assert route.waypoints == ARDUROVER
    assert route.speed_changes == [(1, 5.0), (3, None)]
    assert any("repeats the previous waypoint" in n for n in route.notes)
    assert any("climb/descent" in n for n in route.notes)
    speeds, _ = leg_speeds(route, 3.0, 0.5, 5.0)
    assert speeds == [3.0, 5.0, 5.0, 3.0, 3.0]


def _refused(plan: dict[str, Any]) -> PlanError:
    with pytest.raises(PlanError) as info:
        read_plan(plan)
    return info.value


def test_a_structure_scan_is_refused_saying_which_item_and_what_to_do() -> None:
    plan = _survey_plan()
    survey = _survey(plan)
    survey["complexItemType"] = "StructureScan"
    del survey["TransectStyleComplexItem"]
    err = _refused(plan)
    assert err.code == "unsupported_plan_item"
    assert err.message.startswith("plan item 1 (StructureScan) is a structure scan")
    assert "Convert to simple items" in err.message


def test_a_survey_without_stored_items_is_refused() -> None:
    plan = _survey_plan()
    _survey(plan)["TransectStyleComplexItem"]["Items"] = []
    err = _refused(plan)
    assert err.code == "unsupported_plan_item"
    assert "plan item 1 (survey) holds no stored items" in err.message


def test_a_bad_stored_item_is_named_by_both_indices() -> None:
    plan = _survey_plan()
    _survey(plan)["TransectStyleComplexItem"]["Items"][2]["params"][4] = 95.0
    err = _refused(plan)
    assert err.code == "invalid_coordinate"
    assert err.message.startswith("plan item 1 (survey) stored item 2 (NAV_WAYPOINT)")


@pytest.mark.parametrize(
    ("change", "code", "says"),
    [
        ({"command": 177, "params": [1, 2, 0, 0, 0, 0, 0]}, "unsupported_plan_item", "DO_JUMP"),
        ({"command": 92, "params": [1, 0, 0, 0, 0, 0, 0]}, "unsupported_plan_item",
         "NAV command 92"),
        ({"command": 16, "coordinate": [47.6]}, "invalid_plan", "'coordinate'"),
        ({"command": 16, "coordinate": ["a", 8.0, 0]}, "invalid_coordinate", "coordinate[0..1]"),
        ({"command": 16, "params": [0, 0, 0]}, "invalid_plan", "params"),
        ({"command": "16"}, "invalid_plan", "integer 'command'"),
        ({"command": 178, "params": [1, "fast"]}, "invalid_plan", "speed"),
        ({"type": "Waypoint"}, "invalid_plan", "expected SimpleItem or ComplexItem"),
    ],
)  # fmt: skip
def test_bad_items_are_refused_with_the_item_index(
    change: dict[str, Any], code: str, says: str
) -> None:
    plan = _load("px4-rover-mission.plan")
    item = plan["mission"]["items"][1]
    item.pop("params")
    item.update(change)
    err = _refused(plan)
    assert err.code == code
    assert err.message.startswith("plan item 1")
    assert says in err.message


def test_the_command_path_turns_plan_errors_into_results() -> None:
    plan = _survey_plan()
    plan["fileType"] = "Mission"
    with pytest.raises(CommandError) as info:
        resolve_mission(PlanMission(plan=plan), ControlConfig())
    assert info.value.code == "invalid_plan"
    assert "fileType" in info.value.message
