"""What the loop needs of the vehicle, the instruments and the recorder; the loop's events."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Awaitable, Callable
from typing import Any, Literal, Protocol

from companiond.sensors.readings import Depth, WaterSpeed, Wind
from companiond.state import VehicleState

# The loop's own logger: its events and throttled problems read as the loop's.
log = logging.getLogger("companiond.control.loop")

# How often a repeated problem is logged again (s).
LOG_REPEAT_S = 10.0

EventCallback = Callable[[str, str], None]
TickCallback = Callable[[], None]


class VehicleLink(Protocol):
    """What the loop needs of `companiond.vehicle.Vehicle` (a fake in unit tests)."""

    def snapshot(self) -> VehicleState | None:
        """The latest vehicle state."""
        ...

    @property
    def connected(self) -> bool:
        """True while the autopilot link is up."""
        ...

    async def send_setpoint(self, lat: float, lon: float, speed_m_s: float | None = None) -> None:
        """Send a position target (PX4 drives it at its own cruise: a speed is refused)."""
        ...

    async def send_velocity(
        self, v_north_m_s: float, v_east_m_s: float, *, toward: tuple[float, float]
    ) -> None:
        """Send a velocity-only setpoint (PX4 flies |v| over ground, bow along v), toward
        the (lat, lon) carrot it was computed for."""
        ...

    def set_engaging(self, on: bool) -> None:
        """A start or resume is entering OFFBOARD (its setpoints may go out in a mode that
        is not ours), or no longer."""
        ...

    async def hold(self) -> None:
        """Stop offboard; the boat holds."""
        ...

    def hold_soon(self) -> Awaitable[None]:
        """`hold()` with its command sent before this returns; await it for the result."""
        ...

    async def return_to_launch(self) -> None:
        """PX4's RTL."""
        ...

    def kick(self) -> None:
        """Tell the watchdog the loop is alive."""
        ...


class ReadingSource(Protocol):
    """What the loop reads of `companiond.sensors.hub.SensorHub` for the recorder."""

    def latest_wind(self, now: float | None = None) -> Wind | None:
        """The newest fresh wind reading."""
        ...

    def latest_water(
        self, now: float | None = None, sentence: Literal["VBW", "VHW"] | None = None
    ) -> WaterSpeed | None:
        """The newest fresh water-speed reading (of `sentence`, or either)."""
        ...

    def latest_depth(self, now: float | None = None) -> Depth | None:
        """The newest fresh depth reading."""
        ...


class SampleSink(Protocol):
    """Where samples go (`companiond.boat.recorder.Recorder`)."""

    def write(self, record: dict[str, Any]) -> None:
        """Queue one record; never blocks."""
        ...


class Events:
    """The loop's event callbacks, and its once-every-few-seconds log of a repeated problem."""

    def __init__(self) -> None:
        self.callbacks: list[EventCallback] = []
        self._logged: dict[str, float] = {}

    def emit(self, kind: str, text: str) -> None:
        """Call every callback with ``(kind, text)``; a failing callback is logged, not raised."""
        for cb in list(self.callbacks):
            try:
                cb(kind, text)
            except Exception:
                log.exception("control loop event callback %r failed", cb)

    def log_every(self, key: str, text: str, level: int = logging.WARNING) -> None:
        """Log `text` unless the same `key` was logged within the last LOG_REPEAT_S."""
        now = time.monotonic()
        if now - self._logged.get(key, -math.inf) >= LOG_REPEAT_S:
            self._logged[key] = now
            log.log(level, "%s", text)
