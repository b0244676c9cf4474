"""Reactive mode's wiring: instrument readings → force estimate → predicted drift.

`ReactiveCorrector` listens to every instrument reading (the `SensorHub` listener), folds
it into the `ForceEstimator` together with the vehicle's velocity over ground and heading
*at that moment* (the vector triangles need them), and answers the control loop's question
"what drift do you predict now, at this commanded speed?" with a `Prediction`: a drift
vector, or None and the reason the loop must fall back to control `off`.

Policy (why a prediction is refused):
- no current estimate, or only the along-hull part (VHW alone): the cross-track current,
  which is what reactive mode must cancel, is unknown; flying on a guess of zero would be a
  silent failure, so the loop falls back to `off` and says why;
- the vehicle's state is unknown or older than ``max_state_age_s`` when a reading arrives:
  that reading cannot be turned into a true wind or a current and is refused (counted);
- the model predicts something non-finite or larger than ``max_drift_m_s``.
A missing wind alone does not refuse: the leeway it causes is small beside the current, so
reactive mode keeps flying on the current and the prediction says ``wind absent``.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

from companiond.control.adaptive import AdaptiveEffectModel
from companiond.control.effect import DefaultEffectModel, EffectModel, EffectModelError
from companiond.control.forces import ForceEstimate, ForceEstimator
from companiond.sensors.readings import Reading, WaterSpeed, Wind
from companiond.state import VehicleState

log = logging.getLogger(__name__)

# A displacement rate above this is a broken estimate, not a river (m/s).
MAX_DRIFT_M_S = 5.0


@dataclass(frozen=True, slots=True)
class Prediction:
    """The drift to correct for now, or None with the reason reactive mode cannot fly."""

    drift: tuple[float, float] | None  # displacement rate (N, E), m/s
    reason: str | None  # why drift is None
    force: ForceEstimate
    model: str  # which effect model predicted it
    note: str | None = None  # a caveat that does not stop reactive mode (e.g. no wind)


class ReactiveCorrector:
    """Feeds the force estimator from readings and predicts drift with the effect model."""

    def __init__(
        self,
        estimator: ForceEstimator,
        model: EffectModel | None = None,
        *,
        vehicle_state: Callable[[], VehicleState | None],
        max_state_age_s: float = 1.0,
        max_drift_m_s: float = MAX_DRIFT_M_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.estimator = estimator
        self.model: EffectModel = model or DefaultEffectModel()
        self._state = vehicle_state
        self._max_state_age_s = max_state_age_s
        self._max_drift = max_drift_m_s
        self._clock = clock
        self.accepted = 0
        self.refused = 0

    def _motion(self, t: float) -> tuple[float, float, float]:
        """Velocity over ground and heading now, NaN when unknown (the estimator says why)."""
        s = self._state()
        nan = math.nan
        if s is None or not s.connected:
            return nan, nan, nan
        if s.position_t and t - s.position_t > self._max_state_age_s:
            return nan, nan, nan
        return s.v_north_m_s, s.v_east_m_s, s.heading_rad

    def on_reading(self, reading: Reading) -> None:
        """Fold one reading in; the SensorHub listener. Never raises."""
        try:
            if isinstance(reading, Wind):
                ok = self.estimator.update_wind(reading, *self._motion(reading.t))
            elif isinstance(reading, WaterSpeed):
                ok = self.estimator.update_water(reading, *self._motion(reading.t))
            else:
                return
        except Exception:
            # The estimator is pure math; a bug there must not stop the instruments.
            log.exception("force estimator failed on %r", reading)
            ok = False
        if ok:
            self.accepted += 1
        else:
            self.refused += 1

    def observe(
        self, state: VehicleState, speed_cmd: float, *, steady: bool, now: float | None = None
    ) -> bool:
        """Show an adaptive effect model the boat's motion this tick; True when it learnt."""
        if not isinstance(self.model, AdaptiveEffectModel):
            return False
        t = self._clock() if now is None else now
        return self.model.observe(
            t,
            self.estimate(t),
            speed_cmd=speed_cmd,
            v_north=state.v_north_m_s,
            v_east=state.v_east_m_s,
            heading_rad=state.heading_rad,
            steady=steady and state.connected,
        )

    def estimate(self, now: float | None = None) -> ForceEstimate:
        """The force estimate at monotonic `now` (default: the clock)."""
        return self.estimator.estimate(self._clock() if now is None else now)

    def predict(
        self, speed_cmd: float, now: float | None = None, *, track_rad: float | None = None
    ) -> Prediction:
        """The drift at commanded speed `speed_cmd` on `track_rad`, or None with the reason."""
        force = self.estimate(now)
        name = self.model.name
        if not force.current_valid:
            return Prediction(None, f"current estimate absent ({force.reason})", force, name)
        if force.current_partial:
            return Prediction(
                None,
                "only the along-hull current is known (VHW without VBW): cross current unknown",
                force,
                name,
            )
        return self.drift_for(force, speed_cmd, track_rad=track_rad)

    def drift_for(
        self, force: ForceEstimate, speed_cmd: float, *, track_rad: float | None = None
    ) -> Prediction:
        """The effect model's drift for a full force estimate, checked; or None and why.

        `track_rad` is the direction of the leg being steered for (the hull's leeway
        depends on the wind across it, `DefaultEffectModel`); None where there is none.
        """
        name = self.model.name
        if not math.isfinite(speed_cmd):
            return Prediction(None, "commanded speed is not finite", force, name)
        try:
            dn, de = self.model.predict(force, speed_cmd, track_rad)
        except (EffectModelError, ValueError) as exc:
            return Prediction(None, f"effect model failed: {exc}", force, name)
        if not (math.isfinite(dn) and math.isfinite(de)):
            return Prediction(None, "effect model predicted a non-finite drift", force, name)
        if math.hypot(dn, de) > self._max_drift:
            return Prediction(
                None,
                f"predicted drift {math.hypot(dn, de):.1f} m/s exceeds {self._max_drift:g} m/s",
                force,
                name,
            )
        note = None if force.wind_valid else "wind absent: leeway not corrected"
        return Prediction((dn, de), None, force, name, note)
