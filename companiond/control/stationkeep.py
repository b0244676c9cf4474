"""Station-keeping against the drift: the carrot that keeps a boat on one point.

PX4 HOLD on a rover or boat stops the motor, and the current carries the boat away (0.5 m/s
is 60 m in two minutes). Keeping station instead asks the hull for the water-relative
velocity that cancels the predicted drift plus a gentle pull toward the point:

    ground velocity wanted  g = k·(P − x), at most `max_speed_m_s`
    hull through the water  w = g − drift − i,   i the integral of what the model misses

The bow is pointed along w (into the current) by a position target `lead_m` ahead on that
bearing, and the speed asked is g projected on that heading: PX4's rover speed loop holds
speed over ground along the heading, so asking 0 there means "stem the current". A boat
cannot back up on a jet, so the speed is never negative; a boat pushed past the point
turns round instead. Pure functions: the loop owns the state between ticks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from companiond import geo


@dataclass(frozen=True, slots=True)
class KeepParams:
    """Station-keeping gains and limits (from `[failsafe]`)."""

    gain_per_s: float = 0.15
    max_speed_m_s: float = 1.0
    lead_m: float = 8.0
    # The integral learns the drift the effect model misses (or all of it, without one).
    ki_per_s2: float = 0.004
    i_max_m_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("gain_per_s", "max_speed_m_s", "lead_m", "i_max_m_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} = {v!r} must be finite and positive")
        if not (math.isfinite(self.ki_per_s2) and self.ki_per_s2 >= 0):
            raise ValueError(f"ki_per_s2 = {self.ki_per_s2!r} must be finite and >= 0")


@dataclass(frozen=True, slots=True)
class KeepSetpoint:
    """One station-keeping setpoint in the keep's own NED frame (the point at the origin)."""

    target_n: float
    target_e: float
    speed_m_s: float
    error_m: float  # distance from the point
    integral: tuple[float, float]


def keep_station(
    pos: tuple[float, float],
    drift: tuple[float, float] | None,
    integral: tuple[float, float],
    dt_s: float,
    params: KeepParams,
) -> KeepSetpoint:
    """The setpoint that holds the boat at (0, 0) from `pos`, against `drift` (m/s)."""
    n, e = pos
    values = (n, e, *integral, dt_s, *(drift or (0.0, 0.0)))
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"station-keeping refuses non-finite input {values}")
    en, ee = -n, -e
    err = math.hypot(en, ee)
    gn, ge = params.gain_per_s * en, params.gain_per_s * ee
    g = math.hypot(gn, ge)
    if g > params.max_speed_m_s:
        gn, ge = gn * params.max_speed_m_s / g, ge * params.max_speed_m_s / g
    lim = params.i_max_m_s
    dt = min(max(dt_s, 0.0), 1.0)
    i_n = min(max(integral[0] + params.ki_per_s2 * en * dt, -lim), lim)
    i_e = min(max(integral[1] + params.ki_per_s2 * ee * dt, -lim), lim)
    dn, de = drift or (0.0, 0.0)
    wn, we = gn - dn + i_n, ge - de + i_e
    if math.hypot(wn, we) < 1e-3:
        # Nothing to stem and nowhere to go: face the point (or north, on top of it).
        wn, we = (en, ee) if err > 1e-3 else (1.0, 0.0)
    bearing = geo.bearing_of(wn, we)
    un, ue = math.cos(bearing), math.sin(bearing)
    speed = max(0.0, gn * un + ge * ue)
    return KeepSetpoint(
        target_n=n + params.lead_m * un,
        target_e=e + params.lead_m * ue,
        speed_m_s=speed,
        error_m=err,
        integral=(i_n, i_e),
    )


# A boat under way cannot stop on the spot, and one that chases the point it passed at speed
# only circles it. So keeping begins by coming to rest: bow into the drift (or straight on,
# without an estimate), zero speed over ground asked, until the boat has been slower than
# `SETTLE_SOG_M_S` with its bow within `SETTLE_BOW_RAD` of the drift's opposite for
# `SETTLE_S` (or `SETTLE_MAX_S` has passed). Where it came to rest is the point kept from
# then on. The bow matters: a boat swinging round into the current passes through a slow
# moment mid-turn, and a point taken then is one it is still carried away from (3 m on, the
# pull back flips the bow downstream and it circles: 6-7 m off, seen in 12 % of pauses).
SETTLE_SOG_M_S = 0.3
SETTLE_BOW_RAD = math.radians(20.0)
SETTLE_S = 2.0
SETTLE_MAX_S = 30.0
# A drift estimate below this is the paddle wheels' noise (the daemon on the sim, still
# water: 0.03-0.11 m/s of "current"), not a current to stem: a bow turned to face it swings
# a boat still under way off its line (paused just after its start, at 1.3 m/s, a boat went
# on 8-14 m, curving 90°), and one swung after it on its point circles. Left to the pull
# and the integral, 0.15 m/s holds the boat within a metre of its point (0.15 / `gain_per_s`).
STEM_MIN_M_S = 0.15
# With nothing to stem, a point this near is kept with the bow where it is, asking for
# nothing: a jet turns only while it pushes water, so each swing of the bow towards a point
# a metre behind it (where the boat slid to rest, or the fix's noise) is a burst of thrust
# that carries it past, and it circled its point at ~1 m/s, 4-10 m off (the quick pond's
# boat paused right after its start; tests/control/test_stationkeep.py). Beyond
# `REST_OUT_M` the pull brings it back to within `REST_IN_M`.
REST_IN_M = 1.0
REST_OUT_M = 2.5


class StationKeeper:
    """Station-keeping in a frame whose origin is where it began; the loop owns one."""

    def __init__(self, params: KeepParams) -> None:
        self.params = params
        self.point = (0.0, 0.0)
        self.integral = (0.0, 0.0)
        self.settled = False
        self.elapsed_s = 0.0
        self._slow_s = 0.0
        self._resting = True  # on its point with nothing to stem: the bow left as it is
        self.last: KeepSetpoint | None = None

    def update(
        self,
        pos: tuple[float, float],
        sog_m_s: float,
        heading_rad: float,
        drift: tuple[float, float] | None,
        dt_s: float,
    ) -> KeepSetpoint:
        """The setpoint (in this frame) for the boat at `pos`, moving at `sog_m_s`."""
        values = (*pos, sog_m_s, heading_rad, *(drift or (0.0, 0.0)))
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"station-keeping refuses non-finite input {values}")
        dt = min(max(dt_s, 0.0), 1.0) if math.isfinite(dt_s) else 0.0
        self.elapsed_s += dt
        dn, de = drift or (0.0, 0.0)
        stemming = math.hypot(dn, de) > STEM_MIN_M_S
        if not self.settled:
            facing = not stemming or (
                abs(geo.wrap_pi(heading_rad - geo.bearing_of(-dn, -de))) < SETTLE_BOW_RAD
            )
            at_rest = sog_m_s < SETTLE_SOG_M_S and facing
            self._slow_s = self._slow_s + dt if at_rest else 0.0
            if self._slow_s >= SETTLE_S or self.elapsed_s >= SETTLE_MAX_S:
                self.settled = True
                self.point = pos
        if not self.settled:
            # Coming to rest: stem the drift, ask for nothing over ground.
            bearing = geo.bearing_of(-dn, -de) if stemming else heading_rad
            lead = self.params.lead_m
            self.last = KeepSetpoint(
                target_n=pos[0] + lead * math.cos(bearing),
                target_e=pos[1] + lead * math.sin(bearing),
                speed_m_s=0.0,
                error_m=0.0,
                integral=self.integral,
            )
            return self.last
        rel = (pos[0] - self.point[0], pos[1] - self.point[1])
        err = math.hypot(*rel)
        if stemming or err > REST_OUT_M:
            self._resting = False
        elif err < REST_IN_M:
            self._resting = True
        if self._resting:
            # Near the point, nothing to stem: bow as it is, no speed over ground asked.
            lead = self.params.lead_m
            self.last = KeepSetpoint(
                target_n=pos[0] + lead * math.cos(heading_rad),
                target_e=pos[1] + lead * math.sin(heading_rad),
                speed_m_s=0.0,
                error_m=err,
                integral=self.integral,
            )
            return self.last
        r = keep_station(rel, drift if stemming else None, self.integral, dt, self.params)
        self.integral = r.integral
        self.last = KeepSetpoint(
            target_n=r.target_n + self.point[0],
            target_e=r.target_e + self.point[1],
            speed_m_s=r.speed_m_s,
            error_m=r.error_m,
            integral=r.integral,
        )
        return self.last
