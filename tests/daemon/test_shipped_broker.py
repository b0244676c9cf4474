"""The shipped broker config (systemd/mosquitto/) starts on mosquitto 2.0 as Debian ships it,
binds what the docs say, and no account can take another's client id (issue 26)."""

from __future__ import annotations

import asyncio
import json
import re
import ssl
from pathlib import Path
from typing import Any

import aiomqtt

from tests.daemon.broker import ACL, PROTOCOL, collector, needs_mosquitto
from tests.daemon.conftest import BOAT, BOAT_PREFIX, BOAT_USER, USERS, serve
from tests.daemon.shipped import CONF, ShippedBroker, before_first_listener, listeners

P = BOAT_PREFIX
OPERATOR: dict[str, Any] = {"username": "operator", "password": USERS["operator"]}


def test_no_listener_option_comes_before_the_first_listener() -> None:
    # main's file had use_username_as_clientid there: mosquitto 2.0 then opened an implicit
    # 0.0.0.0:1883 for it and failed on the explicit 127.0.0.1:1883 ("Address in use").
    assert before_first_listener(CONF.read_text()) == []


def test_every_listener_binds_what_the_docs_say_and_forces_the_client_id() -> None:
    found = listeners(CONF.read_text())
    assert [line for line, _ in found] == ["listener 1883 127.0.0.1", "listener 8883"]
    for line, options in found:
        # Client ids are shared by all listeners: one without it lets any account be a boat.
        assert "use_username_as_clientid" in options, line
    assert {"cafile", "certfile", "keyfile"} <= found[1][1]  # shore: TLS only
    docs = (CONF.parents[2] / "docs" / "operations.md").read_text()
    assert "127.0.0.1:1883" in docs
    assert "8883" in docs


@needs_mosquitto
async def test_the_shipped_config_starts_and_listens_only_where_it_says(
    shipped: ShippedBroker,
) -> None:
    opened = {
        int(p) for p in re.findall(r"Opening ipv[46] listen socket on port (\d+)", shipped.log)
    }
    assert opened == {shipped.port, shipped.tls_port}, shipped.log
    # Anonymous clients are refused; the operator gets in over TLS too.
    try:
        async with aiomqtt.Client("127.0.0.1", shipped.port, protocol=PROTOCOL):
            raise AssertionError("an anonymous client was let in")
    except aiomqtt.MqttError:
        pass
    async with _tls_client(shipped, **OPERATOR) as client:
        await client.publish(f"{P}/cmd/by/operator", b'{"id": "t", "command": "ping"}', qos=1)


def _tls_client(broker: ShippedBroker, **kw: Any) -> aiomqtt.Client:
    return aiomqtt.Client(
        "127.0.0.1",
        broker.tls_port,
        protocol=PROTOCOL,
        tls_params=aiomqtt.TLSParameters(
            ca_certs=str(broker.workdir / "certs" / "ca.crt"), cert_reqs=ssl.CERT_REQUIRED
        ),
        tls_insecure=True,  # the test certificate names localhost, not 127.0.0.1
        **kw,
    )


@needs_mosquitto
async def test_no_other_account_can_take_the_boats_session_on_either_listener(
    shipped: ShippedBroker,
) -> None:
    async with serve(shipped.port, **BOAT) as served:
        for account in ("dashboard", "operator"):
            for client_id in (BOAT_USER, f"companiond-jetyak1-{BOAT_USER}", "companiond-jetyak1"):
                creds: dict[str, Any] = {"username": account, "password": USERS[account]}
                for client in (
                    aiomqtt.Client(
                        "127.0.0.1", shipped.port, identifier=client_id, protocol=PROTOCOL, **creds
                    ),
                    _tls_client(shipped, identifier=client_id, **creds),
                ):
                    async with client:
                        await asyncio.sleep(0.1)
        await asyncio.sleep(0.3)
        assert served.link.stats.disconnects == 0
        assert served.link.connected
    assert f"Client {BOAT_USER} already connected" not in shipped.log


def _block(acl: str, user: str) -> str:
    """The ACL lines of one account (its `user` line to the next blank line)."""
    m = re.search(rf"^user {re.escape(user)}\n(?:.+\n)*", acl, re.MULTILINE)
    assert m is not None, f"the shipped ACL has no block for {user!r}"
    return m.group(0)


async def test_two_boats_and_two_operator_clients_keep_their_sessions(tmp_path: Path) -> None:
    # A fleet as operations.md says: a copy of the boat's block per boat, and an account
    # per operator client (a console subscribed to results, a script sending commands).
    acl = ACL.read_text()
    boat = _block(acl, BOAT_USER)
    operator = _block(acl, "operator")
    acl += "\n" + boat.replace("jetyak1", "jetyak2")
    acl += "\n" + operator.replace("operator", "operator-cli")
    users = {**USERS, "boat-jetyak2": "boat2-secret", "operator-cli": "cli-secret"}
    boat2: dict[str, Any] = {
        "vehicle_id": "jetyak2",
        "username": "boat-jetyak2",
        "password": "boat2-secret",
    }
    broker = ShippedBroker(tmp_path, users=users, acl_text=acl)
    await broker.start()
    try:
        async with (
            serve(broker.port, **BOAT) as one,
            serve(broker.port, **boat2) as two,
            collector(broker.port, ["companiond/+/cmd/result"], **OPERATOR) as console,
        ):
            for i in range(3):  # each a connection of its own, as mosquitto_pub makes
                async with aiomqtt.Client(
                    "127.0.0.1", broker.port, username="operator-cli",
                    password="cli-secret", protocol=PROTOCOL,
                ) as cli:  # fmt: skip
                    for vid in ("jetyak1", "jetyak2"):
                        body = json.dumps({"id": f"{vid}-{i}", "command": "ping"}).encode()
                        await cli.publish(f"companiond/{vid}/cmd/by/operator-cli", body, qos=1)
            got = await console.wait_for("companiond/+/cmd/result", count=6)
            assert sorted(json.loads(_payload(m))["id"] for m in got) == sorted(
                f"{v}-{i}" for v in ("jetyak1", "jetyak2") for i in range(3)
            )
            assert one.link.stats.disconnects == two.link.stats.disconnects == 0
        assert "already connected" not in broker.log
    finally:
        await broker.stop()


def _payload(msg: aiomqtt.Message) -> bytes:
    assert isinstance(msg.payload, bytes)
    return msg.payload
