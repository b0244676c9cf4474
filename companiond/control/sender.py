"""Sending setpoints: checked finite, moved inside the fence, handed to the vehicle, counted."""

from __future__ import annotations

from collections.abc import Callable

from companiond import geo
from companiond.config import FailsafeConfig
from companiond.control.commanding import Flying
from companiond.control.ports import Events, VehicleLink
from companiond.control.schedule import TickStats
from companiond.control.steering import SetpointInfo, finite_setpoint
from companiond.fence import Fence
from companiond.state import VehicleState

# What to do about a refused setpoint (the executor pauses the mission and holds).
RefuseCallback = Callable[[Flying | None, str], None]


class SetpointSender:
    """The one way a setpoint reaches the vehicle: nothing non-finite or outside the fence."""

    def __init__(
        self,
        *,
        vehicle: VehicleLink,
        fence: Fence | None,
        cfg: FailsafeConfig,
        stats: TickStats,
        events: Events,
        now: Callable[[], float],
        on_refuse: RefuseCallback,
    ) -> None:
        self.vehicle = vehicle
        self.fence = fence
        self.cfg = cfg
        self.stats = stats
        self.events = events
        self._now = now
        self._on_refuse = on_refuse

    def checked(self, sp: SetpointInfo, origin: geo.Origin) -> SetpointInfo:
        """The setpoint moved inside the fence (by its margin) if it would leave it."""
        if self.fence is None:
            return sp
        clip = self.fence.clip(sp.lat, sp.lon, self.cfg.fence_margin_m)
        if not clip.clipped:
            return sp
        self.stats.clipped += 1
        self.events.log_every(
            "clip",
            f"setpoint {clip.moved_m:.1f} m outside the fence's margin: moved inside",
        )
        n, e = origin.to_ned(clip.lat, clip.lon)
        return SetpointInfo(n, e, clip.lat, clip.lon, sp.speed_m_s)

    def refuse(self, f: Flying | None, why: str) -> None:
        """Count a setpoint that must not go out, and have the boat stopped."""
        self.stats.refused += 1
        self._on_refuse(f, why)

    async def send(self, sp: SetpointInfo, snap: VehicleState, f: Flying | None) -> bool:
        """Hand one setpoint to the vehicle; True when it went out."""
        if not finite_setpoint(sp):
            self.refuse(f, f"non-finite setpoint {sp}")
            return False
        try:
            await self.vehicle.send_setpoint(sp.lat, sp.lon, sp.speed_m_s)
        except ValueError as exc:
            self.refuse(f, str(exc))
            return False
        except Exception as exc:  # VehicleError and MAVSDK errors: the link's business
            self.stats.send_errors += 1
            self.events.log_every("send", f"setpoint not sent: {exc}")
            return False
        self.stats.sent += 1
        if snap.position_t:
            self.stats.latency.append(self._now() - snap.position_t)
        return True
