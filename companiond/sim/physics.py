"""3-DOF hull dynamics (surge, sway, yaw) of a small jet-driven kayak, Fossen style.

The state carries the hull's velocity *relative to the water* (u_r, v_r, r). For a current
that is irrotational and slowly varying, Fossen (2011, §10.3) shows the rigid-body and
added-mass terms can all be written in the relative velocity, so

    M ν̇_r + C(ν_r) ν_r + D(ν_r) ν_r = τ_jet + τ_wind
    η̇ = R(ψ) ν_r + v_current

with M = M_RB + M_A (diagonal; the hull is port/starboard symmetric and x_g = 0). Damping is
linear + quadratic, plus the lift of the skeg aft, which grows with forward speed and keeps
the hull directionally stable against the Munk moment. The jet is a thrust vector at the
stern, turned by the nozzle angle δ (positive δ yaws the bow to starboard). Wind acts on the
windage with Fossen's angle-dependent coefficients, quadratic in the apparent wind.

Everything here is a pure function of floats; the caller owns time and randomness.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

RHO_AIR = 1.225  # kg/m³


@dataclass(frozen=True, slots=True)
class HullParams:
    """Physical parameters of the simulated jet-kayak (SI units)."""

    mass: float = 150.0  # hull + jet + batteries + electronics
    iz: float = 150.0  # yaw inertia, about m·L²/12
    x_udot: float = -7.5  # added mass in surge (about 5 % of m)
    y_vdot: float = -80.0  # added mass in sway
    n_rdot: float = -40.0  # added inertia in yaw
    x_u: float = 15.0  # linear surge damping, N/(m/s)
    x_uu: float = 8.0  # quadratic surge damping, N/(m/s)²
    y_v: float = 50.0  # linear sway damping
    y_vv: float = 100.0  # quadratic sway damping
    n_r: float = 120.0  # linear yaw damping, N·m/(rad/s)
    n_rr: float = 80.0  # quadratic yaw damping
    skeg_lift: float = 30.0  # skeg side force per (forward speed × local sway speed)
    skeg_x: float = -1.5  # skeg position aft of the centre, m
    jet_x: float = -1.6  # jet nozzle position aft of the centre, m
    thrust_max: float = 250.0  # N; the hull tops out near 4.7 m/s
    thrust_reverse_max: float = 100.0  # the reverse bucket brakes
    thrust_tau: float = 0.4  # s, first-order lag of the impeller
    steer_max: float = math.radians(30.0)  # nozzle angle limit
    steer_rate_max: float = math.radians(120.0)  # nozzle slew rate, rad/s
    length: float = 3.5
    area_frontal: float = 0.4  # windage seen from ahead, m²
    area_lateral: float = 1.5  # windage seen from abeam, m²
    c_x: float = 0.6  # Fossen's wind coefficients
    c_y: float = 0.9
    c_n: float = 0.05

    @property
    def m11(self) -> float:
        """Surge mass including added mass."""
        return self.mass - self.x_udot

    @property
    def m22(self) -> float:
        """Sway mass including added mass."""
        return self.mass - self.y_vdot

    @property
    def m33(self) -> float:
        """Yaw inertia including added inertia."""
        return self.iz - self.n_rdot


@dataclass(frozen=True, slots=True)
class HullState:
    """Position (local NED, m), heading (rad from north), water-relative body velocity."""

    n: float = 0.0
    e: float = 0.0
    psi: float = 0.0
    u: float = 0.0  # forward speed through the water
    v: float = 0.0  # starboard speed through the water
    r: float = 0.0  # yaw rate, rad/s, positive clockwise seen from above
    thrust: float = 0.0  # actual jet thrust after the lag, N
    steer: float = 0.0  # actual nozzle angle after the slew limit, rad


@dataclass(frozen=True, slots=True)
class Actuation:
    """What the autopilot asks of the jet: thrust (N) and nozzle angle (rad)."""

    thrust: float = 0.0
    steer: float = 0.0


def wind_force(
    p: HullParams,
    u: float,
    v: float,
    psi: float,
    wind: tuple[float, float],
    *,
    current: tuple[float, float] = (0.0, 0.0),
) -> tuple[float, float, float]:
    """Wind force and moment (X, Y, N) on the windage; wind is the air-motion vector (NED).

    `u`, `v` are water-relative; the current is added to get the hull's motion over ground,
    which is what the air sees.
    """
    wind_n, wind_e = wind
    cur_n, cur_e = current
    c, s = math.cos(psi), math.sin(psi)
    # Hull velocity over ground, in the body frame.
    ug = u + cur_n * c + cur_e * s
    vg = v - cur_n * s + cur_e * c
    # Air motion in the body frame.
    uw = wind_n * c + wind_e * s
    vw = -wind_n * s + wind_e * c
    u_rw = ug - uw
    v_rw = vg - vw
    vr2 = u_rw * u_rw + v_rw * v_rw
    if vr2 == 0.0:
        return 0.0, 0.0, 0.0
    gamma = -math.atan2(v_rw, u_rw)
    q = 0.5 * RHO_AIR * vr2
    x = q * (-p.c_x * math.cos(gamma)) * p.area_frontal
    y = q * (p.c_y * math.sin(gamma)) * p.area_lateral
    n = q * (p.c_n * math.sin(2.0 * gamma)) * p.area_lateral * p.length
    return x, y, n


def accelerations(
    p: HullParams, nu: tuple[float, float, float], tau: tuple[float, float, float]
) -> tuple[float, float, float]:
    """Body accelerations (u̇_r, v̇_r, ṙ) for water-relative velocity ν and forces τ."""
    u, v, r = nu
    tx, ty, tn = tau
    m11, m22, m33 = p.m11, p.m22, p.m33
    # Skeg lift: side force on the fin aft, proportional to forward speed × local sway.
    v_skeg = v + p.skeg_x * r
    y_skeg = -p.skeg_lift * abs(u) * v_skeg
    fx = tx + m22 * v * r - (p.x_u + p.x_uu * abs(u)) * u
    fy = ty - m11 * u * r - (p.y_v + p.y_vv * abs(v)) * v + y_skeg
    fn = tn + (m11 - m22) * u * v - (p.n_r + p.n_rr * abs(r)) * r + p.skeg_x * y_skeg
    return fx / m11, fy / m22, fn / m33


def jet_force(p: HullParams, thrust: float, steer: float) -> tuple[float, float, float]:
    """Force and moment (X, Y, N) of the jet: thrust along the nozzle, at the stern."""
    x = thrust * math.cos(steer)
    y = -thrust * math.sin(steer)  # nozzle to starboard-turn pushes the stern to port...
    return x, y, p.jet_x * y  # ...which yaws the bow to starboard (jet_x < 0)


def clamp(x: float, lo: float, hi: float) -> float:
    """Limit x to [lo, hi]."""
    return lo if x < lo else hi if x > hi else x


def step(
    p: HullParams,
    s: HullState,
    cmd: Actuation,
    dt: float,
    *,
    current: tuple[float, float] = (0.0, 0.0),
    wind: tuple[float, float] = (0.0, 0.0),
) -> HullState:
    """Advance the hull by dt seconds (RK4) under a jet command, a current and a wind.

    `current` is the water-motion vector (NED, m/s) at the hull; `wind` the air-motion vector.
    Non-finite commands count as zero so that bad input can never move the boat.
    """
    t_cmd = cmd.thrust if math.isfinite(cmd.thrust) else 0.0
    d_cmd = cmd.steer if math.isfinite(cmd.steer) else 0.0
    t_cmd = clamp(t_cmd, -p.thrust_reverse_max, p.thrust_max)
    d_cmd = clamp(d_cmd, -p.steer_max, p.steer_max)
    # Actuators: impeller lag and nozzle slew limit, integrated exactly over dt.
    alpha = 1.0 - math.exp(-dt / p.thrust_tau)
    thrust = s.thrust + (t_cmd - s.thrust) * alpha
    dmax = p.steer_rate_max * dt
    steer = s.steer + clamp(d_cmd - s.steer, -dmax, dmax)
    jx, jy, jn = jet_force(p, thrust, steer)
    cn, ce = current

    def deriv(
        psi: float, u: float, v: float, r: float
    ) -> tuple[float, float, float, float, float, float]:
        wx, wy, wnm = wind_force(p, u, v, psi, wind, current=current)
        du, dv, dr = accelerations(p, (u, v, r), (jx + wx, jy + wy, jn + wnm))
        c, sn = math.cos(psi), math.sin(psi)
        return u * c - v * sn + cn, u * sn + v * c + ce, r, du, dv, dr

    k1 = deriv(s.psi, s.u, s.v, s.r)
    h = 0.5 * dt
    k2 = deriv(s.psi + h * k1[2], s.u + h * k1[3], s.v + h * k1[4], s.r + h * k1[5])
    k3 = deriv(s.psi + h * k2[2], s.u + h * k2[3], s.v + h * k2[4], s.r + h * k2[5])
    k4 = deriv(s.psi + dt * k3[2], s.u + dt * k3[3], s.v + dt * k3[4], s.r + dt * k3[5])
    w = dt / 6.0
    inc = [w * (a + 2.0 * b + 2.0 * c + d) for a, b, c, d in zip(k1, k2, k3, k4, strict=True)]
    psi = (s.psi + inc[2]) % (2.0 * math.pi)
    return replace(
        s,
        n=s.n + inc[0],
        e=s.e + inc[1],
        psi=psi,
        u=s.u + inc[3],
        v=s.v + inc[4],
        r=s.r + inc[5],
        thrust=thrust,
        steer=steer,
    )


def steady_thrust(p: HullParams, speed: float) -> float:
    """Thrust (N) that holds a straight-line speed through the water (the surge balance)."""
    return (p.x_u + p.x_uu * abs(speed)) * speed


def ground_velocity(s: HullState, current: tuple[float, float]) -> tuple[float, float]:
    """The hull's velocity over ground (north, east) given the current at it."""
    c, sn = math.cos(s.psi), math.sin(s.psi)
    return s.u * c - s.v * sn + current[0], s.u * sn + s.v * c + current[1]
