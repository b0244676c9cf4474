"""Careless and hostile senders against the shipped broker config (issue 26): a reused id,
an oversized result, duplicate JSON keys, an ordinary command dressed as a safety one."""

from __future__ import annotations

import asyncio
import copy
import json
from typing import Any

import aiomqtt
import pytest

from companiond.mqtt.lanes import Inbox
from tests.daemon.broker import REPO, Collector, collector, needs_mosquitto
from tests.daemon.conftest import BOAT, BOAT_PREFIX, USERS, serve
from tests.daemon.shipped import ShippedBroker

pytestmark = needs_mosquitto

P = BOAT_PREFIX
OPERATOR: dict[str, Any] = {"username": "operator", "password": USERS["operator"]}
MINE = f"{P}/cmd/by/operator"  # the operator's own sender topic
SHARED = f"{P}/cmd"  # plain cmd: one sender for all who write it
WAYPOINTS = [{"lat": 47, "lon": 8}, {"lat": 47.001, "lon": 8}]


def _start(cmd_id: str, **mission: Any) -> dict[str, Any]:
    return {
        "id": cmd_id,
        "command": "mission.start",
        "mission": mission or {"waypoints": WAYPOINTS},
    }


def _json(msg: aiomqtt.Message) -> Any:
    assert isinstance(msg.payload, bytes)
    return json.loads(msg.payload)


async def _ask(op: Collector, topic: str, body: dict[str, Any] | bytes, count: int = 1) -> Any:
    """Publish a command; return its `count`-th result (matched by id)."""
    raw = body if isinstance(body, bytes) else json.dumps(body).encode()
    cmd_id = json.loads(raw)["id"]
    await op.client.publish(topic, raw, qos=1)
    got = await op.wait_for(
        f"{P}/cmd/result", count=count, where=lambda m: _json(m)["id"] == cmd_id
    )
    return _json(got[count - 1])


async def test_a_reused_id_never_swallows_an_abort(shipped: ShippedBroker) -> None:
    # main: the second "stop" came back {"ok": true} from the cache, the mission running on.
    async with (
        serve(shipped.port, **BOAT) as served,
        collector(shipped.port, [f"{P}/cmd/result"], **OPERATOR) as op,
    ):
        stop = {"id": "stop", "command": "mission.abort"}
        assert (await _ask(op, MINE, _start("s1")))["ok"]
        assert (await _ask(op, MINE, stop))["ok"]
        assert served.flight.mission_state == "aborted"
        assert (await _ask(op, MINE, _start("s2")))["ok"]
        again = await _ask(op, MINE, stop, count=2)
        assert again["ok"], again
        assert served.flight.mission_state == "aborted"
        assert [c.id for c in served.flight.calls].count("stop") == 2


async def test_another_senders_id_does_not_answer_my_abort(shipped: ShippedBroker) -> None:
    # main: the operator's abort came back as the earlier ping's result, not run.
    async with (
        serve(shipped.port, **BOAT) as served,
        collector(shipped.port, [f"{P}/cmd/result"], **OPERATOR) as op,
    ):
        assert (await _ask(op, SHARED, {"id": "x1", "command": "ping"}))["command"] == "ping"
        assert (await _ask(op, MINE, _start("s1")))["ok"]
        abort = await _ask(op, MINE, {"id": "x1", "command": "mission.abort"}, count=2)
        assert abort == {"id": "x1", "ok": True, "command": "mission.abort"}
        assert served.flight.mission_state == "aborted"


async def test_a_different_payload_under_a_used_id_is_refused_duplicate_id(
    shipped: ShippedBroker,
) -> None:
    async with (
        serve(shipped.port, **BOAT) as served,
        collector(shipped.port, [f"{P}/cmd/result"], **OPERATOR) as op,
    ):
        served.flight.resolve = True
        bad = await _ask(op, MINE, _start("m1", waypoints=WAYPOINTS, speed_m_s=99.0))
        assert bad["error"]["code"] == "invalid_speed"
        fixed = await _ask(op, MINE, _start("m1", waypoints=WAYPOINTS, speed_m_s=2.0), count=2)
        assert fixed["ok"] is False
        assert fixed["error"]["code"] == "duplicate_id", fixed
        assert "new id" in fixed["error"]["message"]
        assert served.flight.mission_state == "idle"
        # The same payload again is a repeat: the first result, not a second run.
        ping = {"id": "p1", "command": "ping"}
        first = await _ask(op, MINE, ping)
        assert await _ask(op, MINE, ping, count=2) == first
        assert [c.id for c in served.flight.calls] == ["m1", "p1"]


def _plan_with(field: str, value: Any) -> dict[str, Any]:
    plan: dict[str, Any] = json.loads(
        (REPO / "tests/data/plans/mavsdk-px4-survey.plan").read_text()
    )
    plan["mission"]["items"][1][field] = value
    return plan


async def test_an_oversized_field_gives_a_bounded_result_and_the_link_goes_on(
    shipped: ShippedBroker,
) -> None:
    # main: a 120 kB complexItemType made a 1.2 MB result, over the broker's 1 MiB; the
    # broker hung up on every resend, and no later command was ever answered.
    async with (
        serve(shipped.port, **BOAT) as served,
        collector(shipped.port, [f"{P}/cmd/result", f"{P}/status"], **OPERATOR) as op,
    ):
        served.flight.resolve = True
        plan = _plan_with("complexItemType", "x" * 120_000)
        # Ten camera triggers more among its stored items: each skipped one's note named the
        # survey by its type, 14 notes of 120 kB.
        stored = plan["mission"]["items"][1]["TransectStyleComplexItem"]["Items"]
        stored += [copy.deepcopy(stored[1]) for _ in range(10)]
        result = await _ask(op, MINE, _start("big", plan=plan))
        assert result["ok"], result
        assert len(json.dumps(result)) < 8 * 1024
        assert any("characters cut" in note for note in result["notes"])
        assert (await _ask(op, MINE, {"id": "after", "command": "ping"}))["ok"]
        assert served.link.stats.disconnects == 0


async def test_a_result_over_the_brokers_packet_size_is_cut_to_fit(shipped: ShippedBroker) -> None:
    # MQTT 5: mosquitto says its maximum packet size (1 MiB) in the CONNACK; the daemon keeps
    # every result under it even when its own limit (max_result_bytes) is set higher.
    async with (
        serve(shipped.port, max_result_bytes=4 * 1024 * 1024, **BOAT) as served,
        collector(shipped.port, [f"{P}/cmd/result"], **OPERATOR) as op,
    ):
        served.flight.result_extra["huge"] = {f"k{i}": "x" * 1000 for i in range(1500)}
        result = await _ask(op, MINE, {"id": "huge", "command": "ping"})
        assert result["ok"] is True
        assert "over the" in result["truncated"]
        assert "k0" not in result
        assert (await _ask(op, MINE, {"id": "after", "command": "ping"}))["ok"]
        assert served.link.stats.disconnects == 0


async def test_a_result_the_broker_refuses_as_too_large_is_dropped_not_resent_forever(
    shipped: ShippedBroker, caplog: pytest.LogCaptureFixture
) -> None:
    # MQTT 3.1.1 has no way to say the limit, and mosquitto just hangs up on a packet over
    # it: after RESULT_LOSSES connections lost under it the result is dropped, counted and
    # logged, and the commands after it are answered again.
    async with (
        serve(shipped.port, protocol="3.1.1", max_result_bytes=4 * 1024 * 1024, **BOAT) as served,
        collector(shipped.port, [f"{P}/cmd/result"], **OPERATOR) as op,
    ):
        served.flight.result_extra["huge"] = {f"k{i}": "x" * 1000 for i in range(1500)}
        await op.client.publish(MINE, b'{"id": "huge", "command": "ping"}', qos=1)
        async with asyncio.timeout(20):
            while served.link.stats.results_too_large == 0:  # noqa: ASYNC110 (a counter)
                await asyncio.sleep(0.05)
            await served.link.wait_connected()
        assert (await _ask(op, MINE, {"id": "after", "command": "ping"}))["ok"]
        assert served.link.stats.results_too_large == 1
        assert not [m for m in op.on(f"{P}/cmd/result") if _json(m)["id"] == "huge"]
    assert "dropped the result of 'huge'" in caplog.text


async def test_duplicate_json_keys_are_refused_invalid_json(shipped: ShippedBroker) -> None:
    # main: {"command": "hold", "command": "ping"} ran a ping (the last key won) while the
    # safety lane's pre-reader took it for a hold (the first).
    async with (
        serve(shipped.port, **BOAT) as served,
        collector(shipped.port, [f"{P}/cmd/result"], **OPERATOR) as op,
    ):
        for raw in (
            b'{"id": "d1", "command": "hold", "command": "ping"}',
            b'{"id": "d2", "command": "ping", "command": "mission.abort"}',
            b'{"id": "d3", "command": "mission.start", "mission": {"waypoints": [{"lat": 1, '
            b'"lon": 2, "lat": 3}]}}',
        ):
            result = await _ask(op, MINE, raw)
            assert result["error"]["code"] == "invalid_json", result
            assert "twice" in result["error"]["message"]
        assert served.flight.calls == []
        assert served.link.stats.safety_lane == 0


async def test_a_start_whose_plan_says_hold_is_not_a_safety_command(
    shipped: ShippedBroker,
) -> None:
    # main: the pre-reader's pattern found "command": "hold" inside the plan and read the
    # start ahead of everything, outside the inbox's byte cap.
    async with (
        serve(shipped.port, **BOAT) as served,
        collector(shipped.port, [f"{P}/cmd/result"], **OPERATOR) as op,
    ):
        plan = _plan_with("note", {"command": "hold"})
        assert (await _ask(op, SHARED, _start("dressed", plan=plan)))["ok"]
        assert served.link.stats.safety_lane == 0
        assert (await _ask(op, MINE, {"id": "h1", "command": "hold"}))["ok"]
        assert served.link.stats.safety_lane == 1


def _message(payload: bytes, topic: str) -> aiomqtt.Message:
    return aiomqtt.Message(topic, payload, 1, False, 1, None)


def test_dressed_starts_wait_their_turn_inside_the_byte_cap() -> None:
    # main: 80 such starts of 250 kB went into the safety lane, uncounted, ahead of a real
    # abort from another sender.
    plan = _plan_with("note", {"command": "hold"})
    plan["padding"] = "x" * 250_000
    body = json.dumps(_start("s", plan=plan)).encode()
    inbox = Inbox()
    inbox.max_bytes = 4 * 1024 * 1024
    evicted: list[aiomqtt.Message] = []
    inbox.on_evict = evicted.append
    for _ in range(80):
        inbox.put_nowait(_message(copy.copy(body), SHARED))
    inbox.put_nowait(_message(b'{"id": "a", "command": "mission.abort"}', MINE))
    assert inbox.ordinary_bytes <= inbox.max_bytes
    assert len(evicted) > 60  # answered busy, not kept
    assert inbox.get_nowait().payload == b'{"id": "a", "command": "mission.abort"}'
