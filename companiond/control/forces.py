"""The running force estimate: true wind and water current from the instruments.

Pure: the caller hands in each reading together with the vehicle's velocity over ground and
heading at that moment, and asks for the estimate at a given monotonic time. No I/O here.
Each reading first gets its port's known corrections (config `[calibration.<port>]`,
`companiond.sensors.calibration`): the one place they are applied.

Vector triangles (all vectors are motion vectors in NED, m/s; see `companiond.geo`):

* Wind. MWV ``R`` gives the apparent wind: the angle clockwise from the bow the air comes
  *from*, and its speed, as felt on the moving boat. The air's motion relative to the boat
  points the other way, ``-(cos a, sin a)`` in the hull frame; rotated to NED and added to
  the boat's velocity over ground it is the true air motion::

      true_air = body_to_ned(-S cos a, -S sin a, heading) + v_og

  True wind (MWV ``T`` and VWT, angle from the bow; MWD, direction from true north) is used
  only where no apparent wind is coming in (apparent wind plus the GNSS velocity needs no
  assumption). Instruments compute true wind over the *water* (from the paddle wheel) or
  over the *ground* (from GNSS); `ForceParams.true_wind_reference` (config
  `control.true_wind_reference`) says which. Over ground it is the air motion already.
  Over water it is referred to the ground with the boat's water velocity the instrument
  used, from the latest VBW/VHW reading::

      true_air = true_air_over_water + v_og - body_to_ned(forward, starboard, heading)

  and without a recent water-speed reading it is refused with that reason.
* Current. VBW gives the hull's velocity through the water (forward, starboard). The water
  moves at ``current = v_og - body_to_ned(forward, starboard, heading)``. VHW gives only the
  forward part, so only the along-hull component of the current is observable:
  ``current = ((v_og . h) - forward) h`` with ``h`` the hull's unit vector, and the estimate
  is marked partial.

Filtering is `companiond.control.vectorfilter`'s (a gated, normalised exponential average of the
vectors, never of angles; a part silent for ``max_age_s`` is absent, with a reason).

The VHW (partial) current is filtered as the vector of its along-hull projections; while the
hull turns, that average under-reads the current, which is one more reason reactive control
treats a partial current as unknown across the track.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from companiond import geo
from companiond.config import CalibrationConfig, ControlConfig
from companiond.control.params import require_positive
from companiond.control.vectorfilter import VectorFilter
from companiond.control.wheelscale import WheelScaleFilter, WheelScaleParams
from companiond.sensors.calibration import corrected
from companiond.sensors.readings import WaterSpeed, Wind

log = logging.getLogger(__name__)

# The filters' time constants have one home, config `[control]`; ForceParams() flies them too.
_CONTROL_FIELDS = ControlConfig.model_fields


@dataclass(frozen=True, slots=True)
class ForceParams:
    """Every knob of the force estimator, named, documented and defaulted in one place."""

    # Time constant of the exponential low-pass filter (s); config `control.force_tau_s`,
    # whose default (and the reason for it) is this one's.
    tau_s: float = _CONTROL_FIELDS["force_tau_s"].default
    # The wind's own time constant (s), None: `tau_s`. Gusts change the leeway within
    # seconds; config `control.wind_tau_s`, whose default this is.
    wind_tau_s: float | None = _CONTROL_FIELDS["wind_tau_s"].default
    # An input with no accepted reading for this long is absent (s).
    max_age_s: float = 3.0
    # Innovation gate: reject a reading further than gate_k robust sigmas from the estimate.
    gate_k: float = 4.0
    # Floors on the gating sigma, so a very steady signal does not gate out normal noise (m/s).
    wind_sigma_floor_m_s: float = 0.5
    current_sigma_floor_m_s: float = 0.1
    # Readings accepted unconditionally after a (re)start, while the spread is learnt.
    warmup_samples: int = 5
    # Readings needed after a (re)start before that part of the estimate counts as present.
    min_samples: int = 3
    # After this many consecutive rejections the filter restarts from the new readings.
    reinit_after: int = 5
    # Time constant of the robust spread estimate (s); longer than tau so gusts widen the gate.
    sigma_tau_s: float = 20.0
    # Physically impossible readings are refused outright (m/s).
    max_wind_m_s: float = 60.0
    max_water_m_s: float = 15.0
    # A vehicle velocity over ground beyond this is a broken estimate, not a boat (m/s).
    max_ground_speed_m_s: float = 30.0
    # Implausible water speed is refused, and the estimate flies on what it had: a wheel
    # reading at most `stuck_water_m_s` while the boat makes `stuck_sog_m_s` over ground
    # (fouled by weed: common), or a current it implies beyond `max_current_m_s` (no boat
    # surveys in one).
    stuck_water_m_s: float = 0.1
    stuck_sog_m_s: float = 1.0
    max_current_m_s: float = 2.5
    # What the instruments' true wind (MWV T, VWT, MWD) is relative to; config
    # `control.true_wind_reference`. Only used where no apparent wind comes in.
    true_wind_reference: Literal["water", "ground"] = "water"

    def __post_init__(self) -> None:
        require_positive(
            self,
            (
                "tau_s",
                "max_age_s",
                "gate_k",
                "sigma_tau_s",
                "max_wind_m_s",
                "max_water_m_s",
                "max_ground_speed_m_s",
                "stuck_sog_m_s",
                "max_current_m_s",
            ),
        )
        if self.wind_tau_s is not None and not (
            math.isfinite(self.wind_tau_s) and self.wind_tau_s > 0
        ):
            raise ValueError(f"ForceParams.wind_tau_s must be positive, got {self.wind_tau_s}")
        if self.true_wind_reference not in ("water", "ground"):
            raise ValueError(
                "ForceParams.true_wind_reference must be 'water' or 'ground', "
                f"got {self.true_wind_reference!r}"
            )
        if self.reinit_after < 1 or self.warmup_samples < 1 or self.min_samples < 1:
            raise ValueError(
                "ForceParams.reinit_after, warmup_samples and min_samples must be at least 1"
            )


@dataclass(frozen=True, slots=True)
class ForceEstimate:
    """The latest true wind and current; absent parts are None with a reason, never zero."""

    t: float  # time.monotonic() the estimate is for
    wind_n: float | None  # true air motion, m/s NED
    wind_e: float | None
    current_n: float | None  # water motion, m/s NED
    current_e: float | None
    wind_valid: bool
    current_valid: bool
    current_partial: bool  # only the along-hull component is known (VHW)
    wind_sigma_m_s: float | None  # 1-sigma per-axis uncertainty of the filtered vector
    current_sigma_m_s: float | None
    reason: str | None  # why something is absent, None when all is present
    # Where the wind came from: "apparent", "true over water" or "true over ground".
    wind_source: str | None = None

    @property
    def wind_speed_m_s(self) -> float | None:
        """True wind speed, or None when absent."""
        if self.wind_n is None or self.wind_e is None:
            return None
        return math.hypot(self.wind_n, self.wind_e)

    @property
    def wind_from_deg(self) -> float | None:
        """Where the true wind blows from (degrees, 0-360), or None when absent."""
        if self.wind_n is None or self.wind_e is None:
            return None
        return geo.wind_from_deg(self.wind_n, self.wind_e)

    @property
    def current_speed_m_s(self) -> float | None:
        """Current speed, or None when absent."""
        if self.current_n is None or self.current_e is None:
            return None
        return math.hypot(self.current_n, self.current_e)

    @property
    def current_to_deg(self) -> float | None:
        """Where the current flows to (degrees, 0-360), or None when absent."""
        if self.current_n is None or self.current_e is None:
            return None
        return geo.current_to_deg(self.current_n, self.current_e)

    def as_dict(self) -> dict[str, Any]:
        """A JSON-ready dict for telemetry and the recorder (None stays null)."""
        return {
            "t": self.t,
            "wind_n": self.wind_n,
            "wind_e": self.wind_e,
            "current_n": self.current_n,
            "current_e": self.current_e,
            "wind_valid": self.wind_valid,
            "current_valid": self.current_valid,
            "current_partial": self.current_partial,
            "wind_sigma_m_s": self.wind_sigma_m_s,
            "current_sigma_m_s": self.current_sigma_m_s,
            "reason": self.reason,
            "wind_source": self.wind_source,
            "wind_speed_m_s": self.wind_speed_m_s,
            "wind_from_deg": self.wind_from_deg,
            "current_speed_m_s": self.current_speed_m_s,
            "current_to_deg": self.current_to_deg,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ForceEstimate:
        """Rebuild an estimate from `as_dict()` output (e.g. a recorded sample)."""

        def opt(key: str) -> float | None:
            v = d.get(key)
            return None if v is None else float(v)

        return cls(
            t=float(d.get("t") or 0.0),
            wind_n=opt("wind_n"),
            wind_e=opt("wind_e"),
            current_n=opt("current_n"),
            current_e=opt("current_e"),
            wind_valid=bool(d.get("wind_valid")) and d.get("wind_n") is not None,
            current_valid=bool(d.get("current_valid")) and d.get("current_n") is not None,
            current_partial=bool(d.get("current_partial")),
            wind_sigma_m_s=opt("wind_sigma_m_s"),
            current_sigma_m_s=opt("current_sigma_m_s"),
            reason=d.get("reason"),
            wind_source=d.get("wind_source"),
        )


def true_wind(reading: Wind, vel_n: float, vel_e: float, heading_rad: float) -> tuple[float, float]:
    """The air-motion vector (N, E) of a wind reading on a boat moving at (vel_n, vel_e).

    Apparent (R) wind becomes the air motion over ground; true wind (T, N) is returned as the
    instrument gives it, in NED, over whatever it was referred to (see the module doc).
    """
    # The angle is where the air comes FROM, so its motion points the other way.
    back_n = -reading.speed_m_s * math.cos(reading.angle_rad)
    back_e = -reading.speed_m_s * math.sin(reading.angle_rad)
    if reading.reference == "N":
        return back_n, back_e
    rel_n, rel_e = geo.body_to_ned(back_n, back_e, heading_rad)
    if reading.reference == "T":
        return rel_n, rel_e
    return rel_n + vel_n, rel_e + vel_e


def water_current(
    reading: WaterSpeed, vel_n: float, vel_e: float, heading_rad: float
) -> tuple[tuple[float, float], bool]:
    """The current vector (N, E) and whether it is partial (along-hull only, from VHW)."""
    if reading.transverse_m_s is None:
        hn, he = math.cos(heading_rad), math.sin(heading_rad)
        along = vel_n * hn + vel_e * he - reading.longitudinal_m_s
        return (along * hn, along * he), True
    wn, we = geo.body_to_ned(reading.longitudinal_m_s, reading.transverse_m_s, heading_rad)
    return (vel_n - wn, vel_e - we), False


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


class ForceEstimator:
    """Turns wind and water-speed readings into a filtered `ForceEstimate`."""

    def __init__(
        self,
        params: ForceParams | None = None,
        calibration: Mapping[str, CalibrationConfig] | None = None,
        wheel_scale: WheelScaleParams | None = None,
    ) -> None:
        self.params = params or ForceParams()
        # The instruments' known corrections by port (config `[calibration.<port>]`).
        self.calibration: Mapping[str, CalibrationConfig] = dict(calibration or {})
        # What the configured corrections still leave of each wheel's scale, learnt online.
        self._wheel_params = wheel_scale or WheelScaleParams()
        self.wheel_scale: dict[str, WheelScaleFilter] = {}
        self._wind = self._new_filter(self.params.wind_sigma_floor_m_s, self.params.wind_tau_s)
        self._water_full = self._new_filter(self.params.current_sigma_floor_m_s)
        self._water_along = self._new_filter(self.params.current_sigma_floor_m_s)
        self._wind_seen: float | None = None
        self._apparent_seen: float | None = None  # last accepted apparent-wind reading
        self._last_water: WaterSpeed | None = None  # for referring true wind to the ground
        self._wind_source: str | None = None
        self._water_seen: float | None = None
        self._wind_problem: str | None = None
        self._water_problem: str | None = None
        self.water_refused = 0  # implausible water-speed readings refused (fouled wheel)

    def _new_filter(self, floor: float, tau_s: float | None = None) -> VectorFilter:
        p = self.params
        return VectorFilter(
            tau_s=p.tau_s if tau_s is None else tau_s,
            sigma_tau_s=p.sigma_tau_s,
            gate_k=p.gate_k,
            sigma_floor=floor,
            warmup=p.warmup_samples,
            reinit_after=p.reinit_after,
            max_gap_s=p.max_age_s,
        )

    def _motion_ok(self, vel_n: float, vel_e: float, heading_rad: float) -> bool:
        if not _finite(vel_n, vel_e, heading_rad):
            return False
        return math.hypot(vel_n, vel_e) <= self.params.max_ground_speed_m_s

    @property
    def rejected_counts(self) -> dict[str, int]:
        """How many readings each filter has gated out so far (for health reporting)."""
        return {
            "wind": self._wind.total_rejected,
            "water": self._water_full.total_rejected + self._water_along.total_rejected,
        }

    def update_wind(self, reading: Wind, vel_n: float, vel_e: float, heading_rad: float) -> bool:
        """Fold in one wind reading (apparent, or true where no apparent comes); True if used."""
        reading = corrected(reading, self.calibration)
        true = reading.reference != "R"
        recent_apparent = (
            self._apparent_seen is not None
            and reading.t - self._apparent_seen <= self.params.max_age_s
        )
        if true and recent_apparent:
            return False  # apparent wind is coming in: it needs no reference assumption
        self._wind_seen = reading.t
        if not _finite(reading.angle_rad, reading.speed_m_s, reading.t):
            self._wind_problem = "wind reading not finite"
            return False
        if not 0.0 <= reading.speed_m_s <= self.params.max_wind_m_s:
            self._wind_problem = f"wind speed {reading.speed_m_s:.1f} m/s out of range"
            return False
        over_water = true and self.params.true_wind_reference == "water"
        if (reading.reference == "R" or over_water) and not self._motion_ok(
            vel_n, vel_e, heading_rad
        ):
            self._wind_problem = "vehicle velocity or heading unknown"
            return False
        if reading.reference == "T" and not math.isfinite(heading_rad):
            self._wind_problem = "vehicle heading unknown"
            return False
        wn, we = true_wind(reading, vel_n, vel_e, heading_rad)
        source = "apparent"
        if true:
            source = f"true over {self.params.true_wind_reference}"
        if over_water:
            water = self._last_water
            if water is None or abs(reading.t - water.t) > self.params.max_age_s:
                self._wind_problem = (
                    f"true wind ({reading.sentence}) is over the water "
                    "(control.true_wind_reference) but no recent VBW/VHW reading refers it "
                    "to the ground"
                )
                return False
            tw_n, tw_e = geo.body_to_ned(
                water.longitudinal_m_s, water.transverse_m_s or 0.0, heading_rad
            )
            wn, we = wn + vel_n - tw_n, we + vel_e - tw_e
        if self._wind.update(reading.t, wn, we):
            self._wind_problem = None
            self._wind_source = source
            if not true:
                self._apparent_seen = reading.t
            return True
        self._wind_problem = "wind readings rejected as outliers"
        return False

    def update_water(
        self, reading: WaterSpeed, vel_n: float, vel_e: float, heading_rad: float
    ) -> bool:
        """Fold in one VBW/VHW reading; return True when accepted."""
        reading = corrected(reading, self.calibration)
        self._water_seen = reading.t
        values = [reading.longitudinal_m_s, reading.t]
        if reading.transverse_m_s is not None:
            values.append(reading.transverse_m_s)
        if not _finite(*values):
            self._water_problem = "water-speed reading not finite"
            return False
        if max(abs(v) for v in values[:1] + values[2:]) > self.params.max_water_m_s:
            self._water_problem = "water speed out of range"
            return False
        if not self._motion_ok(vel_n, vel_e, heading_rad):
            self._last_water = reading
            self._water_problem = "vehicle velocity or heading unknown"
            return False
        # Before the wheel's scale learns from it: a stuck wheel must teach nothing.
        (cn, ce), _ = water_current(reading, vel_n, vel_e, heading_rad)
        implausible = self._implausible(reading, vel_n, vel_e, cn, ce)
        if implausible is not None:
            self._water_problem = implausible
            self.water_refused += 1
            return False
        reading = self._learnt_scale(reading, vel_n, vel_e, heading_rad)
        self._last_water = reading
        (cn, ce), partial = water_current(reading, vel_n, vel_e, heading_rad)
        filt = self._water_along if partial else self._water_full
        if filt.update(reading.t, cn, ce):
            self._water_problem = None
            return True
        self._water_problem = "water-speed readings rejected as outliers"
        return False

    def _implausible(
        self, reading: WaterSpeed, vel_n: float, vel_e: float, cn: float, ce: float
    ) -> str | None:
        """Why a water-speed reading cannot be right (None when it can)."""
        p = self.params
        where = f"water speed from {reading.port} ({reading.sentence})"
        water = math.hypot(reading.longitudinal_m_s, reading.transverse_m_s or 0.0)
        sog = math.hypot(vel_n, vel_e)
        if water <= p.stuck_water_m_s and sog >= p.stuck_sog_m_s:
            return (
                f"{where} refused: {water:.2f} m/s while the boat makes {sog:.1f} m/s over "
                "ground (a fouled or stuck wheel?)"
            )
        current = math.hypot(cn, ce)
        if current > p.max_current_m_s:
            return (
                f"{where} refused: it implies a {current:.1f} m/s current "
                f"(more than {p.max_current_m_s:g} m/s)"
            )
        return None

    def _learnt_scale(
        self, reading: WaterSpeed, vel_n: float, vel_e: float, heading_rad: float
    ) -> WaterSpeed:
        """Show the port's wheel-scale filter this reading; the reading with its factor."""
        if not self._wheel_params.enabled:
            return reading
        filt = self.wheel_scale.get(reading.port)
        if filt is None:
            filt = self.wheel_scale[reading.port] = WheelScaleFilter(self._wheel_params)
        filt.update(
            reading.t,
            reading.longitudinal_m_s,
            reading.transverse_m_s,
            v_north=vel_n,
            v_east=vel_e,
            heading_rad=heading_rad,
        )
        factor = filt.factor
        if factor == 1.0:
            return reading
        return dataclasses.replace(reading, longitudinal_m_s=reading.longitudinal_m_s * factor)

    def describe_wheel_scale(self) -> dict[str, dict[str, Any]]:
        """Each water-speed port's learnt wheel factor (see companiond.control.wheelscale)."""
        return {port: f.describe() for port, f in self.wheel_scale.items()}

    def _recent(self, filt: VectorFilter, now: float) -> bool:
        return filt.t is not None and now - filt.t <= self.params.max_age_s

    def _fresh(self, filt: VectorFilter, now: float) -> bool:
        return self._recent(filt, now) and filt.accepted >= self.params.min_samples

    def _absent_reason(
        self,
        what: str,
        instrument: str,
        now: float,
        *,
        seen: float | None,
        problem: str | None,
        filters: tuple[VectorFilter, ...],
    ) -> str:
        if seen is None:
            return f"no {what} reading yet"
        if now - seen > self.params.max_age_s:
            return f"{instrument} silent for {now - seen:.1f} s"
        settling = [f for f in filters if self._recent(f, now)]
        if problem is None and settling:
            n = max(f.accepted for f in settling)
            return f"{what} estimate settling ({n} of {self.params.min_samples} readings)"
        return problem or f"{what} readings not usable"

    def estimate(self, now: float) -> ForceEstimate:
        """The estimate at monotonic time `now`; stale parts are absent with a reason."""
        reasons: list[str] = []
        wind_ok = self._fresh(self._wind, now)
        if not wind_ok:
            reasons.append(
                self._absent_reason(
                    "wind",
                    "wind instrument",
                    now,
                    seen=self._wind_seen,
                    problem=self._wind_problem,
                    filters=(self._wind,),
                )
            )
        full_ok = self._fresh(self._water_full, now)
        along_ok = not full_ok and self._fresh(self._water_along, now)
        current_filter = self._water_full if full_ok else self._water_along
        current_ok = full_ok or along_ok
        if not current_ok:
            reasons.append(
                self._absent_reason(
                    "water-speed",
                    "water-speed instrument",
                    now,
                    seen=self._water_seen,
                    problem=self._water_problem,
                    filters=(self._water_full, self._water_along),
                )
            )
        return ForceEstimate(
            t=now,
            wind_n=self._wind.n if wind_ok else None,
            wind_e=self._wind.e if wind_ok else None,
            current_n=current_filter.n if current_ok else None,
            current_e=current_filter.e if current_ok else None,
            wind_valid=wind_ok,
            current_valid=current_ok,
            current_partial=along_ok,
            wind_sigma_m_s=self._wind.sigma if wind_ok else None,
            current_sigma_m_s=current_filter.sigma if current_ok else None,
            reason="; ".join(reasons) if reasons else None,
            wind_source=self._wind_source if wind_ok else None,
        )
