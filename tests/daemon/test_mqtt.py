"""The MQTT link against a real mosquitto: status, telemetry, state, commands, results."""

from __future__ import annotations

import asyncio
import json
import sys
import time
from typing import Any

import aiomqtt
import pytest
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties

from companiond.mqtt.discovery import homeassistant_configs
from tests.daemon.broker import REPO, Broker, collector, embedded_differs, needs_mosquitto
from tests.daemon.conftest import BOAT, BOAT_PREFIX, USERS, serve

P = "companiond/t1"
CONTRACT_FIELDS = {
    "t", "lat", "lon", "heading_deg", "sog_m_s", "cog_deg", "armed", "flight_mode",
    "control_mode", "wind", "current", "setpoint", "leg", "xte_m",
}  # fmt: skip


def _json(msg: aiomqtt.Message) -> Any:
    assert isinstance(msg.payload, bytes)
    return json.loads(msg.payload)


async def _command(
    client: aiomqtt.Client, body: dict[str, Any] | bytes, *, prefix: str = P, **kw: Any
) -> None:
    payload = body if isinstance(body, bytes) else json.dumps(body).encode()
    await client.publish(f"{prefix}/cmd", payload, qos=1, **kw)


@embedded_differs("delivers at the subscription's QoS, not the publication's")
async def test_status_online_then_offline_on_stop_and_telemetry_at_rate(broker: Broker) -> None:
    async with collector(broker.port, [f"{P}/#"]) as sub:
        async with serve(broker.port, telemetry_hz=10.0) as served:
            online = await sub.wait_for(f"{P}/status")
            assert online[0].payload == b"online"
            state = await sub.wait_for(f"{P}/state")
            assert _json(state[0])["mission"]["state"] == "idle"
            first = len(sub.on(f"{P}/telemetry"))
            await sub.wait_for(f"{P}/telemetry", count=first + 21, within_s=20)
            msgs = sub.on(f"{P}/telemetry")[first:]
            stamps = [_json(m)["t"] for m in msgs]
            rate = (len(stamps) - 1) / (stamps[-1] - stamps[0])
            assert 8.0 <= rate <= 12.0, f"telemetry at {rate:.1f} Hz, configured 10"
            body = _json(msgs[-1])
            assert body.keys() >= CONTRACT_FIELDS
            assert body["wind"] == {"speed_m_s": 5.0, "from_deg": 45.0, "sigma_m_s": None}
            assert body["current"] is None
            assert msgs[-1].qos == 0
            assert served.link.stats.telemetry_sent >= 21
        statuses = await sub.wait_for(f"{P}/status", count=2)
        assert statuses[-1].payload == b"offline"


CHILD = """
import asyncio, sys
from companiond.config import MqttConfig
from companiond.mqtt.client import MqttLink
from tests.daemon.fakes import FakeFlight

async def main() -> None:
    f = FakeFlight()
    link = MqttLink(MqttConfig(host="127.0.0.1", port=int(sys.argv[1]), vehicle_id="t1"), f, f)
    await link.run()

asyncio.run(main())
"""


@embedded_differs("did not deliver the retained status this test waits for")
async def test_last_will_says_offline_when_the_daemon_dies(broker: Broker) -> None:
    async with collector(broker.port, [f"{P}/status"]) as sub:
        child = await asyncio.create_subprocess_exec(
            sys.executable, "-c", CHILD, str(broker.port), cwd=REPO
        )
        try:
            await sub.wait_for(f"{P}/status", where=lambda m: m.payload == b"online")
        finally:
            # No DISCONNECT from a killed process: the broker publishes the Last Will.
            child.kill()
            await child.wait()
        offline = await sub.wait_for(f"{P}/status", where=lambda m: m.payload == b"offline")
        assert offline[0].qos == 1


async def test_commands_get_one_result_each_and_state_follows(broker: Broker) -> None:
    async with (
        serve(broker.port) as served,
        collector(broker.port, [f"{P}/cmd/result", f"{P}/state"]) as sub,
    ):
        await _command(sub.client, {"id": "p1", "command": "ping"})
        await _command(
            sub.client,
            {
                "id": "s1",
                "command": "mission.start",
                "mission": {"waypoints": [{"lat": 47, "lon": 8}, {"lat": 47.001, "lon": 8}]},
            },
        )
        results = await sub.wait_for(f"{P}/cmd/result", count=2)
        assert [_json(m) for m in results] == [
            {"id": "p1", "ok": True, "command": "ping"},
            {"id": "s1", "ok": True, "command": "mission.start", "legs": 1},
        ]
        assert all(m.qos == 1 for m in results)
        await sub.wait_for(f"{P}/state", where=lambda m: _json(m)["mission"]["state"] == "running")
        assert [c.id for c in served.flight.calls] == ["p1", "s1"]


BAD = [
    (b'{"id": "j1", "command": "ping"', "invalid_json", "j1"),
    (b"garbage", "invalid_json", None),
    (b'{"id": "' + b"L" * 200 + b'", "command": "ping"}', "invalid_params", "L" * 128),
    (b'{"id": "u1", "command": "launch.rocket"}', "unknown_command", "u1"),
    (b'{"id": "m1", "command": "mission.start"}', "invalid_params", "m1"),
    (
        b'{"id": "n1", "command": "mission.start", "mission": {"waypoints": '
        b'[{"lat": NaN, "lon": 8}, {"lat": 47, "lon": 8}]}}',
        "invalid_params",
        "n1",
    ),
    (
        b'{"id": "l1", "command": "mission.start", "mission": {"waypoints": '
        b'[{"lat": 91, "lon": 8}, {"lat": 47, "lon": 8}]}}',
        "invalid_params",
        "l1",
    ),
    (b'{"id": "big", "command": "ping", "p": "' + b"x" * 5000 + b'"}', "payload_too_large", "big"),
]  # fmt: skip


async def test_bad_commands_are_answered_with_errors_and_nothing_runs(broker: Broker) -> None:
    async with (
        serve(broker.port, max_payload_bytes=4096) as served,
        collector(broker.port, [f"{P}/cmd/result"]) as sub,
    ):
        for payload, _, _ in BAD:
            await _command(sub.client, payload)
        results = [_json(m) for m in await sub.wait_for(f"{P}/cmd/result", count=len(BAD))]
        for (_, code, cmd_id), result in zip(BAD, results, strict=True):
            assert result["ok"] is False
            assert result["id"] == cmd_id
            assert result["error"]["code"] == code
            assert result["error"]["message"]
        assert "91" not in results[6]["error"]["message"] or "90" in results[6]["error"]["message"]
        assert "cut" in results[2]["error"]["message"]
        assert served.flight.calls == []
        assert served.link.stats.rejected == len(BAD)


@embedded_differs("does not flag retained commands as mosquitto does")
async def test_retained_command_is_answered_and_never_run(broker: Broker) -> None:
    async with collector(broker.port, [f"{P}/cmd/result"]) as sub:
        # Left on the broker before the daemon starts: it arrives when the daemon subscribes.
        await _command(sub.client, {"id": "r1", "command": "mission.abort"}, retain=True)
        async with serve(broker.port) as served:
            first = await sub.wait_for(f"{P}/cmd/result")
            # And one published live with the retain flag (MQTT 5 keeps the flag visible).
            await _command(sub.client, {"id": "r2", "command": "mission.abort"}, retain=True)
            results = [_json(m) for m in await sub.wait_for(f"{P}/cmd/result", count=2)]
            assert first
            assert [r["id"] for r in results] == ["r1", "r2"]
            assert {r["error"]["code"] for r in results} == {"retained_command"}
            await _command(sub.client, b"", retain=True)  # clearing it is not a command
            await _command(sub.client, {"id": "after", "command": "ping"})
            results = await sub.wait_for(f"{P}/cmd/result", count=3)
            assert _json(results[2])["id"] == "after"
            assert [c.id for c in served.flight.calls] == ["after"]


async def test_duplicate_id_is_answered_twice_and_run_once(broker: Broker) -> None:
    async with (
        serve(broker.port) as served,
        collector(broker.port, [f"{P}/cmd/result"]) as sub,
    ):
        served.flight.delay_s = 0.3  # the second copy arrives while the first still runs
        cmd = {
            "id": "d1",
            "command": "mission.start",
            "mission": {"waypoints": [{"lat": 47, "lon": 8}, {"lat": 47.001, "lon": 8}]},
        }
        await _command(sub.client, cmd)
        await _command(sub.client, cmd)
        results = await sub.wait_for(f"{P}/cmd/result", count=2)
        await _command(sub.client, cmd)  # and once more after it finished
        results = await sub.wait_for(f"{P}/cmd/result", count=3)
        bodies = [_json(m) for m in results]
        assert bodies[0] == bodies[1] == bodies[2]
        assert bodies[0]["ok"] is True
        assert len(served.flight.calls) == 1
        assert served.link.stats.duplicates == 2


@needs_mosquitto
async def test_mqtt5_response_topic_and_correlation_data(broker: Broker) -> None:
    async with (
        serve(broker.port),
        collector(broker.port, [f"{P}/cmd/result/#"]) as sub,
    ):
        props = Properties(PacketTypes.PUBLISH)  # type: ignore[no-untyped-call]
        props.ResponseTopic = f"{P}/cmd/result/op1"
        props.CorrelationData = b"\x01corr"
        await _command(sub.client, {"id": "c1", "command": "ping"}, properties=props)
        await sub.wait_for(f"{P}/cmd/result")
        replies = await sub.wait_for(f"{P}/cmd/result/op1")
        assert _json(replies[0])["id"] == "c1"
        assert replies[0].properties is not None
        assert getattr(replies[0].properties, "CorrelationData", None) == b"\x01corr"
        assert len(sub.on(f"{P}/cmd/result")) == 1


async def test_mqtt311_works_too(broker: Broker) -> None:
    async with (
        serve(broker.port, protocol="3.1.1") as served,
        collector(broker.port, [f"{P}/cmd/result", f"{P}/telemetry"]) as sub,
    ):
        await _command(sub.client, {"id": "v3", "command": "ping"})
        results = await sub.wait_for(f"{P}/cmd/result")
        assert _json(results[0])["ok"] is True
        await sub.wait_for(f"{P}/telemetry")
        assert len(served.flight.calls) == 1


async def test_broker_restart_reconnects_republishes_and_drops_old_telemetry(
    broker: Broker,
) -> None:
    async with serve(broker.port, telemetry_hz=10.0) as served:
        await broker.kill()
        await asyncio.sleep(1.0)
        assert not served.link.connected
        dropped_during = served.link.stats.telemetry_sent
        await asyncio.sleep(1.0)
        assert served.link.stats.telemetry_sent == dropped_during  # nothing sent, nothing queued
        await broker.start()
        async with asyncio.timeout(10):
            await served.link.wait_connected()
        loop = asyncio.get_running_loop()
        back = loop.time()
        back_unix = time.time()
        async with collector(broker.port, [f"{P}/#"]) as sub:
            status = await sub.wait_for(f"{P}/status")
            assert status[0].payload == b"online"
            assert status[0].retain
            state = await sub.wait_for(f"{P}/state")
            assert state[0].retain  # republished: the restarted broker had lost it
            tel = await sub.wait_for(f"{P}/telemetry", count=5)
            # No backlog from the outage: every sample is fresh.
            assert all(_json(m)["t"] >= back_unix - 0.5 for m in tel)
        assert served.link.stats.connects >= 2
        assert loop.time() - back < 30


async def test_acl_only_operator_may_command(auth_broker: Broker) -> None:
    port = auth_broker.port
    P = BOAT_PREFIX  # noqa: N806 (the module's name for the prefix, this boat's here)
    async with (
        serve(port, **BOAT) as served,
        collector(port, [f"{P}/#"], username="operator", password=USERS["operator"]) as op,
    ):
        await op.wait_for(f"{P}/status")  # the daemon's account may publish its status
        # The dashboard and an anonymous client publish commands: the broker drops them.
        async with collector(
            port, [f"{P}/#"], username="dashboard", password=USERS["dashboard"]
        ) as dash:
            await dash.client.publish(
                f"{P}/cmd", json.dumps({"id": "dash", "command": "mission.abort"}).encode(), qos=1
            )
            await dash.wait_for(f"{P}/telemetry")  # but it can read
        async with aiomqtt.Client("127.0.0.1", port) as anon:
            await anon.publish(
                f"{P}/cmd", json.dumps({"id": "anon", "command": "mission.abort"}).encode(), qos=1
            )
        with pytest.raises(aiomqtt.MqttError):
            async with aiomqtt.Client(
                "127.0.0.1", port, username="operator", password="wrong"
            ) as bad:
                await bad.publish(
                    f"{P}/cmd",
                    json.dumps({"id": "bad", "command": "mission.abort"}).encode(),
                    qos=1,
                )
        # The operator's command, sent last, is the only one that arrives.
        await op.client.publish(
            f"{P}/cmd", json.dumps({"id": "op", "command": "ping"}).encode(), qos=1
        )
        results = await op.wait_for(f"{P}/cmd/result")
        assert [_json(m)["id"] for m in results] == ["op"]
        assert [c.id for c in served.flight.calls] == ["op"]


async def test_homeassistant_discovery(broker: Broker) -> None:
    async with (
        collector(broker.port, ["homeassistant/#"]) as sub,
        serve(broker.port, homeassistant_discovery=True) as served,
    ):
        configs = homeassistant_configs(served.cfg)
        got = await sub.wait_for("homeassistant/sensor/#", count=len(configs))
        by_topic = {m.topic.value: _json(m) for m in got}
        assert set(by_topic) == set(configs)
        wind = by_topic["homeassistant/sensor/companiond_t1/wind_speed/config"]
        assert wind["state_topic"] == f"{P}/telemetry"
        assert wind["availability_topic"] == f"{P}/status"
        assert "value_json.wind.speed_m_s" in wind["value_template"]
        names = {c["name"] for c in by_topic.values()}
        assert {"Wind speed", "Current speed", "Cross-track error", "Battery"} <= names
        # Home Assistant restarting announces itself; the daemon re-sends its configs.
        await sub.client.publish("homeassistant/status", b"online", qos=1)
        await sub.wait_for("homeassistant/sensor/#", count=2 * len(configs))


async def test_cancelled_link_still_says_offline(broker: Broker) -> None:
    async with collector(broker.port, [f"{P}/status"]) as sub:
        async with serve(broker.port) as served:
            await sub.wait_for(f"{P}/status", where=lambda m: m.payload == b"online")
            # A supervisor that cancels instead of calling stop(): the disconnect is clean,
            # so the broker will not send the Last Will; the link says offline itself.
            served.task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await served.task
        offline = await sub.wait_for(f"{P}/status", where=lambda m: m.payload == b"offline")
        assert offline[-1].qos == 1


async def test_a_command_that_hangs_gets_a_timeout_result(broker: Broker) -> None:
    async with (
        serve(broker.port, command_timeout_s=0.3) as served,
        collector(broker.port, [f"{P}/cmd/result"]) as sub,
    ):
        served.flight.hang_ids.add("slow")
        # Both in the same (ordinary) lane: the one behind the hung command still runs.
        await _command(sub.client, {"id": "slow", "command": "control.mode", "mode": "off"})
        await _command(sub.client, {"id": "next", "command": "ping"})
        results = [_json(m) for m in await sub.wait_for(f"{P}/cmd/result", count=2)]
        assert results[0]["id"] == "slow"
        assert results[0]["error"]["code"] == "timeout"
        assert results[1] == {"id": "next", "ok": True, "command": "ping"}


async def test_a_command_whose_work_is_cancelled_is_answered_and_the_next_runs(
    broker: Broker,
) -> None:
    async with (
        serve(broker.port) as served,
        collector(broker.port, [f"{P}/cmd/result"]) as sub,
    ):
        served.flight.cancelled_ids.add("torn")
        await _command(sub.client, {"id": "torn", "command": "mission.abort"})
        await _command(sub.client, {"id": "next", "command": "ping"})
        results = {
            r["id"]: r for r in (_json(m) for m in await sub.wait_for(f"{P}/cmd/result", count=2))
        }
        assert results["torn"]["error"]["code"] == "preempted"
        assert results["next"] == {"id": "next", "ok": True, "command": "ping"}


async def test_a_failing_provider_keeps_the_link_and_commands_alive(broker: Broker) -> None:
    async with (
        serve(broker.port, telemetry_hz=20.0) as served,
        collector(broker.port, [f"{P}/cmd/result", f"{P}/telemetry"]) as sub,
    ):
        served.flight.broken = True
        await asyncio.sleep(0.5)
        await _command(sub.client, {"id": "still", "command": "ping"})
        results = await sub.wait_for(f"{P}/cmd/result")
        assert _json(results[0])["ok"] is True
        assert served.link.stats.provider_errors > 0
        assert served.link.stats.connects == 1  # never dropped the connection
        served.flight.broken = False
        before = len(sub.on(f"{P}/telemetry"))
        await sub.wait_for(f"{P}/telemetry", count=before + 3)


@pytest.mark.parametrize(
    "topic", [f"{P}/status", f"{P}/cmd/result", f"{P}/cmd/resultx", "homeassistant/x/config"]
)
async def test_a_response_topic_outside_cmd_result_is_ignored(broker: Broker, topic: str) -> None:
    async with (
        serve(broker.port),
        collector(broker.port, [f"{P}/#", "homeassistant/#"]) as sub,
    ):
        props = Properties(PacketTypes.PUBLISH)  # type: ignore[no-untyped-call]
        props.ResponseTopic = topic
        await _command(sub.client, {"id": "rt1", "command": "ping"}, properties=props)
        await sub.wait_for(f"{P}/cmd/result")
        await asyncio.sleep(0.3)  # a stray answer would have come by now
        answers = [
            m
            for m in sub.messages
            if isinstance(m.payload, bytes) and b'"ok"' in m.payload and b'"rt1"' in m.payload
        ]
        assert [str(m.topic) for m in answers] == [f"{P}/cmd/result"]


async def test_a_command_unfinished_at_stop_is_answered_before_offline(broker: Broker) -> None:
    async with collector(broker.port, [f"{P}/cmd/result", f"{P}/status"]) as sub:
        async with serve(broker.port) as served:
            served.flight.hang_ids.add("arming")
            await _command(sub.client, {"id": "arming", "command": "ping"})
            await _command(sub.client, {"id": "waiting", "command": "ping"})
            async with asyncio.timeout(5):
                while not served.flight.calls:  # noqa: ASYNC110 (a list, no event)
                    await asyncio.sleep(0.01)
        offline = await sub.wait_for(f"{P}/status", where=lambda m: m.payload == b"offline")
        results = sub.on(f"{P}/cmd/result")
        bodies = {_json(m)["id"]: _json(m) for m in results}
        assert len(results) == 2
        assert bodies["arming"]["error"]["code"] == "shutting_down"
        assert bodies["waiting"]["error"]["code"] == "shutting_down"
        assert sub.messages.index(results[-1]) < sub.messages.index(offline[-1])
