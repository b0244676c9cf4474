"""The publishers: telemetry at its rate (QoS 0, dropped while away) and the retained state.

Telemetry goes out driven by fresh vehicle samples, a timer covering a pause in them; the
state is compared and published when something says it changed, and polled once a second
for what changes without an event.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable
from typing import Any, Protocol

import aiomqtt
from aiomqtt import MqttCodeError, MqttError
from paho.mqtt import client as paho

from companiond.aio import wait_event
from companiond.config import MqttConfig
from companiond.mqtt.stats import MqttStats
from companiond.mqtt.topics import Topics
from companiond.published import State, Telemetry

log = logging.getLogger(__name__)

# Flight events, commands and reconnects publish the state at once; the poll only catches
# what changes without an event (armed by the pilot, a port's status, the recorder's error),
# which telemetry carries at its own rate where it matters: once a second is enough.
STATE_POLL_S = 1.0


class Provider(Protocol):
    """What the MQTT side publishes: the latest telemetry and the current state."""

    def telemetry(self) -> Telemetry | None:
        """The latest telemetry, or None when there is nothing to say yet."""
        ...

    def state(self) -> State:
        """The current state (mission, control, health)."""
        ...


class Publishers:
    """Telemetry and state for one vehicle, on whichever connection is up."""

    def __init__(
        self,
        cfg: MqttConfig,
        provider: Provider,
        stats: MqttStats,
        link_health: Callable[[], dict[str, Any]],
    ) -> None:
        self.cfg = cfg
        self.topics = Topics(cfg.prefix)
        self.stats = stats
        self._provider = provider
        self._link_health = link_health
        self._state_event = asyncio.Event()
        self._sample_event = asyncio.Event()
        self._sample_due = -math.inf  # monotonic time before which a fresh sample waits
        self._last_state: bytes | None = None

    def sample_wanted(self) -> bool:
        """True when a fresh vehicle sample would go out as telemetry now (any thread)."""
        return time.monotonic() >= self._sample_due

    def sample_ready(self, t: float | None = None) -> None:
        """A fresh vehicle sample exists, received at monotonic `t` (default now)."""
        # Not due yet (fixes come faster than telemetry): no wakeup for a sample it would skip.
        # Judged by the receipt: a fix handed over late must not take the place of the next.
        if (time.monotonic() if t is None else t) >= self._sample_due:
            self._sample_event.set()

    def state_changed(self) -> None:
        """Ask for the state to be compared and, if changed, published now."""
        self._state_event.set()

    def forget_state(self) -> None:
        """The next state is published whether changed or not (a new connection)."""
        self._last_state = None

    async def telemetry_loop(self, client: aiomqtt.Client) -> None:
        """Publish telemetry at `mqtt.telemetry_hz` until cancelled."""
        loop = asyncio.get_running_loop()
        period = 1.0 / self.cfg.telemetry_hz
        last = -float("inf")
        deadline = loop.time() + period
        while True:
            nudged = False
            timeout = max(0.0, deadline - loop.time())
            nudged = await wait_event(self._sample_event, timeout)
            self._sample_event.clear()
            now = loop.time()
            if nudged:
                if now - last < 0.9 * period:
                    continue
                # Driven by samples: the timer only covers a pause in them.
                deadline = now + 1.5 * period
            else:
                deadline += period
                if deadline <= now:  # fell behind: skip the missed slots, do not burst
                    deadline = now + period
            try:
                telemetry = self._provider.telemetry()
            except Exception:
                # The provider's bug must not take the connection (and the commands) down.
                self._provider_failed("telemetry")
                continue
            if telemetry is None:
                continue
            last = now
            self._sample_due = time.monotonic() + 0.9 * period
            try:
                await client.publish(
                    self.topics.telemetry, telemetry.to_json(), qos=0, timeout=period
                )
                self.stats.telemetry_sent += 1
            except MqttCodeError as exc:
                if exc.rc in (paho.MQTT_ERR_NO_CONN, paho.MQTT_ERR_CONN_LOST):
                    raise
                self.stats.telemetry_dropped += 1
            except MqttError:
                # A slow socket: this sample is dropped, the next one is fresher anyway.
                self.stats.telemetry_dropped += 1

    async def state_loop(self, client: aiomqtt.Client) -> None:
        """Publish the state when it changes (and on the poll) until cancelled."""
        loop = asyncio.get_running_loop()
        while True:
            # The poll on the grid of aio.sleep_on_grid: it wakes with the other ticks.
            await wait_event(self._state_event, STATE_POLL_S - loop.time() % STATE_POLL_S)
            self._state_event.clear()
            await self.publish_state(client)

    async def publish_state(self, client: aiomqtt.Client) -> None:
        """Publish the state (retained) if it differs from the last one published."""
        try:
            state = self._provider.state()
            health = {**state.health, "mqtt": self._link_health()}
            payload = state.model_copy(update={"health": health}).to_json()
        except Exception:
            self._provider_failed("state")
            return
        if payload == self._last_state:
            return
        await client.publish(self.topics.state, payload, qos=1, retain=True)
        self._last_state = payload
        self.stats.state_sent += 1

    def _provider_failed(self, what: str) -> None:
        self.stats.provider_errors += 1
        # The first failure with its traceback, then one line per hundred.
        if self.stats.provider_errors == 1:
            log.exception("building the %s failed", what)
        elif self.stats.provider_errors % 100 == 0:
            log.error("building the %s keeps failing (%d times)", what, self.stats.provider_errors)
