"""The broker connection itself: aiomqtt's client, built from the config, and what it hides.

aiomqtt ignores a PUBACK that refuses a publish; `Client` overrides its private hook to
report one. Nothing here decides what to do about it: the link does.
"""

from __future__ import annotations

import asyncio
import logging
import ssl
from collections.abc import Callable
from typing import Any, cast

import aiomqtt
from paho.mqtt import client as paho
from paho.mqtt.properties import Properties
from paho.mqtt.reasoncodes import ReasonCode

from companiond.config import MqttConfig
from companiond.mqtt.topics import Topics

# paho's own outgoing queue; a bound here keeps a stalled socket from eating memory.
MAX_QUEUED_OUTGOING = 256


# MQTT 5's DISCONNECT reason "Packet too large": the broker refused what we sent.
PACKET_TOO_LARGE = 0x95


class Client(aiomqtt.Client):
    """aiomqtt's client, keeping what aiomqtt ignores: a PUBACK that refuses a publish, the
    broker's maximum packet size (MQTT 5 CONNACK) and why the broker disconnected us."""

    on_denied: Callable[[str], None] | None = None
    # What the broker takes at most (None: it did not say; paho does not enforce it).
    max_packet_size: int | None = None
    # The reason code of the broker's DISCONNECT (MQTT 5), or None.
    disconnect_reason: int | None = None

    def _on_connect(
        self,
        client: paho.Client,
        userdata: Any,
        flags: paho.ConnectFlags,
        reason_code: ReasonCode,
        properties: Properties | None = None,
    ) -> None:
        size = getattr(properties, "MaximumPacketSize", None)
        self.max_packet_size = size if isinstance(size, int) and size > 0 else None
        super()._on_connect(client, userdata, flags, reason_code, properties)

    def _on_disconnect(
        self,
        client: paho.Client,
        userdata: Any,
        flags: paho.DisconnectFlags,
        reason_code: ReasonCode,
        properties: Properties | None = None,
    ) -> None:
        value = getattr(reason_code, "value", None)
        if isinstance(value, int) and value >= 0x80:
            self.disconnect_reason = value
        super()._on_disconnect(client, userdata, flags, reason_code, properties)

    def _on_publish(
        self,
        client: paho.Client,
        userdata: Any,
        mid: int,
        reason_code: ReasonCode,
        properties: Properties,
    ) -> None:
        # MQTT 5 only: a 3.1.1 broker acknowledges a denied publish like any other.
        if getattr(reason_code, "is_failure", False) and self.on_denied is not None:
            self.on_denied(str(reason_code))
        super()._on_publish(client, userdata, mid, reason_code, properties)


def default_client_id(cfg: MqttConfig) -> str:
    """`companiond-<vehicle_id>[-<username>]`: another account cannot take this session over."""
    base = f"companiond-{cfg.vehicle_id}"
    return f"{base}-{cfg.username}" if cfg.username else base


def make_client(
    cfg: MqttConfig,
    client_id: str,
    inbox: Callable[[int], asyncio.Queue[aiomqtt.Message]],
    *,
    pending_calls: int,
) -> Client:
    """A client for `cfg` (TLS, credentials, the `offline` Last Will, clean session)."""
    tls_params = None
    if cfg.tls is not None:
        tls_params = aiomqtt.TLSParameters(
            ca_certs=str(cfg.tls.ca_certs) if cfg.tls.ca_certs else None,
            certfile=str(cfg.tls.certfile) if cfg.tls.certfile else None,
            keyfile=str(cfg.tls.keyfile) if cfg.tls.keyfile else None,
            cert_reqs=ssl.CERT_REQUIRED,
        )
    v5 = cfg.protocol == "5"
    client = Client(
        cfg.host,
        cfg.port,
        username=cfg.username,
        password=cfg.password.get_secret_value() if cfg.password is not None else None,
        identifier=client_id,
        protocol=aiomqtt.ProtocolVersion.V5 if v5 else aiomqtt.ProtocolVersion.V311,
        will=aiomqtt.Will(Topics(cfg.prefix).status, b"offline", qos=1, retain=True),
        clean_session=None if v5 else True,
        keepalive=cfg.keepalive_s,
        timeout=10.0,
        # aiomqtt builds its queue as queue_type(maxsize=...): a factory keeps a handle.
        queue_type=cast("type[asyncio.Queue[aiomqtt.Message]]", inbox),
        max_queued_outgoing_messages=MAX_QUEUED_OUTGOING,
        tls_params=tls_params,
        tls_insecure=cfg.tls.insecure if cfg.tls is not None else None,
        logger=logging.getLogger(f"{__name__}.paho"),
    )
    # aiomqtt warns past 10 publishes awaiting their acknowledgement; the link's windows
    # are more by design.
    client.pending_calls_threshold = pending_calls
    return client


def refused(granted: Any) -> bool:
    """True when a SUBACK refused the subscription (MQTT 3.1.1: 0x80; MQTT 5: codes >= 0x80)."""
    for code in granted if isinstance(granted, list | tuple) else ():
        value = getattr(code, "value", code)
        if isinstance(value, int) and value >= 0x80:
            return True
    return False
