"""Home Assistant MQTT discovery: one sensor config per telemetry entity, retained."""

from __future__ import annotations

import json
import logging
import re
from typing import Any

import aiomqtt

from companiond import __version__
from companiond.config import MqttConfig
from companiond.mqtt.topics import Topics

log = logging.getLogger(__name__)


async def publish_discovery(client: aiomqtt.Client, cfg: MqttConfig) -> None:
    """Publish every discovery config (retained QoS 1)."""
    for topic, config in homeassistant_configs(cfg).items():
        await client.publish(topic, json.dumps(config).encode(), qos=1, retain=True)
    log.info("published Home Assistant discovery under %s/", cfg.homeassistant_prefix)


def homeassistant_configs(cfg: MqttConfig) -> dict[str, dict[str, Any]]:
    """Home Assistant MQTT discovery configs (topic → payload) for the telemetry entities."""
    topics = Topics(cfg.prefix)
    node = f"companiond_{re.sub(r'[^A-Za-z0-9_-]', '_', cfg.vehicle_id)}"
    device = {
        "identifiers": [node],
        "name": f"companiond {cfg.vehicle_id}",
        "manufacturer": "companiond",
        "model": "surface vehicle companion",
        "sw_version": __version__,
    }

    def field_of(path: str) -> str:
        # Absent values are null in the telemetry; None renders as "unknown" in HA.
        head, _, tail = path.partition(".")
        if tail:
            return f"{{{{ value_json.{head}.{tail} if value_json.{head} is not none else none }}}}"
        return f"{{{{ value_json.{head} }}}}"

    entities: list[tuple[str, str, str, dict[str, Any]]] = [
        (
            "wind_speed",
            "Wind speed",
            "wind.speed_m_s",
            {
                "unit_of_measurement": "m/s",
                "device_class": "wind_speed",
                "state_class": "measurement",
            },
        ),
        (
            "wind_from",
            "Wind direction (from)",
            "wind.from_deg",
            {"unit_of_measurement": "°", "icon": "mdi:weather-windy"},
        ),
        (
            "current_speed",
            "Current speed",
            "current.speed_m_s",
            {"unit_of_measurement": "m/s", "device_class": "speed", "state_class": "measurement"},
        ),
        (
            "current_to",
            "Current direction (to)",
            "current.to_deg",
            {"unit_of_measurement": "°", "icon": "mdi:waves-arrow-right"},
        ),
        (
            "xte",
            "Cross-track error",
            "xte_m",
            {"unit_of_measurement": "m", "device_class": "distance", "state_class": "measurement"},
        ),
        (
            "battery",
            "Battery",
            "battery_pct",
            {"unit_of_measurement": "%", "device_class": "battery", "state_class": "measurement"},
        ),
        ("flight_mode", "Flight mode", "flight_mode", {"icon": "mdi:steering"}),
        ("control_mode", "Control mode", "control_mode", {"icon": "mdi:tune"}),
    ]
    out: dict[str, dict[str, Any]] = {}
    for key, name, path, extra in entities:
        out[f"{cfg.homeassistant_prefix}/sensor/{node}/{key}/config"] = {
            "name": name,
            "unique_id": f"{node}_{key}",
            "object_id": f"{node}_{key}",
            "state_topic": topics.telemetry,
            "value_template": field_of(path),
            "availability_topic": topics.status,
            "payload_available": "online",
            "payload_not_available": "offline",
            "expire_after": 30,
            "device": device,
            **extra,
        }
    return out
