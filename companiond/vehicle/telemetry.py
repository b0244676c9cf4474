"""The vehicle's telemetry: the latest of each MAVSDK stream, folded into one VehicleState.

`TelemetryCache` takes each stream's items (its methods are the stream handlers) and
assembles a `VehicleState` on demand; `subscribe_stream` feeds one MAVSDK stream to a
handler on the event loop. Pure bookkeeping: no commands, no policy.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Callable
from typing import Any

from companiond.geo import Origin, bearing_of, valid_lat_lon
from companiond.state import VehicleState

log = logging.getLogger(__name__)


def mode_name(mode: Any) -> str:
    """A MAVSDK FlightMode enum as PX4's name for it."""
    name = str(getattr(mode, "name", mode))
    return "RTL" if name == "RETURN_TO_LAUNCH" else name


class TelemetryCache:
    """The latest position, velocity, heading, mode, arming, battery and health."""

    def __init__(self) -> None:
        self.lat = math.nan
        self.lon = math.nan
        self.position_t: float | None = None  # monotonic receipt of the last fix
        self.position_changed_t = 0.0  # monotonic time the fix last changed value
        self.v_north = 0.0
        self.v_east = 0.0
        self.heading_rad: float | None = None
        self.flight_mode = "UNKNOWN"
        self.armed = False
        self.battery: float | None = None
        self.health: Any = None
        self.last_rx = -math.inf  # any telemetry at all: the downlink's pulse
        self.changed = asyncio.Event()
        # Called after each new fix, on the event loop (telemetry goes out on fresh samples).
        self.fix_listeners: list[Callable[[], None]] = []

    def touch(self) -> None:
        """Something arrived."""
        self.last_rx = time.monotonic()
        self.changed.set()

    def on_position(self, p: Any) -> None:
        """A Position (lat/lon); one without a fix is ignored."""
        lat, lon = float(p.latitude_deg), float(p.longitude_deg)
        self.touch()
        if not valid_lat_lon(lat, lon):
            log.debug("ignoring position without a fix: (%s, %s)", lat, lon)
            return
        now = time.monotonic()
        if (lat, lon) != (self.lat, self.lon):
            self.position_changed_t = now
        self.lat, self.lon = lat, lon
        self.position_t = now
        for listener in self.fix_listeners:
            listener()

    def on_velocity(self, v: Any) -> None:
        """A VelocityNed."""
        vn, ve = float(v.north_m_s), float(v.east_m_s)
        self.touch()
        if math.isfinite(vn) and math.isfinite(ve):
            self.v_north, self.v_east = vn, ve

    def on_heading(self, h: Any) -> None:
        """A Heading (degrees)."""
        deg = float(h.heading_deg)
        self.touch()
        if math.isfinite(deg):
            self.heading_rad = math.radians(deg) % (2.0 * math.pi)

    def on_flight_mode(self, mode: Any) -> tuple[str, str] | None:
        """A FlightMode; returns (old, new) when it changed."""
        name = mode_name(mode)
        self.touch()
        if name == self.flight_mode:
            return None
        old, self.flight_mode = self.flight_mode, name
        return old, name

    def on_armed(self, armed: Any) -> None:
        """The armed flag."""
        self.touch()
        self.armed = bool(armed)

    def on_battery(self, b: Any) -> None:
        """A Battery (remaining percent)."""
        pct = float(b.remaining_percent)
        self.touch()
        self.battery = min(max(pct / 100.0, 0.0), 1.0) if math.isfinite(pct) else None

    def on_health(self, h: Any) -> None:
        """A Health report."""
        self.touch()
        self.health = h

    def local_mismatch_m(self, pv: Any, origin: Origin | None) -> float | None:
        """How far PX4's local position (PositionVelocityNed) is from our fix through
        `origin`; None when either is unknown."""
        if origin is None or self.position_t is None:
            return None
        pn, pe = float(pv.position.north_m), float(pv.position.east_m)
        if not (math.isfinite(pn) and math.isfinite(pe)):
            return None
        n, e = origin.to_ned(self.lat, self.lon)
        return math.hypot(n - pn, e - pe)

    def snapshot(self, connected: bool) -> VehicleState | None:
        """The latest vehicle state; None before the first position arrives."""
        if self.position_t is None:
            return None
        heading = self.heading_rad
        if heading is None:
            # No heading yet: the course over ground is the best a boat has.
            heading = bearing_of(self.v_north, self.v_east)
        return VehicleState(
            t=time.monotonic(),
            lat=self.lat,
            lon=self.lon,
            v_north_m_s=self.v_north,
            v_east_m_s=self.v_east,
            heading_rad=heading,
            flight_mode=self.flight_mode,
            armed=self.armed,
            battery_remaining=self.battery,
            connected=connected,
            position_t=self.position_t,
            position_changed_t=self.position_changed_t,
            position_ok=None if self.health is None else bool(self.health.is_global_position_ok),
        )


def subscribe_stream(
    loop: asyncio.AbstractEventLoop, plugin: Any, name: str, handle: Callable[[Any], None]
) -> Any:
    """Subscribe `handle` to the stream `name` of a synchronous MAVSDK telemetry plugin;
    each item reaches it on `loop`. Returns the subscription (for `unsubscribe_<name>`).

    Not the asyncio plugin's `subscribe_*()` iterators: each of those hops MAVSDK's thread,
    an asyncio.Queue and a task per item; here an item is one call on the loop. A handler
    that fails is logged (the first time with its traceback) and gets the next item.
    """
    failures = 0

    def on_loop(item: Any) -> None:
        nonlocal failures
        try:
            handle(item)
        except Exception:
            failures += 1
            if failures == 1:
                log.exception("telemetry stream %s: handling an item failed", name)
            elif failures % 100 == 0:
                log.error("telemetry stream %s: %d items failed to handle", name, failures)  # noqa: TRY400

    def on_thread(item: Any, _user_data: Any) -> None:
        with contextlib.suppress(RuntimeError):  # the loop has closed: teardown
            loop.call_soon_threadsafe(on_loop, item)

    return getattr(plugin, f"subscribe_{name}")(on_thread)
