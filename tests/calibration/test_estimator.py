"""Corrections on the way into the force estimator, and the true-wind reference, by hand."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from companiond.boat.flight import Flight
from companiond.config import CalibrationConfig, ConfigError, load_settings
from companiond.control.forces import ForceEstimator, ForceParams
from companiond.sensors.calibration import correct_water, correct_wind, corrected
from companiond.sensors.readings import WaterSpeed, Wind

# A boat heading 060° through the water at 3 m/s forward, 0.4 m/s to starboard; the water
# sets 0.5 m/s to the south. Written out without geo's helpers, so they are checked too.
PSI = math.radians(60.0)
FWD, STBD = 3.0, 0.4
CUR = (-0.5, 0.0)
WATER_N = FWD * math.cos(PSI) - STBD * math.sin(PSI)
WATER_E = FWD * math.sin(PSI) + STBD * math.cos(PSI)
VOG = (WATER_N + CUR[0], WATER_E + CUR[1])
AIR = (-3.0, -6.0)  # over ground: air moving to the south-west


def _bow_relative(n: float, e: float) -> tuple[float, float]:
    """Where a motion (n, e) comes FROM, clockwise from the bow, and its speed."""
    return (math.atan2(-e, -n) - PSI) % (2 * math.pi), math.hypot(n, e)


def _feed(est: ForceEstimator, readings: list[Wind | WaterSpeed]) -> None:
    for r in readings:
        if isinstance(r, Wind):
            est.update_wind(r, *VOG, PSI)
        else:
            est.update_water(r, *VOG, PSI)


def test_true_wind_over_water_at_a_heading_with_leeway_is_referred_to_the_ground() -> None:
    # What a wheel-based instrument reports: the air relative to the water.
    angle, speed = _bow_relative(AIR[0] - CUR[0], AIR[1] - CUR[1])
    est = ForceEstimator(ForceParams(true_wind_reference="water"))
    for t in (0.0, 0.5, 1.0):
        _feed(est, [WaterSpeed(FWD, STBD, t, "p"), Wind(angle, speed, "T", t, "p")])
    f = est.estimate(1.0)
    assert f.wind_source == "true over water"
    assert (f.wind_n, f.wind_e) == pytest.approx(AIR, abs=1e-9)


def test_true_wind_over_ground_at_a_heading_is_taken_as_the_air_motion() -> None:
    angle, speed = _bow_relative(*AIR)
    est = ForceEstimator(ForceParams(true_wind_reference="ground"))
    for t in (0.0, 0.5, 1.0):
        _feed(est, [Wind(angle, speed, "T", t, "p")])
    f = est.estimate(1.0)
    assert f.wind_source == "true over ground"
    assert (f.wind_n, f.wind_e) == pytest.approx(AIR, abs=1e-9)
    # The same reading taken as over the water would be wrong by the current: the switch matters.
    wrong = ForceEstimator(ForceParams(true_wind_reference="water"))
    for t in (0.0, 0.5, 1.0):
        _feed(wrong, [WaterSpeed(FWD, STBD, t, "p"), Wind(angle, speed, "T", t, "p")])
    g = wrong.estimate(1.0)
    assert (g.wind_n, g.wind_e) == pytest.approx((AIR[0] + CUR[0], AIR[1] + CUR[1]), abs=1e-9)


def test_flight_passes_the_reference_and_the_calibration_to_the_estimator(tmp_path: Path) -> None:
    settings = load_settings(
        None,
        sensors=[{"name": "vane", "port": "/dev/null"}],
        control={"true_wind_reference": "ground"},
        calibration={"vane": {"wind_angle_offset_deg": -8.0}},
        recorder={"dir": str(tmp_path)},
        mqtt={"enabled": False},
    )
    flight = Flight(settings)  # builds; nothing connects until it is entered
    est = flight.reactive.estimator
    assert est.params.true_wind_reference == "ground"
    assert est.calibration["vane"].wind_angle_offset_deg == -8.0


# -- the corrections ---------------------------------------------------------------------


def test_miscalibrated_instruments_are_corrected_before_the_vector_triangles() -> None:
    # Wheels 15% high with a +0.1 m/s transverse offset; an anemometer 8° clockwise, 10% high.
    raw_water = WaterSpeed(1.15 * FWD, 1.15 * STBD + 0.1, 0.0, "wheel")
    angle, speed = _bow_relative(AIR[0] - VOG[0], AIR[1] - VOG[1])
    raw_wind = Wind(angle + math.radians(8.0), 1.1 * speed, "R", 0.0, "vane")
    cal = {
        "wheel": CalibrationConfig(
            water_longitudinal_scale=1 / 1.15,
            water_transverse_scale=1 / 1.15,
            water_transverse_offset_m_s=-0.1 / 1.15,
        ),
        "vane": CalibrationConfig(wind_angle_offset_deg=-8.0, wind_speed_factor=1 / 1.1),
    }
    for calibration, close in ((cal, True), ({}, False)):
        est = ForceEstimator(calibration=calibration)
        for t in (0.0, 0.5, 1.0):
            _feed(
                est,
                [
                    WaterSpeed(raw_water.longitudinal_m_s, raw_water.transverse_m_s, t, "wheel"),
                    Wind(raw_wind.angle_rad, raw_wind.speed_m_s, "R", t, "vane"),
                ],
            )
        f = est.estimate(1.0)
        assert f.current_n is not None
        assert f.wind_n is not None
        cur_err = math.hypot(f.current_n - CUR[0], (f.current_e or 0) - CUR[1])
        wind_err = math.hypot(f.wind_n - AIR[0], (f.wind_e or 0) - AIR[1])
        if close:
            assert cur_err < 1e-9
            assert wind_err < 1e-9
        else:
            assert cur_err > 0.4
            assert wind_err > 0.5


def test_vhw_gets_the_longitudinal_correction_only_and_true_wind_none() -> None:
    cal = CalibrationConfig(
        water_longitudinal_scale=0.5,
        water_longitudinal_offset_m_s=0.1,
        water_transverse_scale=2.0,
        wind_angle_offset_deg=10.0,
        wind_speed_factor=2.0,
    )
    vhw = correct_water(WaterSpeed(2.0, None, 0.0, "p", "VHW"), cal)
    assert vhw.longitudinal_m_s == pytest.approx(1.1)
    assert vhw.transverse_m_s is None
    vbw = correct_water(WaterSpeed(2.0, 0.3, 0.0, "p", "VBW"), cal)
    assert vbw.transverse_m_s == pytest.approx(0.6)
    true = Wind(1.0, 5.0, "T", 0.0, "p")
    assert correct_wind(true, cal) is true
    app = correct_wind(Wind(math.radians(355.0), 5.0, "R", 0.0, "p"), cal)
    assert math.degrees(app.angle_rad) == pytest.approx(5.0)
    assert app.speed_m_s == pytest.approx(10.0)
    # Another port's readings are left alone.
    other = WaterSpeed(2.0, 0.3, 0.0, "elsewhere")
    assert corrected(other, {"p": cal}) is other


# -- config validation -------------------------------------------------------------------


def _load(tmp_path: Path, text: str) -> None:
    path = tmp_path / "c.toml"
    path.write_text('[[sensors]]\nname = "vane"\nport = "/dev/null"\n' + text)
    load_settings(path)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[calibration.vane]\nwind_speed_factor = 0\n", "calibration.vane.wind_speed_factor"),
        ("[calibration.vane]\nwind_angle_offset_deg = 200\n", "calibration.vane.wind_angle_"),
        ("[calibration.vane]\nwater_longitudinal_scale = nan\n", "water_longitudinal_scale"),
        ("[calibration.vane]\nwind_offset = 1\n", "calibration.vane.wind_offset: unknown key"),
        ("[calibration.wheel]\nwind_speed_factor = 1\n", "calibration.wheel: no [[sensors]]"),
        ("[calibration.vane]\nwater_transverse_scale = 'x'\n", "calibration.vane.water_trans"),
    ],
)
def test_bad_calibration_config_names_the_key(tmp_path: Path, text: str, message: str) -> None:
    with pytest.raises(ConfigError) as err:
        _load(tmp_path, text)
    assert message in str(err.value)


def test_shipped_example_config_parses_with_its_calibration_section() -> None:
    root = Path(__file__).resolve().parents[2]
    settings = load_settings(root / "systemd" / "companiond.toml")
    assert set(settings.calibration) <= {s.name for s in settings.sensors}
    assert all(c == CalibrationConfig() for c in settings.calibration.values())
