"""A supervisor stopped by Ctrl-C (its run cancelled, as asyncio.run does) clears its claim
on the survey: the next supervisor of the survey starts instead of being refused."""

from __future__ import annotations

import asyncio
import contextlib

import aiomqtt
import pytest

from companiond.config import FleetConfig, MqttConfig
from companiond.fleet.model import PlannedPiece, assign
from companiond.fleet.supervisor import Supervisor
from tests.daemon.broker import Broker, needs_mosquitto
from tests.fleet.fakeboat import ORIGIN, FakeBoat, fake_boats
from tests.fleet.lanes import ll

pytestmark = needs_mosquitto


async def test_a_cancelled_supervisor_clears_its_claim(broker: Broker) -> None:
    def survey() -> Supervisor:
        a = assign("claim", (ORIGIN.lat, ORIGIN.lon), 3.0, ["b1"],
                   [PlannedPiece([ll(0, 0), ll(0, 400)], [0])], run="t")  # fmt: skip
        return Supervisor(
            a, MqttConfig(host="127.0.0.1", port=broker.port, reconnect_min_s=0.1),
            FleetConfig(discover_s=1.0, tick_hz=5.0), say=said.append,
        )  # fmt: skip

    said: list[str] = []
    async with fake_boats([FakeBoat("b1", broker.port, speed_scale=0.2)]):
        first = survey()
        run = asyncio.create_task(first.run())
        async with asyncio.timeout(20):
            while not any("b1: sending" in s for s in said):  # noqa: ASYNC110
                await asyncio.sleep(0.05)
        run.cancel()  # Ctrl-C
        with contextlib.suppress(asyncio.CancelledError):
            await run
        # What a supervisor starting now finds retained on the claim topic: nothing.
        async with aiomqtt.Client(
            "127.0.0.1", broker.port, protocol=aiomqtt.ProtocolVersion.V5
        ) as c:
            await c.subscribe("companiond/fleet/claim/supervisor", qos=1)
            retained: list[bytes] = []
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(1.0):
                    async for m in c.messages:
                        assert isinstance(m.payload, bytes)
                        retained.append(m.payload)
        assert retained in ([], [b""]), retained
        said.clear()
        second = survey()
        again = asyncio.create_task(second.run())
        try:
            await asyncio.sleep(3.0)  # its start: the claim, the boats
            assert not again.done(), again.exception()
        finally:
            again.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await again


async def test_a_cancelled_supervisor_ends_when_its_loop_loses_the_cancellation(
    broker: Broker, monkeypatch: pytest.MonkeyPatch
) -> None:
    # CI hung here for 120 s: the session's work task lost its cancellation (Python 3.11's
    # wait_for inside aiomqtt's publish returns when its PUBACK comes in the same pass) and
    # the session waited for it for ever. The loss is made by hand so that it always happens.
    lost: list[str] = []

    async def loop_losing_a_cancel(self: Supervisor, client: aiomqtt.Client) -> None:
        try:
            await asyncio.sleep(3600)
        except asyncio.CancelledError:
            lost.append("cancel")
        await asyncio.sleep(3600)

    monkeypatch.setattr(Supervisor, "_loop", loop_losing_a_cancel)
    a = assign("lost", (ORIGIN.lat, ORIGIN.lon), 3.0, ["b1"],
               [PlannedPiece([ll(0, 0), ll(0, 400)], [0])], run="t")  # fmt: skip
    said: list[str] = []
    sup = Supervisor(
        a, MqttConfig(host="127.0.0.1", port=broker.port, reconnect_min_s=0.1),
        FleetConfig(discover_s=1.0, tick_hz=5.0), say=said.append,
    )  # fmt: skip
    async with fake_boats([FakeBoat("b1", broker.port, speed_scale=0.2)]):
        run = asyncio.create_task(sup.run())
        async with asyncio.timeout(20):
            while not sup._claimed:  # noqa: ASYNC110
                await asyncio.sleep(0.05)
        await asyncio.sleep(0.2)  # into the loop
        run.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            async with asyncio.timeout(10):  # the old session: for ever
                await run
        assert lost == ["cancel"]
        assert run.done()
