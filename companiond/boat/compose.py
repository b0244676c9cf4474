"""The composition root's pieces: guidance parameters, the effect model and the recorder from
the configuration."""

from __future__ import annotations

import logging
from typing import Any

from companiond.boat.recorder import Recorder
from companiond.config import Settings
from companiond.control.adaptive import AdaptiveEffectModel, AdaptiveParams
from companiond.control.effect import DefaultEffectModel, EffectModel, EffectModelError
from companiond.control.guidance import GuidanceParams

log = logging.getLogger("companiond.boat.flight")


def guidance_params(settings: Settings, **overrides: Any) -> GuidanceParams:
    """Guidance parameters from `[control]` and `[autopilot]`, with keyword overrides."""
    c = settings.control
    base: dict[str, Any] = {
        "lookahead_m": c.lookahead_m,
        "off_follows_line": c.off_follows_line,
        "speed_along_bow": c.speed_along_bow,
        "max_offset_m": c.max_offset_m,
        "min_speed_m_s": c.min_speed_m_s,
        "max_speed_m_s": c.max_speed_m_s,
        "autopilot_decel_m_s2": settings.autopilot.decel_m_s2,
        "brake_margin_m": settings.autopilot.brake_margin_m,
    }
    base.update(overrides)
    return GuidanceParams(**base)


def load_model(settings: Settings) -> tuple[EffectModel, str | None]:
    """The configured model (or the default), wrapped in the online adaptation when on."""
    base, error = _load_base_model(settings)
    a = settings.adaptive
    if not a.enabled:
        return base, error
    return AdaptiveEffectModel(base, AdaptiveParams(**a.model_dump())), error


def _default_model(settings: Settings) -> DefaultEffectModel:
    c = settings.control
    return DefaultEffectModel(c.leeway_coeff, c.apparent_leeway_s_m)


def _load_base_model(settings: Settings) -> tuple[EffectModel, str | None]:
    path = settings.control.effect_model
    if path is None:
        return _default_model(settings), None
    from companiond.control.effect import load_effect_model

    try:
        return load_effect_model(path), None
    except EffectModelError as exc:
        # A bad model file must not ground the boat: fly the physical default, say so loudly.
        log.error("effect model %s refused (%s); flying the default model", path, exc)  # noqa: TRY400
        return _default_model(settings), str(exc)


def build_recorder(settings: Settings) -> Recorder | None:
    """The recorder of `[recorder]` (None when it is off), with the run's metadata."""
    c = settings.control
    r = settings.recorder
    if not r.enabled:
        return None
    return Recorder(
        r.dir,
        rotate_bytes=r.rotate_bytes,
        flush_interval_s=r.flush_interval_s,
        metadata={
            "rate_hz": c.rate_hz,
            "vehicle": settings.vehicle.connection,
            "sensors": [s.name for s in settings.sensors],
            # The corrections the estimate applied; the samples' readings are raw.
            "calibration": {k: v.model_dump() for k, v in settings.calibration.items()},
            # What `evaluate.audit_setpoints` checks every setpoint against.
            "fence": [list(v) for v in settings.mission.geofence] or None,
            "max_position_age_s": settings.failsafe.max_position_age_s,
        },
    )
