"""FakeBoat: a stand-in for a daemon and its boat on the MQTT wire (a test double, so named).

It speaks the daemon's topics on a real broker: `status` (retained, `offline` as its last
will), `state` (retained, on change), `telemetry` at 5 Hz, and answers `mission.start`,
`mission.pause`, `mission.resume`, `mission.abort`, `hold` and `ping` on `cmd` and
`cmd/by/+` with results on `cmd/result` and on an MQTT 5 response topic under it. Its boat
moves kinematically along the mission's waypoints at the mission's speed (no PX4, no hull):
the supervisor's logic is what these tests are about; tests/fleet/test_flight.py flies real daemons.

Told to keep station (`mission.pause`, `hold`) it brakes along its route at the deceleration
its state publishes in `health.autopilot_tuning` (a real daemon's figures at the config's
defaults, built by the daemon's own `resolve_tuning`), so the supervisor's predicted stop is
tested against a boat that really coasts. A boat `speed_scale` times faster is a boat whose
time runs that much faster: its deceleration is scaled by `speed_scale`², so it stops in
the same distance as the real boat would. `brake=None`: an older daemon that publishes no
figures (and stops at once).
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
from companiond.config import AutopilotConfig
from companiond.control.tuning import resolve_tuning

ORIGIN = geo.Origin(34.05, -81.21)
# A real daemon's braking figures at the config's defaults (parameters not read).
TUNING = resolve_tuning(AutopilotConfig(), 3.0)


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
    # Its autopilot's braking at real time, (decel m/s², margin m); None: publishes none.
    brake: tuple[float, float] | None = (TUNING.decel_m_s2, TUNING.brake_margin_m)
    v: float = 0.0  # its speed over ground now (m/s)
    _client: aiomqtt.Client | None = None

    @property
    def prefix(self) -> str:
        """Its topic prefix."""
        return f"companiond/{self.vid}"

    @property
    def decel_m_s2(self) -> float | None:
        """The deceleration it brakes at (its time runs `speed_scale` times faster)."""
        return None if self.brake is None else self.brake[0] * self.speed_scale**2

    def state(self) -> dict[str, Any]:
        """The retained state payload."""
        health: dict[str, Any] = {}
        if self.brake is not None:
            tuning = TUNING.state_dict()
            tuning["decel_m_s2"], tuning["brake_margin_m"] = self.decel_m_s2, self.brake[1]
            health["autopilot_tuning"] = tuning
        return {"mission": dict(self.mission), "control": {}, "failsafe": self.failsafe,
                "health": health}  # fmt: skip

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
        """Move along the route (braking when told to keep station); whether the state changed."""
        if self.frozen or not self.route or self.mission["state"] not in ("running", "paused"):
            self.v = 0.0
            return False
        if self.paused or self.mission["state"] != "running":
            decel = self.decel_m_s2
            if decel is None or self.v <= 0.0:
                self.v = 0.0
                return False
            # Braking on along its route, as PX4 coasts to its hold point.
            slow = max(self.v - decel * dt, 0.0)
            go = (self.v + slow) / 2.0 * dt
            self.v = slow
        else:
            self.v = self.speed * self.speed_scale
            go = self.v * dt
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
        if changed:
            self.mission["leg"] = self.leg
        if self.leg >= len(self.route) - 1:
            self.v = 0.0
            if self.mission["state"] != "running":
                return changed  # braked to its last waypoint: still paused there
            self.mission["state"] = "done"
            self.mission["leg"] = None
            return True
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
                    tel = {"t": 0, "lat": lat, "lon": lon, "sog_m_s": self.v,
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
