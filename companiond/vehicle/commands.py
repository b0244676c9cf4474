"""What the daemon asks of PX4: arm, setpoints, OFFBOARD, HOLD, RTL, missions, fence, params."""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Awaitable, Sequence
from typing import Final

from companiond.fence import Zone
from companiond.geo import Origin, bearing_of, heading_deg, valid_lat_lon
from companiond.modes import Owner, whose_mode
from companiond.vehicle.core import CONFIRM_TIMEOUT_S, INFLIGHT_WAIT_S, VehicleCore
from companiond.vehicle.errors import VehicleError
from companiond.vehicle.params import ParamReading, read_float_params
from companiond.vehicle.px4_mission import mission_items
from companiond.vehicle.setpoints import (
    MAX_SETPOINT_RANGE_M,
    Setpoint,
    refuse_position_speed,
    validate_setpoint,
    validate_velocity,
)

log = logging.getLogger("companiond.vehicle.session")

STREAM_BEFORE_OFFBOARD_S: Final = 1.0  # PX4: setpoints streaming for a second before OFFBOARD


class VehicleCommands(VehicleCore):
    """The commands to PX4, each confirmed from telemetry; VehicleError when refused."""

    async def wait_healthy(self, timeout_s: float | None = None) -> None:
        """Wait until PX4 reports a global position and a home; raise VehicleError on timeout."""
        limit = self._cfg.health_timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + limit
        while True:
            missing = self._health_missing()
            if not missing:
                return
            left = deadline - time.monotonic()
            if left <= 0:
                raise VehicleError(
                    f"autopilot not healthy after {limit:.1f} s: {', '.join(missing)}"
                )
            await self._wait_change(left)

    async def arm(self) -> None:
        """Arm; raise VehicleError if PX4 refuses or does not report armed."""
        from mavsdk.exceptions import MavsdkError

        self._require_link("arm")
        try:
            await self._mav(self._action.arm())
        except MavsdkError as exc:
            raise VehicleError(f"arming refused: {exc}") from exc
        if not await self._wait_for(lambda: self.latest.armed, CONFIRM_TIMEOUT_S):
            raise VehicleError(f"PX4 accepted arming but is not armed after {CONFIRM_TIMEOUT_S} s")
        log.info("armed")

    async def disarm(self) -> None:
        """Disarm; raise VehicleError if PX4 refuses or does not report disarmed."""
        from mavsdk.exceptions import MavsdkError

        self._require_link("disarm")
        try:
            await self._mav(self._action.disarm())
        except MavsdkError as exc:
            raise VehicleError(f"disarming refused: {exc}") from exc
        if not await self._wait_for(lambda: not self.latest.armed, CONFIRM_TIMEOUT_S):
            raise VehicleError(
                f"PX4 accepted disarming but is still armed after {CONFIRM_TIMEOUT_S} s"
            )
        log.info("disarmed")

    async def send_setpoint(self, lat: float, lon: float, speed_m_s: float | None = None) -> None:
        """Send a position target; PX4's rover drives it at RO_SPEED_LIM.

        A speed is refused (ValueError): PX4 main's rover ignores a velocity sent with a
        position, so a caller that means a speed sends `send_velocity`. Raises ValueError
        for a bad target before anything is sent, VehicleError when the link is down or
        MAVSDK refuses. Yaw points from the boat to the target.
        """
        from mavsdk.asyncio.plugins.offboard import PositionGlobalYaw, PositionNedYaw
        from mavsdk.exceptions import MavsdkError

        refuse_position_speed(speed_m_s)
        validate_setpoint(lat, lon, None)
        north, east = self._local(lat, lon)
        self._refuse_hands_off()
        self._require_link("send a setpoint")
        yaw_deg = heading_deg(self._bearing_to(lat, lon))
        # The synchronous plugin, on the loop's thread: a setpoint only updates what MAVSDK
        # streams (~3 µs); the asyncio wrapper's executor round trip costs 50 times that.
        offboard = self._offboard_sync
        try:
            if north is not None and east is not None:
                offboard.set_position_ned(PositionNedYaw(north, east, 0.0, yaw_deg))
            else:
                position_global = PositionGlobalYaw(
                    lat, lon, 0.0, yaw_deg, PositionGlobalYaw.AltitudeType.REL_HOME
                )
                offboard.set_position_global(position_global)
        except MavsdkError as exc:
            raise VehicleError(f"setpoint refused by MAVSDK: {exc}") from exc
        self._sent(Setpoint(lat, lon, north, east, yaw_deg, None, time.monotonic()))

    async def send_velocity(
        self, v_north_m_s: float, v_east_m_s: float, *, toward: tuple[float, float]
    ) -> None:
        """Send a velocity-only setpoint: PX4's rover flies |v| over ground, bow along v.

        `toward` is the (lat, lon) carrot it was computed for (recorded, checked, never
        sent). Raises ValueError for a bad velocity or carrot before anything is sent,
        VehicleError when the link is down or MAVSDK refuses.
        """
        from mavsdk.asyncio.plugins.offboard import VelocityNedYaw
        from mavsdk.exceptions import MavsdkError

        validate_velocity(v_north_m_s, v_east_m_s)
        lat, lon = toward
        speed = math.hypot(v_north_m_s, v_east_m_s)
        validate_setpoint(lat, lon, speed)
        north, east = self._local(lat, lon)
        self._refuse_hands_off()
        self._require_link("send a setpoint")
        # PX4's rover reads the bow from the vector; the yaw sent says the same.
        yaw_deg = heading_deg(bearing_of(v_north_m_s, v_east_m_s))
        try:
            self._offboard_sync.set_velocity_ned(
                VelocityNedYaw(v_north_m_s, v_east_m_s, 0.0, yaw_deg)
            )
        except MavsdkError as exc:
            raise VehicleError(f"velocity setpoint refused by MAVSDK: {exc}") from exc
        sp = Setpoint(
            lat,
            lon,
            north,
            east,
            yaw_deg,
            speed,
            time.monotonic(),
            kind="velocity",
            v_north_m_s=v_north_m_s,
            v_east_m_s=v_east_m_s,
        )
        self._sent(sp)

    def set_engaging(self, on: bool) -> None:
        """A start or resume is entering OFFBOARD (True) or done (False): while on, a
        setpoint may go out in a mode that is not ours (`_refuse_hands_off`)."""
        self._engaging = on

    def _refuse_hands_off(self) -> None:
        """Raise VehicleError for a setpoint while PX4 flies a pilot's mode (or its own
        failsafe's: RTL, LAND, POSCTL, ...) and the daemon neither flies OFFBOARD nor is
        entering it.

        PX4 keeps OFFBOARD as the user's intended mode through its own failsafes (RTL,
        LAND, HOLD): an offboard-loss or position fallback ends when its cause clears, and
        PX4 then goes back to OFFBOARD by itself if a setpoint stream is there
        (commander/failsafe/framework.h, `ClearCondition::WhenConditionClears`). MAVSDK
        restarts its 20 Hz stream on any setpoint, so one stray setpoint while hands-off
        could hand the boat back to a daemon that commands nothing.
        """
        if self._offboard_wanted or self._engaging:
            return
        mode = self.latest.flight_mode
        if whose_mode(mode, mission_ours=self._mission_wanted) is Owner.PILOT:
            raise VehicleError(
                f"cannot send a setpoint: PX4 is in {mode}, a pilot's or PX4's own "
                "failsafe's mode; a setpoint stream would let PX4 slip back into OFFBOARD "
                "when its failsafe clears (start or resume to take the boat)"
            )

    def _local(self, lat: float, lon: float) -> tuple[float | None, float | None]:
        """(lat, lon) in PX4's local frame, (None, None) without an origin; ValueError when
        it is further from the origin than any survey."""
        origin = self._origin
        if origin is None:
            return None, None
        north, east = origin.to_ned(lat, lon)
        if math.hypot(north, east) > MAX_SETPOINT_RANGE_M:
            raise ValueError(
                f"setpoint ({lat}, {lon}) is {math.hypot(north, east) / 1000:.1f} km from "
                f"PX4's origin; the limit is {MAX_SETPOINT_RANGE_M / 1000:.0f} km"
            )
        return north, east

    def _sent(self, sp: Setpoint) -> None:
        self._setpoint = sp
        if self._stream_since is None:
            self._stream_since = sp.t

    async def start_offboard(self) -> None:
        """Enter OFFBOARD (a setpoint must have been sent); confirm it from telemetry.

        PX4 wants the setpoint stream running for a while before the switch, so this waits
        until MAVSDK has streamed for STREAM_BEFORE_OFFBOARD_S since the first setpoint.
        """
        from mavsdk.exceptions import MavsdkError

        since = self._stream_since
        if since is None:
            raise VehicleError(
                "send a setpoint before starting offboard (PX4 requires a setpoint stream; "
                "a stop or HOLD ends it)"
            )
        self._require_link("start offboard")
        # Guard from the moment PX4 may switch; the waits below kick it themselves.
        self._watchdog.arm()
        self._offboard_wanted = True

        def streamed_enough() -> bool:
            self._watchdog.kick()
            return time.monotonic() - since >= STREAM_BEFORE_OFFBOARD_S

        await self._wait_for(streamed_enough, STREAM_BEFORE_OFFBOARD_S + 0.5)
        try:
            await self._mav(self._offboard.start())
        except MavsdkError as exc:
            self._watchdog.disarm()
            self._offboard_wanted = False
            raise VehicleError(f"offboard start refused: {exc}") from exc

        def in_offboard() -> bool:
            self._watchdog.kick()
            return self.latest.flight_mode == "OFFBOARD"

        if not await self._wait_for(in_offboard, CONFIRM_TIMEOUT_S):
            mode = self.latest.flight_mode
            await self.hold()
            raise VehicleError(
                f"PX4 did not enter OFFBOARD within {CONFIRM_TIMEOUT_S:.0f} s (mode {mode})"
            )
        self._watchdog.kick()
        log.info("offboard started")

    async def hold(self) -> None:
        """Stop offboard (PX4 then holds) or pause our MISSION; idempotent; confirm it.

        Modes the daemon did not put the boat in (MANUAL, POSCTL, RTL, a ground station's
        MISSION, ...: a pilot or a failsafe; `companiond.modes`) are left alone. Raises
        VehicleError when the link is down or PX4 refuses; the watchdog then keeps guarding,
        so a loop that stops kicking still ends offboard.
        """
        await self.hold_soon()

    def hold_soon(self) -> Awaitable[None]:
        """`hold()`, with its command handed to MAVSDK before this returns: await the result
        for PX4's confirmation. Lets a caller act first and report after."""
        mode = self.latest.flight_mode
        ours = whose_mode(mode, mission_ours=self._mission_wanted) is Owner.OURS
        if not self._offboard_wanted and not ours:
            self._watchdog.disarm()
            if mode != "HOLD":
                log.warning("not commanding HOLD: PX4 is in %s, which is not ours to end", mode)
            return _nothing()
        self._require_link("hold")
        # The caller may be the control loop itself, which does not kick while it waits here.
        self._watchdog.kick()
        sent = self._send_stop()
        return self._confirm_hold(sent)

    async def _confirm_hold(self, sent: asyncio.Future[None]) -> None:
        await self._after_stop(sent)
        self._watchdog.disarm()
        if not await self._wait_mode(lambda m: m == "HOLD", CONFIRM_TIMEOUT_S):
            raise VehicleError(
                f"PX4 did not report HOLD within {CONFIRM_TIMEOUT_S:.0f} s "
                f"(mode {self.latest.flight_mode})"
            )
        log.info("holding")

    async def return_to_launch(self) -> None:
        """PX4's RTL; confirm it. Raises VehicleError when refused (the caller holds instead)."""
        from mavsdk.exceptions import MavsdkError

        self._require_link("return to launch")
        self._watchdog.kick()
        try:
            await self._mav(self._action.return_to_launch())
        except MavsdkError as exc:
            raise VehicleError(f"PX4 refused RTL: {exc}") from exc
        self._offboard_wanted = False
        self._mission_wanted = False
        self._stream_since = None
        self._watchdog.disarm()
        if not await self._wait_mode(lambda m: m == "RTL", CONFIRM_TIMEOUT_S):
            raise VehicleError(
                f"PX4 did not report RTL within {CONFIRM_TIMEOUT_S:.0f} s "
                f"(mode {self.latest.flight_mode})"
            )
        log.info("returning to launch")

    async def upload_geofence(
        self, vertices: Sequence[tuple[float, float]], zones: Sequence[Zone] = ()
    ) -> None:
        """Give PX4 the fence as its own second line: the config's inclusion polygon
        (`vertices`, may be empty) and a plan's zones (polygons and circles, inclusion or
        exclusion); nothing at all clears PX4's fence. Raises VehicleError."""
        from mavsdk.asyncio.plugins.geofence import (
            Circle,
            FenceType,
            GeofenceAsync,
            GeofenceData,
            Point,
            Polygon,
        )
        from mavsdk.exceptions import MavsdkError

        self._require_link("upload the geofence")
        if self._geofence is None:
            self._geofence = GeofenceAsync(self._system)
        polygons, circles = [], []
        if vertices:
            polygons.append(
                Polygon([Point(lat, lon) for lat, lon in vertices], FenceType.INCLUSION)
            )
        for z in zones:
            kind = FenceType.INCLUSION if z.inclusion else FenceType.EXCLUSION
            if z.center is not None:
                circles.append(Circle(Point(*z.center), z.radius_m, kind))
            else:
                polygons.append(Polygon([Point(lat, lon) for lat, lon in z.polygon], kind))
        try:
            if polygons or circles:
                await self._mav(self._geofence.upload_geofence(GeofenceData(polygons, circles)))
            else:
                await self._mav(self._geofence.clear_geofence())
        except MavsdkError as exc:
            raise VehicleError(f"PX4 refused the geofence: {exc}") from exc
        log.info(
            "geofence uploaded to PX4: %d polygon(s), %d circle(s)", len(polygons), len(circles)
        )

    async def read_params(self, names: Sequence[str], *, timeout_s: float = 5.0) -> ParamReading:
        """PX4 float parameters by name, within `timeout_s`; what was not read says why."""
        if self._system is None:
            return ParamReading({}, dict.fromkeys(names, "not connected"))
        from mavsdk.asyncio.plugins.param import ParamAsync

        plugin = ParamAsync(self._system)
        return await read_float_params(plugin, names, timeout_s=timeout_s, run=self._mav)

    async def wait_idle(self, timeout_s: float = INFLIGHT_WAIT_S) -> None:
        """Wait until no MAVSDK call is in flight (a HOLD still on its way, say)."""
        pending = {t for t in self._inflight if not t.done()}
        if pending:
            await asyncio.wait(pending, timeout=timeout_s)

    async def start_mission_mode(
        self,
        waypoints: Sequence[tuple[float, float]],
        speed_m_s: float,
        *,
        acceptance_radius_m: float = 3.0,
    ) -> None:
        """Upload lat/lon waypoints with a speed as a PX4 mission and fly it in MISSION mode."""
        from mavsdk.exceptions import MavsdkError

        if len(waypoints) < 1:
            raise ValueError("a mission needs at least one waypoint")
        for lat, lon in waypoints:
            validate_setpoint(lat, lon, speed_m_s)
        self._require_link("start a mission")
        if self._offboard_wanted:
            await self.hold()
        items = mission_items(waypoints, speed_m_s, acceptance_radius_m)
        try:
            await self._mav(self._mission.upload_mission(items))
            await self._mav(self._mission.start_mission())
        except MavsdkError as exc:
            raise VehicleError(f"mission refused: {exc}") from exc
        if not await self._wait_mode(lambda m: m == "MISSION", CONFIRM_TIMEOUT_S):
            raise VehicleError(
                f"PX4 did not enter MISSION within {CONFIRM_TIMEOUT_S:.0f} s "
                f"(mode {self.latest.flight_mode})"
            )
        self._mission_wanted = True
        log.info("mission of %d waypoints started at %.1f m/s", len(waypoints), speed_m_s)

    async def mission_finished(self) -> bool:
        """True when PX4 reports the uploaded mission finished."""
        from mavsdk.exceptions import MavsdkError

        try:
            return bool(await self._mav(self._mission.is_mission_finished()))
        except MavsdkError as exc:
            raise VehicleError(f"mission progress unavailable: {exc}") from exc

    def _bearing_to(self, lat: float, lon: float) -> float:
        """Bearing from the boat to the target (the current heading when on top of it)."""
        if self.latest.position_t is None or not valid_lat_lon(self.latest.lat, self.latest.lon):
            return self.latest.heading_rad or 0.0
        north, east = Origin(self.latest.lat, self.latest.lon).to_ned(lat, lon)
        if math.hypot(north, east) < 0.1:
            return self.latest.heading_rad or 0.0
        return bearing_of(north, east)

    def _health_missing(self) -> list[str]:
        h = self.latest.health
        if h is None:
            return ["no health report yet"]
        missing = [] if self.connected else ["the link is down"]
        if not h.is_global_position_ok:
            missing.append("no global position")
        if not h.is_home_position_ok:
            missing.append("no home position")
        return missing

    async def _stop_offboard_or_hold(self) -> None:
        await self._after_stop(self._send_stop())

    def _send_stop(self) -> asyncio.Future[None]:
        """Hand MAVSDK the offboard stop (or PX4 HOLD) now; the future is its answer."""
        # MAVSDK ends its setpoint stream on stop; the next OFFBOARD needs a fresh one.
        self._stream_since = None
        loop = asyncio.get_running_loop()
        # The synchronous plugins in an executor thread, submitted here and now: the
        # asyncio wrappers would only submit on the awaiting task's first step.
        if self._offboard_wanted or self.latest.flight_mode == "OFFBOARD":
            call = self._offboard_sync.stop
        else:
            call = self._action._plugin.hold
        fut: asyncio.Future[None] = loop.run_in_executor(None, call)
        self._track(fut)
        return fut

    async def _after_stop(self, sent: asyncio.Future[None]) -> None:
        from mavsdk.exceptions import MavsdkError

        try:
            await asyncio.shield(sent)
        except MavsdkError as first:
            log.warning("offboard stop/hold failed (%s); sending HOLD", first)
            try:
                await self._mav(self._action.hold())
            except MavsdkError as exc:
                raise VehicleError(f"PX4 refused HOLD: {exc}") from exc
        self._offboard_wanted = False
        self._mission_wanted = False


async def _nothing() -> None:
    """An awaitable that has nothing to wait for."""
