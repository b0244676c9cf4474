"""The paddle wheel's scale, learnt on the water: the one wheel error adaptation cannot see.

A longitudinal wheel that reads a few per cent high or low puts an error into the current
estimate that lies *along the heading*: on a straight leg the speed loop absorbs it and the
crab is right, so the effect model's online adaptation (`companiond.control.adaptive`, which
learns from the drift across the heading) never sees it. After a corner it is across the new
leg until the current filter forgets it: a 15 % error at 3 m/s is 0.45 m/s of current on the
old heading, 0.32 m/s across a leg 45° on. The headings a survey flies make it observable
the way the calibration star does offline (`companiond calibrate`): the current over
ground is the same whatever the heading, the wheel's error turns with the hull.

`WheelScaleFilter` is a linear Kalman filter on ``x = (k, c_n, c_e)``: ``k`` the factor the
longitudinal reading (after the configured corrections) is still off by, ``c`` the current
over ground. Each VBW/VHW reading ``(x_l, x_t)`` with the GNSS velocity ``v`` and heading
``ψ`` (bow ``h``, starboard ``s``) gives::

    v·h        = k·x_l + c·h     (the along-hull triangle; k·x_l the true water speed)
    v·s − x_t  = c·s             (across the hull; VBW only)

``c`` is a random walk that follows the current across the water within seconds; ``k`` one
that drifts over hours (fouling). On one heading ``k`` and ``c·h`` trade off exactly: the
filter's own covariance says so, and ``k`` is learnt only from what the headings separate.

Readings are averaged over ``window_s`` before each update. Applied only when it has
learnt something, and bounded: the factor (the posterior mean) is used once its 1σ is below
``max_std`` (never before ``min_updates`` windows), and clipped to ``[min_scale,
max_scale]``. A window beyond ``gate_k`` sigmas or ``max_innovation_m_s`` is refused; a run
of them (the current jumped, the boat was lifted out) restarts the current and returns the
factor to its prior, the configured correction, never to the new data. A silence restarts
the current only. Until it flies the wheel is read as configured. `describe()` says what
it learnt and whether it flies.
What it cannot see: a scale common to the wheel and the GNSS (GNSS is the reference), the
transverse wheel's scale (it reads leeway only), and an offset beside the scale when the
speed through the water hardly varies (both show as one factor at that speed).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from companiond.config import WheelScaleConfig
from companiond.control.params import require_positive

log = logging.getLogger(__name__)
# The knobs a user sets have one home, config `[wheel_scale]`; the params fly its defaults.
_CONFIG = WheelScaleConfig.model_fields

FloatArray = npt.NDArray[np.float64]
# The current's variance when nothing is known of it ((m/s)²): the first readings set it.
_CURRENT_PRIOR_VAR = 25.0


@dataclass(frozen=True, slots=True)
class WheelScaleParams:
    """Every knob of the wheel-scale filter, named and defaulted in one place."""

    enabled: bool = _CONFIG["enabled"].default
    # Prior 1σ of the factor around 1 (the configured correction is taken as right).
    prior_std: float = _CONFIG["prior_std"].default
    # Random walks: the factor's per √s (fouling: ~1 % an hour), the current's per √s
    # (the sim's hard weather changes it ~0.01 m/s per second of travel; 0.01 learnt a
    # little faster in the paper's weather, and was overconfident, 2.5 % off, in the hard).
    scale_walk: float = 2e-4
    current_walk_m_s: float = _CONFIG["current_walk_m_s"].default
    # One reading's noise (m/s): the wheel's, the GNSS velocity's, and their timing.
    noise_m_s: float = 0.08
    # Extra timing noise while turning: the heading and the reading are this far apart (s).
    timing_s: float = 0.1
    # Readings are averaged over windows this long before one update (s): the wheel's
    # noise, unaveraged, would be the factor's regressor's only variation on a leg, and
    # pull the factor towards zero (errors in variables).
    window_s: float = 2.0
    # Readings while the hull turns faster than this (rad/s) are skipped. A turn is where the
    # factor is learnt (the current is the same, the heading is not): 0.7 rad/s keeps the
    # sim hull's turns; the timing noise above weighs them down.
    max_yaw_rate_rad_s: float = 0.7
    # Innovation gates: sigmas, and a ceiling per equation (m/s) above anything a scale
    # error makes in one window (15 % at 3 m/s: ~0.3 m/s on a 45° turn's first window).
    # A run of refusals means the water changed under the filter: the current restarts and
    # the factor goes back to its prior (the configured correction), never to the new data.
    gate_k: float = 4.0
    max_innovation_m_s: float = 0.6
    restart_after: int = 5
    # A silence longer than this restarts the current (s); the factor is kept.
    max_gap_s: float = 3.0
    # Below this speed through the water the wheel reads little and stalls (m/s).
    min_speed_m_s: float = 1.0
    # When the factor flies: its 1σ below max_std, after min_updates windows, clipped. The
    # estimate is the posterior mean, shrunk towards the configured correction by its prior:
    # flown as soon as a turn has taught it anything (the prior's 1σ is 0.1; one 45° turn
    # of the bench's octagon brings it to about 0.06) (bench/hull.py, paper weather,
    # wheels 15 % high, 16 seeds: max error 1.35 → 1.09 × the perfect instruments'; a gate at
    # 1σ < 0.03 or 0.05 waited past the first corner, where the error is made: 1.26, 1.28).
    max_std: float = _CONFIG["max_std"].default
    min_updates: int = 3
    min_scale: float = _CONFIG["min_scale"].default
    max_scale: float = _CONFIG["max_scale"].default

    def __post_init__(self) -> None:
        require_positive(
            self,
            (
                "prior_std",
                "scale_walk",
                "current_walk_m_s",
                "noise_m_s",
                "window_s",
                "max_yaw_rate_rad_s",
                "gate_k",
                "max_innovation_m_s",
                "max_gap_s",
                "min_speed_m_s",
                "max_std",
            ),
        )
        if not (math.isfinite(self.timing_s) and self.timing_s >= 0):
            raise ValueError(f"WheelScaleParams.timing_s must be >= 0, got {self.timing_s}")
        if not 0 < self.min_scale < 1 < self.max_scale:
            raise ValueError("WheelScaleParams: min_scale < 1 < max_scale expected")
        if self.restart_after < 1 or self.min_updates < 0:
            raise ValueError("WheelScaleParams: restart_after >= 1 and min_updates >= 0 expected")


@dataclass(slots=True)
class _Window:
    """Readings being averaged into one update: sums of their equations' rows."""

    t0: float
    H: FloatArray
    z: FloatArray
    timing2: float
    n: int = 1


class WheelScaleFilter:
    """Kalman filter of the longitudinal wheel's residual factor and the current."""

    def __init__(self, params: WheelScaleParams | None = None) -> None:
        self.params = p = params or WheelScaleParams()
        self.x = np.array([1.0, 0.0, 0.0], dtype=np.float64)
        self.P = np.diag([p.prior_std**2, _CURRENT_PRIOR_VAR, _CURRENT_PRIOR_VAR])
        self.t: float | None = None  # the last window folded in
        self._reading_t: float | None = None
        self._heading: float | None = None
        self._full_t: float | None = None  # the last VBW (both wheels) reading
        self._win: _Window | None = None
        self.updates = 0
        self.refused: dict[str, int] = {}
        self.refused_run = 0
        self.restarts = 0
        self.in_use = False

    @property
    def scale(self) -> float:
        """The factor as estimated (unclipped)."""
        return float(self.x[0])

    @property
    def scale_std(self) -> float:
        """The factor's 1σ."""
        return math.sqrt(max(float(self.P[0, 0]), 0.0))

    @property
    def factor(self) -> float:
        """What the longitudinal reading is multiplied by: the estimate while it flies, else 1."""
        if not (self.params.enabled and self.in_use):
            return 1.0
        return min(max(self.scale, self.params.min_scale), self.params.max_scale)

    def _refuse(self, why: str) -> None:
        self.refused[why] = self.refused.get(why, 0) + 1

    def _restart_current(self) -> None:
        """Forget the current (keep the factor and its variance): the next readings set it."""
        self.x[1:] = 0.0
        self.P[1:, :] = 0.0
        self.P[:, 1:] = 0.0
        self.P[1, 1] = self.P[2, 2] = _CURRENT_PRIOR_VAR

    def update(
        self,
        t: float,
        longitudinal: float,
        transverse: float | None,
        *,
        v_north: float,
        v_east: float,
        heading_rad: float,
    ) -> bool:
        """Offer one wheel reading (after the configured corrections); True when it closed a
        window that updated the estimate."""
        p = self.params
        if not p.enabled:
            return False
        vals = (t, longitudinal, v_north, v_east, heading_rad)
        if not all(math.isfinite(v) for v in vals) or (
            transverse is not None and not math.isfinite(transverse)
        ):
            self._refuse("non_finite")
            self._win = None
            return False
        if transverse is None:
            if self._full_t is not None and abs(t - self._full_t) <= p.max_gap_s:
                return False  # VHW beside VBW: the same wheel, already counted
        else:
            self._full_t = t
        prev_t, prev_heading = self._reading_t, self._heading
        self._reading_t, self._heading = t, heading_rad
        if prev_t is not None and t - prev_t > p.max_gap_s:
            self._restart_current()
            self._win = None
            prev_t = prev_heading = None
        rate = 0.0
        if prev_t is not None and prev_heading is not None and t > prev_t:
            d = (heading_rad - prev_heading + math.pi) % (2.0 * math.pi) - math.pi
            rate = abs(d) / (t - prev_t)
        if longitudinal < p.min_speed_m_s:
            self._refuse("slow")
            self._win = None
            return False
        if rate > p.max_yaw_rate_rad_s:
            self._refuse("turning")
            self._win = None
            return False
        hn, he = math.cos(heading_rad), math.sin(heading_rad)
        sn, se = -he, hn
        rows = [[longitudinal, hn, he]]
        zs = [v_north * hn + v_east * he]
        if transverse is not None:
            rows.append([0.0, sn, se])
            zs.append(v_north * sn + v_east * se - transverse)
        hm = np.array(rows, dtype=np.float64)
        z = np.array(zs, dtype=np.float64)
        timing2 = (math.hypot(v_north, v_east) * rate * p.timing_s) ** 2
        w = self._win
        if w is None or w.H.shape != hm.shape or t < w.t0:
            self._win = _Window(t0=t, H=hm, z=z, timing2=timing2)
            return False
        w.n += 1
        w.H += hm
        w.z += z
        w.timing2 = max(w.timing2, timing2)
        if t - w.t0 < p.window_s:
            return False
        self._win = None
        return self._fold(t, w.H / w.n, w.z / w.n, (p.noise_m_s**2 + w.timing2) / w.n)

    def _fold(self, t: float, hm: FloatArray, z: FloatArray, sigma2: float) -> bool:
        """One Kalman step on a window's averages (the averaged equations hold exactly)."""
        p = self.params
        dt = 0.0 if self.t is None else max(t - self.t, 0.0)
        self.t = t
        self.P[0, 0] += p.scale_walk**2 * dt
        self.P[1, 1] += p.current_walk_m_s**2 * dt
        self.P[2, 2] += p.current_walk_m_s**2 * dt
        s_cov = hm @ self.P @ hm.T + sigma2 * np.eye(hm.shape[0])
        nu = z - hm @ self.x
        nis = float(nu @ np.linalg.solve(s_cov, nu))
        # The ceiling once the current is known (right after a restart it is not).
        known = max(self.P[1, 1], self.P[2, 2]) < 1.0
        too_far = known and float(np.max(np.abs(nu))) > p.max_innovation_m_s
        if nis > p.gate_k**2 * hm.shape[0] or too_far:
            self.refused_run += 1
            self._refuse("innovation")
            if self.refused_run >= p.restart_after:
                log.warning(
                    "wheel-scale filter: %d windows in a row refused: the water changed; "
                    "the factor %.3f ± %.3f is forgotten until the headings show it again",
                    self.refused_run,
                    self.scale,
                    self.scale_std,
                )
                self.restarts += 1
                self.refused_run = 0
                self._restart_current()
                self.x[0] = 1.0
                self.P[0, 0] = p.prior_std**2
                self._decide()
            return False
        self.refused_run = 0
        gain = self.P @ hm.T @ np.linalg.inv(s_cov)
        self.x = self.x + gain @ nu
        # Joseph form: stays symmetric and positive through thousands of updates.
        ikh = np.eye(3) - gain @ hm
        self.P = ikh @ self.P @ ikh.T + sigma2 * (gain @ gain.T)
        self.updates += 1
        self._decide()
        return True

    def _decide(self) -> None:
        p = self.params
        use = self.updates >= p.min_updates and self.scale_std < p.max_std
        if use != self.in_use:
            log.info(
                "wheel scale %s: %.3f ± %.3f after %d windows",
                "learnt, in use" if use else "not sure enough, not in use",
                self.scale,
                self.scale_std,
                self.updates,
            )
            self.in_use = use

    def describe(self) -> dict[str, Any]:
        """What it learnt, how sure it is, what it refused and whether it flies."""
        return {
            "enabled": self.params.enabled,
            "in_use": bool(self.in_use),
            "factor": self.factor,
            "estimate": self.scale,
            "std": self.scale_std,
            "updates": self.updates,
            "refused": dict(self.refused),
            "restarts": self.restarts,
        }
