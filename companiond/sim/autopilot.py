"""A PX4-like rover/boat autopilot: modes, arming, offboard, missions, and its control loops.

The guidance is PX4's rover position control in spirit: pure pursuit on a straight track
(lookahead = PP_LOOKAHD_GAIN × speed, clamped to [PP_LOOKAHD_MIN, PP_LOOKAHD_MAX]), a heading
loop that asks for a limited yaw rate, a yaw-rate loop on the nozzle, and a speed loop on the
jet with a feed-forward from the hull's thrust/speed map. MISSION follows the legs between
waypoints with no integral on the cross-track error and no current compensation: this is
"the autopilot alone", the baseline the daemon's corrections are measured against.

OFFBOARD reads setpoints as PX4 main's rover does (`offboard_contract="px4"`, the default;
src/modules/rover_ackermann/AckermannDriveModes/AckermannOffboardMode and the same in
rover_differential): one kind of setpoint, the first valid of position, velocity, attitude
(yaw) and body rate (yaw rate).

- position: driven to at the cruising speed (RO_SPEED_LIM), straight from where the boat is
  (PX4 publishes the target with no start every cycle, so the track restarts each time),
  slowing only to arrive; a velocity sent with it is ignored (and counted);
- velocity only: the speed over ground |v| (PX4's rover speed loop: the ground speed's norm,
  signed by its body-x part) with the bow held at atan2(v_e, v_n); a zero vector idles;
- yaw (attitude) and yaw rate (body rate): only a differential rover (`drive`) flies them;
  PX4's Ackermann offboard mode publishes nothing for them, so the boat idles;
- DO_CHANGE_SPEED feeds the navigator: AUTO modes (MISSION, a HOLD reposition) only.

`offboard_contract="feed_forward"` is the older reading, kept only to compare against: a
speed sent with a position target is flown.
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass, field, replace
from typing import Any

from companiond import geo
from companiond.sim.physics import Actuation, HullParams, clamp, steady_thrust
from companiond.sim.throttle import ThrottledLog

log = logging.getLogger(__name__)
warn = ThrottledLog(log)

MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_NAV_LOITER_UNLIM = 17
MAV_CMD_NAV_LOITER_TURNS = 18
MAV_CMD_NAV_LOITER_TIME = 19
MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_CHANGE_SPEED = 178
NAV_POSITION_COMMANDS = frozenset(
    {
        MAV_CMD_NAV_WAYPOINT,
        MAV_CMD_NAV_LOITER_UNLIM,
        MAV_CMD_NAV_LOITER_TURNS,
        MAV_CMD_NAV_LOITER_TIME,
        MAV_CMD_NAV_LAND,
        MAV_CMD_NAV_TAKEOFF,
    }
)


# What PX4 says of a failsafe as STATUSTEXT (critical; real PX4 SITL, the geofence's HOLD
# and RTL): its reason goes only in an EVENT message, which MAVSDK does not hand on.
FAILSAFE_TEXT = "Failsafe activated"


class Mode(enum.Enum):
    """The PX4 modes the sim flies, valued by their PX4 custom_mode (main<<16 | sub<<24)."""

    MANUAL = 1 << 16
    ALTCTL = 2 << 16  # where PX4 main's rover failsafe put the boat on GNSS loss (SITL)
    POSCTL = 3 << 16
    HOLD = 4 << 16 | 3 << 24
    MISSION = 4 << 16 | 4 << 24
    OFFBOARD = 6 << 16

    @classmethod
    def from_px4(cls, main: int, sub: int) -> Mode | None:
        """The mode for a PX4 (main, sub) pair, or None if the sim does not fly it."""
        if main in (1, 2, 3, 6):
            return cls(main << 16)
        if main == 4 and sub in (3, 4):
            return cls(main << 16 | sub << 24)
        return None


OFFBOARD_CONTRACTS = ("px4", "feed_forward")
DRIVES = ("ackermann", "differential")


class Result(enum.IntEnum):
    """MAV_RESULT values the autopilot answers with."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


@dataclass(frozen=True, slots=True)
class AutopilotParams:
    """Tuning, named like PX4's parameters where there is one."""

    cruise_speed: float = 3.0  # m/s
    lookahead_gain: float = 1.0  # PP_LOOKAHD_GAIN, s
    lookahead_min: float = 1.0  # PP_LOOKAHD_MIN, m
    lookahead_max: float = 10.0  # PP_LOOKAHD_MAX, m
    offboard_accept_m: float = 1.0  # arrived at an offboard target
    offboard_rearm_m: float = 3.0  # drive again when pushed this far from it
    nav_acc_rad: float = 2.0  # NAV_ACC_RAD, mission waypoint acceptance
    acc_rad_max: float = 8.0  # the largest acceptance radius a sharp corner may get
    decel: float = 0.4  # m/s², planned deceleration to stop at a target
    min_corner_speed: float = 1.0  # m/s at a mission corner
    heading_gain: float = 1.5  # yaw-rate setpoint per rad of heading error
    yaw_rate_max: float = 0.5  # rad/s, about 29°/s: a turning circle of ~12 m at cruise
    yaw_rate_kp: float = 1.5  # rad of nozzle per rad/s of yaw-rate error
    yaw_rate_ff: float = 1.2  # rad of nozzle per rad/s of yaw-rate setpoint at cruise
    yaw_rate_ki: float = 0.4
    speed_kp: float = 150.0  # N per m/s of speed error
    speed_ki: float = 15.0
    speed_i_max: float = 60.0  # N
    steer_thrust_min: float = 60.0  # N, kept while driving so that the nozzle can steer
    turn_thrust: float = 150.0  # N, the floor in a turn at 2 m/s or more
    crawl_speed: float = 0.4  # m/s, while turning toward a target abeam or behind
    offboard_entry_s: float = 0.5  # a setpoint this recent is needed to enter OFFBOARD
    offboard_loss_s: float = 1.0  # COM_OF_LOSS_T
    # How OFFBOARD reads its setpoints: "px4" (PX4 main's rover) or "feed_forward" (the old
    # reading, a speed sent with a position is flown: for comparison only).
    offboard_contract: str = "px4"
    drive: str = "ackermann"  # "differential" also flies yaw and yaw-rate setpoints
    # The EKF dead-reckons this long after the GNSS fix goes; then PX4's failsafe takes the
    # boat out of OFFBOARD (real PX4 SITL: no 3D fix 0.8 s after the driver stopped, the
    # failsafe 5.9 s later).
    dead_reckon_s: float = 5.9

    def __post_init__(self) -> None:
        if self.offboard_contract not in OFFBOARD_CONTRACTS:
            raise ValueError(
                f"offboard_contract = {self.offboard_contract!r}: expected one of "
                f"{OFFBOARD_CONTRACTS}"
            )
        if self.drive not in DRIVES:
            raise ValueError(f"drive = {self.drive!r}: expected one of {DRIVES}")


# The PX4 parameters the sim answers over MAVLink's PARAM protocol (PX4 rover, v1.16+
# names): name -> (AutopilotParams field, PX4 unit per sim unit). RO_YAW_RATE_LIM is in
# deg/s on PX4, rad/s here.
PX4_PARAMS: dict[str, tuple[str, float]] = {
    "RO_SPEED_LIM": ("cruise_speed", 1.0),
    "RO_DECEL_LIM": ("decel", 1.0),
    "RO_YAW_RATE_LIM": ("yaw_rate_max", 180.0 / math.pi),
    "NAV_ACC_RAD": ("nav_acc_rad", 1.0),
    "PP_LOOKAHD_GAIN": ("lookahead_gain", 1.0),
    "PP_LOOKAHD_MIN": ("lookahead_min", 1.0),
    "PP_LOOKAHD_MAX": ("lookahead_max", 1.0),
    "COM_OF_LOSS_T": ("offboard_loss_s", 1.0),
}


def px4_param_values(params: AutopilotParams) -> dict[str, float]:
    """The sim's tuning under PX4's parameter names and units."""
    return {name: getattr(params, f) * k for name, (f, k) in PX4_PARAMS.items()}


def with_px4_param(params: AutopilotParams, name: str, value: float) -> AutopilotParams:
    """`params` with one PX4 parameter set; KeyError for an unknown name, ValueError for a
    value that is not a finite positive number."""
    field_name, k = PX4_PARAMS[name]
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} = {value!r}: expected a finite positive number")
    changes: dict[str, Any] = {field_name: value / k}
    return replace(params, **changes)


@dataclass(frozen=True, slots=True)
class Nav:
    """What the autopilot knows of itself (the EKF estimate, not the truth)."""

    n: float
    e: float
    vn: float
    ve: float
    psi: float
    r: float


@dataclass(frozen=True, slots=True)
class MissionItem:
    """One MISSION_ITEM_INT as uploaded, with its position already in local NED."""

    seq: int
    frame: int
    command: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int  # lat × 1e7 (or local x for local frames)
    y: int
    z: float
    autocontinue: int = 1
    n: float = 0.0
    e: float = 0.0


@dataclass(slots=True)
class _Track:
    """A straight track from a start to a target, and the speed to go at."""

    start: tuple[float, float]
    target: tuple[float, float]
    speed: float | None  # None: cruise


@dataclass(slots=True)
class Autopilot:
    """Mode logic and control loops; call `update` at the integration rate."""

    hull: HullParams = field(default_factory=HullParams)
    params: AutopilotParams = field(default_factory=AutopilotParams)
    mode: Mode = Mode.HOLD
    armed: bool = False
    mission: list[MissionItem] = field(default_factory=list)
    mission_current: int = 0
    mission_finished: bool = False
    events: list[tuple[str, int]] = field(default_factory=list)  # ("current"|"reached", seq)
    # What PX4 says of its failsafes (STATUSTEXT: severity name, text), for the link to send.
    texts: list[tuple[str, str]] = field(default_factory=list)
    _sp_t: float = -math.inf
    _sp_target: tuple[float, float] | None = None
    _sp_velocity: tuple[float, float] | None = None
    _sp_speed: float | None = None
    _sp_yaw: float | None = None  # an attitude (yaw-only) setpoint, rad
    _sp_yaw_rate: float | None = None  # a body-rate (yaw-rate) setpoint, rad/s
    # Position targets that came with a speed PX4's rover does not fly (px4 contract).
    speed_ignored: int = 0
    position_lost: bool = False  # the EKF has no position: PX4's failsafe holds the boat
    _track: _Track | None = None
    _arrived: bool = False
    _mission_speed: float | None = None
    _reposition: _Track | None = None
    _i_speed: float = 0.0
    _i_rate: float = 0.0
    _nav: Nav | None = None
    _now: float = 0.0

    # -- commands ------------------------------------------------------------------------

    def arm(self, arm: bool) -> Result:
        """Arm or disarm; arming needs a position estimate."""
        if arm and self._nav is None:
            return Result.TEMPORARILY_REJECTED
        if arm != self.armed:
            log.info("%s", "armed" if arm else "disarmed")
        self.armed = arm
        return Result.ACCEPTED

    def set_mode(self, mode: Mode, now: float) -> Result:
        """Switch mode with PX4's rules: OFFBOARD needs a fresh setpoint, MISSION a mission."""
        if mode is Mode.OFFBOARD and now - self._sp_t > self.params.offboard_entry_s:
            log.warning(
                "OFFBOARD refused: no setpoint in the last %.1f s", self.params.offboard_entry_s
            )
            return Result.TEMPORARILY_REJECTED
        if self.position_lost and mode in (Mode.OFFBOARD, Mode.MISSION, Mode.HOLD, Mode.POSCTL):
            log.warning("%s refused: no position estimate", mode.name)
            return Result.DENIED
        if mode is Mode.MISSION:
            return self.start_mission(now)
        self._enter(mode)
        return Result.ACCEPTED

    def pilot_switch(self, mode: Mode) -> bool:
        """The RC pilot flips the mode switch; False if PX4 would not take the mode."""
        if mode is Mode.OFFBOARD and self._now - self._sp_t > self.params.offboard_entry_s:
            log.warning("pilot: OFFBOARD refused, no offboard setpoints streaming")
            return False
        if mode is Mode.MISSION:
            if self.start_mission(self._now) is not Result.ACCEPTED:
                return False
        else:
            self._enter(mode)
        log.info("pilot switched to %s", mode.name)
        return True

    def _enter(self, mode: Mode) -> None:
        if mode is not self.mode:
            log.info("mode %s -> %s", self.mode.name, mode.name)
        if mode is Mode.OFFBOARD and self.mode is not Mode.OFFBOARD:
            self._track = None
            self._arrived = False
        if mode is not Mode.HOLD:
            self._reposition = None
        self.mode = mode
        self._i_speed = self._i_rate = 0.0

    def set_position_target(self, n: float, e: float, speed: float | None, now: float) -> bool:
        """An offboard position setpoint (local NED); refused if not finite."""
        if not (math.isfinite(n) and math.isfinite(e)) or (
            speed is not None and not (math.isfinite(speed) and speed >= 0.0)
        ):
            warn.warning(
                "sp", "offboard setpoint refused: not finite (n=%r e=%r speed=%r)", n, e, speed
            )
            return False
        self._sp_t = now
        self._sp_velocity = None
        self._sp_yaw = self._sp_yaw_rate = None
        if speed is not None and self.params.offboard_contract == "px4":
            # PX4's offboard mode publishes the position with cruising_speed NaN.
            self.speed_ignored += 1
            warn.warning(
                "spd",
                "a speed sent with a position target is ignored: PX4's rover drives a "
                "position at RO_SPEED_LIM (%.1f m/s)",
                self.params.cruise_speed,
            )
            speed = None
        self._sp_speed = speed
        if self._sp_target is None or math.dist(self._sp_target, (n, e)) > 0.05:
            # A new target restarts the track from where the boat is (PX4 rover offboard).
            self._sp_target = (n, e)
            self._track = None
            self._arrived = False
        return True

    def set_velocity_target(self, vn: float, ve: float, now: float) -> bool:
        """An offboard velocity-only setpoint (NED); refused if not finite."""
        if not (math.isfinite(vn) and math.isfinite(ve)):
            warn.warning("vel", "offboard velocity refused: not finite (vn=%r ve=%r)", vn, ve)
            return False
        self._sp_t = now
        self._sp_target = None
        self._track = None
        self._sp_yaw = self._sp_yaw_rate = None
        self._sp_velocity = (vn, ve)
        return True

    def set_attitude_target(self, yaw: float | None, yaw_rate: float | None, now: float) -> bool:
        """An offboard yaw (attitude) or yaw-rate (body rate) setpoint; refused if not finite.

        It keeps the offboard stream alive; only a differential rover flies it."""
        given = [x for x in (yaw, yaw_rate) if x is not None]
        if not given or not all(math.isfinite(x) for x in given):
            warn.warning("att", "offboard yaw setpoint refused (yaw=%r rate=%r)", yaw, yaw_rate)
            return False
        self._sp_t = now
        self._sp_target = None
        self._track = None
        self._sp_velocity = None
        self._sp_yaw = yaw
        self._sp_yaw_rate = None if yaw is not None else yaw_rate
        if self.params.drive != "differential":
            warn.warning(
                "att", "yaw and yaw-rate setpoints are not flown by an Ackermann rover: idling"
            )
        return True

    def reposition(self, n: float, e: float, speed: float | None) -> Result:
        """DO_REPOSITION: go to a point in HOLD and stop there."""
        if not (math.isfinite(n) and math.isfinite(e)):
            return Result.DENIED
        if self._nav is None:
            return Result.TEMPORARILY_REJECTED
        self._enter(Mode.HOLD)
        self._reposition = _Track((self._nav.n, self._nav.e), (n, e), speed)
        self._arrived = False
        return Result.ACCEPTED

    def change_speed(self, speed: float) -> Result:
        """DO_CHANGE_SPEED as a command: the cruise speed of the AUTO modes (the navigator's);
        OFFBOARD does not read it."""
        if not math.isfinite(speed) or speed < 0.0:
            return Result.DENIED
        self._mission_speed = speed if speed > 0.0 else None
        if self.mode is Mode.OFFBOARD:
            warn.warning("chg", "DO_CHANGE_SPEED in OFFBOARD: kept for AUTO modes, not flown here")
        return Result.ACCEPTED

    def lose_position(self, lost: bool) -> None:
        """The EKF's position is gone (or back): PX4's failsafe leaves the position modes."""
        positional = self.mode in (Mode.OFFBOARD, Mode.MISSION, Mode.HOLD, Mode.POSCTL)
        if lost and not self.position_lost and self.armed and positional:
            log.warning("failsafe: no position estimate: %s -> ALTCTL", self.mode.name)
            self.texts.append(("critical", FAILSAFE_TEXT))
            self._enter(Mode.ALTCTL)
        self.position_lost = lost

    def set_mission(self, items: list[MissionItem]) -> None:
        """Replace the mission; a mission in progress falls to HOLD."""
        if self.mode is Mode.MISSION:
            self._enter(Mode.HOLD)
        self.mission = items
        self.mission_current = 0
        self.mission_finished = False
        self._mission_speed = None
        self._track = None
        self._event(("current", 0))

    def set_mission_current(self, seq: int) -> bool:
        """Jump to mission item `seq`."""
        if not 0 <= seq < len(self.mission):
            return False
        self.mission_current = seq
        self.mission_finished = False
        self._track = None
        self._event(("current", seq))
        return True

    def start_mission(self, now: float) -> Result:
        """MISSION_START or a switch to MISSION: run from the current item (or 0 if done)."""
        self._now = now
        if not any(it.command in NAV_POSITION_COMMANDS for it in self.mission):
            log.warning("MISSION refused: no mission with waypoints")
            return Result.DENIED
        if self.mission_finished or self.mission_current >= len(self.mission):
            self.mission_current = 0
            self.mission_finished = False
            self._mission_speed = None
            self._event(("current", 0))
        self._enter(Mode.MISSION)
        self._track = None
        return Result.ACCEPTED

    def _event(self, event: tuple[str, int]) -> None:
        # Drained by the MAVLink side; a headless World (benches) keeps only the latest.
        self.events.append(event)
        if len(self.events) > 64:
            del self.events[:-64]

    @property
    def setpoint_age(self) -> float:
        """Seconds since the last offboard setpoint."""
        return self._now - self._sp_t

    # -- control -------------------------------------------------------------------------

    def update(self, now: float, nav: Nav, dt: float) -> Actuation:
        """One control step: mode supervision, guidance, and the heading and speed loops."""
        self._now = now
        self._nav = nav
        if self.mode is Mode.OFFBOARD and now - self._sp_t > self.params.offboard_loss_s:
            log.warning(
                "offboard setpoints lost for %.1f s (COM_OF_LOSS_T): HOLD", now - self._sp_t
            )
            self.texts.append(("critical", FAILSAFE_TEXT))
            self._enter(Mode.HOLD)
        if not self.armed:
            self._i_speed = self._i_rate = 0.0
            return Actuation()
        if self.mode is Mode.OFFBOARD:
            return self._offboard(nav, dt)
        if self.mode is Mode.MISSION:
            return self._mission(nav, dt)
        if self.mode is Mode.HOLD and self._reposition is not None:
            return self._goto(self._reposition, nav, dt)
        # HOLD with no target, and MANUAL or POSCTL with the sticks centred (nobody on the
        # RC): the engine idles and the boat drifts with the current and the wind.
        self._i_speed = self._i_rate = 0.0
        return Actuation()

    def _offboard(self, nav: Nav, dt: float) -> Actuation:
        if self.params.offboard_contract == "feed_forward":
            return self._offboard_feed_forward(nav, dt)
        # PX4 main's rover: the first valid of position, velocity, attitude, body rate.
        if self._sp_target is not None:
            # The target comes with no start every cycle: the track starts where the boat is.
            if self._track is None:
                self._track = _Track((nav.n, nav.e), self._sp_target, None)
            elif not self._arrived:
                self._track.start = (nav.n, nav.e)
            return self._goto(self._track, nav, dt)
        if self._sp_velocity is not None:
            vn, ve = self._sp_velocity
            speed = math.hypot(vn, ve)
            if speed < 1e-3:
                return self._coast(nav, dt)
            return self._drive(nav, geo.bearing_of(vn, ve), speed, dt, velocity=True)
        if self.params.drive == "differential":
            if self._sp_yaw is not None:
                return self._turn(nav, self._yaw_rate_for(nav, self._sp_yaw), dt)
            if self._sp_yaw_rate is not None:
                return self._turn(nav, self._sp_yaw_rate, dt)
        return self._coast(nav, dt)

    def _yaw_rate_for(self, nav: Nav, yaw: float) -> float:
        p = self.params
        return clamp(p.heading_gain * geo.wrap_pi(yaw - nav.psi), -p.yaw_rate_max, p.yaw_rate_max)

    def _turn(self, nav: Nav, r_sp: float, dt: float) -> Actuation:
        """Turn on the spot (a differential rover's yaw setpoint, no speed asked).

        The sim's hull has one steerable jet, not two thrusters: it turns with the least
        thrust that gives it steerage (simulator-only, an approximation)."""
        p = self.params
        r_sp = clamp(r_sp, -p.yaw_rate_max, p.yaw_rate_max)
        self._i_speed = 0.0
        along = nav.vn * math.cos(nav.psi) + nav.ve * math.sin(nav.psi)
        # Pulses of steerage thrust, none once it makes way: a turn, not a drive.
        thrust = p.steer_thrust_min if abs(r_sp) > 0.02 and along < 0.3 else 0.0
        return Actuation(thrust, self._rate_loop(nav, r_sp, dt))

    def _offboard_feed_forward(self, nav: Nav, dt: float) -> Actuation:
        """The older reading (comparison only): a speed sent with a position is flown."""
        if self._sp_velocity is not None:
            vn, ve = self._sp_velocity
            speed = math.hypot(vn, ve)
            if speed < 0.05:
                return self._coast(nav, dt)
            return self._drive(nav, geo.bearing_of(vn, ve), speed, dt)
        if self._sp_target is None:
            return self._coast(nav, dt)
        if self._track is None:
            self._track = _Track((nav.n, nav.e), self._sp_target, self._sp_speed)
        self._track.speed = self._sp_speed
        return self._goto(self._track, nav, dt)

    def _goto(self, track: _Track, nav: Nav, dt: float) -> Actuation:
        """Drive along a track to its target and stop there, with hysteresis against orbits."""
        p = self.params
        d = math.dist((nav.n, nav.e), track.target)
        if self._arrived:
            if d < p.offboard_rearm_m:
                return self._coast(nav, dt)
            # Pushed off the target: a fresh track from here.
            self._arrived = False
            track.start = (nav.n, nav.e)
        # Arrived: inside the radius, or level with the target and close (a boat that slides
        # past a metre off would otherwise come round in a circle for it).
        length = math.dist(track.start, track.target)
        level = (
            length > 1e-6
            and d < p.offboard_rearm_m
            and geo.cross_track(track.start, track.target, (nav.n, nav.e))[1] >= length
        )
        if d < p.offboard_accept_m or level:
            self._arrived = True
            return self._coast(nav, dt)
        cruise = p.cruise_speed if track.speed is None else track.speed
        return self._follow((track.start, track.target), cruise, 0.0, nav, dt)

    def _follow(
        self,
        leg: tuple[tuple[float, float], tuple[float, float]],
        cruise: float,
        end_speed: float,
        nav: Nav,
        dt: float,
        *,
        switch_at: float = 0.5,
    ) -> Actuation:
        """Pure pursuit along leg A→B at `cruise`, down to `end_speed` `switch_at` m from B."""
        a, b = leg
        p = self.params
        sog = math.hypot(nav.vn, nav.ve)
        lookahead = clamp(p.lookahead_gain * sog, p.lookahead_min, p.lookahead_max)
        aim = pure_pursuit_aim(a, b, (nav.n, nav.e), lookahead)
        bearing = geo.bearing_of(aim[0] - nav.n, aim[1] - nav.e)
        d = math.dist((nav.n, nav.e), b)
        braking = math.sqrt(end_speed**2 + 2.0 * p.decel * max(0.0, d - switch_at))
        # On the braking curve the speed setpoint falls at `decel`: feed that forward.
        accel = -p.decel if braking < cruise and braking > end_speed else 0.0
        # Close to a stop target the bearing to it swings with every GPS wobble: no forced
        # turning thrust there, or the noise itself would push the boat about.
        gentle = end_speed == 0.0 and d < 3.0
        return self._drive(nav, bearing, min(cruise, braking), dt, accel, gentle=gentle)

    def _drive(
        self,
        nav: Nav,
        bearing: float,
        speed: float,
        dt: float,
        accel: float = 0.0,
        *,
        gentle: bool = False,
        velocity: bool = False,
    ) -> Actuation:
        """Heading and speed loops: nozzle from the yaw-rate loop, thrust from the speed loop.

        `velocity`: a velocity setpoint's speed, flown as PX4 flies it (no slowing for the
        heading error: that is RO_SPEED_RED, in PX4's position control only; the speed
        measured as the ground speed's norm signed by its body-x part)."""
        p = self.params
        err = geo.wrap_pi(bearing - nav.psi)
        if not velocity:
            # Slow down for big heading errors, down to a crawl when the target is abeam or
            # behind: a jet at full lock and little thrust turns nearly on the spot, while
            # one at speed circles a turning radius away.
            speed = max(speed * max(0.0, math.cos(err)), min(speed, p.crawl_speed))
        r_sp = clamp(p.heading_gain * err, -p.yaw_rate_max, p.yaw_rate_max)
        # Brake with the reverse bucket only when roughly on course: reversed, the jet steers
        # the wrong way. Off course, a floor of thrust keeps steerage (a jet turns only while
        # it pushes water), more of it in a fast turn, none at all right at a stop target.
        sog = math.hypot(nav.vn, nav.ve)
        # Slow and facing away: pivot. A burst of thrust at full lock swings the stern
        # round within about a hull length, as jet-boat drivers do.
        pivot = abs(err) > 1.0 and sog < 1.0
        if abs(err) < 0.4:
            floor = -self.hull.thrust_reverse_max
        elif gentle and not pivot:
            floor = 0.0
        else:
            fast = 1.0 if pivot else clamp(sog - 1.0, 0.0, 1.0)
            floor = p.steer_thrust_min + fast * (p.turn_thrust - p.steer_thrust_min)
        # PX4's one rover speed controller measures the ground speed's norm in every mode.
        ground = velocity or self.params.offboard_contract == "px4"
        thrust = self._speed_loop(nav, speed, dt, floor, accel, ground=ground)
        return Actuation(thrust, self._rate_loop(nav, r_sp, dt))

    def _coast(self, nav: Nav, dt: float) -> Actuation:
        """Brake to a stop with the reverse bucket, then idle."""
        along = nav.vn * math.cos(nav.psi) + nav.ve * math.sin(nav.psi)
        self._i_rate = 0.0
        if along > 0.15:
            self._i_speed = 0.0
            return Actuation(
                clamp(-self.params.speed_kp * along, -self.hull.thrust_reverse_max, 0.0)
            )
        self._i_speed = 0.0
        return Actuation()

    def _speed_loop(
        self,
        nav: Nav,
        speed: float,
        dt: float,
        floor: float,
        accel: float = 0.0,
        *,
        ground: bool = False,
    ) -> float:
        p = self.params
        along = nav.vn * math.cos(nav.psi) + nav.ve * math.sin(nav.psi)
        if ground:
            # PX4's rover speed loop: the ground speed's norm, signed by its body-x part.
            along = math.copysign(math.hypot(nav.vn, nav.ve), along)
        err = speed - along
        base = steady_thrust(self.hull, speed) + self.hull.m11 * accel + p.speed_kp * err
        # Conditional integration (anti-windup): hold the integral while the thrust is
        # pinned at a limit and the error would push it further into that limit.
        unclamped = base + self._i_speed
        pinned_hi = unclamped >= self.hull.thrust_max and err > 0.0
        pinned_lo = unclamped <= floor and err < 0.0
        if not (pinned_hi or pinned_lo):
            self._i_speed = clamp(
                self._i_speed + p.speed_ki * err * dt, -p.speed_i_max, p.speed_i_max
            )
        thrust = base + self._i_speed
        return clamp(thrust, floor, self.hull.thrust_max)

    def _rate_loop(self, nav: Nav, r_sp: float, dt: float) -> float:
        p = self.params
        err = r_sp - nav.r
        lim = self.hull.steer_max
        self._i_rate = clamp(self._i_rate + p.yaw_rate_ki * err * dt, -0.5 * lim, 0.5 * lim)
        return clamp(p.yaw_rate_ff * r_sp + p.yaw_rate_kp * err + self._i_rate, -lim, lim)

    def _mission(self, nav: Nav, dt: float) -> Actuation:
        p = self.params
        # Skip over non-position items, applying the ones we understand.
        while self.mission_current < len(self.mission):
            item = self.mission[self.mission_current]
            if item.command in NAV_POSITION_COMMANDS:
                break
            if item.command == MAV_CMD_DO_CHANGE_SPEED and item.param2 > 0.0:
                self._mission_speed = item.param2
            elif item.command == MAV_CMD_NAV_RETURN_TO_LAUNCH:
                log.info("mission item %d: RTL is not flown by the sim; skipped", item.seq)
            self._advance()
        if self.mission_current >= len(self.mission):
            self._finish()
            return Actuation()
        item = self.mission[self.mission_current]
        target = (item.n, item.e)
        if self._track is None:
            prev = self._previous_waypoint()
            self._track = _Track(prev if prev is not None else (nav.n, nav.e), target, None)
        a, b = self._track.start, self._track.target
        acc = item.param2 if item.param2 > 0.0 else p.nav_acc_rad
        cruise = self._mission_speed if self._mission_speed is not None else p.cruise_speed
        nxt_wp = self._next_waypoint(after=self.mission_current)
        if nxt_wp is None:
            end_speed = 0.0
        else:
            turn = abs(
                geo.wrap_pi(
                    geo.bearing_of(nxt_wp[0] - b[0], nxt_wp[1] - b[1])
                    - geo.bearing_of(b[0] - a[0], b[1] - a[1])
                )
            )
            end_speed = min(cruise, max(p.min_corner_speed, cruise * (1.0 - turn / math.pi)))
            # Start the turn where an arc at the corner speed and the yaw-rate limit meets
            # the next leg (PX4's rover scales its acceptance radius with the corner the same
            # way), so that it does not overshoot the corner by a turning radius.
            radius = end_speed / p.yaw_rate_max
            acc = clamp(radius * math.tan(min(turn, 2.6) / 2.0), acc, p.acc_rad_max)
        d = math.dist((nav.n, nav.e), b)
        leg = math.dist(a, b)
        # Passing the end of a leg also switches (no orbiting a missed waypoint), except at
        # the last one, where the boat is meant to stop: there it comes back to within acc.
        along = geo.cross_track(a, b, (nav.n, nav.e))[1] if leg > 0.0 else 0.0
        passed = nxt_wp is not None and leg > 0.0 and along > leg
        # The last waypoint is where the boat stops: brake onto it, and call it reached inside
        # the radius once level with it (PX4 then holds; here the engine stops).
        final_reached = d < 0.5 or (d < acc and along >= leg - 0.3)
        arrived = final_reached if nxt_wp is None else d < acc
        if arrived or passed:
            self._event(("reached", item.seq))
            self._advance()
            self._track = None
            if self._next_waypoint() is None:
                self._finish()
                return self._coast(nav, dt)
            return self._mission(nav, dt)
        switch_at = acc if nxt_wp is not None else 0.5
        return self._follow((a, b), cruise, end_speed, nav, dt, switch_at=switch_at)

    def _advance(self) -> None:
        self.mission_current += 1
        if self.mission_current < len(self.mission):
            self._event(("current", self.mission_current))

    def _finish(self) -> None:
        log.info("mission complete: HOLD")
        self.mission_finished = True
        self.mission_current = max(0, len(self.mission) - 1)
        self._enter(Mode.HOLD)

    def _previous_waypoint(self) -> tuple[float, float] | None:
        for it in reversed(self.mission[: self.mission_current]):
            if it.command in NAV_POSITION_COMMANDS:
                return it.n, it.e
        return None

    def _next_waypoint(self, after: int | None = None) -> tuple[float, float] | None:
        start = self.mission_current if after is None else after + 1
        for it in self.mission[start:]:
            if it.command in NAV_POSITION_COMMANDS:
                return it.n, it.e
        return None


def pure_pursuit_aim(
    a: tuple[float, float], b: tuple[float, float], p: tuple[float, float], lookahead: float
) -> tuple[float, float]:
    """The point to steer at on track A→B from P with a lookahead distance.

    Within the lookahead of B: B. Otherwise the point one lookahead ahead of P's projection
    on the line (line-of-sight guidance): on the line this is pure pursuit, and far off it the
    boat closes the line at a bounded angle instead of crossing it square and snaking.
    """
    if math.dist(p, b) <= lookahead:
        return b
    length = math.dist(a, b)
    if length < 1e-6:
        return b
    _, along = geo.cross_track(a, b, p)
    un, ue = (b[0] - a[0]) / length, (b[1] - a[1]) / length
    s = clamp(along + lookahead, 0.0, length)
    return a[0] + s * un, a[1] + s * ue
