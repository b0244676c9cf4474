"""The shared force map: one map from every boat's logs of this water, sent to the boats."""

from __future__ import annotations

import asyncio
import base64
import contextlib
import hashlib
import json
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import aiomqtt
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties

from companiond import geo
from companiond.config import FleetConfig, MqttConfig
from companiond.fleet.model import CurrentFn, FleetError

if TYPE_CHECKING:
    from companiond.maps.forcemap import MapParams


def train_shared(
    logs: Sequence[Path],
    out: Path,
    *,
    progress: Callable[[str], None] | None = None,
    params: MapParams | None = None,
) -> dict[str, Any]:
    """Fit one map from all the boats' recorder logs (files or directories) into `out`."""
    from companiond.maps.forcefit import train_from_logs
    from companiond.maps.forcemap import ForceMapError
    from companiond.samplelog import RecorderError

    try:
        fmap, report = train_from_logs(list(logs), out, progress=progress, params=params)
    except (ForceMapError, RecorderError) as exc:
        raise FleetError(str(exc)) from None
    return {"file": str(out), "report": report.as_dict(), "describe": fmap.describe()}


def current_from_map(path: Path, frame: geo.Origin) -> CurrentFn:
    """The predicted current of a force map at local points of `frame` (zero outside it)."""
    from companiond.maps.forcemap import ForceMapError, load_forcemap

    try:
        fmap = load_forcemap(path)
    except (ForceMapError, OSError) as exc:
        raise FleetError(f"{path}: cannot load the force map: {exc}") from None
    if "current" not in fmap.fields:
        raise FleetError(f"{path}: the force map has no current field")

    def current(p: tuple[float, float]) -> tuple[float, float]:
        q = fmap.predict(*frame.to_geodetic(*p))
        c = q.current
        if c is None or not bool(q.inside[0]):
            return (0.0, 0.0)  # off the map: still water, as the plan assumes
        return (float(c.north[0]), float(c.east[0]))

    return current


def forcemap_command(path: Path, cmd_id: str) -> dict[str, Any]:
    """The `forcemap.set` command carrying the map file (base64 of its bytes, and a digest)."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FleetError(f"{path}: cannot read the force map: {exc.strerror or exc}") from None
    return {
        "id": cmd_id,
        "command": "forcemap.set",
        "map_b64": base64.b64encode(data).decode("ascii"),
        "sha256": hashlib.sha256(data).hexdigest(),
    }


async def send_forcemap(
    path: Path, boats: Sequence[str], mqtt: MqttConfig, fleet: FleetConfig, timeout_s: float = 30.0
) -> dict[str, Any]:
    """Send the map to each boat; each boat's result (or why there is none)."""
    cmd_id = f"forcemap-{uuid.uuid4().hex[:8]}"
    body = json.dumps(forcemap_command(path, cmd_id)).encode()
    account = mqtt.username
    root = mqtt.topic_root
    reply = {b: f"{root}/{b}/cmd/result/{account or 'fleet-forcemap'}" for b in boats}
    results: dict[str, Any] = {}
    async with aiomqtt.Client(
        mqtt.host,
        mqtt.port,
        username=account,
        password=mqtt.password.get_secret_value() if mqtt.password is not None else None,
        identifier=account or f"companiond-fleet-forcemap-{cmd_id}",
        protocol=aiomqtt.ProtocolVersion.V5,
    ) as client:
        for topic in reply.values():
            await client.subscribe(topic, qos=1)
        for b in boats:
            props = Properties(PacketTypes.PUBLISH)  # type: ignore[no-untyped-call]
            props.ResponseTopic = reply[b]
            props.MessageExpiryInterval = fleet.command_expiry_s
            cmd = f"{root}/{b}/cmd/by/{account}" if account else f"{root}/{b}/cmd"
            await client.publish(cmd, body, qos=1, properties=props)
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(timeout_s):
                async for msg in client.messages:
                    for b, topic in reply.items():
                        if msg.topic.matches(topic) and isinstance(msg.payload, bytes):
                            res = json.loads(msg.payload)
                            if res.get("id") == cmd_id:
                                results[b] = res
                    if len(results) == len(boats):
                        break
    for b in boats:
        results.setdefault(b, {"ok": False, "error": {"code": "timeout", "message": "no answer"}})
    return results
