"""MAVSDK's own log lines, routed into Python logging (once per process)."""

from __future__ import annotations

import logging
from typing import Any

_logs_routed = False


def route_mavsdk_logs() -> None:
    """Send MAVSDK's own log lines to Python logging (once per process)."""
    global _logs_routed  # noqa: PLW0603 - MAVSDK's log hook is process-wide itself
    if _logs_routed:
        return
    from mavsdk import log_subscribe
    from mavsdk.logging import LogLevel

    mlog = logging.getLogger("mavsdk")
    levels = {
        LogLevel.DEBUG: logging.DEBUG,
        LogLevel.INFO: logging.INFO,
        LogLevel.WARN: logging.WARNING,
        LogLevel.ERROR: logging.ERROR,
    }

    def handler(level: Any, message: str, file: str | None, line: int) -> bool:
        mlog.log(levels.get(level, logging.INFO), "%s", message)
        return True

    log_subscribe(handler)
    _logs_routed = True
