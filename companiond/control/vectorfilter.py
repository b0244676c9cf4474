"""The force estimate's filter: a gated, normalised exponential average of 2-D vectors.

The average is a normalised exponential one of the *vectors* (never of angles), with
weights ``exp(-age / tau)`` so irregular sampling is handled exactly and the first samples are
not biased towards zero. Outliers are gated on the innovation at ``gate_k`` robust sigmas; a
run of ``reinit_after`` consecutive rejections means the world changed (or the filter was
wrong), so the filter restarts from the new readings rather than rejecting them forever.
The uncertainty is the robust spread of the innovations over the square root of the filter's
effective sample count. An input silent (or rejected) for ``max_age_s`` makes that part of
the estimate absent, with a reason: never a silent zero. After such a silence the filter
starts afresh, and a part counts as present only once ``min_samples`` readings have come in
since its (re)start.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

log = logging.getLogger(__name__)

# Mean of a Rayleigh variable over its per-axis sigma: turns mean |innovation| (2-D) into sigma.
_RAYLEIGH_MEAN = math.sqrt(math.pi / 2.0)


@dataclass(slots=True)
class VectorFilter:
    """A gated, normalised exponential average of 2-D vectors sampled at irregular times."""

    tau_s: float
    sigma_tau_s: float
    gate_k: float
    sigma_floor: float
    warmup: int
    reinit_after: int
    # A gap longer than this between accepted samples restarts the filter: after a silence
    # the old estimate is not trusted, and the new one has to settle again.
    max_gap_s: float = math.inf
    n: float = 0.0
    e: float = 0.0
    # Sums of weights and squared weights: their ratio is the effective sample count.
    w1: float = 0.0
    w2: float = 0.0
    # Robust spread: a normalised average of |innovation|, with its own weight sum.
    abs_dev: float = 0.0
    abs_w: float = 0.0
    t: float | None = None
    accepted: int = 0
    rejected_run: int = 0
    total_rejected: int = field(default=0)

    def reset(self) -> None:
        """Forget everything; the next sample starts afresh."""
        self.n = self.e = self.w1 = self.w2 = self.abs_dev = self.abs_w = 0.0
        self.t = None
        self.accepted = 0
        self.rejected_run = 0

    @property
    def raw_spread(self) -> float:
        """The robust per-axis sigma of single samples about the estimate (m/s)."""
        return self.abs_dev / _RAYLEIGH_MEAN

    @property
    def spread(self) -> float:
        """The gating sigma: the robust spread, floored so a steady signal keeps a gate."""
        return max(self.raw_spread, self.sigma_floor)

    @property
    def n_eff(self) -> float:
        """The filter's effective number of samples, (Σw)² / Σw²."""
        return self.w1 * self.w1 / self.w2 if self.w2 > 0.0 else 0.0

    @property
    def sigma(self) -> float:
        """The per-axis 1-sigma uncertainty of the estimate itself (m/s)."""
        if self.w2 <= 0.0:
            return math.inf
        if self.abs_w <= 0.0:
            # One sample: nothing is known of the noise yet; say so with the gating floor.
            return self.sigma_floor
        return self.raw_spread / math.sqrt(max(self.n_eff, 1.0))

    def update(self, t: float, vn: float, ve: float) -> bool:
        """Offer a sample at monotonic time t; return True when it was accepted."""
        if self.t is not None and t < self.t:
            # Out-of-order readings (two ports, one late) are folded in as if simultaneous.
            t = self.t
        if self.t is not None and t - self.t > self.max_gap_s:
            self.reset()
        innovation = math.hypot(vn - self.n, ve - self.e) if self.accepted else 0.0
        gated = self.accepted >= self.warmup and innovation > self.gate_k * self.spread
        if gated:
            self.rejected_run += 1
            self.total_rejected += 1
            if self.rejected_run < self.reinit_after:
                return False
            log.info(
                "force filter restarting after %d consecutive outliers (last %.2f m/s off)",
                self.rejected_run,
                innovation,
            )
            self.reset()
            innovation = 0.0
        dt = 0.0 if self.t is None else t - self.t
        decay = math.exp(-dt / self.tau_s)
        self.w1 = self.w1 * decay + 1.0
        self.w2 = self.w2 * decay * decay + 1.0
        gain = 1.0 / self.w1
        self.n += gain * (vn - self.n)
        self.e += gain * (ve - self.e)
        if self.accepted:
            sdecay = math.exp(-dt / self.sigma_tau_s)
            self.abs_w = self.abs_w * sdecay + 1.0
            self.abs_dev += (innovation - self.abs_dev) / self.abs_w
        self.t = t
        self.accepted += 1
        self.rejected_run = 0
        return True
