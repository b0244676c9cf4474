"""The vehicle's telemetry: the latest of each MAVSDK stream, folded into one VehicleState.

`TelemetryCache` takes each stream's items (its methods are the stream handlers) and
assembles a `VehicleState` on demand; `subscribe_stream` feeds one MAVSDK stream to a
handler on the event loop, through a `StreamInbox` shared by all streams. Pure
bookkeeping: no commands, no policy.

Why an inbox: MAVSDK calls back on its own threads, and handing each item to the loop with
`call_soon_threadsafe` wakes the loop once per item or nearly (position, velocity and heading
come from one MAVLink message, three callbacks). A wakeup costs ~0.3 ms of CPU on these
machines, far more than the item. So items are stamped with their receipt time on MAVSDK's
thread and queued; the loop is woken only for an *urgent* one (a mode or arming change, a
fix somebody waits for) and otherwise takes the queue when it next reads the vehicle
(`drain`, called by every reader of the cache) or on its next grid tick.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from companiond.geo import Origin, bearing_of, valid_lat_lon
from companiond.state import VehicleState

log = logging.getLogger(__name__)

# A GNSS course older than this is not reported in the snapshot (s): the receiver's rate is
# 5-10 Hz, so it is a few missed reports, and the course loop then reads the estimator's.
GNSS_COURSE_MAX_AGE_S = 1.0
# GPS_RAW_INT's cog and vel are UINT16_MAX when unknown: MAVSDK hands them on as 655.35.
_UNKNOWN_CDEG = 655.0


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
        # How far the reported velocity says the boat went since the fix last changed: a
        # fix that stays put while this grows is frozen, at any speed.
        self.moved_since_change_m = 0.0
        self._velocity_t: float | None = None
        self.v_north = 0.0
        self.v_east = 0.0
        self.heading_rad: float | None = None
        self.flight_mode = "UNKNOWN"
        self.armed = False
        self.battery: float | None = None
        self.battery_t: float | None = None  # when the last battery report came
        self.health: Any = None
        self.gnss_fix_type: int | None = None
        self.gnss_satellites: int | None = None
        self.gnss_eph_m: float | None = None
        self.gnss_course_rad: float | None = None
        self.gnss_speed_m_s: float | None = None
        self.gnss_course_t = -math.inf  # monotonic receipt of the last known GNSS course
        self.last_rx = -math.inf  # any telemetry at all: the downlink's pulse
        self.changed = asyncio.Event()
        # Called after each new fix with its monotonic receipt time, on the event loop
        # (telemetry goes out on fresh samples).
        self.fix_listeners: list[Callable[[float], None]] = []

    def touch(self, t: float | None = None) -> None:
        """Something arrived (at monotonic time `t`, by default now)."""
        self.last_rx = time.monotonic() if t is None else max(t, self.last_rx)
        self.changed.set()

    def on_position(self, p: Any, t: float | None = None) -> None:
        """A Position (lat/lon) received at monotonic `t` (now by default); one without a
        fix is ignored."""
        lat, lon = float(p.latitude_deg), float(p.longitude_deg)
        self.touch(t)
        if not valid_lat_lon(lat, lon):
            log.debug("ignoring position without a fix: (%s, %s)", lat, lon)
            return
        now = time.monotonic() if t is None else t
        if (lat, lon) != (self.lat, self.lon):
            self.position_changed_t = now
            self.moved_since_change_m = 0.0
        self.lat, self.lon = lat, lon
        self.position_t = now
        for listener in self.fix_listeners:
            listener(now)

    def on_velocity(self, v: Any, t: float | None = None) -> None:
        """A VelocityNed."""
        vn, ve = float(v.north_m_s), float(v.east_m_s)
        self.touch(t)
        now = time.monotonic() if t is None else t
        if self._velocity_t is not None:
            # The speed held since the last sample (a stream at PX4's rate: ~0.1 s).
            dt = min(max(now - self._velocity_t, 0.0), 1.0)
            self.moved_since_change_m += math.hypot(self.v_north, self.v_east) * dt
        self._velocity_t = now
        if math.isfinite(vn) and math.isfinite(ve):
            self.v_north, self.v_east = vn, ve

    def on_heading(self, h: Any, t: float | None = None) -> None:
        """A Heading (degrees)."""
        deg = float(h.heading_deg)
        self.touch(t)
        if math.isfinite(deg):
            self.heading_rad = math.radians(deg) % (2.0 * math.pi)

    def on_flight_mode(self, mode: Any, t: float | None = None) -> tuple[str, str] | None:
        """A FlightMode; returns (old, new) when it changed."""
        name = mode_name(mode)
        self.touch(t)
        if name == self.flight_mode:
            return None
        old, self.flight_mode = self.flight_mode, name
        return old, name

    def on_armed(self, armed: Any, t: float | None = None) -> None:
        """The armed flag."""
        self.touch(t)
        self.armed = bool(armed)

    def on_battery(self, b: Any, t: float | None = None) -> None:
        """A Battery (remaining percent)."""
        pct = float(b.remaining_percent)
        self.touch(t)
        self.battery_t = time.monotonic() if t is None else t
        self.battery = min(max(pct / 100.0, 0.0), 1.0) if math.isfinite(pct) else None

    def on_health(self, h: Any, t: float | None = None) -> None:
        """A Health report."""
        self.touch(t)
        self.health = h

    def on_gps_info(self, g: Any, t: float | None = None) -> None:
        """A GpsInfo (GPS_RAW_INT's fix type and satellites)."""
        self.touch(t)
        try:
            self.gnss_fix_type = int(g.fix_type)
            sats = int(g.num_satellites)
            # GPS_RAW_INT's satellites_visible is UINT8_MAX when unknown (PX4 without GNSS).
            self.gnss_satellites = None if sats >= 255 else sats
        except (TypeError, ValueError):
            log.debug("ignoring a malformed GpsInfo %r", g)

    def on_raw_gps(self, r: Any, t: float | None = None) -> None:
        """A RawGps: its horizontal uncertainty is PX4's eph (GPS_RAW_INT h_acc).

        0 or NaN is "not reported" (a receiver without h_acc, or no fix at all)."""
        self.touch(t)
        eph = float(r.horizontal_uncertainty_m)
        self.gnss_eph_m = eph if math.isfinite(eph) and eph > 0.0 else None
        cog, vel = float(r.cog_deg), float(r.velocity_m_s)
        if all(math.isfinite(v) and 0.0 <= v < _UNKNOWN_CDEG for v in (cog, vel)):
            self.gnss_course_rad = math.radians(cog) % (2.0 * math.pi)
            self.gnss_speed_m_s = vel
            self.gnss_course_t = time.monotonic() if t is None else t
        else:  # the receiver does not know its course: none, not the last one
            self.gnss_course_rad = self.gnss_speed_m_s = None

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
        now = time.monotonic()
        # A course from a 3D fix only (GpsInfo's fix type is the same GPS_RAW_INT's).
        fix3d = self.gnss_fix_type is not None and self.gnss_fix_type >= 3
        fresh = fix3d and now - self.gnss_course_t <= GNSS_COURSE_MAX_AGE_S
        return VehicleState(
            t=now,
            lat=self.lat,
            lon=self.lon,
            v_north_m_s=self.v_north,
            v_east_m_s=self.v_east,
            heading_rad=heading,
            flight_mode=self.flight_mode,
            armed=self.armed,
            battery_remaining=self.battery,
            battery_t=self.battery_t,
            connected=connected,
            position_t=self.position_t,
            position_changed_t=self.position_changed_t,
            moved_since_change_m=self.moved_since_change_m,
            position_ok=None if self.health is None else bool(self.health.is_global_position_ok),
            gnss_fix_type=self.gnss_fix_type,
            gnss_satellites=self.gnss_satellites,
            gnss_eph_m=self.gnss_eph_m,
            gnss_course_rad=self.gnss_course_rad if fresh else None,
            gnss_speed_m_s=self.gnss_speed_m_s if fresh else None,
        )


Handler = Callable[[Any, float], None]
"""Takes one stream item and its monotonic receipt time, on the event loop."""

# Items queued before the loop is woken whatever their urgency (a loop that reads nothing).
INBOX_WAKE_AT = 64


class StreamInbox:
    """Stream items from MAVSDK's threads, queued for the event loop; see the module doc."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._items: deque[tuple[Handler, Any, float]] = deque()
        self._scheduled = False
        self.wakeups = 0  # times an item woke the loop

    def put(self, handle: Handler, item: Any, *, urgent: bool) -> None:
        """Queue one item (any thread); wake the loop for it when `urgent`."""
        items = self._items
        items.append((handle, item, time.monotonic()))
        # Append, then look at the flag (the loop clears it, then drains): no item is left
        # behind by a drain that was already scheduled.
        if (urgent or len(items) >= INBOX_WAKE_AT) and not self._scheduled:
            self._scheduled = True
            self.wakeups += 1
            with contextlib.suppress(RuntimeError):  # the loop has closed: teardown
                self._loop.call_soon_threadsafe(self._scheduled_drain)

    def _scheduled_drain(self) -> None:
        self._scheduled = False
        self.drain()

    def drain(self) -> None:
        """Hand every queued item to its handler, in arrival order (on the event loop)."""
        items = self._items
        while items:
            handle, item, t = items.popleft()
            handle(item, t)


def subscribe_stream(
    inbox: StreamInbox,
    plugin: Any,
    name: str,
    handle: Handler,
    urgent: Callable[[], bool] | bool = True,
) -> Any:
    """Subscribe `handle` to the stream `name` of a synchronous MAVSDK telemetry plugin;
    each item reaches it on the inbox's loop. Returns the subscription (for
    `unsubscribe_<name>`).

    `urgent` says whether an item wakes the loop at once (a predicate is asked on MAVSDK's
    thread, per item: it must be a quick read); otherwise it waits for the next drain. Not
    the asyncio plugin's `subscribe_*()` iterators: each of those hops MAVSDK's thread, an
    asyncio.Queue and a task per item. A handler that fails is logged (the first time with
    its traceback) and gets the next item.
    """
    failures = 0

    def on_loop(item: Any, t: float) -> None:
        nonlocal failures
        try:
            handle(item, t)
        except Exception:
            failures += 1
            if failures == 1:
                log.exception("telemetry stream %s: handling an item failed", name)
            elif failures % 100 == 0:
                log.error("telemetry stream %s: %d items failed to handle", name, failures)  # noqa: TRY400

    put = inbox.put
    if isinstance(urgent, bool):
        flag = urgent

        def on_thread(item: Any, _user_data: Any) -> None:
            put(on_loop, item, urgent=flag)

    else:
        wanted = urgent

        def on_thread(item: Any, _user_data: Any) -> None:
            put(on_loop, item, urgent=wanted())

    return getattr(plugin, f"subscribe_{name}")(on_thread)
