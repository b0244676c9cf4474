"""Fixtures: a real broker per test (tests/daemon/broker.py), an MqttLink served by a fake."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from companiond.config import MqttConfig
from companiond.mqtt.client import MqttLink
from tests.daemon.broker import ACL, MQTT_PROTOCOL, Broker, running_broker
from tests.daemon.fakes import FakeFlight
from tests.daemon.shipped import ShippedBroker

# The shipped ACL's accounts (systemd/mosquitto/companiond.acl): one boat, jetyak1.
BOAT_USER = "boat-jetyak1"
USERS = {
    BOAT_USER: "boat-secret",
    "operator": "op-secret",
    "dashboard": "dash-secret",
}
# serve(port, **BOAT): the daemon of jetyak1 on its own account.
BOAT: dict[str, Any] = {"vehicle_id": "jetyak1", "username": BOAT_USER, "password": "boat-secret"}
BOAT_PREFIX = "companiond/jetyak1"


@pytest.fixture
async def broker(tmp_path: Path) -> AsyncIterator[Broker]:
    """An anonymous mosquitto on a free loopback port."""
    async with running_broker(tmp_path) as b:
        yield b


@pytest.fixture
async def auth_broker(tmp_path: Path) -> AsyncIterator[Broker]:
    """A mosquitto with a password file and the shipped ACL (anonymous may connect)."""
    async with running_broker(tmp_path, users=USERS, acl=ACL) as b:
        yield b


@pytest.fixture
async def shipped(tmp_path: Path) -> AsyncIterator[ShippedBroker]:
    """mosquitto from the shipped companiond.conf and ACL, as Debian lays it out (shipped.py)."""
    b = ShippedBroker(tmp_path, users=USERS)
    await b.start()
    try:
        yield b
    finally:
        await b.stop()


@dataclass
class Served:
    """A running MqttLink and the fake behind it."""

    link: MqttLink
    flight: FakeFlight
    cfg: MqttConfig
    task: asyncio.Task[None]


@contextlib.asynccontextmanager
async def serve(
    port: int, *, wait: bool = True, command_timeout_s: float = 60.0, **cfg: Any
) -> AsyncIterator[Served]:
    """Run an MqttLink against the broker on `port` (connected, if `wait`) until the block ends."""
    options: dict[str, Any] = {
        "host": "127.0.0.1",
        "port": port,
        "vehicle_id": "t1",
        "protocol": MQTT_PROTOCOL,
        "reconnect_min_s": 0.1,
        "reconnect_max_s": 0.5,
    }
    options.update(cfg)
    config = MqttConfig(**options)
    flight = FakeFlight()
    link = MqttLink(config, flight, flight, command_timeout_s=command_timeout_s)
    task = asyncio.create_task(link.run())
    try:
        if wait:
            async with asyncio.timeout(10):
                await link.wait_connected()
        yield Served(link, flight, config, task)
    finally:
        await link.stop()
        try:
            if not task.done():
                async with asyncio.timeout(5):
                    await task
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
