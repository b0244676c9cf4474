"""The supervisor keeps each boat's latest telemetry and reads it at its tick: a burst from
many boats on a real mosquitto leaves every boat's last values in the model, and the status
and state events sent in the middle of the burst are each acted on."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math

import aiomqtt
import pytest

from companiond.config import FleetConfig, MqttConfig
from companiond.fleet.model import PlannedPiece, assign
from companiond.fleet.supervisor import Supervisor
from tests.daemon.broker import Broker, needs_mosquitto
from tests.fleet.fakeboat import ORIGIN
from tests.fleet.lanes import ll
from tests.support.poll import until

pytestmark = needs_mosquitto

BOATS = [f"sb{i:02d}" for i in range(30)]
ROUNDS = 20


def _tel(i: int, r: int) -> bytes:
    """Boat i's telemetry of round r: its position says the round."""
    lat, lon = ORIGIN.to_geodetic(2.0 * r, 30.0 * i)
    return json.dumps({
        "t": 0.0, "lat": lat, "lon": lon, "sog_m_s": 0.1 * r, "leg": 0, "xte_m": 0.01 * r,
        "failsafe": "station_keep" if i == 5 and r == ROUNDS - 1 else None,
    }).encode()  # fmt: skip


@pytest.mark.parametrize("own", [True, False], ids=["own-connection", "shared-connection"])
async def test_a_burst_of_telemetry_leaves_each_boats_latest_values_and_the_events(
    broker: Broker, own: bool
) -> None:
    # own: the telemetry link (MQTT 3.1.1, its thread); shared: aiomqtt's queue_type.
    a = assign(
        "burst", (ORIGIN.lat, ORIGIN.lon), 3.0, BOATS,
        [PlannedPiece([ll(0, 30 * i), ll(40, 30 * i)], [i]) for i in range(len(BOATS))],
        run="t",
    )  # fmt: skip
    said: list[str] = []
    # A slow tick: many messages of each boat arrive between two reads.
    cfg = FleetConfig(discover_s=1.0, tick_hz=1.0, min_separation_m=0.0, answer_s=60.0,
                      telemetry_connection=own)  # fmt: skip
    mqtt = MqttConfig(host="127.0.0.1", port=broker.port, reconnect_min_s=0.1)
    async with aiomqtt.Client("127.0.0.1", broker.port, protocol=aiomqtt.ProtocolVersion.V5) as pub:
        for b in BOATS:
            await pub.publish(f"companiond/{b}/status", b"online", qos=1, retain=True)
            state = {"mission": {"state": "idle"}, "failsafe": {}, "health": {}}
            await pub.publish(f"companiond/{b}/state", json.dumps(state).encode(), qos=1,
                              retain=True)  # fmt: skip
        sup = Supervisor(a, mqtt, cfg, say=said.append)
        run = asyncio.create_task(sup.run())
        try:
            # Telemetry until every boat has been sent its piece (nobody answers here).
            while any(sup.a.boats[b].pieces[0].state != "sent" for b in BOATS):
                for i, b in enumerate(BOATS):
                    await pub.publish(f"companiond/{b}/telemetry", _tel(i, 0))
                await asyncio.sleep(0.2)
            assert not run.done()
            # The burst: ROUNDS messages of every boat as fast as they go; in its middle,
            # sb07 goes offline and sb03 reports its mission running on leg 1.
            for r in range(ROUNDS):
                for i, b in enumerate(BOATS):
                    await pub.publish(f"companiond/{b}/telemetry", _tel(i, r))
                if r == ROUNDS // 2:
                    await pub.publish("companiond/sb07/status", b"offline", qos=1, retain=True)
                    piece = sup.a.boats["sb03"].pieces[0].id
                    running = {"mission": {"state": "running", "command_id": piece, "leg": 1},
                               "failsafe": {}, "health": {}}  # fmt: skip
                    await pub.publish("companiond/sb03/state", json.dumps(running).encode(),
                                      qos=1, retain=True)  # fmt: skip

            def latest() -> bool:
                return all(
                    (lv := sup.live[b]).pos is not None
                    and math.dist(lv.pos, (2.0 * (ROUNDS - 1), 30.0 * i)) < 1e-3
                    for i, b in enumerate(BOATS)
                )

            await until(latest, 10.0, "every boat's last position in the model")
            assert (sup._link is not None) is own  # the path this case is about
        finally:
            run.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await run
    for i, b in enumerate(BOATS):
        lv = sup.live[b]
        assert lv.tel_raw is None  # read
        assert math.isclose(lv.sog, 0.1 * (ROUNDS - 1)), (b, lv.sog)
        assert lv.tel_leg == 0
        assert math.isclose(lv.max_xte_m, 0.01 * (ROUNDS - 1)), (b, lv.max_xte_m)
        assert lv.failsafe == ("station_keep" if i == 5 else None), (b, lv.failsafe)
    # The events in the burst: each acted on.
    assert sup.a.boats["sb07"].status == "failed"
    assert "offline" in (sup.a.boats["sb07"].reason or "")
    assert [r.boat for r in sup.a.replans] == ["sb07"]
    assert any("re-plan: sb07 offline" in s for s in said)
    p3 = sup.a.boats["sb03"].pieces[0]
    assert (p3.state, p3.leg) == ("running", 1)
