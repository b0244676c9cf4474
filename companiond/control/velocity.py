"""What PX4's rover flies: a setpoint's carrot and speed as a velocity-only setpoint.

PX4 main's rover in OFFBOARD reads one kind of setpoint (AckermannOffboardMode and
DifferentialOffboardMode): a position target is driven to at `RO_SPEED_LIM` and a velocity
sent with it is ignored; a velocity-only setpoint is flown as the speed over ground |v| with
the bow held at atan2(v_e, v_n). So wherever the speed matters the daemon sends velocity:
the direction from the boat to the guidance's carrot (the heading PX4 would have pointed at
that carrot as a position target) and the speed of the guidance's speed law, recomputed from
the boat's position every tick (the daemon closes the position loop at its own rate).

A zero vector would point PX4's yaw setpoint north (atan2(0, 0)), so a speed of zero goes
out as `HOLD_BOW_M_S` along the wanted heading: "no speed over ground, bow this way", which
PX4's speed loop holds (it stems the current to keep the ground speed at that).
"""

from __future__ import annotations

import math
from typing import Final

from companiond import geo

# The least speed sent, m/s: below PX4's RO_SPEED_TH (0.1 m/s) it reads as standing still,
# and it keeps the vector's direction, so the bow stays where it is meant to be.
HOLD_BOW_M_S: Final = 0.02
# A carrot closer than this to the boat has no bearing worth trusting (m).
MIN_CARROT_M: Final = 0.05


def velocity_toward(
    pos: tuple[float, float],
    target: tuple[float, float],
    speed_m_s: float,
    heading_rad: float,
) -> tuple[float, float]:
    """The NED velocity (m/s) that points the bow from `pos` at `target` at `speed_m_s`.

    On top of the target, the bow keeps `heading_rad`. Raises ValueError for non-finite
    input or a negative speed (a jet cannot back up)."""
    values = (*pos, *target, speed_m_s, heading_rad)
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"velocity setpoint from non-finite input {values}")
    if speed_m_s < 0.0:
        raise ValueError(f"velocity setpoint speed {speed_m_s} m/s is negative")
    dn, de = target[0] - pos[0], target[1] - pos[1]
    bearing = geo.bearing_of(dn, de) if math.hypot(dn, de) > MIN_CARROT_M else heading_rad
    return geo.vector_from_bearing(max(speed_m_s, HOLD_BOW_M_S), bearing)


def arrival_speed_m_s(
    speed_m_s: float, distance_m: float, decel_m_s2: float, min_speed_m_s: float
) -> float:
    """The speed to close the end of a route at: PX4's arrival slowdown, now the daemon's.

    A position target made PX4 brake onto it (sqrt(2·decel·d)); a velocity does not, so the
    final leg is braked here along the same curve, down to `min_speed_m_s` (the boat must
    still reach the acceptance radius; keeping station then brings it to rest)."""
    if decel_m_s2 <= 0.0 or not math.isfinite(distance_m):
        return speed_m_s
    braking = math.sqrt(2.0 * decel_m_s2 * max(0.0, distance_m))
    return min(speed_m_s, max(min_speed_m_s, braking))


def velocity_from(
    lat: float,
    lon: float,
    heading_rad: float,
    target: tuple[float, float],
    speed_m_s: float,
) -> tuple[float, float]:
    """`velocity_toward` from the boat at (lat, lon) to the (lat, lon) `target`."""
    return velocity_toward((0.0, 0.0), geo.Origin(lat, lon).to_ned(*target), speed_m_s, heading_rad)


class SpeedTrim:
    """The daemon's slow outer loop on the speed over ground PX4 makes of a velocity.

    PX4's rover speed loop is mostly feed-forward (throttle = speed / RO_MAX_THR_SPEED,
    RO_SPEED_P and _I near zero by default): where RO_MAX_THR_SPEED does not match the hull
    the boat flies a steady fraction off the speed asked (SIH's rover in PX4 SITL: +15 % at
    0.8 m/s, -15 % at 3 m/s). The trim follows the ratio of the speed made to the speed
    asked, averaged over `tau_s` while the speed asked is steady, and only when that average
    is off by more than `deadband` does it learn a factor for what is sent: a speed loop
    that holds its speed (the simulator's) is left alone, turns and gusts average out.
    """

    def __init__(
        self,
        *,
        gain_per_s: float = 0.1,
        limits: tuple[float, float] = (0.7, 1.4),
        steady_s: float = 4.0,
        tau_s: float = 10.0,
        deadband: float = 0.06,
        min_speed_m_s: float = 0.3,
    ) -> None:
        self.gain_per_s = gain_per_s
        self.limits = limits
        self.steady_s = steady_s
        self.tau_s = tau_s
        self.deadband = deadband
        self.min_speed_m_s = min_speed_m_s
        self.factor = 1.0
        self.ratio = 1.0  # the speed made over the speed asked, averaged
        self._asked: float | None = None
        self._steady_since = 0.0

    def reset(self) -> None:
        """Forget the steady speed (the factor is kept: it is the autopilot's)."""
        self._asked = None

    def command(self, asked_m_s: float, sog_m_s: float, now: float, dt_s: float) -> float:
        """The speed to send for `asked_m_s`, the boat making `sog_m_s` now."""
        if not all(math.isfinite(v) for v in (asked_m_s, sog_m_s, now, dt_s)):
            return asked_m_s
        if self._asked is None or abs(asked_m_s - self._asked) > 0.05 * max(asked_m_s, 0.1):
            self._asked, self._steady_since = asked_m_s, now
        steady = now - self._steady_since >= self.steady_s
        if steady and asked_m_s >= self.min_speed_m_s:
            dt = min(max(dt_s, 0.0), 1.0)
            # The ratio of what the autopilot made of what it was sent.
            made = sog_m_s / (asked_m_s * self.factor)
            self.ratio += (made - self.ratio) * min(1.0, dt / self.tau_s)
            off = 1.0 - self.ratio * self.factor
            if abs(off) > self.deadband:
                lo, hi = self.limits
                self.factor = min(max(self.factor + self.gain_per_s * off * dt, lo), hi)
        return asked_m_s * self.factor


class CourseLoop:
    """The daemon's slow loop on the course PX4 makes good of a velocity's direction.

    PX4's rover flies a velocity-only setpoint's direction as a heading (the yaw setpoint
    is atan2(v_e, v_n)); the boat's course over ground is that heading plus its crab, the
    current's set and the hull's slip. Where the direction sent is a course to make good
    (control off: the bearing to the leg's end), the daemon sends it less the steady crab
    it measures: course over ground minus heading, low-passed over `tau_s`, bounded by
    `max_crab_rad`, learnt only while the ground speed is at least `min_speed_m_s` (below
    it the course is noise) and the bow turns slower than `max_turn_rad_s`.

    Slow on purpose: the course lags the heading through every swing of the bow, so a fast
    estimate takes each swing for a crab and turns the bow further the same way, a weave
    that grows (on PX4 SITL, fed PX4's velocity estimate, whose course swung up to 14-24°
    about the true one, a 2 s filter flew an 80 m leg 3.95 m off its line; the sender now
    feeds it the receiver's course, `sender.course_velocity`, docs/tracking.md session 9).
    The rate of turn is low-passed over `turn_tau_s`: a tick's jitter of the heading is not
    a turn. The estimate starts at zero and moves only through the filter, and fades to zero
    over `tau_s` when the boat is too slow; where the direction is already a heading
    (reactive) it is dropped at once.
    """

    def __init__(
        self,
        *,
        tau_s: float = 10.0,
        min_speed_m_s: float = 0.5,
        max_turn_rad_s: float = math.radians(3.0),
        turn_tau_s: float = 1.0,
        max_crab_rad: float = math.radians(35.0),
    ) -> None:
        self.tau_s = tau_s
        self.min_speed_m_s = min_speed_m_s
        self.max_turn_rad_s = max_turn_rad_s
        self.turn_tau_s = turn_tau_s
        self.max_crab_rad = max_crab_rad
        self.turn_rad_s = 0.0  # the bow's rate of turn, low-passed over `turn_tau_s`
        self.crab_rad = 0.0  # the correction flown now (course over ground minus heading)
        self._heading: float | None = None

    def reset(self) -> None:
        """Forget the crab (a new mission, or none)."""
        self.crab_rad = 0.0
        self.turn_rad_s = 0.0
        self._heading = None

    def update(
        self, v_north_m_s: float, v_east_m_s: float, heading_rad: float, dt_s: float, *, on: bool
    ) -> float:
        """Filter one measurement (when `on`, steady and fast enough; else fade); the crab."""
        values = (v_north_m_s, v_east_m_s, heading_rad, dt_s)
        if not all(math.isfinite(v) for v in values):
            return self.crab_rad  # a bad sample moves nothing
        last, self._heading = self._heading, heading_rad
        if last is not None and dt_s > 0.0:
            # The rate over a second, not a tick: a heading's jitter is not a turn.
            rate = geo.wrap_pi(heading_rad - last) / dt_s
            self.turn_rad_s += (rate - self.turn_rad_s) * min(1.0, dt_s / self.turn_tau_s)
        k = min(1.0, max(dt_s, 0.0) / self.tau_s) if self.tau_s > 0 else 1.0
        if not on:
            # The direction is a heading that allows for the drift itself (reactive's
            # carrot): the crab would be taken off twice. Dropping it is no step in what
            # the boat is meant to make good, only in who allows for the crab.
            self.crab_rad = 0.0
            return self.crab_rad
        if math.hypot(v_north_m_s, v_east_m_s) < self.min_speed_m_s:
            self.crab_rad -= self.crab_rad * k
            return self.crab_rad
        if last is None or dt_s <= 0.0:
            return self.crab_rad  # no rate of turn yet
        if self.turning:
            return self.crab_rad  # in a turn the course lags the bow: no crab to learn
        crab = geo.wrap_pi(math.atan2(v_east_m_s, v_north_m_s) - heading_rad)
        target = min(max(crab, -self.max_crab_rad), self.max_crab_rad)
        self.crab_rad += (target - self.crab_rad) * k
        return self.crab_rad

    @property
    def turning(self) -> bool:
        """True while the bow turns faster than `max_turn_rad_s` (over `turn_tau_s`)."""
        return abs(self.turn_rad_s) > self.max_turn_rad_s

    def steer(self, v_north_m_s: float, v_east_m_s: float) -> tuple[float, float]:
        """The velocity to send for the wanted one: its direction turned against the crab."""
        c, s = math.cos(-self.crab_rad), math.sin(-self.crab_rad)
        # Bearings run clockwise from north: turning by -crab rotates (n, e) as below.
        return v_north_m_s * c - v_east_m_s * s, v_north_m_s * s + v_east_m_s * c


def bow_speed_factor(
    crab_rad: float,
    v_north_m_s: float,
    v_east_m_s: float,
    heading_rad: float,
    *,
    min_speed_m_s: float = 0.5,
    limits: tuple[float, float] = (0.8, 1.25),
) -> float:
    """The factor on a mission's speed that makes PX4's speed loop hold it along the bow.

    PX4's rover speed loop holds the ground velocity's norm (AckermannSpeedControl: the
    norm, signed by its body-x part). A boat whose bow swings off its ground track (a
    gust, the start of a turn, the crab of a new leg not yet taken up) then gets no more
    thrust, so its ground velocity comes round slowly: bench/hull.py, hard weather, seeds
    1-8, pooled max error 1.38 × the calm floor against 1.22 with a speed loop on the
    ground velocity along the bow, the old simulator's. The daemon asks cos(crab
    expected) / cos(crab now) times the speed: 1 when the boat crabs as the guidance
    allowed for, so the speed made good is the one asked; more while the bow points
    further off the track than that. Bounded by `limits`; 1 below `min_speed_m_s` or for
    non-finite input.
    """
    values = (crab_rad, v_north_m_s, v_east_m_s, heading_rad)
    if not all(math.isfinite(v) for v in values):
        return 1.0
    if math.hypot(v_north_m_s, v_east_m_s) < min_speed_m_s:
        return 1.0
    now = geo.wrap_pi(math.atan2(v_east_m_s, v_north_m_s) - heading_rad)
    lo, hi = limits
    c = math.cos(now)
    if c <= 0.0:
        return hi
    return min(max(math.cos(crab_rad) / c, lo), hi)
