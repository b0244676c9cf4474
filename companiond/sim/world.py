"""The simulated world: the hull, its lake, its autopilot, and the noisy estimate it flies on."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from companiond import geo
from companiond.sim.autopilot import Autopilot, Nav
from companiond.sim.environment import Bathymetry, CurrentField, Wind, ou_step
from companiond.sim.physics import HullParams, HullState, ground_velocity, step


@dataclass(frozen=True, slots=True)
class Truth:
    """Ground truth at one instant (sim seconds, NED metres, radians, m/s)."""

    t: float
    n: float
    e: float
    lat: float
    lon: float
    heading: float
    u: float  # forward speed through the water
    v: float  # starboard speed through the water
    r: float
    vn: float  # velocity over ground
    ve: float
    current_n: float  # water motion at the boat
    current_e: float
    wind_n: float  # air motion
    wind_e: float
    depth: float
    thrust: float
    steer: float
    mode: str
    armed: bool


@dataclass(slots=True)
class GpsNoise:
    """GPS/EKF position error: a slowly correlated random walk (OU) plus a little jitter."""

    sigma_m: float = 0.3
    tau_s: float = 20.0
    jitter_m: float = 0.03
    vel_sigma: float = 0.03
    seed: int = 0
    _rng: np.random.Generator = field(init=False)
    dn: float = 0.0
    de: float = 0.0

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng([self.seed, 4])

    def advance(self, dt: float) -> None:
        """Advance the correlated part by dt."""
        z = self._rng.standard_normal(2)
        self.dn = ou_step(self.dn, self.sigma_m, self.tau_s, dt, float(z[0]))
        self.de = ou_step(self.de, self.sigma_m, self.tau_s, dt, float(z[1]))

    def sample(self) -> tuple[float, float, float, float]:
        """Position (n, e) and velocity (vn, ve) errors for one estimate."""
        z = self._rng.standard_normal(4)
        return (
            self.dn + self.jitter_m * float(z[0]),
            self.de + self.jitter_m * float(z[1]),
            self.vel_sigma * float(z[2]),
            self.vel_sigma * float(z[3]),
        )


@dataclass(slots=True)
class World:
    """Everything that moves; `advance(dt)` integrates one step under autopilot control."""

    origin: geo.Origin
    current: CurrentField
    wind: Wind
    bathymetry: Bathymetry
    gps: GpsNoise
    hull: HullParams = field(default_factory=HullParams)
    state: HullState = field(default_factory=HullState)
    autopilot: Autopilot = field(default_factory=Autopilot)
    t: float = 0.0
    nav: Nav = field(init=False)

    def __post_init__(self) -> None:
        self.nav = self._estimate()

    def current_here(self) -> tuple[float, float]:
        """The current at the hull now."""
        return self.current.at(self.state.n, self.state.e, self.t)

    def _estimate(self) -> Nav:
        en, ee, evn, eve = self.gps.sample()
        vn, ve = ground_velocity(self.state, self.current_here())
        return Nav(
            self.state.n + en, self.state.e + ee, vn + evn, ve + eve, self.state.psi, self.state.r
        )

    def advance(self, dt: float) -> None:
        """One control + integration step of dt seconds."""
        self.gps.advance(dt)
        self.nav = self._estimate()
        cmd = self.autopilot.update(self.t, self.nav, dt)
        self.wind.advance(dt)
        self.state = step(
            self.hull, self.state, cmd, dt, current=self.current_here(), wind=self.wind.vector()
        )
        self.t += dt

    def truth(self) -> Truth:
        """The ground truth now."""
        s = self.state
        cn, ce = self.current_here()
        vn, ve = ground_velocity(s, (cn, ce))
        wn, we = self.wind.vector()
        lat, lon = self.origin.to_geodetic(s.n, s.e)
        return Truth(
            t=self.t,
            n=s.n,
            e=s.e,
            lat=lat,
            lon=lon,
            heading=s.psi,
            u=s.u,
            v=s.v,
            r=s.r,
            vn=vn,
            ve=ve,
            current_n=cn,
            current_e=ce,
            wind_n=wn,
            wind_e=we,
            depth=self.bathymetry.depth(s.n, s.e),
            thrust=s.thrust,
            steer=s.steer,
            mode=self.autopilot.mode.name,
            armed=self.autopilot.armed,
        )

    def apparent_wind_body(self) -> tuple[float, float]:
        """Air motion relative to the hull, in the body frame (forward, starboard)."""
        vn, ve = ground_velocity(self.state, self.current_here())
        wn, we = self.wind.vector()
        return geo.ned_to_body(wn - vn, we - ve, self.state.psi)
