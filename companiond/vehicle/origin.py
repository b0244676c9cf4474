"""PX4's local origin: fetched at connect and after a recovery, and fetched again when PX4's
local position stops agreeing with ours (an EKF reset moved it)."""

from __future__ import annotations

import asyncio
import itertools
import logging
import math
import time
from typing import Any, Final

from companiond.geo import Origin
from companiond.vehicle.core import VehicleCore

log = logging.getLogger("companiond.vehicle.session")

ORIGIN_TIMEOUT_S: Final = 5.0
ORIGIN_RETRY_S: Final = 5.0
# PX4's local position this far from ours (its global position through our origin), for
# this long, means PX4 moved its origin (an EKF reset): fetch it again.
ORIGIN_MISMATCH_M: Final = 5.0
ORIGIN_MISMATCH_S: Final = 1.0


class OriginTracking(VehicleCore):
    """Keeps `_origin` PX4's: fetched, retried until known, dropped on a reset."""

    def _on_local(self, pv: Any, t: float | None = None) -> None:
        origin = self._origin
        off = self.latest.local_mismatch_m(pv, origin)
        now = time.monotonic() if t is None else t
        if off is None or off <= ORIGIN_MISMATCH_M:
            if off is not None:
                self._origin_mismatch_since = None
            return
        if self._origin_mismatch_since is None:
            self._origin_mismatch_since = now
            return
        if now - self._origin_mismatch_since < ORIGIN_MISMATCH_S or self._tg is None:
            return
        log.warning(
            "PX4's local position is %.1f m from ours through origin %s: PX4 moved its origin; "
            "sending global setpoints until the new one is known",
            off,
            origin,
        )
        self._emit("origin", "PX4 moved its local origin; fetching it again")
        self._origin = None
        self._origin_mismatch_since = None
        self._tg.create_task(self._origin_until_known(), name="vehicle origin")

    async def _fetch_origin(self) -> bool:
        """Ask PX4 for its GPS global origin; True when known."""
        from mavsdk.exceptions import MavsdkError

        try:
            o = await asyncio.wait_for(
                self._mav(self._telemetry.get_gps_global_origin()), timeout=ORIGIN_TIMEOUT_S
            )
            origin = Origin(float(o.latitude_deg), float(o.longitude_deg), _finite_or_zero(o))
        except (MavsdkError, TimeoutError, ValueError) as exc:
            log.warning(
                "PX4 did not give its GPS global origin (%s); sending global setpoints until "
                "it does",
                exc or "timeout",
            )
            return False
        if self._origin is not None and (self._origin.lat, self._origin.lon) != (
            origin.lat,
            origin.lon,
        ):
            log.warning("PX4's origin moved from %s to %s (did PX4 restart?)", self._origin, origin)
        self._origin = origin
        log.info("PX4 local origin: %.7f, %.7f", origin.lat, origin.lon)
        return True

    async def _origin_until_known(self) -> None:
        for attempt in itertools.count(1):
            if await self._fetch_origin():
                return
            log.debug("origin attempt %d failed; next in %.0f s", attempt, ORIGIN_RETRY_S)
            await asyncio.sleep(ORIGIN_RETRY_S)


def _finite_or_zero(o: Any) -> float:
    alt = float(getattr(o, "altitude_m", 0.0))
    return alt if math.isfinite(alt) else 0.0
