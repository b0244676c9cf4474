"""The sim's MAVLink 2 face: PX4-like telemetry, commands and the mission protocol (pymavlink).

The link is polled from the sim's own loop (non-blocking), so it never needs a thread. All
position and velocity telemetry comes from the noisy estimate, never from the truth.

Faults (set live by the runner): each direction of the radio cut on its own, a frozen or
unhealthy GPS in the telemetry (the autopilot itself keeps flying on the live estimate), DO_SET_MODE
and arming refused on purpose, an EKF origin reset (LOCAL_POSITION_NED and local setpoints
in the new frame; the world and its truth log keep theirs), the battery level. The fence
(mission_type 1) is uploaded, downloaded and cleared with the mission protocol and watched
here, as PX4's GF_ACTION: 1 warns, "hold" switches to HOLD.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from companiond import geo
from companiond.sim.autopilot import (
    NAV_POSITION_COMMANDS,
    PX4_PARAMS,
    MissionItem,
    Mode,
    Nav,
    Result,
    px4_param_values,
    with_px4_param,
)
from companiond.sim.faults import Battery, Radio, Refusals
from companiond.sim.fence import FENCE_COMMANDS, Fence
from companiond.sim.throttle import ThrottledLog
from companiond.sim.world import World

log = logging.getLogger(__name__)
warn = ThrottledLog(log)

SYSTEM_ID = 1
COMPONENT_ID = 1  # MAVSDK only sees an autopilot on component 1

MAV_CMD_DO_REPOSITION = 192
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_DO_CHANGE_SPEED = 178
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_MISSION_START = 300
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
MAV_CMD_DO_SET_MISSION_CURRENT = 224
# The autopilot's failsafe texts (`Autopilot.texts`) by severity name, as MAV_SEVERITY.
_SEVERITY = {
    "critical": mavlink2.MAV_SEVERITY_CRITICAL,
    "warning": mavlink2.MAV_SEVERITY_WARNING,
    "info": mavlink2.MAV_SEVERITY_INFO,
}
# Commands whose param1 is an integer (a sequence number or a message id).
_INT_PARAM1_COMMANDS = (
    MAV_CMD_DO_SET_MISSION_CURRENT,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    MAV_CMD_REQUEST_MESSAGE,
)

# SYS_STATUS sensor bits: what MAVSDK's health needs (GPS included for global position).
_SENSORS = (
    mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink2.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink2.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink2.MAV_SYS_STATUS_AHRS
    | mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY
    | mavlink2.MAV_SYS_STATUS_PREARM_CHECK
)

# Position bits of SET_POSITION_TARGET_*'s type_mask (set = ignore).
_IGNORE_POS = 0b111
_IGNORE_VEL = 0b111000
_IGNORE_YAW = 1 << 10
_IGNORE_YAW_RATE = 1 << 11

_FRAMES_GLOBAL = (
    mavlink2.MAV_FRAME_GLOBAL,
    mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    mavlink2.MAV_FRAME_GLOBAL_INT,
    mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    mavlink2.MAV_FRAME_GLOBAL_TERRAIN_ALT,
    mavlink2.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
)


def open_link(address: str) -> Any:
    """A pymavlink connection on any pymavlink address, speaking MAVLink 2 as system 1/1."""
    conn = mavutil.mavlink_connection(
        address, source_system=SYSTEM_ID, source_component=COMPONENT_ID, autoreconnect=True
    )
    # Force MAVLink 2 whatever dialect mavutil picked for the process.
    conn.mav = mavlink2.MAVLink(conn, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
    conn.mav.robust_parsing = True
    conn.WIRE_PROTOCOL_VERSION = "2.0"
    return conn


@dataclass(slots=True)
class _Upload:
    """An incoming mission upload in progress."""

    count: int
    src: tuple[int, int]
    mission_type: int = 0
    items: list[MissionItem] = field(default_factory=list)
    last_request_t: float = 0.0
    retries: int = 0


# Default stream intervals (s), keyed by message id, at rates MAVSDK expects.
_DEFAULT_INTERVALS: dict[int, float] = {
    mavlink2.MAVLINK_MSG_ID_HEARTBEAT: 0.5,
    mavlink2.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.1,
    mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.1,
    mavlink2.MAVLINK_MSG_ID_ATTITUDE: 0.1,
    mavlink2.MAVLINK_MSG_ID_VFR_HUD: 0.25,
    mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT: 0.2,
    mavlink2.MAVLINK_MSG_ID_HOME_POSITION: 2.0,
    mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    mavlink2.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
    mavlink2.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
    mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: 5.0,
}


FENCE_ACTIONS = ("warn", "hold")  # PX4's GF_ACTION 1 (warning) and 5 (hold... a boat's loiter)


class MavlinkEndpoint:
    """Serves one MAVLink link for a World: call `poll(now)` often, `send_due(now)` each step."""

    def __init__(
        self,
        address: str,
        world: World,
        *,
        battery: Battery | None = None,
        fence_action: str = "warn",
    ) -> None:
        if fence_action not in FENCE_ACTIONS:
            raise ValueError(f"fence_action {fence_action!r}: expected one of {FENCE_ACTIONS}")
        self.address = address
        self.world = world
        self.conn: Any = open_link(address)
        self.radio = Radio(self.conn)
        self.conn.mav.file = self.radio  # every outgoing byte goes through the radio
        self.battery = battery or Battery()
        # A battery report that stops: no BATTERY_STATUS, SYS_STATUS's remaining is -1
        # (unknown), as from a power module that went away.
        self.battery_silent = False
        self.refusals = Refusals()
        self.fence: Fence | None = None
        self.fence_action = fence_action
        self.fence_breached = False
        self.fence_breaches = 0
        self.gps_frozen: Nav | None = None  # the estimate the telemetry is stuck at
        self.gps_healthy = True
        # GNSS quality as GPS_RAW_INT reports it; `set_gnss` degrades it. Without a 3D fix
        # the EKF dead-reckons (the reported position goes on, drifting) until PX4's
        # failsafe takes the boat out of the position modes `dead_reckon_s` later.
        self.gnss_fix_type = 3
        self.gnss_satellites = 14
        self.gnss_eph_m: float | None = None  # None: the GPS noise's sigma
        self._gnss_lost_t: float | None = None
        self._dr_from: Nav | None = None  # the estimate dead reckoning started from
        self.ekf_origin = world.origin  # PX4's local frame; `reset_origin` moves it
        self.intervals = dict(_DEFAULT_INTERVALS)
        self._next_send: dict[int, float] = {}
        self._upload: _Upload | None = None
        self._boot = time.monotonic()
        self._home = (world.origin.lat, world.origin.lon)  # home, lat/lon: where it started
        self._senders: dict[int, Callable[[], None]] = {
            mavlink2.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            mavlink2.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position,
            mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position,
            mavlink2.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            mavlink2.MAVLINK_MSG_ID_VFR_HUD: self._vfr_hud,
            mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT: self._gps_raw,
            mavlink2.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            mavlink2.MAVLINK_MSG_ID_BATTERY_STATUS: self._battery,
            mavlink2.MAVLINK_MSG_ID_MISSION_CURRENT: self._mission_current,
            mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: self._gps_origin,
            mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
        }
        self.rejected = 0  # malformed or refused inputs, for tests and logs
        self._ll_cache: tuple[Nav, tuple[int, int]] | None = None

    @property
    def link_up(self) -> bool:
        """Whether the radio is up both ways."""
        return self.radio.downlink and self.radio.uplink

    @link_up.setter
    def link_up(self, up: bool) -> None:
        self.radio.downlink = self.radio.uplink = up

    def freeze_gps(self, frozen: bool, healthy: bool = True) -> None:
        """Hold the reported position and velocity where they are now (or let them go)."""
        if not frozen:
            self.gps_frozen = None
        elif self.gps_frozen is None:
            self.gps_frozen = self.world.nav
        self.gps_healthy = healthy or not frozen

    def set_gnss(
        self, fix_type: int, satellites: int | None = None, eph_m: float | None = None
    ) -> None:
        """What the GNSS receiver reports from now on (PX4's `sensor_gps_sim stop` is fix 0,
        no satellites); a fix below 3D makes the EKF dead-reckon, then PX4 fail safe."""
        if not (isinstance(fix_type, int) and 0 <= fix_type <= 8):
            raise ValueError(f"fix_type {fix_type!r}: expected a GPS_FIX_TYPE 0..8")
        if satellites is not None and not (isinstance(satellites, int) and 0 <= satellites < 255):
            raise ValueError(f"satellites {satellites!r}: expected 0..254")
        if eph_m is not None and not (math.isfinite(eph_m) and 0.0 < eph_m < 65.0):
            raise ValueError(f"eph_m {eph_m!r}: expected metres in (0, 65)")
        self.gnss_fix_type = fix_type
        self.gnss_satellites = (14 if fix_type >= 3 else 0) if satellites is None else satellites
        self.gnss_eph_m = eph_m
        lost = fix_type < 3
        if lost and self._gnss_lost_t is None:
            log.warning("GNSS fix lost (simulated, fix type %d): the EKF dead-reckons", fix_type)
            self._gnss_lost_t = self.world.t
            self._dr_from = self.world.nav
        elif not lost and self._gnss_lost_t is not None:
            log.warning("GNSS fix back (fix type %d)", fix_type)
            self._gnss_lost_t = self._dr_from = None
            self.world.autopilot.lose_position(False)
            self._ll_cache = None

    @property
    def dead_reckoning(self) -> bool:
        """The EKF is flying on dead reckoning (no GNSS fix, not yet given up)."""
        return self._gnss_lost_t is not None and not self.world.autopilot.position_lost

    def _check_gnss(self) -> None:
        if self._gnss_lost_t is None or self.world.autopilot.position_lost:
            return
        if self.world.t - self._gnss_lost_t >= self.world.autopilot.params.dead_reckon_s:
            log.warning(
                "EKF: no GNSS for %.1f s: global position invalid", self.world.t - self._gnss_lost_t
            )
            self.world.autopilot.lose_position(True)

    def reset_origin(self, lat: float, lon: float) -> None:
        """An EKF origin reset: GPS_GLOBAL_ORIGIN and home move there; the boat does not."""
        self.ekf_origin = geo.Origin(lat, lon, self.world.origin.alt)
        self._home = (lat, lon)
        log.warning("EKF origin reset to (%.7f, %.7f)", lat, lon)
        if self.radio.downlink:
            # PX4 publishes both as soon as they change.
            self._gps_origin()
            self._home_position()

    def statustext(self, severity: int, text: str) -> None:
        """A STATUSTEXT as PX4 sends its warnings (at most 50 characters)."""
        self.conn.mav.statustext_send(severity, text.encode()[:50])

    def close(self) -> None:
        """Close the link."""
        with contextlib.suppress(OSError):
            self.conn.close()

    # -- time -----------------------------------------------------------------------------

    def _ms(self) -> int:
        return int((time.monotonic() - self._boot) * 1000) & 0xFFFFFFFF

    # -- outgoing -------------------------------------------------------------------------

    def send_due(self, now: float) -> None:
        """Send every stream whose interval has elapsed, and the autopilot's mission events."""
        ap = self.world.autopilot
        events, ap.events = ap.events, []
        texts, ap.texts = ap.texts, []
        self._check_fence()
        self._check_gnss()
        if not self.radio.downlink:
            return
        for severity, text in texts:
            self.statustext(_SEVERITY[severity], text)
        for kind, seq in events:
            if kind == "reached":
                self.conn.mav.mission_item_reached_send(seq)
            self._mission_current()
        for msg_id, interval in self.intervals.items():
            if interval <= 0.0:
                continue
            due = self._next_send.get(msg_id, 0.0)
            if now >= due:
                self._senders[msg_id]()
                # Catch up without bursts after a stall.
                self._next_send[msg_id] = max(due + interval, now)

    def _heartbeat(self) -> None:
        ap = self.world.autopilot
        base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if ap.armed:
            base |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        if ap.mode in (Mode.MISSION, Mode.OFFBOARD, Mode.HOLD):
            base |= mavlink2.MAV_MODE_FLAG_AUTO_ENABLED | mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED
        else:
            base |= mavlink2.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        base |= mavlink2.MAV_MODE_FLAG_STABILIZE_ENABLED
        status = mavlink2.MAV_STATE_ACTIVE if ap.armed else mavlink2.MAV_STATE_STANDBY
        self.conn.mav.heartbeat_send(
            mavlink2.MAV_TYPE_SURFACE_BOAT, mavlink2.MAV_AUTOPILOT_PX4, base, ap.mode.value, status
        )

    def _sys_status(self) -> None:
        healthy = self.gps_healthy and not self.world.autopilot.position_lost
        health = _SENSORS if healthy else _SENSORS & ~mavlink2.MAV_SYS_STATUS_SENSOR_GPS
        self.conn.mav.sys_status_send(
            _SENSORS, _SENSORS, health, 150, 16000, 800, self._battery_pct(), 0, 0, 0, 0, 0, 0
        )

    def _battery_pct(self) -> int:
        if self.battery_silent:
            return -1
        return round(self.battery.percent(self.world.t))

    def _nav(self) -> Nav:
        """The estimate the telemetry reports: the live one, the one the GPS froze at, or
        the dead-reckoned one (the velocity at the loss carried on) without a fix."""
        if self.gps_frozen is not None:
            return self.gps_frozen
        d = self._dr_from
        if d is not None and self._gnss_lost_t is not None:
            dt = self.world.t - self._gnss_lost_t
            nav = self.world.nav
            return Nav(d.n + d.vn * dt, d.e + d.ve * dt, d.vn, d.ve, nav.psi, nav.r)
        return self.world.nav

    def _to_ekf(self, n: float, e: float) -> tuple[float, float]:
        """World-local NED to PX4's local frame (they differ after an origin reset)."""
        if self.ekf_origin is self.world.origin:
            return n, e
        return self.ekf_origin.to_ned(*self.world.origin.to_geodetic(n, e))

    def _from_ekf(self, n: float, e: float) -> tuple[float, float]:
        """PX4's local frame to world-local NED."""
        if self.ekf_origin is self.world.origin or not (math.isfinite(n) and math.isfinite(e)):
            return n, e
        return self.world.origin.to_ned(*self.ekf_origin.to_geodetic(n, e))

    def _latlon_int(self) -> tuple[int, int]:
        # The geodetic conversion is the costliest thing the sim does: once per estimate.
        nav = self._nav()
        if self._ll_cache is None or self._ll_cache[0] is not nav:
            lat, lon = self.world.origin.to_geodetic(nav.n, nav.e)
            self._ll_cache = (nav, (round(lat * 1e7), round(lon * 1e7)))
        return self._ll_cache[1]

    def _global_position(self) -> None:
        nav = self._nav()
        lat, lon = self._latlon_int()
        # The heading is the compass's: it does not freeze with the GPS.
        hdg = round(geo.heading_deg(self.world.nav.psi) * 100) % 36000
        alt = round(self.world.origin.alt * 1000)
        self.conn.mav.global_position_int_send(
            self._ms(), lat, lon, alt, 0, round(nav.vn * 100), round(nav.ve * 100), 0, hdg
        )

    def _local_position(self) -> None:
        nav = self._nav()
        n, e = self._to_ekf(nav.n, nav.e)
        self.conn.mav.local_position_ned_send(self._ms(), n, e, 0.0, nav.vn, nav.ve, 0.0)

    def _attitude(self) -> None:
        nav = self.world.nav
        self.conn.mav.attitude_send(self._ms(), 0.0, 0.0, geo.wrap_pi(nav.psi), 0.0, 0.0, nav.r)

    def _vfr_hud(self) -> None:
        nav, s = self._nav(), self.world.state
        throttle = round(100 * max(0.0, s.thrust) / self.world.hull.thrust_max)
        self.conn.mav.vfr_hud_send(
            0.0,
            math.hypot(nav.vn, nav.ve),
            round(geo.heading_deg(nav.psi)) % 360,
            throttle,
            self.world.origin.alt,
            0.0,
        )

    def _gps_raw(self) -> None:
        nav = self._nav()
        lat, lon = self._latlon_int()
        fix = self.gnss_fix_type if self.gps_healthy else 1
        if fix < 3:
            # No fix: the receiver's own position and accuracy are unknown.
            self.conn.mav.gps_raw_int_send(
                int(time.time() * 1e6),
                fix,
                0,
                0,
                0,
                65535,
                65535,
                0,
                65535,
                self.gnss_satellites,
                h_acc=0,
                v_acc=0,
                vel_acc=0,
            )
            return
        eph = self.world.gps.sigma_m if self.gnss_eph_m is None else self.gnss_eph_m
        sog = math.hypot(nav.vn, nav.ve)
        cog = (
            round(math.degrees(geo.bearing_of(nav.vn, nav.ve)) * 100) % 36000
            if sog > 0.2
            else 65535
        )
        self.conn.mav.gps_raw_int_send(
            int(time.time() * 1e6),
            fix,
            lat,
            lon,
            round(self.world.origin.alt * 1000),
            min(65534, round(80 * max(1.0, eph / 0.3))),  # HDOP × 100, with the accuracy
            120,
            round(sog * 100),
            cog,
            self.gnss_satellites,
            h_acc=round(eph * 1000),
            v_acc=500,
            vel_acc=50,
        )

    def _home_position(self) -> None:
        lat, lon = self._home
        n, e = self.ekf_origin.to_ned(lat, lon)
        alt = round(self.world.origin.alt * 1000)
        self.conn.mav.home_position_send(
            round(lat * 1e7),
            round(lon * 1e7),
            alt,
            n,
            e,
            0.0,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            int(time.time() * 1e6),
        )

    def _gps_origin(self) -> None:
        o = self.ekf_origin
        self.conn.mav.gps_global_origin_send(
            round(o.lat * 1e7), round(o.lon * 1e7), round(o.alt * 1000), int(time.time() * 1e6)
        )

    def _extended_sys_state(self) -> None:
        landed = (
            mavlink2.MAV_LANDED_STATE_ON_GROUND
            if not self.world.autopilot.armed
            else mavlink2.MAV_LANDED_STATE_IN_AIR
        )
        self.conn.mav.extended_sys_state_send(mavlink2.MAV_VTOL_STATE_UNDEFINED, landed)

    def _battery(self) -> None:
        if self.battery_silent:
            return
        cells = [4000] * 4 + [65535] * 6
        self.conn.mav.battery_status_send(
            0,
            mavlink2.MAV_BATTERY_FUNCTION_ALL,
            mavlink2.MAV_BATTERY_TYPE_LION,
            2500,
            cells,
            800,
            -1,
            -1,
            self._battery_pct(),
        )

    def _mission_current(self) -> None:
        ap = self.world.autopilot
        total = len(ap.mission)
        if total == 0:
            state = mavlink2.MISSION_STATE_NO_MISSION
        elif ap.mission_finished:
            state = mavlink2.MISSION_STATE_COMPLETE
        elif ap.mode is Mode.MISSION:
            state = mavlink2.MISSION_STATE_ACTIVE
        else:
            state = mavlink2.MISSION_STATE_NOT_STARTED
        seq = min(ap.mission_current, max(0, total - 1))
        mode = 1 if ap.mode is Mode.MISSION else 0
        self.conn.mav.mission_current_send(seq, total, state, mode)

    def _autopilot_version(self) -> None:
        caps = (
            mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
            | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
            | mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        )
        # flight_sw_version encodes 1.15.0 release as PX4 does (major<<24|minor<<16|patch<<8|type).
        version = 1 << 24 | 15 << 16 | 0 << 8 | 255
        self.conn.mav.autopilot_version_send(
            caps,
            version,
            version,
            0,
            0,
            [0] * 8,
            [0] * 8,
            [0] * 8,
            0x1234,
            0x5678,
            0x53494D424F4154,
        )

    # -- incoming -------------------------------------------------------------------------

    def poll(self, now: float) -> int:
        """Handle every message waiting on the link; returns how many were read."""
        count = 0
        while True:
            try:
                msg = self.conn.recv_msg()
            except (OSError, ValueError) as exc:
                warn.warning("read", "MAVLink read failed: %s", exc)
                break
            if msg is None:
                break
            count += 1
            if not self.radio.uplink:
                self.radio.dropped_in += 1
                continue  # the simulated uplink is down: nothing gets through
            try:
                self._handle(msg, now)
            except Exception:
                # One bad message must never stop the boat's own loop.
                log.exception("MAVLink message %s could not be handled", msg.get_type())
                self.rejected += 1
        self._mission_upload_timeout(now)
        self._arm_when_due(now)
        return count

    def _arm_when_due(self, now: float) -> None:
        r = self.refusals
        if r.arm_due is None or now < r.arm_due:
            return
        r.arm_due = None
        result = self.world.autopilot.arm(True)
        if r.arm_requester is not None:
            system, component = r.arm_requester
            self.conn.mav.command_ack_send(
                MAV_CMD_COMPONENT_ARM_DISARM, int(result), 0, 0, system, component
            )

    def _for_us(self, msg: Any) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, SYSTEM_ID) and tc in (0, COMPONENT_ID)

    def _handle(self, msg: Any, now: float) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            return
        if not self._for_us(msg):
            return
        handler = {
            "COMMAND_LONG": self._command_long,
            "COMMAND_INT": self._command_int,
            "SET_POSITION_TARGET_LOCAL_NED": self._sp_local,
            "SET_POSITION_TARGET_GLOBAL_INT": self._sp_global,
            "MISSION_COUNT": self._mission_count,
            "MISSION_ITEM_INT": self._mission_item_int,
            "MISSION_REQUEST_LIST": self._mission_request_list,
            "MISSION_REQUEST_INT": self._mission_request_int,
            "MISSION_REQUEST": self._mission_request_int,
            "MISSION_CLEAR_ALL": self._mission_clear_all,
            "MISSION_SET_CURRENT": self._mission_set_current,
            "PARAM_REQUEST_LIST": self._param_request_list,
            "PARAM_REQUEST_READ": self._param_request_read,
            "PARAM_SET": self._param_set,
        }.get(kind)
        if handler is not None:
            handler(msg, now)

    # -- the parameter protocol (PARAM_REQUEST_LIST / _READ / PARAM_SET -> PARAM_VALUE) ---

    def _param_value(self, name: str) -> None:
        values = px4_param_values(self.world.autopilot.params)
        names = list(PX4_PARAMS)
        self.conn.mav.param_value_send(
            name.encode(),
            float(values[name]),
            mavlink2.MAV_PARAM_TYPE_REAL32,
            len(names),
            names.index(name),
        )

    def _param_request_list(self, msg: Any, now: float) -> None:
        for name in PX4_PARAMS:
            self._param_value(name)

    def _param_name(self, msg: Any) -> str | None:
        """The parameter a READ or SET names, by id or index; None (logged) when unknown."""
        raw = msg.param_id
        name = (raw.decode(errors="replace") if isinstance(raw, bytes) else str(raw)).rstrip("\0")
        index = getattr(msg, "param_index", -1)
        names = list(PX4_PARAMS)
        if index >= 0 and not name:
            name = names[index] if index < len(names) else ""
        if name not in PX4_PARAMS:
            # PX4 stays silent on a name it does not have; the client times out.
            warn.warning("param", "parameter %r (index %d) unknown: not answered", name, index)
            self.rejected += 1
            return None
        return name

    def _param_request_read(self, msg: Any, now: float) -> None:
        name = self._param_name(msg)
        if name is not None:
            self._param_value(name)

    def _param_set(self, msg: Any, now: float) -> None:
        name = self._param_name(msg)
        if name is None:
            return
        ap = self.world.autopilot
        try:
            ap.params = with_px4_param(ap.params, name, float(msg.param_value))
            log.info("parameter %s set to %g", name, msg.param_value)
        except ValueError as exc:
            warn.warning("param_set", "PARAM_SET refused: %s", exc)
            self.rejected += 1
        # PX4 answers a SET with the value it now holds, changed or not.
        self._param_value(name)

    def _ack(self, msg: Any, command: int, result: int) -> None:
        self.conn.mav.command_ack_send(
            command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )

    def _command_long(self, msg: Any, now: float) -> None:
        params = (
            msg.param1,
            msg.param2,
            msg.param3,
            msg.param4,
            msg.param5,
            msg.param6,
            msg.param7,
        )
        self._command(msg, msg.command, params, None, now)

    def _command_int(self, msg: Any, now: float) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        self._command(msg, msg.command, params, msg.frame, now)

    def _command(
        self,
        msg: Any,
        command: int,
        p: tuple[float, ...],
        frame: int | None,
        now: float,
    ) -> None:
        ap = self.world.autopilot
        result: int | None
        if command == MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] not in (0.0, 1.0):
                result = Result.DENIED
            elif p[0] == 1.0 and self.refusals.arm:
                log.warning("arming refused (fault injected): TEMPORARILY_REJECTED")
                self.refusals.count("ARM")
                result = Result.TEMPORARILY_REJECTED
            elif p[0] == 1.0 and self.refusals.arm_delay_s > 0.0 and not ap.armed:
                # Slow preflight checks: acknowledged (and armed) when they are done; a
                # repeat of the request (MAVSDK retries) does not restart them.
                r = self.refusals
                if r.arm_due is None:
                    r.arm_due = now + r.arm_delay_s
                r.arm_requester = (msg.get_srcSystem(), msg.get_srcComponent())
                return
            else:
                if p[0] == 0.0 and self.refusals.arm_due is not None:
                    log.info("disarmed while arming: the pending arm is cancelled")
                    self.refusals.arm_due = None
                result = ap.arm(p[0] == 1.0)
        elif command == MAV_CMD_DO_SET_MODE:
            result = self._set_mode(p, now)
        elif command == MAV_CMD_MISSION_START:
            result = self._refused(Mode.MISSION)
            if result is Result.ACCEPTED:
                result = ap.start_mission(now)
        elif command == MAV_CMD_DO_REPOSITION:
            result = self._reposition(p, frame)
        elif command == MAV_CMD_DO_CHANGE_SPEED:
            result = ap.change_speed(p[1])
        elif command in _INT_PARAM1_COMMANDS and not math.isfinite(p[0]):
            result = Result.DENIED  # int(NaN) would raise, and the sender would get no ACK
        elif command == MAV_CMD_DO_SET_MISSION_CURRENT:
            result = Result.ACCEPTED if ap.set_mission_current(int(p[0])) else Result.DENIED
        elif command == MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(int(p[0]), p[1])
        elif command == MAV_CMD_REQUEST_MESSAGE:
            self._request_message(msg, int(p[0]))
            return
        elif command == MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(msg, command, Result.ACCEPTED)
            self._autopilot_version()
            return
        else:
            log.info("command %d not supported: UNSUPPORTED", command)
            result = Result.UNSUPPORTED
        if result != Result.ACCEPTED:
            self.rejected += 1
        if result is not None:
            self._ack(msg, command, int(result))

    def _refused(self, mode: Mode) -> Result | None:
        """The injected refusal of a switch to `mode` (None: no ack), or ACCEPTED."""
        if mode not in self.refusals.modes:
            return Result.ACCEPTED
        self.refusals.count(mode.name)
        log.warning("mode %s refused (fault injected): %s", mode.name, self.refusals.result_name)
        return self.refusals.result

    def _set_mode(self, p: tuple[float, ...], now: float) -> Result | None:
        base, main, sub = p[0], p[1], p[2]
        if not all(math.isfinite(x) for x in (base, main, sub)):
            return Result.DENIED
        if not int(base) & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            log.warning("DO_SET_MODE without the custom-mode flag (base %s): DENIED", base)
            return Result.DENIED
        mode = Mode.from_px4(int(main), int(sub))
        if mode is None:
            log.warning("PX4 mode main=%d sub=%d not flown by the sim: UNSUPPORTED", main, sub)
            return Result.UNSUPPORTED
        refusal = self._refused(mode)
        if refusal is not Result.ACCEPTED:
            return refusal
        return self.world.autopilot.set_mode(mode, now)

    def _reposition(self, p: tuple[float, ...], frame: int | None) -> Result:
        if frame is None:
            lat, lon = p[4], p[5]
        elif frame in _FRAMES_GLOBAL:
            # In COMMAND_INT every global frame carries degrees × 1e7.
            lat, lon = p[4] / 1e7, p[5] / 1e7
        else:
            return Result.UNSUPPORTED
        if not geo.valid_lat_lon(lat, lon):
            log.warning("DO_REPOSITION to an invalid position (%r, %r): DENIED", lat, lon)
            return Result.DENIED
        n, e = self.world.origin.to_ned(lat, lon)
        speed = p[0] if math.isfinite(p[0]) and p[0] > 0.0 else None
        return self.world.autopilot.reposition(n, e, speed)

    def _set_interval(self, msg_id: int, interval_us: float) -> Result:
        if msg_id not in self._senders:
            return Result.UNSUPPORTED
        if not math.isfinite(interval_us):
            return Result.DENIED
        if interval_us == -1:
            self.intervals[msg_id] = 0.0
        elif interval_us == 0:
            default = _DEFAULT_INTERVALS.get(msg_id)
            if default is None:
                self.intervals.pop(msg_id, None)
            else:
                self.intervals[msg_id] = default
        elif interval_us > 0:
            # PX4 caps stream rates; so does the sim (50 Hz, its integration rate).
            self.intervals[msg_id] = max(0.02, interval_us / 1e6)
        else:
            return Result.DENIED
        return Result.ACCEPTED

    def _request_message(self, msg: Any, msg_id: int) -> None:
        sender = self._senders.get(msg_id)
        if sender is None:
            self._ack(msg, MAV_CMD_REQUEST_MESSAGE, Result.UNSUPPORTED)
            return
        self._ack(msg, MAV_CMD_REQUEST_MESSAGE, Result.ACCEPTED)
        sender()

    def _sp_local(self, msg: Any, now: float) -> None:
        if msg.coordinate_frame != mavlink2.MAV_FRAME_LOCAL_NED:
            warn.warning(
                "frame",
                "SET_POSITION_TARGET_LOCAL_NED in frame %d refused (only LOCAL_NED, 1)",
                msg.coordinate_frame,
            )
            self.rejected += 1
            return
        self._setpoint(msg, *self._from_ekf(msg.x, msg.y), now)

    def _sp_global(self, msg: Any, now: float) -> None:
        if msg.coordinate_frame not in _FRAMES_GLOBAL:
            warn.warning(
                "gframe", "SET_POSITION_TARGET_GLOBAL_INT in frame %d refused", msg.coordinate_frame
            )
            self.rejected += 1
            return
        lat, lon = msg.lat_int / 1e7, msg.lon_int / 1e7
        if msg.type_mask & _IGNORE_POS == _IGNORE_POS:
            self._setpoint(msg, math.nan, math.nan, now)
            return
        if not geo.valid_lat_lon(lat, lon):
            warn.warning("range", "global setpoint (%r, %r) out of range: refused", lat, lon)
            self.rejected += 1
            return
        n, e = self.world.origin.to_ned(lat, lon)
        self._setpoint(msg, n, e, now)

    def _setpoint(self, msg: Any, n: float, e: float, now: float) -> None:
        ap = self.world.autopilot
        pos = msg.type_mask & _IGNORE_POS != _IGNORE_POS
        vel = msg.type_mask & _IGNORE_VEL != _IGNORE_VEL
        if pos:
            speed = math.hypot(msg.vx, msg.vy) if vel else None
            ok = ap.set_position_target(n, e, speed, now)
        elif vel:
            ok = ap.set_velocity_target(msg.vx, msg.vy, now)
        elif not msg.type_mask & _IGNORE_YAW or not msg.type_mask & _IGNORE_YAW_RATE:
            yaw = None if msg.type_mask & _IGNORE_YAW else msg.yaw
            rate = None if msg.type_mask & _IGNORE_YAW_RATE else msg.yaw_rate
            ok = ap.set_attitude_target(yaw, rate, now)
        else:
            warn.warning(
                "mask",
                "setpoint with neither position nor velocity (type_mask %d) refused",
                msg.type_mask,
            )
            ok = False
        if not ok:
            self.rejected += 1

    # -- mission protocol (the mission, and the fence: mission_type 1) ----------------------

    def _mission_ack(self, dst: tuple[int, int], result: int, mission_type: int = 0) -> None:
        self.conn.mav.mission_ack_send(dst[0], dst[1], result, mission_type)

    def _stored(self, mission_type: int) -> list[MissionItem] | None:
        """The items kept for a mission type, or None for a type the sim does not keep."""
        if mission_type == mavlink2.MAV_MISSION_TYPE_MISSION:
            return self.world.autopilot.mission
        if mission_type == mavlink2.MAV_MISSION_TYPE_FENCE:
            return list(self.fence.items) if self.fence is not None else []
        return None

    def _mission_count(self, msg: Any, now: float) -> None:
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        kind = msg.mission_type
        if kind not in (mavlink2.MAV_MISSION_TYPE_MISSION, mavlink2.MAV_MISSION_TYPE_FENCE):
            # Rally points are not simulated; an empty upload is harmless.
            code = (
                mavlink2.MAV_MISSION_ACCEPTED
                if msg.count == 0
                else mavlink2.MAV_MISSION_UNSUPPORTED
            )
            self._mission_ack(src, code, kind)
            return
        if msg.count == 0:
            self._store(kind, [], src)
            return
        if msg.count > 1000:
            self._mission_ack(src, mavlink2.MAV_MISSION_NO_SPACE, kind)
            return
        self._upload = _Upload(count=msg.count, src=src, mission_type=kind)
        self._request_item(now)

    def _store(self, kind: int, items: list[MissionItem], src: tuple[int, int]) -> None:
        """Keep a complete upload (or an empty one) and acknowledge it."""
        if kind == mavlink2.MAV_MISSION_TYPE_MISSION:
            self.world.autopilot.set_mission(items)
            log.info("mission of %d items accepted", len(items))
        else:
            try:
                self._set_fence(Fence.from_items(items, self.world.origin) if items else None)
            except ValueError as exc:
                log.warning("fence refused: %s", exc)
                self.rejected += 1
                self._mission_ack(src, mavlink2.MAV_MISSION_ERROR, kind)
                return
        self._mission_ack(src, mavlink2.MAV_MISSION_ACCEPTED, kind)

    def _set_fence(self, fence: Fence | None) -> None:
        self.fence = fence
        self.fence_breached = False
        if fence is None:
            log.info("fence cleared")
        else:
            inc, exc = len(fence.inclusions), len(fence.exclusions)
            log.info(
                "fence of %d items accepted (%d inclusion, %d exclusion)", len(fence), inc, exc
            )

    def _check_fence(self) -> None:
        """PX4's geofence on the live estimate: warn on a breach, or HOLD (fence_action)."""
        if self.fence is None:
            return
        nav = self.world.nav
        breached = not self.fence.inside(nav.n, nav.e)
        if breached == self.fence_breached:
            return
        self.fence_breached = breached
        if not breached:
            log.info("geofence: back inside")
            self._warn_text(mavlink2.MAV_SEVERITY_INFO, "Geofence: back inside")
            return
        self.fence_breaches += 1
        ap = self.world.autopilot
        if self.fence_action == "hold" and ap.armed and ap.mode is not Mode.HOLD:
            ap.set_mode(Mode.HOLD, self.world.t)
            log.warning("geofence violated: HOLD")
            self._warn_text(mavlink2.MAV_SEVERITY_CRITICAL, "Geofence violated: Hold")
        else:
            log.warning("geofence violated (warning only)")
            self._warn_text(mavlink2.MAV_SEVERITY_WARNING, "Geofence violated")

    def _warn_text(self, severity: int, text: str) -> None:
        if self.radio.downlink:
            self.statustext(severity, text)

    def _request_item(self, now: float) -> None:
        up = self._upload
        if up is None:
            return
        up.last_request_t = now
        self.conn.mav.mission_request_int_send(up.src[0], up.src[1], len(up.items), up.mission_type)

    def _mission_upload_timeout(self, now: float) -> None:
        up = self._upload
        if up is None or now - up.last_request_t < 0.5:
            return
        if up.retries >= 5:
            log.warning("mission upload timed out at item %d of %d", len(up.items), up.count)
            self._mission_ack(up.src, mavlink2.MAV_MISSION_OPERATION_CANCELLED, up.mission_type)
            self._upload = None
            return
        up.retries += 1
        self._request_item(now)

    def _mission_item_int(self, msg: Any, now: float) -> None:
        up = self._upload
        if up is None or msg.mission_type != up.mission_type:
            return
        if msg.seq != len(up.items):
            # A duplicate or out-of-order item: ask again for the one we want.
            self._request_item(now)
            return
        item, error = self._to_item(msg)
        if item is None:
            log.warning("mission item %d refused: %s", msg.seq, error)
            self._mission_ack(up.src, error_code(error), up.mission_type)
            self._upload = None
            self.rejected += 1
            return
        up.items.append(item)
        up.retries = 0
        if len(up.items) < up.count:
            self._request_item(now)
            return
        self._upload = None
        self._store(up.mission_type, up.items, up.src)

    def _to_item(self, msg: Any) -> tuple[MissionItem | None, str]:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.z)
        fence = msg.mission_type == mavlink2.MAV_MISSION_TYPE_FENCE
        if fence and msg.command not in FENCE_COMMANDS:
            return None, "command"
        n = e = 0.0
        if msg.command in NAV_POSITION_COMMANDS or fence:
            if msg.frame not in _FRAMES_GLOBAL:
                return None, "frame"
            lat, lon = msg.x / 1e7, msg.y / 1e7
            if not geo.valid_lat_lon(lat, lon) or (msg.x == 0 and msg.y == 0):
                return None, "x"
            n, e = self.world.origin.to_ned(lat, lon)
            if math.hypot(n, e) > 50_000.0:
                return None, "x"
        if fence and not math.isfinite(msg.param1):
            return None, "param1"
        if not all(math.isfinite(x) for x in params[1:2]):
            return None, "param2"
        item = MissionItem(
            seq=msg.seq,
            frame=msg.frame,
            command=msg.command,
            param1=msg.param1,
            param2=msg.param2 if math.isfinite(msg.param2) else 0.0,
            param3=msg.param3,
            param4=msg.param4,
            x=msg.x,
            y=msg.y,
            z=msg.z,
            autocontinue=msg.autocontinue,
            n=n,
            e=e,
        )
        return item, ""

    def _mission_request_list(self, msg: Any, now: float) -> None:
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        items = self._stored(msg.mission_type)
        count = len(items) if items is not None else 0
        self.conn.mav.mission_count_send(src[0], src[1], count, msg.mission_type)

    def _mission_request_int(self, msg: Any, now: float) -> None:
        if self._upload is not None:
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        items = self._stored(msg.mission_type)
        if items is None or not 0 <= msg.seq < len(items):
            self._mission_ack(src, mavlink2.MAV_MISSION_INVALID_SEQUENCE, msg.mission_type)
            return
        it = items[msg.seq]
        current = msg.mission_type == 0 and it.seq == self.world.autopilot.mission_current
        self.conn.mav.mission_item_int_send(
            src[0],
            src[1],
            it.seq,
            it.frame,
            it.command,
            int(current),
            it.autocontinue,
            it.param1,
            it.param2,
            it.param3,
            it.param4,
            it.x,
            it.y,
            it.z,
            msg.mission_type,
        )

    def _mission_clear_all(self, msg: Any, now: float) -> None:
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.mission_type in (mavlink2.MAV_MISSION_TYPE_MISSION, mavlink2.MAV_MISSION_TYPE_ALL):
            self.world.autopilot.set_mission([])
        if msg.mission_type in (mavlink2.MAV_MISSION_TYPE_FENCE, mavlink2.MAV_MISSION_TYPE_ALL):
            self._set_fence(None)
        self._mission_ack(src, mavlink2.MAV_MISSION_ACCEPTED, msg.mission_type)

    def _mission_set_current(self, msg: Any, now: float) -> None:
        if not self.world.autopilot.set_mission_current(msg.seq):
            log.warning("MISSION_SET_CURRENT %d out of range", msg.seq)
            self.rejected += 1


def error_code(field_name: str) -> int:
    """The MAV_MISSION_RESULT for an item refused because of `field_name`."""
    codes: dict[str, int] = {
        "frame": mavlink2.MAV_MISSION_UNSUPPORTED_FRAME,
        "x": mavlink2.MAV_MISSION_INVALID_PARAM5_X,
        "param1": mavlink2.MAV_MISSION_INVALID_PARAM1,
        "param2": mavlink2.MAV_MISSION_INVALID_PARAM2,
        "command": mavlink2.MAV_MISSION_UNSUPPORTED,
    }
    return codes.get(field_name, int(mavlink2.MAV_MISSION_ERROR))
