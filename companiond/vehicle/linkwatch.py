"""The link watch: telemetry silence becomes link_lost, its return link_restored (rates and
origin asked again); a serial connection is re-added after a while without a link."""

from __future__ import annotations

import asyncio
import logging
import time
from typing import Final

from companiond.aio import sleep_on_grid
from companiond.vehicle.origin import OriginTracking

log = logging.getLogger("companiond.vehicle.session")

# Telemetry rates asked of PX4.
POSITION_RATE_HZ: Final = 10.0
SLOW_RATE_HZ: Final = 2.0
# PX4's local position only tells an origin reset (ORIGIN_MISMATCH_S of disagreement): its
# 10 Hz default would cost a callback each 0.1 s for nothing.
LOCAL_RATE_HZ: Final = 2.0
# GPS_RAW_INT: a lost fix is seen within a fifth of a second.
GNSS_RATE_HZ: Final = 5.0
# After this long without a link, a serial connection is added again (a USB adapter
# that was unplugged comes back as a new device).
READD_AFTER_S: Final = 5.0
# The link watch's tick (on the instruments' grid): events and re-adds only; the loop's
# failsafe reads the link itself each tick. Small against the 3 s heartbeat timeout.
LINK_POLL_S: Final = 0.2


class LinkWatch(OriginTracking):
    """Watches the link and recovers from its loss."""

    async def _set_rates(self) -> None:
        """Ask PX4 for telemetry rates; a refusal is logged, the defaults still work."""
        from mavsdk.exceptions import MavsdkError

        t = self._telemetry
        rates = [
            ("position", t.set_rate_position, POSITION_RATE_HZ),
            ("velocity", t.set_rate_velocity_ned, POSITION_RATE_HZ),
            ("battery", t.set_rate_battery, SLOW_RATE_HZ),
            ("local position", t.set_rate_position_velocity_ned, LOCAL_RATE_HZ),
            ("GNSS", t.set_rate_gps_info, GNSS_RATE_HZ),
        ]
        for name, setter, hz in rates:
            try:
                await self._mav(setter(hz))
            except MavsdkError as exc:
                log.warning("PX4 refused %s telemetry at %.0f Hz: %s", name, hz, exc)

    async def _watch_link(self) -> None:
        """Turn heartbeat/telemetry silence into link_lost and its return into link_restored."""
        refetch: asyncio.Task[None] | None = None
        assert self._tg is not None  # started by _run
        while True:
            await sleep_on_grid(LINK_POLL_S)  # wakes with the instrument reader
            self.drain()
            up = self.connected
            now = time.monotonic()
            if up == self._link_up:
                if not up and self._down_since is not None:
                    await self._maybe_readd(now)
                continue
            self._link_up = up
            if not up:
                self._down_since = now
                self._readd_at = now + READD_AFTER_S
                text = (
                    f"no telemetry from the autopilot for {self._cfg.heartbeat_timeout_s:.1f} s; "
                    "sending nothing until it returns"
                )
                log.error("link lost: %s", text)
                self._emit("link_lost", text)
            else:
                down_for = now - (self._down_since or now)
                self._down_since = None
                text = (
                    f"autopilot link back after {down_for:.1f} s (mode {self.latest.flight_mode})"
                )
                log.warning("link restored: %s", text)
                self._emit("link_restored", text)
                if refetch is None or refetch.done():
                    refetch = self._tg.create_task(self._after_restore(), name="vehicle restore")

    async def _after_restore(self) -> None:
        await self._set_rates()
        if not await self._fetch_origin():
            await self._origin_until_known()

    async def _maybe_readd(self, now: float) -> None:
        """For a serial link, re-add the connection after a while without a link."""
        url = self._cfg.connection
        if not url.startswith("serial://"):
            return
        if self._readd_at is None or now < self._readd_at:
            return
        self._readd_at = now + READD_AFTER_S
        log.warning("re-adding the autopilot connection %s", url)
        try:
            if self._conn_handle is not None:
                await self._mav(self._mavsdk.remove_connection(self._conn_handle))
            self._conn_handle = await self._mav(self._mavsdk.add_any_connection(url))
        except Exception as exc:
            self._conn_handle = None
            log.warning("re-adding %s failed: %s; trying again later", url, exc)
