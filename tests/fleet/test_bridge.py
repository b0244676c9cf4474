"""The LTE link: the boat's mosquitto bridged to the shore's with the shipped bridge config.

The link (a TCP relay) is cut mid-survey; meanwhile the boat publishes its state and
results and the shore sends commands. When it returns, every QoS 1 message of both sides
has arrived, in order, and a command that waited past its MQTT 5 message expiry never
reaches the boat. CI cuts for 6 s with a 2 s expiry; `COMPANIOND_BRIDGE_CUT_S=30` cuts for
the 30 s of the issue (with a 20 s expiry, the supervisor's default).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
from pathlib import Path

import aiomqtt
import pytest
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties

from tests.daemon.broker import REPO, Broker, collector, needs_mosquitto, running_broker
from tests.fleet.tcprelay import TcpRelay

pytestmark = needs_mosquitto
BRIDGE = REPO / "systemd" / "mosquitto" / "companiond-bridge.conf"
P = "companiond/jetyak1"
CUT_S = float(os.environ.get("COMPANIOND_BRIDGE_CUT_S", "6"))
EXPIRY_S = 20 if CUT_S >= 30 else 2
# Lines of the shipped file that are the real installation's, not the test's: the shore's
# TLS and account (the test's shore is anonymous on loopback), and the disk persistence.
LOCAL_ONLY = ("remote_username", "remote_password", "bridge_cafile", "bridge_insecure",
              "persistence", "persistence_location", "address")  # fmt: skip


def bridge_lines(shore_port: int) -> list[str]:
    """The shipped bridge config, aimed at a shore on 127.0.0.1:`shore_port`."""
    out = []
    for line in BRIDGE.read_text().splitlines():
        key = line.split(" ", 1)[0]
        if not line.strip() or line.startswith("#") or key in LOCAL_ONLY:
            if key == "address":
                out.append(f"address 127.0.0.1:{shore_port}")
            continue
        out.append(line)
    return out


def _props(expiry_s: int) -> Properties:
    props = Properties(PacketTypes.PUBLISH)  # type: ignore[no-untyped-call]
    props.MessageExpiryInterval = expiry_s
    return props


async def _until(check: object, within_s: float, what: str) -> None:
    try:
        async with asyncio.timeout(within_s):
            while not check():  # type: ignore[operator]  # noqa: ASYNC110
                await asyncio.sleep(0.1)
    except TimeoutError:
        raise AssertionError(f"no {what} within {within_s} s") from None


@pytest.mark.timeout(120 + 2 * CUT_S)
async def test_a_cut_link_loses_nothing_and_runs_no_stale_command(
    broker: Broker, tmp_path: Path
) -> None:
    shore = broker
    async with TcpRelay(shore.port) as link:
        boat_dir = tmp_path / "boat"
        boat_dir.mkdir()
        async with (
            running_broker(boat_dir, extra=bridge_lines(link.port)) as boat,
            collector(shore.port, [f"{P}/#"]) as on_shore,
            collector(boat.port, [f"{P}/cmd", f"{P}/cmd/by/#"]) as on_boat,
        ):
            await on_shore.wait_for(f"{P}/bridge", where=lambda m: m.payload == b"1")
            async with aiomqtt.Client(
                "127.0.0.1", boat.port, protocol=aiomqtt.ProtocolVersion.V5
            ) as daemon:
                await daemon.publish(f"{P}/status", b"online", qos=1, retain=True)
                await on_shore.wait_for(f"{P}/status")
                link.cut()
                await on_shore.wait_for(f"{P}/bridge", where=lambda m: m.payload == b"0")
                # While the link is down: the boat's state changes and results, the shore's
                # commands, one that will be stale when the link returns and one that will not.
                for i in range(5):
                    state = json.dumps({"mission": {"state": "running", "leg": i}}).encode()
                    await daemon.publish(f"{P}/state", state, qos=1, retain=True)
                    res = json.dumps({"id": f"r{i}", "ok": True}).encode()
                    await daemon.publish(f"{P}/cmd/result/fleet", res, qos=1)
                stale = json.dumps({"id": "stale", "command": "mission.pause"}).encode()
                fresh = json.dumps({"id": "fresh", "command": "ping"}).encode()
                await on_shore.client.publish(
                    f"{P}/cmd/by/fleet", stale, qos=1, properties=_props(EXPIRY_S)
                )
                await on_shore.client.publish(
                    f"{P}/cmd/by/fleet", fresh, qos=1, properties=_props(600)
                )
                await asyncio.sleep(CUT_S)
                assert not on_boat.on(f"{P}/cmd/#")
                link.mend()
                await on_shore.wait_for(
                    f"{P}/bridge", count=2, where=lambda m: m.payload == b"1", within_s=40
                )
                results = await on_shore.wait_for(f"{P}/cmd/result/fleet", count=5, within_s=20)
                await on_boat.wait_for(f"{P}/cmd/by/fleet", within_s=20)
                await asyncio.sleep(1.0)  # anything else queued has arrived by now
    assert [json.loads(m.payload)["id"] for m in results] == [f"r{i}" for i in range(5)]
    legs = [json.loads(m.payload)["mission"]["leg"] for m in on_shore.on(f"{P}/state")]
    # Every state change arrived, in order; a reconnecting bridge hands on the retained
    # state again (the same message: a state is the whole picture, so that is harmless).
    assert [x for i, x in enumerate(legs) if i == 0 or legs[i - 1] != x] == [0, 1, 2, 3, 4]
    got = [json.loads(m.payload)["id"] for m in on_boat.on(f"{P}/cmd/by/fleet")]
    assert got == ["fresh"], got
    assert link.cuts == 1


@pytest.mark.timeout(120)
async def test_the_supervisor_shows_a_cut_bridge_at_once_and_the_boat_flies_on(
    broker: Broker, tmp_path: Path
) -> None:
    # The shipped bridge between a boat's broker and the shore's, a fake daemon on the
    # boat's broker flying a long lane, the supervisor on shore. The link is cut: the
    # bridge's notification (its last will on shore) says so at once, while the boat's
    # own last will never crosses; the boat is not failed, and shows up again on mending.
    from companiond.fleet.model import PlannedPiece, assign
    from companiond.fleet.supervisor import Supervisor
    from tests.fleet.fakeboat import ORIGIN, FakeBoat, fake_boats
    from tests.fleet.test_supervisor import fleet_cfg, mqtt_cfg

    piece = PlannedPiece([ORIGIN.to_geodetic(0, 0), ORIGIN.to_geodetic(0, 400)], [0])
    a = assign("pond", (ORIGIN.lat, ORIGIN.lon), 3.0, ["jetyak1"], [piece], run="t")
    async with TcpRelay(broker.port) as link:
        boat_dir = tmp_path / "boat"
        boat_dir.mkdir()
        async with (
            running_broker(boat_dir, extra=bridge_lines(link.port)) as boat,
            collector(broker.port, [f"{P}/bridge"]) as on_shore,
        ):
            await on_shore.wait_for(f"{P}/bridge", where=lambda m: m.payload == b"1")
            fake = FakeBoat("jetyak1", boat.port)
            async with fake_boats([fake]):
                sup = Supervisor(a, mqtt_cfg(broker.port), fleet_cfg(stuck_s=60.0))
                run = asyncio.create_task(sup.run())
                try:
                    piece_ = sup.a.boats["jetyak1"].pieces[0]
                    await _until(lambda: piece_.state == "running", 30, "running piece")
                    link.cut()
                    await _until(
                        lambda: "bridge down" in sup.render(), 20, "bridge down in the view"
                    )
                    assert any(e["kind"] == "bridge" and "down" in e["text"] for e in sup.events)
                    assert sup.a.boats["jetyak1"].status == "waiting"  # not failed
                    assert not sup.a.replans
                    link.mend()
                    await _until(
                        lambda: sup.live["jetyak1"].bridge_up is True, 40, "bridge up again"
                    )
                    await _until(
                        lambda: "bridge down" not in sup.render(), 10, "the link in the view"
                    )
                    assert any(e["kind"] == "bridge" and "up again" in e["text"]
                               for e in sup.events)  # fmt: skip
                    assert sup.a.boats["jetyak1"].status == "waiting"
                finally:
                    run.cancel()
                    with contextlib.suppress(asyncio.CancelledError):
                        await run
