"""The calibration least squares on synthetic runs with known instrument errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from companiond.maps.calibrate import (
    IDENTITY,
    CalibrationError,
    Fit,
    calibrate,
    read_observations,
    toml_snippet,
)
from companiond.sim.instrument_faults import InstrumentFaults
from tests.calibration.synthetic import Leg, samples, star, write_log

# The stated tolerances: what the fit must recover, from 8 × 40 s legs of 2 Hz readings.
SCALE_TOL = 0.01
OFFSET_TOL_M_S = 0.02
ANGLE_TOL_DEG = 0.5
FACTOR_TOL = 0.01

FAULTS = InstrumentFaults(
    wheel_long_scale=1.15,
    wheel_long_offset_m_s=0.1,
    wheel_trans_scale=0.7,
    wheel_trans_offset_m_s=-0.08,
    wind_angle_offset_deg=8.0,
    wind_speed_factor=1.1,
)


def _values(fits: list[Fit]) -> dict[str, tuple[float, float | None, bool]]:
    return {e.name: (e.value, e.sigma, e.held) for f in fits for e in f.estimates}


def _fit(tmp_path: Path, legs: list[Leg], faults: InstrumentFaults, **kw: object) -> list[Fit]:
    log = write_log(tmp_path / "cal-000.jsonl", samples(legs, faults, **kw))  # type: ignore[arg-type]
    return calibrate(read_observations([log]))


def test_recovers_every_correction_with_speed_and_leeway_diversity(tmp_path: Path) -> None:
    fits = _fit(tmp_path, star(speeds=(1.5, 3.0), leeway=0.6), FAULTS)
    got = _values(fits)
    # The corrections undo the faults: true = (raw − offset) / scale.
    expect = {
        "water_longitudinal_scale": (1 / 1.15, SCALE_TOL),
        "water_longitudinal_offset_m_s": (-0.1 / 1.15, OFFSET_TOL_M_S),
        "water_transverse_scale": (1 / 0.7, 3 * SCALE_TOL),
        "water_transverse_offset_m_s": (0.08 / 0.7, OFFSET_TOL_M_S),
        "wind_angle_offset_deg": (-8.0, ANGLE_TOL_DEG),
        "wind_speed_factor": (1 / 1.1, FACTOR_TOL),
    }
    for name, (value, tol) in expect.items():
        v, sigma, held = got[name]
        assert not held, name
        assert v == pytest.approx(value, abs=tol), name
        assert sigma is not None
        assert 0 < sigma < tol, name  # the 1σ says the fit is at least this good
    # The nuisances: the current and the true wind, found beside the corrections.
    water = next(f for f in fits if f.instrument == "water")
    cn, ce = water.nuisance[0]
    assert (cn, ce) == pytest.approx((-0.354, -0.354), abs=0.02)
    wind = next(f for f in fits if f.instrument == "wind")
    assert wind.nuisance[0] == pytest.approx((-4.95, -4.95), abs=0.15)


def test_one_speed_holds_the_offset_and_says_so(tmp_path: Path) -> None:
    faults = InstrumentFaults(wheel_long_scale=1.15, wheel_trans_scale=0.8)
    got = _values(_fit(tmp_path, star(), faults))
    v, sigma, held = got["water_longitudinal_offset_m_s"]
    assert held
    assert v == 0.0
    assert sigma is None
    # ... and the scale alone is found (the offset was zero), within the tolerance.
    assert got["water_longitudinal_scale"][0] == pytest.approx(1 / 1.15, abs=SCALE_TOL)
    # No leeway: nothing varies across the hull, the transverse scale is not observable.
    assert got["water_transverse_scale"][2]
    assert got["water_transverse_offset_m_s"][0] == pytest.approx(0.0, abs=OFFSET_TOL_M_S)


def test_perfect_instruments_give_identity(tmp_path: Path) -> None:
    got = _values(_fit(tmp_path, star(speeds=(1.5, 3.0)), InstrumentFaults()))
    assert got["water_longitudinal_scale"][0] == pytest.approx(1.0, abs=SCALE_TOL)
    assert got["wind_angle_offset_deg"][0] == pytest.approx(0.0, abs=ANGLE_TOL_DEG)
    assert got["wind_speed_factor"][0] == pytest.approx(1.0, abs=FACTOR_TOL)


def test_snippet_is_valid_toml_and_config(tmp_path: Path) -> None:
    import tomllib

    from companiond.config import load_settings

    text = toml_snippet(_fit(tmp_path, star(speeds=(1.5, 3.0), leeway=0.6), FAULTS))
    data = tomllib.loads(text)
    assert set(data["calibration"]) == {"wheel", "vane"}
    settings = load_settings(
        None,
        sensors=[{"name": "wheel", "port": "/dev/null"}, {"name": "vane", "port": "/dev/null"}],
        calibration=data["calibration"],
    )
    assert settings.calibration["vane"].wind_angle_offset_deg == pytest.approx(-8.0, abs=0.5)


def test_one_heading_is_refused_for_heading_diversity(tmp_path: Path) -> None:
    legs = [Leg(90.0, 3.0, duration_s=200.0), Leg(100.0, 3.0, duration_s=200.0)]
    with pytest.raises(CalibrationError, match="too little heading diversity") as err:
        _fit(tmp_path, legs, FAULTS)
    assert "90° 799" in str(err.value)  # one skipped at the 10° turn


def test_control_on_is_refused_with_the_line(tmp_path: Path) -> None:
    recs = samples(star(), FAULTS)
    recs[5]["control_mode"] = "reactive"
    log = write_log(tmp_path / "cal-000.jsonl", recs)
    with pytest.raises(CalibrationError, match=r"cal-000\.jsonl:7: control_mode 'reactive'"):
        read_observations([log])


def test_garbled_line_is_refused_with_the_line(tmp_path: Path) -> None:
    log = write_log(tmp_path / "cal-000.jsonl", samples(star(), FAULTS))
    lines = log.read_text().splitlines()
    lines[3] = lines[3][:40]
    log.write_text("\n".join(lines) + "\n")
    with pytest.raises(CalibrationError, match=r"cal-000\.jsonl:4: not a JSON record"):
        read_observations([log])


def test_wrong_type_is_refused_with_the_line(tmp_path: Path) -> None:
    recs = samples(star(), FAULTS)
    recs[2]["vn"] = "fast"
    log = write_log(tmp_path / "cal-000.jsonl", recs)
    with pytest.raises(CalibrationError, match=r"cal-000\.jsonl:4: vn = 'fast' is not a number"):
        read_observations([log])


def test_empty_log_is_refused(tmp_path: Path) -> None:
    log = tmp_path / "cal-000.jsonl"
    log.write_text("")
    with pytest.raises(CalibrationError, match="no records"):
        read_observations([log])
    write_log(log, [])
    with pytest.raises(CalibrationError, match="no samples"):
        read_observations([log])


def test_a_veering_gusting_wind_still_shows_the_vane_offset(tmp_path: Path) -> None:
    # The sim's paper weather over a 320 s star: veer 8° over 30 s, gusts 15 % over 8 s.
    # One true wind per run (least squares, until session 6) found the 8° offset with a 1σ
    # of 2.5-4.7° and an RMS error of 4.4° over these seeds, held (1σ > 5°) on one; the true
    # wind as a random walk under a Kalman filter: 1σ 2.2-2.4°, RMS error 2.6°. An estimate
    # within 2σ of none is held (MIN_SIGNIFICANCE), as the factor (truth 1) mostly is.
    faults = InstrumentFaults(wind_angle_offset_deg=8.0, wheel_long_scale=1.15)
    errors, shown = [], 0
    for seed in range(8):
        fits = _fit(tmp_path, star(), faults, seed=seed, gust_rel=0.15, veer_deg=8.0)
        est = {e.name: e for f in fits for e in f.estimates}
        for name, truth in (("wind_angle_offset_deg", -8.0), ("wind_speed_factor", 1.0)):
            e = est[name]
            value, sigma = e.found if e.held and e.found else (e.value, e.sigma)
            assert sigma is not None
            assert abs(value - truth) < 3.0 * sigma, (seed, name, value, sigma)
            if e.held:
                assert e.value == IDENTITY[name]
                assert e.why is not None
                assert "not distinguishable from none" in e.why
        angle = est["wind_angle_offset_deg"]
        value, sigma = angle.found or (angle.value, angle.sigma or 0.0)
        assert sigma < 2.5
        errors.append(value + 8.0)
        shown += not angle.held
        wind = next(f for f in fits if f.instrument == "wind")
        assert wind.walk_m_s is not None
        assert wind.walk_m_s > 0.05  # the wind was seen to wander
    assert (sum(e * e for e in errors) / len(errors)) ** 0.5 < 3.0
    assert shown >= 6


def test_a_steady_wind_picks_the_smallest_walk(tmp_path: Path) -> None:
    fits = _fit(tmp_path, star(), InstrumentFaults(wind_angle_offset_deg=8.0))
    wind = next(f for f in fits if f.instrument == "wind")
    assert wind.walk_m_s is not None
    assert wind.walk_m_s <= 0.05
    assert _values(fits)["wind_angle_offset_deg"][0] == pytest.approx(-8.0, abs=ANGLE_TOL_DEG)
