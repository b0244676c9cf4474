"""The supervisor's telemetry connection (companiond/fleet/telemetry.py) on a real mosquitto:
it reads, it comes back when its session is taken, and on the shipped broker (client id =
account) it needs an account of its own; a refused one stops the supervisor before it claims."""

from __future__ import annotations

import asyncio
import contextlib
import gc
import json
from pathlib import Path

import aiomqtt
import pytest
from pydantic import SecretStr

from companiond.config import FleetConfig, MqttConfig, TlsConfig
from companiond.fleet.model import FleetError, PlannedPiece, assign
from companiond.fleet.supervisor import Supervisor
from companiond.fleet.telemetry import TelemetryLink
from tests.daemon.broker import ACL, Broker, needs_mosquitto, running_broker
from tests.daemon.conftest import BOAT_USER, USERS
from tests.daemon.shipped import ShippedBroker
from tests.daemon.test_security import _make_pki
from tests.fleet.fakeboat import ORIGIN
from tests.fleet.lanes import ll
from tests.support.net import free_tcp_port
from tests.support.poll import until

pytestmark = needs_mosquitto

V5 = aiomqtt.ProtocolVersion.V5


async def test_the_link_reads_and_comes_back_when_another_client_takes_its_session(
    broker: Broker,
) -> None:
    got: list[tuple[str, bytes]] = []
    mqtt = MqttConfig(host="127.0.0.1", port=broker.port, reconnect_min_s=0.1)
    link = TelemetryLink(
        mqtt,
        client_id="sup-telemetry",
        username=None,
        password=None,
        take=lambda t, p: got.append((t, p)),
    )
    link.follow(["companiond/b1/telemetry"])
    await link.start()
    try:
        async with aiomqtt.Client("127.0.0.1", broker.port, protocol=V5) as pub:
            await until(lambda: link.connected, 5.0, "connected")
            await asyncio.sleep(0.2)  # its SUBSCRIBE went out on its thread
            await pub.publish("companiond/b1/telemetry", b"one")
            await pub.publish("companiond/b2/telemetry", b"not followed")
            await until(lambda: len(got) == 1, 5.0, "the message")
            assert got == [("companiond/b1/telemetry", b"one")]
            # Another client with its id: the broker closes the link's connection.
            with contextlib.suppress(aiomqtt.MqttError):
                async with aiomqtt.Client("127.0.0.1", broker.port, identifier="sup-telemetry"):
                    await until(lambda: link.connects >= 2, 10.0, "the link back")
            link.follow(["companiond/b2/telemetry"])  # more boats: the live connection
            await until(lambda: link.connected, 5.0, "connected again")
            await asyncio.sleep(0.3)

            async def sent() -> None:
                await pub.publish("companiond/b1/telemetry", b"two")
                await pub.publish("companiond/b2/telemetry", b"three")

            await sent()
            await until(lambda: len(got) >= 3, 5.0, "the messages after the reconnect")
        assert got[-2:] == [
            ("companiond/b1/telemetry", b"two"),
            ("companiond/b2/telemetry", b"three"),
        ]
    finally:
        await link.stop()
    assert not link.connected


async def test_the_link_over_tls_with_a_client_certificate(tmp_path: Path) -> None:
    pki = tmp_path / "pki"
    pki.mkdir()
    _make_pki(pki)
    tls_port = free_tcp_port()
    extra = [f"listener {tls_port} 127.0.0.1", f"cafile {pki / 'ca.crt'}",
             f"certfile {pki / 'server.crt'}", f"keyfile {pki / 'server.key'}",
             "require_certificate true"]  # fmt: skip
    got: list[bytes] = []
    async with running_broker(tmp_path, extra=extra) as broker:
        tls = TlsConfig(
            ca_certs=pki / "ca.crt", certfile=pki / "client.crt", keyfile=pki / "client.key"
        )
        mqtt = MqttConfig(host="127.0.0.1", port=tls_port, tls=tls)
        link = TelemetryLink(
            mqtt, client_id="tls", username=None, password=None, take=lambda _t, p: got.append(p)
        )
        link.follow(["companiond/b1/telemetry"])
        await link.start()
        try:
            await asyncio.sleep(0.3)  # subscribed
            async with aiomqtt.Client("127.0.0.1", broker.port, protocol=V5) as pub:
                for i in range(50):  # a burst: TLS records hold several packets
                    await pub.publish("companiond/b1/telemetry", str(i).encode())
                await until(lambda: len(got) == 50, 5.0, "the burst over TLS")
            assert got == [str(i).encode() for i in range(50)]
        finally:
            await link.stop()


async def test_a_link_to_no_broker_is_a_clear_error() -> None:
    broker_down = MqttConfig(host="127.0.0.1", port=1, reconnect_min_s=0.1)
    link = TelemetryLink(broker_down, client_id="x", username=None, password=None, take=print)
    with pytest.raises(ConnectionError, match=r"the telemetry connection to 127\.0\.0\.1:1 failed"):
        await link.start()


FLEET, FLEET_TEL = "fleet", "fleet-telemetry"
# The shipped ACL with a supervisor account and its telemetry account (docs/fleet.md).
ACCOUNTS = f"""
user {FLEET}
topic write companiond/jetyak1/cmd/by/{FLEET}
topic read companiond/jetyak1/status
topic read companiond/jetyak1/state
topic read companiond/jetyak1/cmd/result/{FLEET}
topic read companiond/jetyak1/bridge
topic readwrite companiond/fleet/#

user {FLEET_TEL}
topic read companiond/jetyak1/telemetry
"""


def _shipped(tmp_path: Path) -> ShippedBroker:
    users = {**USERS, FLEET: "fleet-secret", FLEET_TEL: "tel-secret"}
    return ShippedBroker(tmp_path, users=users, acl_text=ACL.read_text() + ACCOUNTS)


def _supervisor(
    port: int, tel_password: str, said: list[str], *, freeze_gc: bool = False
) -> Supervisor:
    a = assign("tel", (ORIGIN.lat, ORIGIN.lon), 3.0, ["jetyak1"],
               [PlannedPiece([ll(0, 0), ll(40, 0)], [0])], run="t")  # fmt: skip
    mqtt = MqttConfig(host="127.0.0.1", port=port, username=FLEET,
                      password=SecretStr("fleet-secret"), reconnect_min_s=0.1)  # fmt: skip
    cfg = FleetConfig(discover_s=1.0, answer_s=60.0, telemetry_username=FLEET_TEL,
                      telemetry_password=SecretStr(tel_password))  # fmt: skip
    return Supervisor(a, mqtt, cfg, say=said.append, freeze_gc=freeze_gc)


async def test_with_an_account_the_telemetry_comes_on_an_account_of_its_own(
    tmp_path: Path,
) -> None:
    broker = _shipped(tmp_path)
    await broker.start()
    said: list[str] = []
    try:
        async with aiomqtt.Client("127.0.0.1", broker.port, username=BOAT_USER,
                                  password=USERS[BOAT_USER], protocol=V5) as boat:  # fmt: skip
            p = "companiond/jetyak1"
            await boat.publish(f"{p}/status", b"online", qos=1, retain=True)
            state = {"mission": {"state": "idle"}, "failsafe": {}, "health": {}}
            await boat.publish(f"{p}/state", json.dumps(state).encode(), qos=1, retain=True)
            # As `fleet run` makes it: the start-up's objects frozen out of the collector.
            assert gc.get_freeze_count() == 0
            sup = _supervisor(broker.port, "tel-secret", said, freeze_gc=True)
            run = asyncio.create_task(sup.run())
            try:
                lat, lon = ll(3.0, 4.0)
                tel = json.dumps({"lat": lat, "lon": lon, "sog_m_s": 0.5}).encode()

                def seen() -> bool:
                    pos = sup.live["jetyak1"].pos
                    return pos is not None and abs(pos[0] - 3.0) < 1e-3

                for _ in range(60):
                    await boat.publish(f"{p}/telemetry", tel)
                    if seen() and sup.a.boats["jetyak1"].pieces[0].state == "sent":
                        break
                    await asyncio.sleep(0.1)
                assert seen(), "the telemetry read into the model"
                assert sup.a.boats["jetyak1"].pieces[0].state == "sent"  # the boat was ready
                assert not run.done()
                assert gc.get_freeze_count() > 0
            finally:
                gc.unfreeze()
                run.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await run
        # Two connections, two accounts: neither took the other's session over.
        assert "already connected" not in broker.log
    finally:
        await broker.stop()


async def test_a_refused_telemetry_account_stops_the_supervisor_before_it_claims(
    tmp_path: Path,
) -> None:
    broker = _shipped(tmp_path)
    await broker.start()
    said: list[str] = []
    try:
        sup = _supervisor(broker.port, "wrong", said)
        with pytest.raises(FleetError, match=rf"refused the telemetry connection of account "
                           rf"'{FLEET_TEL}'"):  # fmt: skip
            await asyncio.wait_for(sup.run(), 20)
        # Nothing claimed: the next supervisor of this survey is not refused.
        async with aiomqtt.Client("127.0.0.1", broker.port, username="operator",
                                  password=USERS["operator"], protocol=V5) as op:  # fmt: skip
            await op.subscribe("companiond/fleet/tel/supervisor", qos=1)
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(1.0):
                    async for msg in op.messages:
                        assert not msg.payload, f"a claim was left: {msg.payload!r}"
    finally:
        await broker.stop()


async def test_a_telemetry_account_that_is_the_supervisors_own_is_refused(broker: Broker) -> None:
    a = assign("same", (ORIGIN.lat, ORIGIN.lon), 3.0, ["b1"],
               [PlannedPiece([ll(0, 0), ll(40, 0)], [0])], run="t")  # fmt: skip
    mqtt = MqttConfig(host="127.0.0.1", port=broker.port, username=FLEET)
    sup = Supervisor(a, mqtt, FleetConfig(discover_s=1.0, telemetry_username=FLEET))
    with pytest.raises(FleetError, match="needs an account of its own"):
        await asyncio.wait_for(sup.run(), 20)


async def test_a_supervisor_that_stops_on_an_error_leaves_no_task_behind(
    broker: Broker, caplog: pytest.LogCaptureFixture
) -> None:
    # Its session's reader was left reading when the start failed: its end (the connection
    # closed) was an exception nobody retrieved, logged when collected (under CPython 3.11.7
    # that log's traceback, parsed inside pytest's own parse, broke the run at its end).
    a = assign("left", (ORIGIN.lat, ORIGIN.lon), 3.0, ["b1"],
               [PlannedPiece([ll(0, 0), ll(40, 0)], [0])], run="t")  # fmt: skip
    mqtt = MqttConfig(host="127.0.0.1", port=broker.port, username=FLEET)
    sup = Supervisor(a, mqtt, FleetConfig(discover_s=1.0, telemetry_username=FLEET))
    before = asyncio.all_tasks()
    with pytest.raises(FleetError, match="needs an account of its own"):
        await asyncio.wait_for(sup.run(), 20)
    await asyncio.sleep(0.2)
    left = [t for t in asyncio.all_tasks() - before if t is not asyncio.current_task()]
    assert not left, left
    del sup
    gc.collect()
    assert "never retrieved" not in caplog.text
