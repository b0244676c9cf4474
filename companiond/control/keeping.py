"""Station keeping in the loop: each tick's target towards the point, and what it reports."""

from __future__ import annotations

import logging

from companiond.control.commanding import Commanding, Held
from companiond.control.executor import Executor
from companiond.control.ports import VehicleLink
from companiond.control.reactive import ReactiveCorrector
from companiond.control.sender import SetpointSender
from companiond.control.status import KeepInfo
from companiond.control.steering import SetpointInfo, Steering
from companiond.state import VehicleState

log = logging.getLogger("companiond.control.loop")


class StationKeeping:
    """Flies the station-keeping that the executor began (`Commanding.keep`)."""

    def __init__(
        self,
        *,
        vehicle: VehicleLink,
        cmd: Commanding,
        executor: Executor,
        sender: SetpointSender,
        steer: Steering,
        reactive: ReactiveCorrector | None,
    ) -> None:
        self.vehicle = vehicle
        self.cmd = cmd
        self.executor = executor
        self.sender = sender
        self.steer = steer
        self.reactive = reactive

    async def tick(self, snap: VehicleState, mono: float, dt: float) -> SetpointInfo | None:
        """Compute and send this tick's station-keeping setpoint; None when nothing was sent."""
        k = self.cmd.keep
        assert k is not None
        if k.until is not None and mono >= k.until:
            self.executor.keep_over(k, snap)
            return None
        if not self.vehicle.connected or not snap.connected:
            return None
        drift = None
        if self.reactive is not None:
            pred = self.reactive.predict(0.0)
            drift = pred.drift
        try:
            pos = k.origin.to_ned(snap.lat, snap.lon)
            settled = k.keeper.settled
            r = k.keeper.update(pos, snap.sog_m_s, snap.heading_rad, drift, dt)
        except ValueError as exc:
            self.sender.refuse(None, f"station-keeping: {exc}")
            return None
        if k.keeper.settled and not settled:
            # The drift since holding counts from where the boat came to rest.
            lat0, lon0 = k.point
            self.cmd.held = Held(lat0, lon0)
            log.info("station-keeping at %.7f, %.7f", lat0, lon0)
        lat, lon = k.origin.to_geodetic(r.target_n, r.target_e)
        sp = SetpointInfo(r.target_n, r.target_e, lat, lon, r.speed_m_s)
        sp = self.sender.checked(sp, k.origin)
        self.steer.drift = drift
        return await self.sender.send(sp, snap, None)

    def info(self, now: float) -> KeepInfo | None:
        """The station-keeping in progress, for the status."""
        k = self.cmd.keep
        if k is None:
            return None
        left = None if k.until is None else max(0.0, k.until - now)
        last = k.keeper.last
        lat, lon = k.point
        return KeepInfo(lat, lon, k.reason, None if last is None else last.error_m, left)
