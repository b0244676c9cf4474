"""Command parsing and mission-request validation, without a broker."""

from __future__ import annotations

import json
from typing import Any

import pytest

from companiond.config import ControlConfig
from companiond.messages import (
    CommandError,
    ControlModeCommand,
    MissionStart,
    PlanMission,
    Result,
    WaypointMission,
    parse_command,
    peek_head_id,
    peek_id,
    plan_waypoints,
    resolve_mission,
    truncated_note,
)
from companiond.published import Telemetry

CONTRACT_FIELDS = {
    "t", "lat", "lon", "heading_deg", "sog_m_s", "cog_deg", "armed", "flight_mode",
    "control_mode", "wind", "current", "setpoint", "leg", "xte_m",
}  # fmt: skip


def _err(payload: bytes) -> CommandError:
    with pytest.raises(CommandError) as info:
        parse_command(payload)
    return info.value


@pytest.mark.parametrize(
    ("payload", "code", "hint"),
    [
        (b"{not json", "invalid_json", "not valid JSON"),
        (b"\xff\xfe{}", "invalid_json", "UTF-8"),
        (b"[1, 2]", "invalid_json", "one JSON object"),
        (b'{"id": "a", "command": "fly"}', "unknown_command", "'fly'"),
        (b'{"id": "a"}', "invalid_params", "command"),
        (b'{"command": "ping"}', "invalid_params", "id: required"),
        (b'{"id": "a", "command": "mission.start"}', "invalid_params", "mission: required"),
        (b'{"id": "a", "command": "ping", "extra": 1}', "invalid_params", "extra: unknown key"),
        (b'{"id": "a", "command": "control.mode", "mode": "turbo"}', "invalid_params", "mode"),
        (
            b'{"id": "a", "command": "mission.start", "mission": '
            b'{"waypoints": [{"lat": NaN, "lon": 8}]}}',
            "invalid_params",
            "mission.waypoints[0].lat: Input should be a finite number",
        ),
        (
            b'{"id": "a", "command": "mission.start", "mission": '
            b'{"waypoints": [{"lat": 47, "lon": 8}, {"lat": 91, "lon": 8}]}}',
            "invalid_params",
            "mission.waypoints[1].lat: Input should be less than or equal to 90",
        ),
        (
            b'{"id": "a", "command": "mission.start", "mission": {"waypoints": '
            b'[{"lat": 47, "lon": 8}], "speed_m_s": -1}}',
            "invalid_params",
            "speed_m_s",
        ),
    ],
)
def test_bad_commands_are_refused_with_a_code_and_a_reason(
    payload: bytes, code: str, hint: str
) -> None:
    err = _err(payload)
    assert err.code == code
    assert hint in err.message


def test_good_commands_parse() -> None:
    cmd = parse_command(b'{"id": "m1", "command": "control.mode", "mode": "off"}')
    assert isinstance(cmd, ControlModeCommand)
    assert cmd.mode == "off"
    start = parse_command(
        json.dumps(
            {
                "id": "s1",
                "command": "mission.start",
                "mission": {"waypoints": [{"lat": 47, "lon": 8}, {"lat": 47.001, "lon": 8}]},
            }
        ).encode()
    )
    assert isinstance(start, MissionStart)
    assert isinstance(start.mission, WaypointMission)
    plan = parse_command(b'{"id": "p", "command": "mission.start", "mission": {"plan": {}}}')
    assert isinstance(plan, MissionStart)
    assert isinstance(plan.mission, PlanMission)


def test_peek_id_reads_ids_of_bad_commands_only_when_present() -> None:
    assert peek_id(b'{"id": "x7", "command": "nope"}') == ("x7", False)
    assert peek_id(b'{"id": 5}') == (None, False)
    assert peek_id(b'{"id": ""}') == (None, False)
    assert peek_id(b"garbage") == (None, False)
    assert peek_id(b"[1, 2]") == (None, False)


def test_peek_id_reads_the_id_of_broken_json_and_cuts_an_over_long_one() -> None:
    assert peek_id(b'{"id": "j1", "command": "ping"') == ("j1", False)
    assert peek_id(b'{"id": "j2", "command": "ping", "x": [}') == ("j2", False)
    long_id = "a" * 300
    assert peek_id(json.dumps({"id": long_id}).encode()) == ("a" * 128, True)
    assert peek_id(b'{"id": "' + b"b" * 300 + b'",') == ("b" * 128, True)
    # Found by fuzzing the link: an escaped or over-long id of a payload too big to parse.
    assert peek_head_id(b'{"id": "a\\u0041\\"b", "x": "' + b"y" * 5000) == ('aA"b', False)
    assert peek_head_id(b'{"id": "' + b"c" * 200 + b'", "x": 1') == ("c" * 128, True)
    assert peek_head_id(b'{"id": "bad\\uZZ"}') == (None, False)
    assert "128" in truncated_note(True)
    assert truncated_note(False) == ""


def _plan(items: list[dict[str, Any]]) -> dict[str, Any]:
    return {"fileType": "Plan", "version": 1, "mission": {"items": items, "version": 2}}


def _wp(lat: float, lon: float) -> dict[str, Any]:
    return {"type": "SimpleItem", "command": 16, "params": [0, 0, 0, None, lat, lon, 0]}


def test_qgc_plan_waypoints_are_extracted_and_other_items_noted() -> None:
    items = [
        _wp(47.0, 8.0),
        {"type": "SimpleItem", "command": 178, "params": [1, 2.0, -1, 0, 0, 0, 0]},
        _wp(47.001, 8.0),
        {"type": "SimpleItem", "command": 20, "params": [0, 0, 0, 0, 0, 0, 0]},
    ]
    waypoints, notes = plan_waypoints(_plan(items))
    assert waypoints == [(47.0, 8.0), (47.001, 8.0)]
    assert len(notes) == 1
    assert "NAV_RETURN_TO_LAUNCH (20) skipped" in notes[0]
    # The DO_CHANGE_SPEED is not a note but the first leg's speed.
    control = ControlConfig(min_speed_m_s=1.0, cruise_speed_m_s=3.0, max_speed_m_s=4.0)
    req = resolve_mission(PlanMission.model_validate({"plan": _plan(items)}), control)
    assert req.speed_m_s == 3.0
    assert req.leg_speeds == [2.0]
    fixed = PlanMission.model_validate({"plan": _plan(items), "speed_m_s": 3.5})
    req = resolve_mission(fixed, control)
    assert req.leg_speeds is None
    assert "not applied" in req.notes[-1]


@pytest.mark.parametrize(
    ("plan", "code"),
    [
        ({"nothing": 1}, "invalid_plan"),
        (_plan([{"type": "ComplexItem", "complexItemType": "survey"}]), "unsupported_plan_item"),
        (_plan([{"type": "SimpleItem", "command": 92, "params": [0] * 7}]),
         "unsupported_plan_item"),
        (_plan([{"type": "SimpleItem", "command": 177, "params": [1, 3, 0, 0, 0, 0, 0]}]),
         "unsupported_plan_item"),
        (_plan([_wp(91.0, 8.0)]), "invalid_coordinate"),
        (_plan([_wp(10**400, 8.0)]), "invalid_coordinate"),  # no float holds it
        (_plan([{"type": "SimpleItem", "command": 16, "params": [0, 0, 0, 0, None, 8, 0]}]),
         "invalid_coordinate"),
    ],
)  # fmt: skip
def test_bad_plans_are_refused(plan: dict[str, Any], code: str) -> None:
    with pytest.raises(CommandError) as info:
        plan_waypoints(plan)
    assert info.value.code == code


def test_speed_limits_and_defaults_come_from_the_config() -> None:
    control = ControlConfig(min_speed_m_s=1.0, cruise_speed_m_s=2.0, max_speed_m_s=3.0)
    wps = [{"lat": 47.0, "lon": 8.0}, {"lat": 47.001, "lon": 8.0}]
    req = resolve_mission(WaypointMission.model_validate({"waypoints": wps}), control)
    assert req.speed_m_s == 2.0
    assert req.control_mode == control.mode
    fast = WaypointMission.model_validate({"waypoints": wps, "speed_m_s": 4.0, "control": "off"})
    with pytest.raises(CommandError) as info:
        resolve_mission(fast, control)
    assert info.value.code == "invalid_speed"
    assert "[1.0, 3.0]" in info.value.message


def test_results_and_telemetry_serialise_to_the_contract() -> None:
    ok = json.loads(Result.success("a", "ping", pong=True).to_json())
    assert ok == {"id": "a", "ok": True, "command": "ping", "pong": True}
    bad = json.loads(Result.failure(None, "invalid_json", "nope").to_json())
    assert bad == {"id": None, "ok": False, "error": {"code": "invalid_json", "message": "nope"}}
    tel = json.loads(Telemetry(t=1.0, xte_m=float("nan")).to_json())
    assert tel.keys() >= CONTRACT_FIELDS
    assert tel["xte_m"] is None  # NaN never reaches JSON
    assert tel["wind"] is None


def test_hold_and_force_parse_strictly() -> None:
    from companiond.messages import SAFETY_COMMANDS, Hold, MissionStart

    hold = parse_command(b'{"id": "h", "command": "hold"}')
    assert isinstance(hold, Hold)
    assert hold.force is False
    forced = parse_command(b'{"id": "h", "command": "hold", "force": true}')
    assert isinstance(forced, Hold)
    assert forced.force is True
    start = parse_command(
        b'{"id": "s", "command": "mission.start", "force": true,'
        b' "mission": {"waypoints": [{"lat": 1, "lon": 2}], "control": "shadow"}}'
    )
    assert isinstance(start, MissionStart)
    assert start.force is True
    # No coercion: a string or a number is not a yes.
    for bad in (b'"yes"', b"1", b'"true"'):
        with pytest.raises(CommandError) as info:
            parse_command(b'{"id": "h", "command": "hold", "force": ' + bad + b"}")
        assert info.value.code == "invalid_params"
        assert "force" in info.value.message
    assert {"hold", "mission.abort", "mission.pause"} == SAFETY_COMMANDS


@pytest.mark.parametrize(
    ("where", "value"),
    [("speed", "true"), ("speed", '"3"'), ("lat", '"47"'), ("lat", "true"), ("lon", "false")],
)
def test_numbers_are_json_numbers_never_coerced(where: str, value: str) -> None:
    lat = value if where == "lat" else "47"
    lon = value if where == "lon" else "8"
    speed = value if where == "speed" else "3"
    payload = (
        '{"id": "t1", "command": "mission.start", "mission": {"waypoints": '
        f'[{{"lat": {lat}, "lon": {lon}}}, {{"lat": 47.001, "lon": 8}}], "speed_m_s": {speed}}}}}'
    ).encode()
    with pytest.raises(CommandError) as info:
        parse_command(payload)
    assert info.value.code == "invalid_params"
    assert "valid number" in info.value.message


def test_integers_still_count_as_numbers() -> None:
    payload = (
        b'{"id": "t2", "command": "mission.start", "mission": {"waypoints": '
        b'[{"lat": 47, "lon": 8}, {"lat": 47.001, "lon": 8}], "speed_m_s": 3}}'
    )
    command = parse_command(payload)
    assert isinstance(command, MissionStart)
    assert isinstance(command.mission, WaypointMission)
    assert command.mission.speed_m_s == 3.0


def test_telemetry_carries_the_estimates_sigma_and_null_when_unknown() -> None:
    import math

    from companiond.boat.daemon import _sigma
    from companiond.control.forces import ForceEstimate
    from companiond.published import CurrentOut, Telemetry, WindOut

    f = ForceEstimate(
        t=0.0, wind_n=1.0, wind_e=0.0, current_n=None, current_e=None, wind_valid=True,
        current_valid=False, current_partial=False, wind_sigma_m_s=0.3,
        current_sigma_m_s=math.nan, reason=None,
    )  # fmt: skip
    assert _sigma(f, "wind") == 0.3
    assert _sigma(f, "current") is None  # not finite: not a figure
    assert _sigma(None, "wind") is None
    t = Telemetry(
        t=1.0,
        wind=WindOut(speed_m_s=1.0, from_deg=0.0, sigma_m_s=0.3),
        current=CurrentOut(speed_m_s=0.2, to_deg=90.0),
    )
    body = json.loads(t.to_json())
    assert body["wind"]["sigma_m_s"] == 0.3
    assert body["current"]["sigma_m_s"] is None
