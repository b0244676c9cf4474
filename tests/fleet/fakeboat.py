"""FakeBoat: a stand-in for a daemon and its boat on the MQTT wire (a test double, so named).

It speaks the daemon's topics on a real broker: `status` (retained, `offline` as its last
will), `state` (retained, on change), `telemetry` at 5 Hz, and answers `mission.start`,
`mission.pause`, `mission.resume`, `mission.abort`, `hold` and `ping` on `cmd` and
`cmd/by/+` with results on `cmd/result` and on an MQTT 5 response topic under it. Its boat
moves kinematically along the mission's waypoints at the mission's speed (no PX4, no hull):
the supervisor's logic is what these tests are about; tests/fleet/test_flight.py flies real daemons.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from typing import Any

import aiomqtt
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties

from companiond import geo

ORIGIN = geo.Origin(34.05, -81.21)


@dataclass
class FakeBoat:
    """One fake boat; see the module doc."""

    vid: str
    port: int
    pos: tuple[float, float] = (0.0, 0.0)  # local (north, east) around ORIGIN
    speed_scale: float = 1.0  # × the mission's speed (a slow boat)
    refuse: str | None = None  # answer every mission.start with this error code
    mission: dict[str, Any] = field(default_factory=lambda: {"state": "idle"})
    route: list[tuple[float, float]] = field(default_factory=list)
    leg: int = 0
    speed: float = 3.0
    paused: bool = False
    failsafe: dict[str, Any] = field(default_factory=dict)
    track: list[tuple[float, float]] = field(default_factory=list)
    commands: list[dict[str, Any]] = field(default_factory=list)
    frozen: bool = False  # stops moving (a fouled jet): the supervisor must call it stuck
    _client: aiomqtt.Client | None = None

    @property
    def prefix(self) -> str:
        """Its topic prefix."""
        return f"companiond/{self.vid}"

    def state(self) -> dict[str, Any]:
        """The retained state payload."""
        return {"mission": dict(self.mission), "control": {}, "failsafe": self.failsafe,
                "health": {}}  # fmt: skip

    async def _publish_state(self) -> None:
        assert self._client is not None
        await self._client.publish(
            f"{self.prefix}/state", json.dumps(self.state()).encode(), qos=1, retain=True
        )

    async def _answer(self, msg: aiomqtt.Message, result: dict[str, Any]) -> None:
        assert self._client is not None
        body = json.dumps(result).encode()
        await self._client.publish(f"{self.prefix}/cmd/result", body, qos=1)
        topic = getattr(msg.properties, "ResponseTopic", None)
        if isinstance(topic, str) and topic.startswith(f"{self.prefix}/cmd/result/"):
            props = Properties(PacketTypes.PUBLISH)  # type: ignore[no-untyped-call]
            corr = getattr(msg.properties, "CorrelationData", None)
            if corr is not None:
                props.CorrelationData = corr
            await self._client.publish(topic, body, qos=1, properties=props)

    async def _on_command(self, msg: aiomqtt.Message) -> None:
        assert isinstance(msg.payload, bytes)
        cmd = json.loads(msg.payload)
        self.commands.append(cmd)
        name, cid = cmd.get("command"), cmd.get("id")
        if name == "mission.start":
            if self.refuse is not None:
                err = {"code": self.refuse, "message": "refused"}
                await self._answer(msg, {"id": cid, "ok": False, "error": err})
                return
            if self.mission["state"] in ("running", "paused"):
                await self._answer(msg, {"id": cid, "ok": False, "error": {
                    "code": "invalid_state", "message": "a mission is running"}})  # fmt: skip
                return
            wps = cmd["mission"]["waypoints"]
            self.route = [ORIGIN.to_ned(w["lat"], w["lon"]) for w in wps]
            self.speed = cmd["mission"].get("speed_m_s", 3.0)
            self.leg = 0
            self.paused = False
            self.mission = {"state": "running", "id": f"m-{cid}", "command_id": cid,
                            "leg": 0, "legs": len(wps) - 1}  # fmt: skip
            await self._answer(msg, {"id": cid, "ok": True, "command": name, "legs": len(wps) - 1})
            await self._publish_state()
        elif name in ("mission.pause", "hold"):
            self.paused = True
            if self.mission["state"] == "running":
                self.mission["state"] = "paused"
            await self._answer(msg, {"id": cid, "ok": True, "command": name})
            await self._publish_state()
        elif name == "mission.abort":
            self.paused = False
            if self.mission["state"] in ("running", "paused"):
                self.mission["state"] = "aborted"
            await self._answer(msg, {"id": cid, "ok": True, "command": name})
            await self._publish_state()
        elif name == "mission.resume":
            self.paused = False
            if self.mission["state"] == "paused":
                self.mission["state"] = "running"
            await self._answer(msg, {"id": cid, "ok": True, "command": name})
            await self._publish_state()
        else:
            await self._answer(msg, {"id": cid, "ok": True, "command": name})

    def _step(self, dt: float) -> bool:
        """Move along the route; whether the state changed."""
        if self.mission["state"] != "running" or self.paused or self.frozen or not self.route:
            return False
        go = self.speed * self.speed_scale * dt
        changed = False
        while go > 0 and self.leg < len(self.route) - 1:
            target = self.route[self.leg + 1]
            d = math.dist(self.pos, target)
            if d <= go:
                self.pos = target
                go -= d
                self.leg += 1
                changed = True
            else:
                f = go / d
                self.pos = (self.pos[0] + (target[0] - self.pos[0]) * f,
                            self.pos[1] + (target[1] - self.pos[1]) * f)  # fmt: skip
                go = 0
        if self.leg >= len(self.route) - 1:
            self.mission["state"] = "done"
            self.mission["leg"] = None
            return True
        if changed:
            self.mission["leg"] = self.leg
        return changed

    async def die(self) -> None:
        """Drop the connection as a killed daemon would: the broker sends the last will
        (MQTT 5 DISCONNECT reason 0x04, "disconnect with will message")."""
        assert self._client is not None
        from paho.mqtt.reasoncodes import ReasonCode

        paho = self._client._client  # aiomqtt has no will-sending disconnect
        paho.disconnect(reasoncode=ReasonCode(PacketTypes.DISCONNECT, identifier=4))
        self.frozen = True

    async def run(self) -> None:
        """Connect, announce, serve commands and move until cancelled."""
        will = aiomqtt.Will(f"{self.prefix}/status", b"offline", qos=1, retain=True)
        async with aiomqtt.Client(
            "127.0.0.1", self.port, identifier=f"fake-{self.vid}",
            protocol=aiomqtt.ProtocolVersion.V5, will=will, keepalive=5,
        ) as client:  # fmt: skip
            self._client = client
            await client.subscribe(f"{self.prefix}/cmd", qos=1)
            await client.subscribe(f"{self.prefix}/cmd/by/+", qos=1)
            await client.publish(f"{self.prefix}/status", b"online", qos=1, retain=True)
            await self._publish_state()

            async def reader() -> None:
                async for msg in client.messages:
                    if not msg.retain:
                        await self._on_command(msg)

            task = asyncio.create_task(reader())
            try:
                while True:
                    if self._step(0.2):
                        await self._publish_state()
                    self.track.append(self.pos)
                    lat, lon = ORIGIN.to_geodetic(*self.pos)
                    moving = self.mission["state"] == "running" and not self.paused
                    tel = {"t": 0, "lat": lat, "lon": lon, "sog_m_s": self.speed if moving else 0,
                           "leg": self.mission.get("leg"),
                           "mission_state": self.mission["state"],
                           "failsafe": self.failsafe.get("action"), "xte_m": 0.1}  # fmt: skip
                    await client.publish(f"{self.prefix}/telemetry", json.dumps(tel).encode())
                    await asyncio.sleep(0.2)
            finally:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task


@contextlib.asynccontextmanager
async def fake_boats(boats: list[FakeBoat]) -> AsyncIterator[dict[str, asyncio.Task[None]]]:
    """Run fake boats until the block ends; a task cancelled early is a boat gone silent
    (its connection dropped without DISCONNECT: the broker sends its last will)."""
    tasks = {b.vid: asyncio.create_task(b.run()) for b in boats}
    await asyncio.sleep(0.5)
    try:
        yield tasks
    finally:
        for t in tasks.values():
            t.cancel()
        for t in tasks.values():
            with contextlib.suppress(asyncio.CancelledError, aiomqtt.MqttError):
                await t
