"""Online adaptation of the effect model: it learns from the drift the boat actually shows.

The trained (or default) effect model is fixed; the water and the hull change during a day
(fouling, load, wind shadow, an instrument that reads a little off). `AdaptiveEffectModel`
wraps that *base* model and adds a small linear correction learnt on the water::

    drift = base(force, speed) + (b_n, b_e) + g_c · current + g_w · wind

What it learns from is the one part of the drift that needs no water instrument: the
boat's velocity over ground *across its heading* (GNSS velocity and compass). The speed
loop (PX4 rover's, over ground along the heading) absorbs the part along the heading, and
an error of the predicted drift along the hull leaves the crab heading unchanged (the
water velocity guidance asks for points along the hull already), so the across-heading
drift is exactly what guidance needs right. Each observation is a scalar
``y = v_og · s`` (``s`` the starboard unit vector) against the prediction ``s · drift``:
only the component of the correction across the heading of the moment is seen, and the
legs' different headings make the whole vector observable.

The estimator is exponentially weighted least squares in information form, with a prior
that is never forgotten (``R ← λR + (1-λ)R0 + φφᵀ``): the information never drops below
the prior's, so a direction the data do not excite (one straight leg) keeps its prior
instead of winding its covariance up. Then:

- **bounded**: each parameter is clipped to a trust region around the base model
  (``max_bias_m_s``, ``max_current_gain``, ``max_leeway``);
- **gated**: only steady windows count (the caller says the boat is on a straight leg; the
  yaw rate, the speed and the force estimate's change over the window are checked here);
  observations are averaged over ``window_s`` and the innovation is gated at ``gate_k``
  robust sigmas and at ``max_innovation_m_s``; anything non-finite is refused; a long run of
  rejections resets the correction to zero (the base model), never to the new data;
- **checked**: every steady window is first scored, before it updates anything (and
  whether or not the gate lets it in), against both the base model and the adapted one
  (prequential, i.e. held-out for the model that predicts it); the correction is *in use*
  once its running squared error over the last ``compare_windows`` is below the base
  model's by ``use_margin``, and stops the moment it is worse than the base model's over
  the last ``stop_windows``; else the base model flies as it is.

`describe()` says what it learnt (parameters and their standard deviations), how much it
saw and refused, the two running errors, and whether the correction is in use.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from companiond import geo
from companiond.control.effect import EffectModel
from companiond.control.forces import ForceEstimate
from companiond.control.params import require_positive

log = logging.getLogger(__name__)

PARAMETERS: tuple[str, ...] = ("bias_n_m_s", "bias_e_m_s", "current_gain", "leeway")
FloatArray = npt.NDArray[np.float64]
# The noise of one averaged window the prior is scaled by (m/s): the prior of parameter i
# weighs as `prior_windows` windows that each pin it to ±bound_i at this noise.
_SIGMA_REF_M_S = 0.05


@dataclass(frozen=True, slots=True)
class AdaptiveParams:
    """Every knob of the adaptation, named and defaulted in one place (config `[adaptive]`)."""

    enabled: bool = True
    # Memory of the estimate, in accepted windows (λ = 1 - 1/memory).
    memory_windows: float = 120.0
    # Observations are averaged over this long before one update (s).
    window_s: float = 1.0
    # How many windows' worth of evidence the prior (no correction) is worth.
    prior_windows: float = 30.0
    # The trust region around the base model.
    max_bias_m_s: float = 0.3
    max_current_gain: float = 0.3
    max_leeway: float = 0.03
    # Innovation gates: robust sigmas, and an absolute ceiling (m/s).
    gate_k: float = 4.0
    max_innovation_m_s: float = 0.5
    sigma_floor_m_s: float = 0.03
    # Consecutive rejected windows after which the correction is reset to zero.
    reset_after: int = 15
    # Steadiness of a window: yaw rate, speed over ground, change of the current estimate.
    max_yaw_rate_rad_s: float = 0.05
    min_speed_m_s: float = 0.8
    max_force_change_m_s: float = 0.05
    # Accepted windows before the correction may fly, and by how much its running squared
    # error over the last `compare_windows` must be below the base model's (a fraction) for
    # it to start flying; it stops as soon as it is worse than the base model over the
    # last `stop_windows` (a correction gone wrong stops flying within a few windows).
    # Tuned on bench/hull.py: a correction learnt from less, or flown on a smaller gain,
    # followed the estimate's lag and the gusts and flew worse than none.
    min_updates: int = 40
    compare_windows: float = 30.0
    stop_windows: float = 5.0
    use_margin: float = 0.2

    def __post_init__(self) -> None:
        positive = (
            "memory_windows",
            "window_s",
            "prior_windows",
            "max_bias_m_s",
            "max_current_gain",
            "max_leeway",
            "gate_k",
            "max_innovation_m_s",
            "sigma_floor_m_s",
            "max_yaw_rate_rad_s",
            "min_speed_m_s",
            "max_force_change_m_s",
            "compare_windows",
            "stop_windows",
        )
        require_positive(self, positive)
        if self.memory_windows < 2:
            raise ValueError("AdaptiveParams.memory_windows must be at least 2")
        if self.reset_after < 1 or self.min_updates < 0:
            raise ValueError("AdaptiveParams.reset_after >= 1 and min_updates >= 0 expected")
        if not (math.isfinite(self.use_margin) and 0.0 <= self.use_margin < 1.0):
            raise ValueError(f"AdaptiveParams.use_margin must be in [0, 1), got {self.use_margin}")

    @property
    def bounds(self) -> FloatArray:
        """The trust region's half-widths, in `PARAMETERS` order."""
        b, g, w = self.max_bias_m_s, self.max_current_gain, self.max_leeway
        return np.array([b, b, g, w], dtype=np.float64)


def _features(force: ForceEstimate) -> tuple[float, float, float, float] | None:
    if not (force.current_valid and not force.current_partial):
        return None
    cn, ce = force.current_n, force.current_e
    if cn is None or ce is None:
        return None
    wn, we = (force.wind_n, force.wind_e) if force.wind_valid else (0.0, 0.0)
    if wn is None or we is None:
        wn = we = 0.0
    vals = (cn, ce, wn, we)
    return vals if all(math.isfinite(v) for v in vals) else None


def regressor(force: ForceEstimate, heading_rad: float) -> FloatArray | None:
    """φ: how each parameter moves the predicted drift across the heading (None: unusable)."""
    f = _features(force)
    if f is None or not math.isfinite(heading_rad):
        return None
    cn, ce, wn, we = f
    sn, se = -math.sin(heading_rad), math.cos(heading_rad)  # starboard unit vector
    return np.array([sn, se, sn * cn + se * ce, sn * wn + se * we], dtype=np.float64)


def correction(theta: FloatArray, force: ForceEstimate) -> tuple[float, float]:
    """The correction vector (N, E, m/s) that `theta` adds to the base model's drift."""
    f = _features(force)
    if f is None:
        return 0.0, 0.0
    cn, ce, wn, we = f
    bn, be, g, lw = (float(v) for v in theta)
    return bn + g * cn + lw * wn, be + g * ce + lw * we


class RecursiveLeastSquares:
    """Exponentially weighted least squares with a never-forgotten prior, in information form.

    Minimises ``Σ λ^(k-j) (y_j - φ_jᵀθ)² + θᵀ R0 θ`` (λ-discounted data, a fixed prior
    around zero) one observation at a time; `theta` is clipped to ``±bounds``.
    """

    def __init__(self, prior_info: FloatArray, forgetting: float, bounds: FloatArray) -> None:
        if not 0.0 < forgetting < 1.0:
            raise ValueError(f"forgetting factor must be in (0, 1), got {forgetting}")
        self.R0 = np.asarray(prior_info, dtype=np.float64)
        self.lam = forgetting
        self.bounds = np.asarray(bounds, dtype=np.float64)
        self.R = self.R0.copy()
        self.r = np.zeros(self.R0.shape[0], dtype=np.float64)
        self.theta = np.zeros(self.R0.shape[0], dtype=np.float64)
        self.clipped = False

    def reset(self) -> None:
        """Back to the prior: no correction."""
        self.R = self.R0.copy()
        self.r[:] = 0.0
        self.theta[:] = 0.0
        self.clipped = False

    def update(self, phi: FloatArray, y: float) -> None:
        """Fold one observation ``y ≈ φᵀθ`` in."""
        lam = self.lam
        self.R = lam * self.R + (1.0 - lam) * self.R0 + np.outer(phi, phi)
        self.r = lam * self.r + phi * y
        raw = np.linalg.solve(self.R, self.r)
        self.theta = np.clip(raw, -self.bounds, self.bounds)
        self.clipped = bool(np.any(np.abs(raw) > self.bounds))

    def std(self, sigma: float) -> FloatArray:
        """Per-parameter standard deviation for observation noise `sigma`."""
        return np.asarray(sigma * np.sqrt(np.diag(np.linalg.inv(self.R))), dtype=np.float64)


@dataclass(slots=True)
class _Window:
    """Observations being averaged into one update."""

    t0: float
    n: int = 0
    y: float = 0.0  # sum of the base model's residuals across the heading
    phi: FloatArray | None = None
    heading0: float = 0.0
    heading_prev: float = 0.0
    t_prev: float = 0.0
    current0: tuple[float, float] = (0.0, 0.0)
    current_last: tuple[float, float] = (0.0, 0.0)
    max_rate: float = 0.0


class AdaptiveEffectModel(EffectModel):
    """A base effect model plus a bounded, gated, checked correction learnt online."""

    name = "adaptive"

    def __init__(self, base: EffectModel, params: AdaptiveParams | None = None) -> None:
        self.base = base
        self.name = base.name  # "adaptive" while the correction flies
        self.params = p = params or AdaptiveParams()
        info = p.prior_windows * _SIGMA_REF_M_S**2 / p.bounds**2
        self.rls = RecursiveLeastSquares(np.diag(info), 1.0 - 1.0 / p.memory_windows, p.bounds)
        self._win: _Window | None = None
        self.updates = 0
        self._fresh = 0  # updates since the last reset
        self.windows = 0  # steady windows completed (accepted or not)
        self.rejected: dict[str, int] = {}
        self.rejected_run = 0
        self.resets = 0
        # Running (λ-weighted) squared errors, base vs adapted, and the innovation spread.
        self._w = self._ws = 0.0
        self.mse_base = self.mse_adapted = 0.0
        self._short_base = self._short_adapted = 0.0
        self._abs_dev = 0.0
        self._abs_w = 0.0
        self.in_use = False

    # -- prediction ----------------------------------------------------------------------

    def predict(
        self, force: ForceEstimate, speed_cmd: float, track_rad: float | None = None
    ) -> tuple[float, float]:
        """The base model's drift, plus the correction while it is in use."""
        dn, de = self.base.predict(force, speed_cmd, track_rad)
        if not (self.params.enabled and self.in_use):
            return dn, de
        cn, ce = correction(self.rls.theta, force)
        return dn + cn, de + ce

    @property
    def sigma_m_s(self) -> float:
        """The robust spread of accepted innovations (m/s), floored."""
        raw = self._abs_dev * math.sqrt(math.pi / 2.0) if self._abs_w > 0 else 0.0
        return max(raw, self.params.sigma_floor_m_s)

    def describe(self) -> dict[str, Any]:
        """What it learnt, how sure it is, what it refused and whether it flies."""
        theta = self.rls.theta
        std = self.rls.std(self.sigma_m_s)
        return {
            "name": self.name,
            "base": self.base.describe(),
            "adaptive": {
                "enabled": self.params.enabled,
                "in_use": bool(self.in_use),
                "parameters": {k: float(v) for k, v in zip(PARAMETERS, theta, strict=True)},
                "std": {k: float(v) for k, v in zip(PARAMETERS, std, strict=True)},
                "at_bound": self.rls.clipped,
                "updates": self.updates,
                "windows": self.windows,
                "rejected": dict(self.rejected),
                "resets": self.resets,
                "rmse_base_m_s": math.sqrt(self.mse_base) if self._w > 0 else None,
                "rmse_adapted_m_s": math.sqrt(self.mse_adapted) if self._w > 0 else None,
                "innovation_sigma_m_s": self.sigma_m_s,
            },
        }

    # -- learning ------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget the correction (the base model flies)."""
        self.rls.reset()
        self._win = None
        self.in_use = False
        self.name = self.base.name
        self.rejected_run = 0
        self._fresh = 0
        self._w = self._ws = self.mse_base = self.mse_adapted = 0.0
        self._short_base = self._short_adapted = 0.0
        self._abs_dev = self._abs_w = 0.0

    def _refuse(self, why: str) -> bool:
        self.rejected[why] = self.rejected.get(why, 0) + 1
        self._win = None
        return False

    def observe(
        self,
        t: float,
        force: ForceEstimate,
        *,
        speed_cmd: float,
        v_north: float,
        v_east: float,
        heading_rad: float,
        steady: bool = True,
    ) -> bool:
        """Offer one tick of motion; True when it completed a window that updated the model.

        `steady` is the caller's word that the boat is on a straight leg (not turning, past
        its run-in); everything else is checked here.
        """
        p = self.params
        if not p.enabled:
            return False
        if not steady:
            self._win = None
            return False
        vals = (t, speed_cmd, v_north, v_east, heading_rad)
        if not all(math.isfinite(v) for v in vals):
            return self._refuse("non_finite")
        if math.hypot(v_north, v_east) < p.min_speed_m_s:
            return self._refuse("slow")
        phi = regressor(force, heading_rad)
        if phi is None:
            return self._refuse("no_force")
        try:
            # The heading of the moment stands for the track the base is flown on.
            bn, be = self.base.predict(force, speed_cmd, heading_rad)
        except ValueError:
            return self._refuse("base_failed")
        _, y_obs = geo.ned_to_body(v_north, v_east, heading_rad)
        _, y_base = geo.ned_to_body(bn, be, heading_rad)
        resid = y_obs - y_base
        if not math.isfinite(resid):
            return self._refuse("non_finite")
        cur = (force.current_n or 0.0, force.current_e or 0.0)
        w = self._win
        if w is None or t < w.t_prev:
            self._win = _Window(t0=t, heading0=heading_rad, heading_prev=heading_rad, t_prev=t)
            w = self._win
            w.current0 = cur
        else:
            dt = t - w.t_prev
            if dt > 0:
                rate = abs(geo.wrap_pi(heading_rad - w.heading_prev)) / dt
                w.max_rate = max(w.max_rate, rate)
        w.heading_prev, w.t_prev = heading_rad, t
        w.current_last = cur
        w.n += 1
        w.y += resid
        w.phi = phi if w.phi is None else w.phi + phi
        if t - w.t0 < p.window_s:
            return False
        self._win = None
        return self._close(w)

    def _close(self, w: _Window) -> bool:
        p = self.params
        self.windows += 1
        if w.max_rate > p.max_yaw_rate_rad_s:
            return self._refuse("turning")
        change = math.dist(w.current0, w.current_last)
        if change > p.max_force_change_m_s:
            return self._refuse("force_changing")
        assert w.phi is not None
        phi = w.phi / w.n
        y = w.y / w.n
        nu = y - float(phi @ self.rls.theta)
        if not math.isfinite(nu):
            return self._refuse("non_finite")
        # Scored before anything learns from it: a held-out test for both models.
        self._score(y, nu)
        warm = self._fresh >= 5
        if abs(nu) > p.max_innovation_m_s or (warm and abs(nu) > p.gate_k * self.sigma_m_s):
            self.rejected_run += 1
            self._refuse("innovation")
            if self.rejected_run >= p.reset_after:
                log.warning(
                    "adaptive effect model: %d windows in a row refused (last %.2f m/s off): "
                    "correction reset to the base model",
                    self.rejected_run,
                    nu,
                )
                self.resets += 1
                self.reset()
            self._decide()
            return False
        self.rejected_run = 0
        self.rls.update(phi, y)
        self.updates += 1
        self._fresh += 1
        self._abs_w = min(self._abs_w + 1.0, p.memory_windows)
        self._abs_dev += (abs(nu) - self._abs_dev) / self._abs_w
        self._decide()
        return True

    def _score(self, y: float, nu: float) -> None:
        p = self.params
        self._w = min(self._w + 1.0, p.compare_windows)
        self.mse_base += (y * y - self.mse_base) / self._w
        self.mse_adapted += (nu * nu - self.mse_adapted) / self._w
        self._ws = min(self._ws + 1.0, p.stop_windows)
        self._short_base += (y * y - self._short_base) / self._ws
        self._short_adapted += (nu * nu - self._short_adapted) / self._ws

    def _decide(self) -> None:
        p = self.params
        better = self.mse_adapted < (1.0 - p.use_margin) * self.mse_base
        worse = self._short_adapted > self._short_base
        # Plain bools: numpy's would not serialise into the telemetry.
        use = bool(self._fresh >= p.min_updates and (better or self.in_use) and not worse)
        if use != self.in_use:
            log.info(
                "adaptive effect model %s (rmse %.3f vs base %.3f m/s over recent windows)",
                "in use" if use else "not in use: the base model flies",
                math.sqrt(self.mse_adapted),
                math.sqrt(self.mse_base),
            )
            self.in_use = use
            self.name = "adaptive" if use else self.base.name
