"""The topic names of one vehicle, the sender a command topic names, and MQTT 5 reply-to."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

from paho.mqtt.properties import Properties

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class Topics:
    """The topic names of one vehicle."""

    prefix: str

    @property
    def status(self) -> str:
        """`online` / `offline`."""
        return f"{self.prefix}/status"

    @property
    def telemetry(self) -> str:
        """The telemetry stream."""
        return f"{self.prefix}/telemetry"

    @property
    def state(self) -> str:
        """The retained state."""
        return f"{self.prefix}/state"

    @property
    def cmd(self) -> str:
        """Incoming commands."""
        return f"{self.prefix}/cmd"

    @property
    def result(self) -> str:
        """Command results."""
        return f"{self.prefix}/cmd/result"

    @property
    def cmd_by(self) -> str:
        """Incoming commands of named senders: `cmd/by/<sender>` (a filter)."""
        return f"{self.prefix}/cmd/by/+"

    def sender(self, topic: str) -> str | None:
        """The sender a command topic names ("" for plain `cmd`); None: not a command topic."""
        if topic == self.cmd:
            return ""
        head = f"{self.prefix}/cmd/by/"
        if topic.startswith(head) and "/" not in topic[len(head) :] and len(topic) > len(head):
            return topic[len(head) :]
        return None


def as_bytes(payload: Any) -> bytes:
    """A message payload as bytes (aiomqtt may hand over bytes, bytearray, str or None)."""
    if isinstance(payload, bytes):
        return payload
    if isinstance(payload, bytearray):
        return bytes(payload)
    if payload is None:
        return b""
    return str(payload).encode()


def reply_to(props: Properties | None, results: str) -> tuple[str | None, bytes | None]:
    """The response topic (only under `results/`) and correlation data of an MQTT 5 command."""
    if props is None:
        return None, None
    topic = getattr(props, "ResponseTopic", None)
    correlation = getattr(props, "CorrelationData", None)
    if isinstance(topic, str) and (not topic or any(c in topic for c in "+#")):
        log.warning("ignored response topic %r: wildcards are not allowed", topic)
        topic = None
    elif isinstance(topic, str) and not topic.startswith(f"{results}/"):
        # Anywhere else a result could overwrite the status, the state or another
        # system's topics (a Home Assistant config): answered on `results` only.
        log.warning("ignored response topic %r: it must lie under %s/", topic, results)
        topic = None
    return (
        topic if isinstance(topic, str) else None,
        bytes(correlation) if isinstance(correlation, bytes | bytearray) else None,
    )
