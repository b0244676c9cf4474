"""The effect model: default physics, fitting recovers coefficients, skops files are guarded."""

# X and Y are the scikit-learn names for features and targets; kept on purpose.
# ruff: noqa: N806

from __future__ import annotations

import json
import math
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import skops.io as sio

from companiond.boat.recorder import Recorder
from companiond.cli import main
from companiond.control.effect import (
    FEATURES,
    DefaultEffectModel,
    EffectModelError,
    LinearEffectModel,
    fit_effect_model,
    load_effect_model,
    prior_coefficients,
)
from companiond.control.effecttraining import (
    train_from_logs,
    training_row,
    training_set_from_samples,
)
from companiond.control.forces import ForceEstimate

# drift = C @ [wind_n, wind_e, current_n, current_e, speed_cmd] + b
C_TRUE = np.array(
    [
        [0.035, -0.004, 0.98, 0.02, -0.05],
        [0.006, 0.028, -0.01, 1.03, 0.02],
    ]
)
B_TRUE = np.array([0.04, -0.03])


def force(
    wind: tuple[float, float] | None, current: tuple[float, float] | None, partial: bool = False
) -> ForceEstimate:
    return ForceEstimate(
        t=0.0,
        wind_n=None if wind is None else wind[0],
        wind_e=None if wind is None else wind[1],
        current_n=None if current is None else current[0],
        current_e=None if current is None else current[1],
        wind_valid=wind is not None,
        current_valid=current is not None,
        current_partial=partial,
        wind_sigma_m_s=None if wind is None else 0.1,
        current_sigma_m_s=None if current is None else 0.02,
        reason=None,
    )


def synthetic(n: int, seed: int = 0, noise: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    X = np.column_stack(
        [
            rng.normal(0, 5, n),
            rng.normal(0, 5, n),
            rng.normal(0, 0.4, n),
            rng.normal(0, 0.4, n),
            rng.uniform(1.0, 4.0, n),
        ]
    )
    Y = X @ C_TRUE.T + B_TRUE + rng.normal(0, noise, (n, 2))
    return X, Y


def test_default_model_is_current_plus_leeway_times_wind() -> None:
    m = DefaultEffectModel(leeway_coeff=0.03)
    assert m.predict(force((10.0, -5.0), (0.2, 0.4)), 3.0) == pytest.approx((0.5, 0.25))
    # Absent current: wind only; absent wind: current only; nothing: nothing.
    assert m.predict(force((10.0, -5.0), None), 3.0) == pytest.approx((0.3, -0.15))
    assert m.predict(force(None, (0.2, 0.4)), 3.0) == pytest.approx((0.2, 0.4))
    assert m.predict(force(None, None), 3.0) == (0.0, 0.0)
    assert m.describe() == {"name": "default", "leeway_coeff": 0.03, "apparent_leeway": 0.0025}
    with pytest.raises(ValueError, match="leeway"):
        DefaultEffectModel(leeway_coeff=math.nan)


def test_on_a_track_the_default_leeway_is_the_hulls_from_the_apparent_wind_across_it() -> None:
    m = DefaultEffectModel()
    cur = (0.2, -0.1)
    # A beam wind (air moving east at 10 m/s) on a northward track at 3 m/s: the air past the
    # hull is (-3, 10), |A| = 10.44, 10 of it across: 0.0025 × 10.44 × 10 = 0.261 m/s east.
    got = m.predict(force((0.0, 10.0), cur), 3.0, 0.0)
    assert got == pytest.approx((0.2, -0.1 + 0.0025 * math.hypot(3.0, 10.0) * 10.0))
    # The same wind on the reverse track drifts the boat the same way, as much.
    assert m.predict(force((0.0, 10.0), cur), 3.0, math.pi) == pytest.approx(got)
    # Straight astern or ahead: nothing across the hull, no leeway.
    assert m.predict(force((10.0, 0.0), cur), 3.0, 0.0) == pytest.approx(cur)
    # A quartering head wind drifts it more than a quartering following one as strong.
    head = m.predict(force((-7.0, 7.0), None), 3.0, 0.0)
    follow = m.predict(force((7.0, 7.0), None), 3.0, 0.0)
    assert head == pytest.approx((0.0, 0.0025 * math.hypot(10.0, 7.0) * 7.0))
    assert follow == pytest.approx((0.0, 0.0025 * math.hypot(4.0, 7.0) * 7.0))
    # No wind: the current alone; no direction (or a broken one): the linear first guess.
    assert m.predict(force(None, cur), 3.0, 0.0) == pytest.approx(cur)
    linear = (0.2 + 0.03 * -7.0, -0.1 + 0.03 * 7.0)
    assert m.predict(force((-7.0, 7.0), cur), 3.0) == pytest.approx(linear)
    assert m.predict(force((-7.0, 7.0), cur), 3.0, math.nan) == pytest.approx(linear)
    with pytest.raises(ValueError, match="apparent_leeway"):
        DefaultEffectModel(apparent_leeway=-0.01)


def test_fit_recovers_the_coefficients() -> None:
    X, Y = synthetic(600)
    model, report = fit_effect_model(X, Y)
    coef, intercept = model.coefficients
    np.testing.assert_allclose(coef, C_TRUE, atol=0.01)
    np.testing.assert_allclose(intercept, B_TRUE, atol=0.03)
    assert report.n_samples == 600
    assert report.n_splits == 5
    assert report.cv_r2 > 0.95
    assert report.cv_rmse_m_s == pytest.approx(0.02, rel=0.2)
    assert report.beats_default
    assert report.as_dict()["beats_default"] is True
    assert not report.grouped
    # And it predicts through the EffectModel interface.
    f = force((4.0, -2.0), (0.3, 0.1))
    x = np.array([4.0, -2.0, 0.3, 0.1, 3.0])
    assert model.predict(f, 3.0) == pytest.approx(tuple(C_TRUE @ x + B_TRUE), abs=0.02)


def test_a_force_that_never_varied_keeps_its_physical_coefficient() -> None:
    # One run in a steady current: the current columns are constant (plus instrument noise),
    # so the data cannot tell their coefficients from the intercept. Least squares makes
    # something up; the ridge towards the default keeps drift ≈ current.
    rng = np.random.default_rng(8)
    n = 400
    X = np.column_stack(
        [
            rng.normal(0, 5, n),
            rng.normal(0, 5, n),
            0.4 + rng.normal(0, 0.005, n),
            -0.2 + rng.normal(0, 0.005, n),
            np.full(n, 3.0),
        ]
    )
    Y = X @ C_TRUE.T + B_TRUE + rng.normal(0, 0.05, (n, 2))
    model, report = fit_effect_model(X, Y)
    coef, _ = model.coefficients
    assert coef[0, 2] == pytest.approx(1.0, abs=0.1)
    assert coef[1, 3] == pytest.approx(1.0, abs=0.1)
    # The wind, which did vary, is still learnt.
    assert coef[0, 0] == pytest.approx(C_TRUE[0, 0], abs=0.005)
    assert report.default_rmse_m_s > report.cv_rmse_m_s
    # In a different current the prediction stays physical: about current + wind leeway.
    pred = model.predict(force((0.0, 0.0), (-0.5, 0.5)), 3.0)
    assert pred == pytest.approx((-0.5, 0.5), abs=0.15)


def test_fit_reports_a_poor_fit_honestly() -> None:
    rng = np.random.default_rng(5)
    X = rng.normal(size=(200, 5))
    Y = rng.normal(size=(200, 2))  # no relation at all
    _, report = fit_effect_model(X, Y)
    assert report.cv_r2 < 0.05


def test_grouped_cross_validation_by_run() -> None:
    X, Y = synthetic(300)
    groups = np.repeat(np.arange(3), 100)
    _, report = fit_effect_model(X, Y, groups=groups)
    assert report.grouped
    assert report.n_splits == 3


def test_fit_refuses_bad_training_data() -> None:
    X, Y = synthetic(50)
    with pytest.raises(EffectModelError, match="at least"):
        fit_effect_model(X[:5], Y[:5])
    with pytest.raises(EffectModelError, match="n×5"):
        fit_effect_model(X[:, :4], Y)
    X[3, 2] = math.nan
    with pytest.raises(EffectModelError, match="non-finite"):
        fit_effect_model(X, Y)


def test_save_load_round_trip(tmp_path: Path) -> None:
    X, Y = synthetic(200)
    model, _ = fit_effect_model(X, Y, source="synthetic")
    path = model.save(tmp_path / "effect.skops")
    loaded = load_effect_model(path)
    np.testing.assert_allclose(loaded.predict_many(X[:20]), model.predict_many(X[:20]))
    assert loaded.metadata["features"] == list(FEATURES)
    assert loaded.metadata["data_sha256"] == model.metadata["data_sha256"]
    assert len(loaded.metadata["data_sha256"]) == 64
    assert loaded.metadata["sklearn_version"]
    assert loaded.metadata["companiond_version"]
    desc = loaded.describe()
    assert desc["name"] == "linear"
    assert desc["source"] == "synthetic"
    json.dumps(desc)


class Sneaky:
    """Not on anybody's allow-list: loading it would run arbitrary code paths."""

    def __init__(self) -> None:
        self.payload = "rm -rf /"


def test_a_file_with_an_untrusted_type_is_refused(tmp_path: Path) -> None:
    X, Y = synthetic(50)
    model, _ = fit_effect_model(X, Y)
    path = tmp_path / "evil.skops"
    sio.dump(
        {
            "format": "companiond.effect/1",
            "model": model.pipeline,
            "metadata": json.dumps(model.metadata),
            "extra": Sneaky(),
        },
        path,
    )
    assert sio.get_untrusted_types(file=path)  # the premise: skops sees it as untrusted
    with pytest.raises(EffectModelError, match=r"untrusted types.*Sneaky"):
        load_effect_model(path)


def save_with_metadata(tmp_path: Path, **changes: Any) -> Path:
    X, Y = synthetic(50)
    model, _ = fit_effect_model(X, Y)
    meta = {**model.metadata, **changes}
    return LinearEffectModel(model.pipeline, meta).save(tmp_path / "m.skops")


def test_a_file_with_wrong_feature_names_is_refused(tmp_path: Path) -> None:
    path = save_with_metadata(
        tmp_path, features=["wind_u", "wind_v", "current_n", "current_e", "speed_cmd"]
    )
    with pytest.raises(EffectModelError, match="feature names"):
        load_effect_model(path)


def test_a_file_with_missing_feature_names_is_refused(tmp_path: Path) -> None:
    path = save_with_metadata(tmp_path, features=None)
    with pytest.raises(EffectModelError, match="feature names"):
        load_effect_model(path)


def test_a_model_of_the_wrong_width_is_refused(tmp_path: Path) -> None:
    X, Y = synthetic(50)
    model, _ = fit_effect_model(X, Y)
    from sklearn.linear_model import LinearRegression
    from sklearn.pipeline import Pipeline

    pipe = Pipeline([("reg", LinearRegression().fit(X[:, :3], Y))])
    path = LinearEffectModel(pipe, model.metadata).save(tmp_path / "w.skops")
    with pytest.raises(EffectModelError, match="3 features"):
        load_effect_model(path)


def test_a_bare_estimator_file_is_refused(tmp_path: Path) -> None:
    X, Y = synthetic(50)
    model, _ = fit_effect_model(X, Y)
    path = tmp_path / "bare.skops"
    sio.dump(model.pipeline, path)
    with pytest.raises(EffectModelError, match="not a companiond effect model"):
        load_effect_model(path)


def test_corrupt_and_missing_files_are_refused(tmp_path: Path) -> None:
    garbage = tmp_path / "garbage.skops"
    garbage.write_bytes(b"\x00not a zip at all" * 10)
    with pytest.raises(EffectModelError, match="not a readable skops file"):
        load_effect_model(garbage)
    X, Y = synthetic(50)
    model, _ = fit_effect_model(X, Y)
    good = model.save(tmp_path / "good.skops")
    truncated = tmp_path / "truncated.skops"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(EffectModelError):
        load_effect_model(truncated)
    # A zip whose schema is not skops'.
    other = tmp_path / "other.skops"
    with zipfile.ZipFile(other, "w") as z:
        z.writestr("schema.json", "{}")
    with pytest.raises(EffectModelError):
        load_effect_model(other)
    with pytest.raises(EffectModelError, match="cannot read"):
        load_effect_model(tmp_path / "absent.skops")


def test_a_fit_that_lost_to_the_default_model_is_refused(tmp_path: Path) -> None:
    X, Y = synthetic(200)
    model, report = fit_effect_model(X, Y)
    assert report.beats_default  # the synthetic data are the default model's physics
    assert load_effect_model(model.save(tmp_path / "good.skops")).metadata["cv_rmse_m_s"] > 0
    # The same file as if its cross-validation had lost to the default model.
    model.metadata["cv_rmse_m_s"] = model.metadata["default_rmse_m_s"] + 0.01
    lost = model.save(tmp_path / "lost.skops")
    with pytest.raises(EffectModelError, match="does not beat the default model"):
        load_effect_model(lost)
    # A file that does not say (an older one) is not refused for it.
    del model.metadata["default_rmse_m_s"]
    load_effect_model(model.save(tmp_path / "older.skops"))
    # The daemon configured with the refused file flies the default model and says why.
    from companiond.boat.flight import Flight
    from companiond.config import load_settings

    settings = load_settings(
        None,
        control={"effect_model": str(lost)},
        mqtt={"enabled": False},
        recorder={"dir": str(tmp_path / "logs")},
    )
    info = Flight(settings).effect_model_info()
    assert info["name"] == "default"
    assert "does not beat the default model" in info["load_error"]


# -- training from recorder samples ------------------------------------------------------


def sample(
    *,
    vn: float = 3.0,
    ve: float = 0.5,
    heading: float = 0.0,
    speed: float | None = 3.0,
    mode: str = "OFFBOARD",
    f: ForceEstimate | None = None,
    mission: str = "m1",
    water_u: float | None = None,
    water_age: float = 0.2,
) -> dict[str, Any]:
    f = f if f is not None else force((2.0, 6.0), (0.0, 0.5))
    water = None
    if water_u is not None:
        water = {"longitudinal_m_s": water_u, "transverse_m_s": 0.0, "age_s": water_age}
    return {
        "water": water,
        "type": "sample",
        "t": 1.7e9,
        "mono": 10.0,
        "vn": vn,
        "ve": ve,
        "heading_rad": heading,
        "flight_mode": mode,
        "armed": True,
        "control_mode": "off",
        "force": f.as_dict(),
        "setpoint": None if speed is None else {"n": 1, "e": 2, "speed_m_s": speed},
        "leg": 0,
        "xte_m": 0.1,
        "mission": mission,
    }


def test_training_row_computes_the_displacement_rate() -> None:
    # Heading 30°, commanded 2.5 m/s, over the ground (2.4, 1.9):
    # drift = v_og - 2.5 (cos 30°, sin 30°) = (2.4 - 2.1651, 1.9 - 1.25) = (0.2349, 0.65).
    row = training_row(sample(vn=2.4, ve=1.9, heading=math.radians(30), speed=2.5))
    assert not isinstance(row, str)
    assert row.x == pytest.approx((2.0, 6.0, 0.0, 0.5, 2.5))
    assert row.drift_commanded == pytest.approx((0.2349, 0.65), abs=1e-4)
    assert row.drift_water is None
    # Against the water speed instead (2.2 m/s through the water along the hull):
    # (2.4 - 2.2 cos 30°, 1.9 - 2.2 sin 30°) = (0.4947, 0.8).
    row = training_row(sample(vn=2.4, ve=1.9, heading=math.radians(30), speed=2.5, water_u=2.2))
    assert not isinstance(row, str)
    assert row.drift_water == pytest.approx((0.4947, 0.8), abs=1e-4)
    # A stale water reading does not count.
    stale = training_row(sample(water_u=2.2, water_age=5.0))
    assert not isinstance(stale, str)
    assert stale.drift_water is None


def test_reference_auto_picks_water_when_the_log_has_it() -> None:
    with_water = [sample(water_u=2.8) for _ in range(10)]
    ts = training_set_from_samples(with_water)
    assert ts.reference == "water"
    assert ts.Y[0] == pytest.approx([3.0 - 2.8, 0.5])
    # Mostly without: commanded, for every row.
    mixed = [*with_water[:2], *(sample() for _ in range(8))]
    ts = training_set_from_samples(mixed)
    assert ts.reference == "commanded"
    assert ts.n_samples == 10
    # Forced to water: the rows without are skipped and counted.
    ts = training_set_from_samples(mixed, reference="water")
    assert ts.n_samples == 2
    assert ts.skipped == {"no_water_speed": 8}


def test_training_set_skips_unusable_samples_by_reason() -> None:
    samples = [
        sample(),
        sample(mode="HOLD"),
        sample(vn=0.1, ve=0.1),
        sample(speed=None),
        sample(f=force(None, (0.1, 0.1))),
        sample(f=force((1.0, 1.0), (0.1, 0.0), partial=True)),
        {**sample(), "force": None},
        {**sample(), "vn": None},
        sample(mission="m2"),
        # Heading east on a northbound leg: turning, not crabbing.
        {**sample(heading=math.pi / 2), "leg_a": [0.0, 0.0], "leg_b": [100.0, 0.0]},
        # A 20° crab on the same leg is fine.
        {**sample(heading=math.radians(20)), "leg_a": [0.0, 0.0], "leg_b": [100.0, 0.0]},
    ]
    ts = training_set_from_samples(samples)
    assert ts.reference == "commanded"
    assert ts.n_samples == 3
    assert ts.skipped == {
        "turning": 1,
        "not_offboard_or_mission": 1,
        "not_moving": 1,
        "no_commanded_speed": 1,
        "no_wind": 1,
        "no_full_current": 1,
        "no_force": 1,
        "no_velocity_or_heading": 1,
    }
    assert ts.groups.tolist() == [0, 1, 0]


def write_log(
    directory: Path,
    n: int,
    seed: int,
    mission: str,
    coef: np.ndarray = C_TRUE,
    intercept: np.ndarray = B_TRUE,
    noise: float = 0.01,
) -> None:
    rng = np.random.default_rng(seed)
    rec = Recorder(directory, name=f"run{seed}")
    for i in range(n):
        wn, we = rng.normal(0, 5, 2)
        cn, ce = rng.normal(0, 0.4, 2)
        speed = float(rng.uniform(1.5, 3.5))
        heading = float(rng.uniform(-math.pi, math.pi))
        x = np.array([wn, we, cn, ce, speed])
        dn, de = coef @ x + intercept + rng.normal(0, noise, 2)
        vn, ve = speed * math.cos(heading) + dn, speed * math.sin(heading) + de
        s = sample(
            vn=vn,
            ve=ve,
            heading=heading,
            speed=speed,
            f=force((wn, we), (cn, ce)),
            mission=mission,
        )
        s["mono"] = float(i)
        rec.write(s)
    rec.write(sample(mode="MANUAL"))  # skipped, and counted
    rec.close_sync()


def test_train_from_recorder_logs_recovers_the_model(tmp_path: Path) -> None:
    write_log(tmp_path / "logs", 150, 1, "a")
    write_log(tmp_path / "logs", 150, 2, "b")
    messages: list[str] = []
    out = tmp_path / "effect.skops"
    model, report, ts = train_from_logs([tmp_path / "logs"], out, progress=messages.append)
    assert ts.n_samples == 300
    assert ts.skipped == {"not_offboard_or_mission": 2}
    assert report.grouped
    assert report.cv_r2 > 0.95
    np.testing.assert_allclose(model.coefficients[0], C_TRUE, atol=0.01)
    assert any("[2/2]" in m and "150 samples kept" in m for m in messages)
    assert load_effect_model(out).metadata["n_samples"] == 300


def test_train_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    write_log(tmp_path / "logs", 120, 3, "a")
    out = tmp_path / "cli.skops"
    assert main(["train", "effect", str(tmp_path / "logs"), "-o", str(out)]) == 0
    captured = capsys.readouterr()
    assert "[1/1]" in captured.err
    assert "120 samples" in captured.out
    assert "R²" in captured.out
    assert load_effect_model(out).metadata["n_samples"] == 120
    # No usable samples: a clear error and exit code 2, no file.
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["train", "effect", str(empty), "-o", str(tmp_path / "none.skops")]) == 2
    assert "no log files" in capsys.readouterr().err
    assert not (tmp_path / "none.skops").exists()
    # An output nobody can write: a clear error, exit code 2.
    bad_out = tmp_path / "no-such-dir" / "m.skops"
    assert main(["train", "effect", str(tmp_path / "logs"), "-o", str(bad_out)]) == 2
    assert "cannot write the model file" in capsys.readouterr().err


def test_train_cli_warns_when_the_fit_does_not_beat_the_default(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Logs whose drift IS the default model, plus noise: nothing to learn beyond it.
    prior = prior_coefficients(0.03)
    write_log(tmp_path / "logs", 60, 4, "a", coef=prior, intercept=np.zeros(2), noise=0.3)
    out = tmp_path / "m.skops"
    assert main(["train", "effect", str(tmp_path / "logs"), "-o", str(out)]) == 0
    assert "does not beat the default model" in capsys.readouterr().err


def test_training_keeps_only_control_off_samples() -> None:
    samples = [
        sample(),
        {**sample(), "control_mode": "shadow"},  # PX4 flies its own mission: uncorrected
        {**sample(), "control_mode": "reactive"},
        {**sample(), "control_mode": "predictive"},
        {k: v for k, v in sample().items() if k != "control_mode"},  # cannot be told apart
    ]
    ts = training_set_from_samples(samples)
    assert ts.n_samples == 2
    assert ts.skipped == {"not_control_off": 3}
