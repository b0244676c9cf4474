"""A low-rate document published on its own topic: retained, and only when it changed.

The survey's `<prefix>/soundings` summary is one (docs/survey.md). Each `Periodic` runs as
one task of the connection's task group (`MqttLink._serve_tasks`), so it stops with it and
starts again, publishing at once, after every reconnect.
"""

from __future__ import annotations

import asyncio
import json
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import aiomqtt

log = logging.getLogger(__name__)


@dataclass(slots=True)
class Periodic:
    """Publish `source()` as JSON to `<prefix>/<suffix>` every `interval_s`, when it changed."""

    suffix: str
    source: Callable[[], dict[str, Any] | None]
    interval_s: float
    qos: int = 1
    retain: bool = True
    sent: int = 0
    _last: bytes | None = field(default=None, repr=False)

    async def run(self, client: aiomqtt.Client, prefix: str) -> None:
        """Until cancelled; the first publish right away (a reconnect republishes)."""
        self._last = None
        topic = f"{prefix}/{self.suffix}"
        while True:
            try:
                doc = self.source()
                payload = None if doc is None else json.dumps(doc, allow_nan=False).encode()
            except Exception:
                # The provider's bug must not take the connection (and the commands) down.
                log.exception("building %s failed", topic)
                payload = None
            if payload is not None and payload != self._last:
                await client.publish(topic, payload, qos=self.qos, retain=self.retain)
                self._last = payload
                self.sent += 1
            await asyncio.sleep(self.interval_s)
