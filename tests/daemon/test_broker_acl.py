"""The broker side: denials seen and reported, a session no other account can take over."""

from __future__ import annotations

import asyncio
import json
import logging
import time
from pathlib import Path
from typing import Any

import aiomqtt
import pytest

from companiond.config import MqttConfig
from companiond.mqtt.transport import default_client_id
from tests.daemon.broker import ACL, Broker, collector, running_broker
from tests.daemon.conftest import BOAT, BOAT_PREFIX, BOAT_USER, USERS, serve

P = BOAT_PREFIX
DAEMON: dict[str, Any] = BOAT
OPERATOR: dict[str, Any] = {"username": "operator", "password": USERS["operator"]}


def _json(msg: aiomqtt.Message) -> Any:
    assert isinstance(msg.payload, bytes)
    return json.loads(msg.payload)


def test_the_client_id_names_the_account() -> None:
    assert default_client_id(MqttConfig(vehicle_id="v1")) == "companiond-v1"
    assert default_client_id(MqttConfig(vehicle_id="v1", username="boat")) == "companiond-v1-boat"


async def test_a_denied_result_publish_is_an_error_and_a_health_flag(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    # The shipped ACL, less the daemon's right to publish results.
    acl = tmp_path / "no-results.acl"
    acl.write_text(
        "\n".join(line for line in ACL.read_text().splitlines() if "cmd/result" not in line)
    )
    caplog.set_level(logging.ERROR, "companiond.mqtt.client")
    async with (
        running_broker(tmp_path, users=USERS, acl=acl) as broker,
        serve(broker.port, **DAEMON) as served,
        collector(broker.port, [f"{P}/state", f"{P}/cmd/result"], **OPERATOR) as sub,
    ):
        await sub.client.publish(f"{P}/cmd", b'{"id": "d1", "command": "ping"}', qos=1)
        states = await sub.wait_for(
            f"{P}/state", where=lambda m: _json(m)["health"]["mqtt"]["publish_denied"]
        )
        assert _json(states[-1])["health"]["mqtt"]["publish_denied"] == "Not authorized"
        assert served.link.stats.publishes_denied >= 1
        assert sub.on(f"{P}/cmd/result") == []
    errors = [r.getMessage() for r in caplog.records if "refused a publish" in r.getMessage()]
    assert errors
    assert f"'{BOAT_USER}'" in errors[0]
    assert "ACL" in errors[0]


async def test_state_health_says_the_link_is_clean_when_nothing_is_denied(
    auth_broker: Broker,
) -> None:
    async with (
        serve(auth_broker.port, **DAEMON) as served,
        collector(auth_broker.port, [f"{P}/state"], **OPERATOR) as sub,
    ):
        state = await sub.wait_for(f"{P}/state")
        assert _json(state[0])["health"]["mqtt"] == {
            "publish_denied": None,
            "subscribe_denied": None,
        }
        assert served.link.stats.publishes_denied == 0


async def test_only_the_named_account_may_command_on_its_sender_topic(
    auth_broker: Broker,
) -> None:
    # The shipped ACL: cmd/by/operator is the operator's alone, so its rate limit is its own.
    async with (
        serve(auth_broker.port, **DAEMON) as served,
        collector(auth_broker.port, [f"{P}/cmd/result"], **OPERATOR) as sub,
        aiomqtt.Client(
            "127.0.0.1", auth_broker.port, username="dashboard", password=USERS["dashboard"]
        ) as dashboard,
    ):
        for i in range(3):
            body = json.dumps({"id": f"d{i}", "command": "ping"}).encode()
            await dashboard.publish(f"{P}/cmd/by/operator", body, qos=1)
        await sub.client.publish(f"{P}/cmd/by/operator", b'{"id": "o1", "command": "ping"}', 1)
        results = await sub.wait_for(f"{P}/cmd/result")
        assert [_json(m)["id"] for m in results] == ["o1"]
        assert served.link.stats.commands == 1
        assert served.link._denied_subscribe is None  # the daemon may read cmd/by/+


async def test_the_backoff_starts_again_from_the_shortest_after_a_connection(
    broker: Broker,
) -> None:
    async with serve(broker.port, reconnect_min_s=0.2, reconnect_max_s=8.0) as served:
        # A long outage grows the delay to seconds...
        await broker.kill()
        await asyncio.sleep(3.5)
        await broker.start()
        async with asyncio.timeout(10):
            await served.link.wait_connected()
        # ...and a connection made resets it: a second short outage is over in moments.
        await broker.kill()
        async with asyncio.timeout(10):
            while served.link.connected:  # noqa: ASYNC110 (a flag, no event for its clearing)
                await asyncio.sleep(0.01)
        await broker.start()
        began = time.monotonic()
        await asyncio.sleep(0.05)
        async with asyncio.timeout(10):
            await served.link.wait_connected()
        assert time.monotonic() - began < 1.5
        assert served.link.stats.connects == 3
