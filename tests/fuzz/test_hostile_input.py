"""Property-based fuzzing of hostile input: MQTT commands, .plan files, GeoJSON.

Cases per property (hypothesis `max_examples`): FUZZ_CASES (default 300; set
COMPANIOND_FUZZ_CASES for a longer run). Each must end in the module's own error type,
never another exception, and every command must yield one JSON result object with its id.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
from collections.abc import Callable
from typing import Any, TypeVar

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companiond.config import ControlConfig, MqttConfig
from companiond.coverage.geometry import (
    CoverageError,
    line_from_geojson,
    water_from_geojson,
)
from companiond.messages import (
    COMMAND_NAMES,
    MAX_ID_LENGTH,
    Command,
    CommandError,
    MissionStart,
    Result,
    parse_command,
    peek_head_id,
    peek_id,
    resolve_mission,
)
from companiond.mqtt.client import MqttLink
from companiond.plans import PlanError, read_plan
from tests.daemon.fakes import FakeFlight

FUZZ_CASES = int(os.environ.get("COMPANIOND_FUZZ_CASES", "300"))
FUZZ = settings(
    max_examples=FUZZ_CASES, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)

# JSON values with the awkward ones: huge, tiny, negative zero, deep nesting, odd strings.
SCALARS = (
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**70), max_value=2**70)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=40)
    | st.sampled_from(["", "NaN", "Infinity", "3", "true", "\u0000", "💥", "a" * 300])
)
JSON = st.recursive(
    SCALARS,
    lambda inner: (
        st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner, max_size=5)
    ),
    max_leaves=20,
)
COORD = st.floats(allow_nan=True, allow_infinity=True) | st.integers(-1000, 1000) | SCALARS
WAYPOINT = st.fixed_dictionaries({"lat": COORD, "lon": COORD}) | JSON
MISSION = st.fixed_dictionaries(
    {},
    optional={
        "waypoints": st.lists(WAYPOINT, max_size=6) | JSON,
        "speed_m_s": COORD,
        "control": st.sampled_from(["off", "reactive", "predictive", "shadow", "fast"]) | JSON,
        "plan": JSON,
    },
)
COMMAND = st.fixed_dictionaries(
    {
        "id": st.text(min_size=0, max_size=200) | SCALARS,
        "command": st.sampled_from(list(COMMAND_NAMES)) | st.text(max_size=20) | SCALARS,
    },
    optional={
        "mission": MISSION | JSON,
        "force": st.booleans() | SCALARS,
        "mode": st.sampled_from(["off", "reactive", "predictive", "shadow"]) | JSON,
        "extra": JSON,
    },
)


E = TypeVar("E", bound=Exception)


def _raised(kind: type[E], fn: Callable[..., object], *args: object) -> E | None:
    """The error of kind `kind` that fn(*args) raised, or None; any other error propagates."""
    try:
        fn(*args)
    except kind as exc:
        return exc
    return None


def _answer(payload: bytes) -> tuple[Command | None, dict[str, Any]]:
    """What the daemon does with a payload before running it: a command, or its one result."""
    try:
        command = parse_command(payload)
    except CommandError as exc:
        cmd_id, _ = peek_id(payload)
        body = json.loads(Result.failure(cmd_id, exc.code, exc.message).to_json())
        return None, body
    return command, json.loads(Result.success(command.id, command.command).to_json())


def _check_result(payload: bytes, body: dict[str, Any]) -> None:
    assert isinstance(body, dict)
    assert isinstance(body["ok"], bool)
    if not body["ok"]:
        assert body["error"]["code"]
        assert body["error"]["message"]
    try:
        sent = json.loads(payload)
    except (ValueError, RecursionError):
        return
    if isinstance(sent, dict) and isinstance(sent.get("id"), str) and sent["id"]:
        # The id when it can be read, cut to the limit when it is too long.
        assert body["id"] == sent["id"][:MAX_ID_LENGTH]


@FUZZ
@given(COMMAND)
def test_every_structured_command_is_parsed_or_refused_with_its_id(body: dict[str, Any]) -> None:
    payload = json.dumps(body).encode()
    command, result = _answer(payload)
    _check_result(payload, result)
    if isinstance(command, MissionStart):
        # The mission request's own checks refuse with CommandError alone, too.
        refused = _raised(CommandError, resolve_mission, command.mission, ControlConfig())
        assert refused is None or refused.code


@FUZZ
@given(st.binary(max_size=300) | JSON.map(lambda v: json.dumps(v).encode()))
def test_any_bytes_get_one_json_result(payload: bytes) -> None:
    _, result = _answer(payload)
    _check_result(payload, result)


@FUZZ
@given(
    st.fixed_dictionaries(
        {"fileType": st.just("Plan") | JSON},
        optional={
            "mission": st.fixed_dictionaries(
                {
                    "items": st.lists(
                        st.fixed_dictionaries(
                            {
                                "type": st.sampled_from(["SimpleItem", "ComplexItem"]) | JSON,
                                "command": st.sampled_from([16, 21, 22, 178, 20, 93, 0]) | JSON,
                                "params": st.lists(COORD, max_size=8) | JSON,
                            },
                            optional={"TransectStyleComplexItem": JSON, "complexItemType": JSON},
                        )
                        | JSON,
                        max_size=8,
                    )
                    | JSON
                }
            )
            | JSON
        },
    )
)
def test_plans_are_read_or_refused_with_plan_error(plan: dict[str, Any]) -> None:
    refused = _raised(PlanError, read_plan, plan)
    if refused is not None:
        assert refused.code
        return
    for lat, lon in read_plan(plan).waypoints:
        assert math.isfinite(lat)
        assert math.isfinite(lon)


POSITION = st.lists(COORD, min_size=0, max_size=3)
RING = st.lists(POSITION, max_size=6)
GEOMETRY = st.fixed_dictionaries(
    {
        "type": st.sampled_from(
            ["Polygon", "MultiPolygon", "LineString", "Point", "GeometryCollection", "Nope"]
        )
        | JSON,
        "coordinates": st.lists(RING, max_size=3)
        | RING
        | st.lists(st.lists(RING, max_size=2))
        | JSON,
    }
)
GEOJSON = (
    GEOMETRY
    | st.fixed_dictionaries({"type": st.just("Feature"), "geometry": GEOMETRY | JSON})
    | st.fixed_dictionaries(
        {
            "type": st.just("FeatureCollection"),
            "features": st.lists(
                st.fixed_dictionaries({"type": st.just("Feature"), "geometry": GEOMETRY}) | JSON,
                max_size=3,
            )
            | JSON,
        }
    )
)


@FUZZ
@given(GEOJSON)
def test_geojson_is_read_or_refused_with_coverage_error(data: dict[str, Any]) -> None:
    for read in (water_from_geojson, line_from_geojson):
        refused = _raised(CoverageError, read, data)
        assert refused is None or str(refused)


def test_findings_an_unknown_geometry_type_is_a_coverage_error() -> None:
    # Found by the fuzzing above: shapely's GeometryTypeError came out as it was.
    for data in ({"type": "GeometryCollection", "coordinates": []}, {"type": "Nope"}):
        for read in (water_from_geojson, line_from_geojson):
            with pytest.raises(CoverageError, match="not a valid GeoJSON geometry"):
                read(data)


LINK_LIMIT = 512  # bytes: small, so that the fuzzer reaches the too-large path


async def _through_the_link(payloads: list[bytes], retain: bool) -> list[dict[str, Any]]:
    """Feed payloads to a link's command intake (no broker) and gather every result."""
    flight = FakeFlight()
    link = MqttLink(MqttConfig(vehicle_id="fz", max_payload_bytes=LINK_LIMIT), flight, flight)
    workers = [
        asyncio.create_task(link._command_worker(link._queue)),
        asyncio.create_task(link._command_worker(link._safety_queue)),
    ]
    try:
        for payload in payloads:
            link._on_command(payload, retain, None)
        # An empty retained payload is how a retained command is cleared: no answer due.
        due = sum(1 for p in payloads if p or not retain)
        async with asyncio.timeout(5):
            while len(link.outbox.waiting) < due:  # noqa: ASYNC110 (a deque, no event)
                await asyncio.sleep(0.001)
        for _ in range(3):  # a second result would come now
            await asyncio.sleep(0)
        return [json.loads(r.result.to_json()) for r in link.outbox.waiting]
    finally:
        for w in workers:
            w.cancel()
        await asyncio.gather(*workers, return_exceptions=True)


@settings(
    max_examples=max(FUZZ_CASES // 6, 20),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(
    st.lists(
        COMMAND.map(lambda b: json.dumps(b).encode()) | st.binary(max_size=600),
        min_size=1,
        max_size=8,
    ),
    st.booleans(),
)
def test_the_link_answers_each_hostile_payload_exactly_once(
    payloads: list[bytes], retain: bool
) -> None:
    results = asyncio.run(_through_the_link(payloads, retain))
    assert len(results) == sum(1 for p in payloads if p or not retain)
    by_id: dict[object, int] = {}
    for body in results:
        assert isinstance(body, dict)
        assert isinstance(body["ok"], bool)
        by_id[body["id"]] = by_id.get(body["id"], 0) + 1
    # Each distinct readable id is answered once per time it was sent.
    sent: dict[object, int] = {}
    for p in payloads:
        # A payload over the limit is never parsed: its id is read from its first 2 KiB.
        readable, _ = peek_head_id(p) if len(p) > LINK_LIMIT else peek_id(p)
        if readable is not None:
            sent[readable] = sent.get(readable, 0) + 1
    for key, n in sent.items():
        assert by_id.get(key, 0) == n, (key, results)


def test_findings_a_too_large_payload_is_answered_with_the_id_its_head_holds() -> None:
    # Found by the fuzzing above: an id after the first 2 KiB of an oversized payload.
    filler = "a" * 2100
    head = json.dumps({"id": "early", "command": "ping", "x": filler}).encode()
    tail = json.dumps({"command": "ping", "x": filler, "id": "late"}).encode()
    results = asyncio.run(_through_the_link([head, tail], False))
    assert [r["id"] for r in results] == ["early", None]
    assert {r["error"]["code"] for r in results} == {"payload_too_large"}
