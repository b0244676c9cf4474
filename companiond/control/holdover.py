"""The drift flown against when the current estimate goes away: the last good one, fading.

A water-speed wheel fouled by weed reads zero while the boat moves; the estimator refuses
it (`companiond.control.forces`) and the current estimate goes absent. Falling back to the
plain waypoint then would step the setpoint by the whole offset (up to `max_offset_m`);
instead the loop flies on the last good drift, fading with FADE_TAU_S (a current changes
over minutes, not seconds). When the estimate comes back it must hold for RECOVER_S before
it is trusted (a flickering wheel does not chatter), and the drift flown moves to it at
SLEW_M_S2 at most: the setpoint never steps. Pure: time comes in as `dt`.
"""

from __future__ import annotations

import math

Vec = tuple[float, float]

FADE_TAU_S = 60.0  # the last good drift's time constant while nothing better comes
RECOVER_S = 2.0  # a returning estimate must hold this long before it is flown again
SLEW_M_S2 = 0.1  # how fast the drift flown may move to the returned estimate (m/s per s)


class DriftHoldover:
    """The drift to fly this tick, from the prediction (None when absent) and its reason."""

    def __init__(self) -> None:
        self.used: Vec | None = None  # the drift flown last tick
        self.reason: str | None = None  # why it is held over; None while the estimate flies
        self._good_for = 0.0

    @property
    def holding(self) -> bool:
        """True while the drift flown is the held-over (or rejoining) one."""
        return self.reason is not None

    def reset(self) -> None:
        """A new mission, or a mode without drift: nothing to hold."""
        self.used, self.reason, self._good_for = None, None, 0.0

    def update(self, drift: Vec | None, reason: str | None, dt: float) -> Vec | None:
        """The drift to fly against; None when there is none to hold (fall back)."""
        dt = max(0.0, dt) if math.isfinite(dt) else 0.0
        if drift is None or not all(math.isfinite(v) for v in drift):
            if self.used is None:
                return None
            if self.reason is None:
                self.reason = reason or "no drift prediction"
            self._good_for = 0.0
            return self._fade(dt)
        if self.reason is None or self.used is None:
            self.used = drift
            return drift
        self._good_for += dt
        if self._good_for < RECOVER_S:
            return self._fade(dt)
        dn, de = drift[0] - self.used[0], drift[1] - self.used[1]
        gap = math.hypot(dn, de)
        step = SLEW_M_S2 * dt
        if gap <= step:
            self.used, self.reason = drift, None
        else:
            self.used = (self.used[0] + dn * step / gap, self.used[1] + de * step / gap)
        return self.used

    def _fade(self, dt: float) -> Vec:
        assert self.used is not None
        f = math.exp(-dt / FADE_TAU_S)
        self.used = (self.used[0] * f, self.used[1] * f)
        return self.used
