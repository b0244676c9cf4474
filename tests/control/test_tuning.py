"""The autopilot constants guidance shares with PX4: vehicle first, config as fallback."""

from __future__ import annotations

import logging
import math

import pytest

from companiond.config import AutopilotConfig
from companiond.control.tuning import PX4_PARAMS, resolve_tuning


def test_the_vehicle_values_fly_and_a_mismatch_is_reported(
    caplog: pytest.LogCaptureFixture,
) -> None:
    cfg = AutopilotConfig(decel_m_s2=0.4, yaw_rate_max_deg_s=28.65)
    with caplog.at_level(logging.WARNING):
        t = resolve_tuning(cfg, 3.0, {"RO_DECEL_LIM": 0.8, "RO_YAW_RATE_LIM": 28.0})
    assert t.decel_m_s2 == 0.8
    assert t.turn_radius_m == pytest.approx(3.0 / math.radians(28.0))
    assert t.yaw_rate_rad_s == pytest.approx(math.radians(28.0))  # the corners' turn speed
    assert t.sources["decel_m_s2"] == "vehicle RO_DECEL_LIM"
    # 0.8 vs 0.4 is a mismatch; 28.0 vs 28.65 is within the 10 % tolerance.
    assert len(t.mismatches) == 1
    assert "RO_DECEL_LIM is 0.8" in t.mismatches[0]
    assert "RO_DECEL_LIM is 0.8" in caplog.text
    assert t.error is None
    assert t.as_dict()["mismatches"] == list(t.mismatches)


def test_the_config_flies_when_the_vehicle_does_not_answer() -> None:
    cfg = AutopilotConfig()
    silent = "the vehicle did not answer within 5 s"
    t = resolve_tuning(cfg, 3.0, {}, dict.fromkeys(PX4_PARAMS, silent))
    assert t.decel_m_s2 == cfg.decel_m_s2
    assert t.turn_radius_m == pytest.approx(3.0 / math.radians(cfg.yaw_rate_max_deg_s))
    assert t.yaw_rate_rad_s == pytest.approx(math.radians(cfg.yaw_rate_max_deg_s))
    assert t.sources["decel_m_s2"] == f"config (RO_DECEL_LIM: {silent})"
    assert t.mismatches == ()
    assert t.error is not None
    assert silent in t.error
    # Not read at all (before connecting, or switched off): the config, said so.
    t = resolve_tuning(cfg, 3.0)
    assert t.sources["turn_radius_m"] == "config (parameters not read)"
    assert t.turn_radius_m == pytest.approx(6.0, abs=0.01)  # the value guidance was tuned with


def test_px4s_no_limit_leaves_the_config() -> None:
    t = resolve_tuning(AutopilotConfig(), 3.0, {"RO_DECEL_LIM": -1.0, "RO_YAW_RATE_LIM": 0.0})
    assert t.decel_m_s2 == 0.4
    assert "not set on the vehicle" in t.sources["decel_m_s2"]
    assert t.mismatches == ()


def test_a_bad_cruise_speed_is_refused() -> None:
    with pytest.raises(ValueError, match="cruise speed"):
        resolve_tuning(AutopilotConfig(), 0.0)
