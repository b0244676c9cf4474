"""The simulated lake: a current field, a gusty wind, and a smooth bathymetry (all seeded).

The current varies over ~100 m and changes slowly in time: the mean vector scaled by
(1 + a·f) and turned by b·g, where f and g are sums of a few plane waves with random
directions, wavelengths of 80-300 m and periods of 5-20 minutes, so the field is smooth and
its variation stays within the stated amplitude. Gusts are Ornstein-Uhlenbeck (first-order
filtered white) noise on the wind speed and direction. The depth is a smooth surface of a
few long-wavelength bumps over a mean, with two sharp features the survey tests must find
(`SHOAL`, a 45° cone rising to 2 m; `DROP_OFF`, the bed 4 m deeper east of a line over a
few metres); shallow patches (circles of a fixed depth) and a live override (the sounder's
fault injection) sit on top of it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from companiond import geo


@dataclass(slots=True)
class _Waves:
    """A sum of plane waves normalised to [-1, 1]: sum_i w_i cos(k_i·x - ω_i t + φ_i)."""

    kn: np.ndarray
    ke: np.ndarray
    omega: np.ndarray
    phase: np.ndarray
    weight: np.ndarray

    @classmethod
    def random(
        cls,
        rng: np.random.Generator,
        count: int,
        wl: tuple[float, float],
        period: tuple[float, float],
    ) -> _Waves:
        direction = rng.uniform(0.0, 2.0 * math.pi, count)
        k = 2.0 * math.pi / rng.uniform(wl[0], wl[1], count)
        omega = 2.0 * math.pi / rng.uniform(period[0], period[1], count)
        weight = rng.uniform(0.5, 1.0, count)
        return cls(
            kn=k * np.cos(direction),
            ke=k * np.sin(direction),
            omega=omega,
            phase=rng.uniform(0.0, 2.0 * math.pi, count),
            weight=weight / weight.sum(),
        )

    def __call__(self, n: float, e: float, t: float) -> float:
        arg = self.kn * n + self.ke * e - self.omega * t + self.phase
        return float(np.dot(self.weight, np.cos(arg)))


@dataclass(slots=True)
class CurrentField:
    """Water motion (NED, m/s) as a function of position and time."""

    speed: float
    to_deg: float
    amplitude: float = 0.15  # relative variation of the speed, ± of the mean
    turn_deg: float = 10.0  # variation of the set, ± degrees
    uniform: bool = False
    seed: int = 0
    steady: bool = False  # spatial variation only, frozen in time (a river, for force maps)
    scale: float = 1.0  # of the variation's wavelengths (80-300 m at 1)
    _speed_waves: _Waves = field(init=False)
    _dir_waves: _Waves = field(init=False)

    def __post_init__(self) -> None:
        rng = np.random.default_rng([self.seed, 1])
        wl = (80.0 * self.scale, 300.0 * self.scale)
        self._speed_waves = _Waves.random(rng, 4, wl, (300.0, 1200.0))
        self._dir_waves = _Waves.random(rng, 4, wl, (300.0, 1200.0))

    def at(self, n: float, e: float, t: float) -> tuple[float, float]:
        """The current vector at (n, e) at sim time t."""
        if self.speed == 0.0:
            return 0.0, 0.0
        if self.uniform:
            return geo.current_vector(self.speed, self.to_deg)
        if self.steady:
            t = 0.0
        speed = self.speed * (1.0 + self.amplitude * self._speed_waves(n, e, t))
        to_deg = self.to_deg + self.turn_deg * self._dir_waves(n, e, t)
        return geo.current_vector(speed, to_deg)


@dataclass(slots=True)
class Wind:
    """Air motion (NED, m/s): a mean wind plus seeded OU gusts on speed and direction."""

    speed: float
    from_deg: float
    gusts: bool = True
    gust_rel: float = 0.15  # standard deviation of the speed, relative to the mean
    gust_tau_s: float = 8.0
    veer_deg: float = 8.0  # standard deviation of the direction
    veer_tau_s: float = 30.0
    seed: int = 0
    _rng: np.random.Generator = field(init=False)
    _ds: float = 0.0  # current gust speed offset, m/s
    _dd: float = 0.0  # current direction offset, degrees

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng([self.seed, 2])

    def advance(self, dt: float) -> None:
        """Advance the gust processes by dt (exact OU discretisation)."""
        if not self.gusts:
            self._ds = self._dd = 0.0
            return
        z1, z2 = self._rng.standard_normal(2)
        self._ds = ou_step(self._ds, self.gust_rel * self.speed, self.gust_tau_s, dt, float(z1))
        self._dd = ou_step(self._dd, self.veer_deg, self.veer_tau_s, dt, float(z2))

    def vector(self) -> tuple[float, float]:
        """The air-motion vector now."""
        speed = max(0.0, self.speed + self._ds)
        return geo.wind_vector(speed, self.from_deg + self._dd)


def ou_step(x: float, sigma: float, tau: float, dt: float, z: float) -> float:
    """One exact step of an Ornstein-Uhlenbeck process with stationary std `sigma`."""
    a = math.exp(-dt / tau)
    return a * x + sigma * math.sqrt(1.0 - a * a) * z


@dataclass(frozen=True, slots=True)
class Shoal:
    """A shallow patch: inside `radius_m` of (n, e) the water is at most `depth_m` deep."""

    n: float
    e: float
    radius_m: float
    depth_m: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.n) and math.isfinite(self.e)):
            raise ValueError("a shallow patch needs a finite centre")
        if not (math.isfinite(self.radius_m) and self.radius_m > 0.0):
            raise ValueError(f"shallow patch radius {self.radius_m!r}: expected a number > 0 m")
        if not (math.isfinite(self.depth_m) and self.depth_m >= 0.0):
            raise ValueError(f"shallow patch depth {self.depth_m!r}: expected a number >= 0 m")


@dataclass(frozen=True, slots=True)
class Cone:
    """A sharp shoal: flat-topped at `top_m` within `core_m` of (n, e), flanks of `slope`."""

    n: float
    e: float
    top_m: float
    core_m: float
    slope: float  # depth gained per metre from the core's edge (1: 45°)

    def depth(self, n: float, e: float) -> float:
        """The cone's own depth at (n, e) (the bed is the shallower of it and the rest)."""
        return self.top_m + self.slope * max(0.0, math.hypot(n - self.n, e - self.e) - self.core_m)


@dataclass(frozen=True, slots=True)
class DropOff:
    """A drop-off: east of ``e = e_m`` the bed is `step_m` deeper, over about `width_m`."""

    e_m: float
    step_m: float
    width_m: float

    def extra(self, e: float) -> float:
        """The depth added at east coordinate `e`."""
        return self.step_m * 0.5 * (1.0 + math.tanh((e - self.e_m) / (self.width_m / 2.0)))


# In the demo's pond (n -7..67, e -4..40): a shoal between the island and the north shore,
# the drop-off along its eastern side. Away from e = 0, where the smooth bed is tested.
SHOAL = Cone(n=50.0, e=12.0, top_m=2.0, core_m=2.0, slope=1.0)
DROP_OFF = DropOff(e_m=30.0, step_m=4.0, width_m=3.0)


@dataclass(slots=True)
class Bathymetry:
    """A smooth lake bed: depth (m) as a function of position."""

    mean_m: float = 8.0
    relief_m: float = 4.0
    min_m: float = 1.0
    seed: int = 0
    shoals: list[Shoal] = field(default_factory=list)
    override_m: float | None = None  # every position reads this depth (a fault), None: off
    cones: tuple[Cone, ...] = (SHOAL,)
    drop_offs: tuple[DropOff, ...] = (DROP_OFF,)
    _waves: _Waves = field(init=False)

    def __post_init__(self) -> None:
        rng = np.random.default_rng([self.seed, 3])
        self._waves = _Waves.random(rng, 5, (150.0, 600.0), (1.0e12, 2.0e12))

    def depth(self, n: float, e: float) -> float:
        """Water depth at (n, e)."""
        if self.override_m is not None:
            return self.override_m
        depth = self.mean_m + self.relief_m * self._waves(n, e, 0.0)
        for drop in self.drop_offs:
            depth += drop.extra(e)
        for cone in self.cones:
            depth = min(depth, cone.depth(n, e))
        depth = max(self.min_m, depth)
        for shoal in self.shoals:
            if math.hypot(n - shoal.n, e - shoal.e) <= shoal.radius_m:
                depth = min(depth, shoal.depth_m)
        return depth

    def depth_many(self, n: np.ndarray, e: np.ndarray) -> np.ndarray:
        """`depth` at many points at once (the survey tests' truth)."""
        n, e = np.asarray(n, dtype=float), np.asarray(e, dtype=float)
        if self.override_m is not None:
            return np.full(np.broadcast(n, e).shape, self.override_m)
        w = self._waves
        arg = np.multiply.outer(n, w.kn) + np.multiply.outer(e, w.ke) + w.phase
        depth = self.mean_m + self.relief_m * (np.cos(arg) @ w.weight)
        for drop in self.drop_offs:
            depth = depth + drop.step_m * 0.5 * (1.0 + np.tanh((e - drop.e_m) / (drop.width_m / 2)))
        for cone in self.cones:
            r = np.hypot(n - cone.n, e - cone.e)
            depth = np.minimum(depth, cone.top_m + cone.slope * np.maximum(0.0, r - cone.core_m))
        depth = np.maximum(self.min_m, depth)
        for shoal in self.shoals:
            inside = np.hypot(n - shoal.n, e - shoal.e) <= shoal.radius_m
            depth = np.where(inside, np.minimum(depth, shoal.depth_m), depth)
        return np.asarray(depth, dtype=float)
