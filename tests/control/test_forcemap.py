"""Force maps: recovery of a known field, uncertainty, files, training from logs, the CLI."""

# X and D are the linear-algebra names; kept on purpose.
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

from companiond import geo
from companiond.boat.recorder import Recorder
from companiond.cli import main
from companiond.maps.forcefit import FieldData, ForceSampleBuilder, fit_forcemap, train_from_logs
from companiond.maps.forcemap import (
    FORMAT,
    ForceMap,
    ForceMapError,
    MapParams,
    load_forcemap,
    matern32,
    query_points,
)
from tests.support.forcemap import (
    MAP_ORIGIN,
    current_field,
    field_data,
    survey_samples,
    to_lat_lon,
    wind_field,
)

FAST = MapParams(hyper_subset=400, block_samples=100)


@pytest.fixture(scope="module")
def fitted() -> ForceMap:
    fmap, _ = fit_forcemap(field_data(3000, seed=1), params=FAST, origin=MAP_ORIGIN)
    return fmap


def test_the_kernel_is_scikit_learns_matern_three_halves() -> None:
    from sklearn.gaussian_process.kernels import Matern

    rng = np.random.default_rng(0)
    A, B = rng.uniform(0, 300, (20, 2)), rng.uniform(0, 300, (30, 2))
    D = np.hypot(A[:, None, 0] - B[None, :, 0], A[:, None, 1] - B[None, :, 1])
    np.testing.assert_allclose(matern32(D, 57.0), Matern(57.0, nu=1.5)(A, B), rtol=1e-12)


def test_the_map_recovers_a_known_field(fitted: ForceMap) -> None:
    rng = np.random.default_rng(5)
    n, e = rng.uniform(-130, 130, 500), rng.uniform(-130, 130, 500)
    q = fitted.predict(*to_lat_lon(n, e))
    assert q.inside.all()
    assert q.current is not None
    assert q.wind is not None
    cn, ce = current_field(n, e)
    wn, we = wind_field(n, e)
    # Samples carry 0.05 m/s of noise (current) and 0.5 m/s (wind); the field varies by
    # ±0.25 m/s and ±1 m/s: the map must do far better than the noise.
    assert np.sqrt(np.mean((q.current.north - cn) ** 2)) < 0.02
    assert np.sqrt(np.mean((q.current.east - ce) ** 2)) < 0.02
    assert np.sqrt(np.mean((q.wind.north - wn) ** 2)) < 0.2
    assert np.sqrt(np.mean((q.wind.east - we) ** 2)) < 0.2
    # And its stated uncertainty is of the size of its real error, not wildly off.
    err = np.abs(q.current.north - cn)
    assert 0.2 < float(np.mean(err) / np.mean(q.current.north_std)) < 5.0


def test_the_standard_deviation_grows_away_from_the_data(fitted: ForceMap) -> None:
    n = np.array([0.0, 200.0, 400.0, 2000.0])
    q = fitted.predict_ned(n, np.zeros(4))
    assert q.current is not None
    std = q.current.north_std
    assert q.inside.tolist() == [True, False, False, False]
    assert std[0] < std[1] < std[2] <= std[3] + 1e-9
    assert std[3] > 5 * std[0]
    # Far from every sample the map says only what the prior says: the data's mean.
    assert q.current.north[3] == pytest.approx(fitted.fields["current"].mean[0], abs=1e-3)


def test_held_out_error_is_reported_per_component() -> None:
    _, report = fit_forcemap(field_data(2000, seed=2), params=FAST)
    cur = report.fields["current"]
    for key in ("holdout_rmse_north_m_s", "holdout_rmse_east_m_s"):
        # Held-out samples carry 0.05 m/s of noise: the error cannot be much below it.
        assert 0.04 < cur[key] < 0.08


def test_maps_round_trip_through_files(fitted: ForceMap, tmp_path: Path) -> None:
    path = fitted.save(tmp_path / "map.skops")
    back = load_forcemap(path)
    pts = to_lat_lon(np.array([0.0, 50.0, 400.0]), np.array([0.0, -80.0, 0.0]))
    a, b = fitted.predict(*pts), back.predict(*pts)
    assert a.current is not None
    assert b.current is not None
    np.testing.assert_allclose(a.current.north, b.current.north, rtol=1e-12)
    np.testing.assert_allclose(a.current.east_std, b.current.east_std, rtol=1e-12)
    assert a.inside.tolist() == b.inside.tolist()
    assert back.origin == fitted.origin
    assert back.metadata["format"] == FORMAT
    assert back.describe()["fields"]["current"]["n_samples"] == 3000


class Sneaky:
    """Not on anybody's allow-list: loading it would run arbitrary code paths."""

    def __init__(self) -> None:
        self.payload = "rm -rf /"


def _payload(fitted: ForceMap, tmp_path: Path) -> dict[str, Any]:
    with zipfile.ZipFile(fitted.save(tmp_path / "good.skops")):
        pass
    loaded = sio.load(tmp_path / "good.skops")
    assert isinstance(loaded, dict)
    return loaded


def test_a_file_with_untrusted_types_is_refused(fitted: ForceMap, tmp_path: Path) -> None:
    payload = _payload(fitted, tmp_path)
    payload["extra"] = Sneaky()
    path = tmp_path / "evil.skops"
    sio.dump(payload, path)
    assert sio.get_untrusted_types(file=path)  # the premise: skops sees it as untrusted
    with pytest.raises(ForceMapError, match=r"untrusted types.*Sneaky"):
        load_forcemap(path)


def test_a_map_of_another_version_is_refused(fitted: ForceMap, tmp_path: Path) -> None:
    payload = _payload(fitted, tmp_path)
    payload["format"] = "companiond.forcemap/2"
    sio.dump(payload, tmp_path / "v2.skops")
    with pytest.raises(ForceMapError, match=r"format companiond.forcemap/2.*reads companiond"):
        load_forcemap(tmp_path / "v2.skops")


def test_files_that_are_not_maps_are_refused(fitted: ForceMap, tmp_path: Path) -> None:
    from companiond.control.effect import fit_effect_model

    X = np.random.default_rng(0).normal(size=(40, 5))
    model, _ = fit_effect_model(X, X[:, 2:4])
    model.save(tmp_path / "effect.skops")
    with pytest.raises(ForceMapError, match="not a companiond force map"):
        load_forcemap(tmp_path / "effect.skops")
    (tmp_path / "garbage.skops").write_bytes(b"not a zip at all")
    with pytest.raises(ForceMapError, match="not a readable skops file"):
        load_forcemap(tmp_path / "garbage.skops")
    with pytest.raises(ForceMapError, match="cannot read the map file"):
        load_forcemap(tmp_path / "missing.skops")
    payload = _payload(fitted, tmp_path)
    payload["arrays"]["current_weights"] = np.zeros((3, 2))
    sio.dump(payload, tmp_path / "shape.skops")
    with pytest.raises(ForceMapError, match=r"'current_weights' has shape \(3, 2\)"):
        load_forcemap(tmp_path / "shape.skops")
    payload = _payload(fitted, tmp_path)
    payload["arrays"]["wind_var_factor"][0, 0] = math.nan
    sio.dump(payload, tmp_path / "nan.skops")
    with pytest.raises(ForceMapError, match="non-finite"):
        load_forcemap(tmp_path / "nan.skops")
    payload = _payload(fitted, tmp_path)
    payload["metadata"] = json.dumps({"format": FORMAT})
    sio.dump(payload, tmp_path / "nometa.skops")
    with pytest.raises(ForceMapError, match="origin, extent or fields are missing"):
        load_forcemap(tmp_path / "nometa.skops")


def test_fitting_refuses_what_cannot_make_a_map() -> None:
    z = np.zeros(0)
    empty = FieldData(z, z, z, z, np.zeros(0, dtype=np.int64))
    with pytest.raises(ForceMapError, match="no field has enough usable samples"):
        fit_forcemap({"current": empty})
    few = field_data(10)
    with pytest.raises(ForceMapError, match=r"current: only 10 usable samples"):
        fit_forcemap(few, params=FAST)
    bad = field_data(200)
    bad["current"].north[3] = math.nan
    with pytest.raises(ForceMapError, match="current samples hold non-finite values"):
        fit_forcemap(bad, params=FAST)
    # A map with one field only is still a map; the other is absent, with the reason.
    one = field_data(300)
    del one["wind"]
    fmap, report = fit_forcemap(one, params=FAST)
    assert set(fmap.fields) == {"current"}
    assert report.fields["wind"] == {"absent": "no usable samples"}


def test_per_sample_forces_come_from_the_vector_triangles() -> None:
    b = ForceSampleBuilder()
    for s in survey_samples(mission_origin=MAP_ORIGIN, east_range=(0.0, 0.0)):
        b.add(s, run="a")
    cur, wind = b.build("current"), b.build("wind")
    assert cur.n > 50
    assert wind.n > 50
    n, e = MAP_ORIGIN.to_ned_many(cur.lat, cur.lon)
    cn, ce = current_field(n, e)
    # The instruments carry 0.03 m/s of noise: the triangle's answer is the field plus it.
    assert np.sqrt(np.mean((cur.north - cn) ** 2)) < 0.05
    assert np.sqrt(np.mean((cur.east - ce) ** 2)) < 0.05
    n, e = MAP_ORIGIN.to_ned_many(wind.lat, wind.lon)
    wn, we = wind_field(n, e)
    assert np.sqrt(np.mean((wind.north - wn) ** 2)) < 0.2
    assert np.sqrt(np.mean((wind.east - we) ** 2)) < 0.2
    # Each reading is used once: its later copies are repeats, not data.
    assert b.skipped["current"]["repeated_reading"] > 3 * cur.n


def test_a_vbw_hidden_behind_a_vhw_is_found_in_water_vbw() -> None:
    b = ForceSampleBuilder()
    for s in survey_samples(mission_origin=MAP_ORIGIN, east_range=(0.0, 0.0)):
        w = s["water"]
        if w is not None:
            s["water_vbw"] = w
            s["water"] = {**w, "transverse_m_s": None, "sentence": "VHW"}
        b.add(s, run="a")
    assert b.build("current").n > 50
    assert "along_hull_only" not in b.skipped["current"]
    # Without water_vbw, the same log has no current at all.
    only_vhw = ForceSampleBuilder()
    for s in survey_samples(mission_origin=MAP_ORIGIN, east_range=(0.0, 0.0)):
        if s["water"] is not None:
            s["water"] = {**s["water"], "transverse_m_s": None, "sentence": "VHW"}
        only_vhw.add(s, run="a")
    assert only_vhw.build("current").n == 0
    assert only_vhw.skipped["current"]["along_hull_only"] > 50


def test_unusable_samples_are_skipped_and_counted_by_reason() -> None:
    good = survey_samples(mission_origin=MAP_ORIGIN, east_range=(0.0, 0.0))
    b = ForceSampleBuilder()
    for s in good[:40]:
        b.add(s, run="a")
    bad: list[dict[str, Any]] = []
    t = good[40]["mono"]
    water: dict[str, Any] = good[40]["water"]
    wind: dict[str, Any] = good[40]["wind_app"]
    changes: list[dict[str, Any]] = [
        {"heading_rad": None},  # a NaN, written as null by the recorder
        {"position_age_s": 5.0},
        {"connected": False},
        {"lat": None},
        {"water": None, "wind_app": None},
        {"vn": 0.1, "ve": 0.0},
        {"water": {**water, "transverse_m_s": None}},
        {"wind_app": {**wind, "age_s": 2.0}},
        {"vn": 80.0},
    ]
    for i, change in enumerate(changes):
        bad.append({**good[40], "mono": t + 0.1 * i, **change})
    bad.append({**good[40], "mono": t + 10.0})  # a gap in the log
    for s in bad:
        b.add(s, run="a")
    cur = b.skipped["current"]
    assert cur["nan_or_missing_motion"] == 1
    assert cur["stale_motion"] == 2
    assert cur["no_position_or_time"] == 1
    assert cur["no_instrument_reading"] == 1
    assert cur["not_moving"] == 1
    assert cur["along_hull_only"] == 1
    assert cur["implausible_motion"] == 1
    assert cur["first_or_after_gap"] >= 2
    assert b.skipped["wind"]["stale_reading"] == 1


def test_outliers_are_removed_and_counted() -> None:
    b = ForceSampleBuilder()
    samples = survey_samples(mission_origin=MAP_ORIGIN, east_range=(0.0, 0.0))
    for i, s in enumerate(samples):
        if s["water"] is not None and s["water"]["age_s"] == 0.0 and i % 100 == 0:
            s["water"] = {**s["water"], "transverse_m_s": s["water"]["transverse_m_s"] + 3.0}
        b.add(s, run="a")
    cur = b.build("current")
    assert b.skipped["current"]["outlier"] >= 5
    n, e = MAP_ORIGIN.to_ned_many(cur.lat, cur.lon)
    assert np.max(np.abs(cur.east - current_field(n, e)[1])) < 0.5


def write_log(directory: Path, name: str, samples: list[dict[str, Any]]) -> None:
    rec = Recorder(directory, name=name)
    for s in samples:
        rec.write(s)
    rec.close_sync()


def test_logs_from_two_origins_train_one_map(tmp_path: Path) -> None:
    # Two days, two missions, two origins 300 m apart: the west half one day, the east the
    # next. Their n/e disagree; their latitudes and longitudes place them on one water.
    west = geo.Origin(*(float(v[0]) for v in to_lat_lon([0.0], [-300.0])))
    east = geo.Origin(*(float(v[0]) for v in to_lat_lon([200.0], [250.0])))
    write_log(
        tmp_path / "day1",
        "day1",
        survey_samples(mission_origin=west, east_range=(-100.0, -10.0), seed=1),
    )
    write_log(
        tmp_path / "day2",
        "day2",
        survey_samples(mission_origin=east, east_range=(10.0, 100.0), seed=2, mono0=5e4),
    )
    messages: list[str] = []
    out = tmp_path / "map.skops"
    fmap, report = train_from_logs(
        [tmp_path / "day1", tmp_path / "day2" / "day2-000.jsonl"],
        out,
        params=FAST,
        progress=messages.append,
    )
    assert any("[2/2]" in m for m in messages)
    assert any("current skipped:" in m and "turning" in m for m in messages)
    rng = np.random.default_rng(3)
    for lo_e, hi_e in ((-90.0, -20.0), (20.0, 90.0)):
        n, e = rng.uniform(-90, 90, 200), rng.uniform(lo_e, hi_e, 200)
        q = load_forcemap(out).predict(*to_lat_lon(n, e))
        assert q.inside.all()
        assert q.current is not None
        cn, ce = current_field(n, e)
        assert np.sqrt(np.mean((q.current.north - cn) ** 2)) < 0.03
        assert np.sqrt(np.mean((q.current.east - ce) ** 2)) < 0.03
    assert report.skipped["current"]["turning"] > 0
    assert fmap.metadata["n_samples"]["current"] > 500


def test_logs_with_no_usable_samples_are_a_clear_error(tmp_path: Path) -> None:
    samples = survey_samples(mission_origin=MAP_ORIGIN, east_range=(0.0, 0.0))[:50]
    write_log(tmp_path / "logs", "still", [{**s, "vn": 0.0, "ve": 0.0} for s in samples])
    with pytest.raises(ForceMapError, match=r"no usable samples in 1 log file\(s\):.*not_moving"):
        train_from_logs([tmp_path / "logs"], tmp_path / "m.skops")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ForceMapError, match="no log files"):
        train_from_logs([tmp_path / "empty"], tmp_path / "m.skops")


def test_query_points_follow_the_documented_shape(fitted: ForceMap) -> None:
    lat, lon = to_lat_lon(np.array([0.0, 3000.0]), np.array([0.0, 0.0]))
    out = query_points(fitted, [(float(lat[0]), float(lon[0])), (float(lat[1]), float(lon[1]))])
    assert [o["inside"] for o in out] == [True, False]
    assert set(out[0]) == {"lat", "lon", "inside", "wind", "current"}
    assert set(out[0]["current"]) == {"north_m_s", "east_m_s", "north_std_m_s", "east_std_m_s"}
    assert out[0]["current"]["north_m_s"] == pytest.approx(float(current_field(0, 0)[0]), abs=0.03)
    with pytest.raises(ForceMapError, match=r"point 0 \(95.0, 0.0\) is not a valid"):
        query_points(fitted, [(95.0, 0.0)])


def test_cli_train_query_and_plot(
    fitted: ForceMap, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    write_log(
        tmp_path / "logs",
        "survey",
        survey_samples(mission_origin=MAP_ORIGIN, east_range=(-50.0, 50.0)),
    )
    out = tmp_path / "cli.skops"
    assert main(["train", "forcemap", str(tmp_path / "logs"), "-o", str(out), "--json"]) == 0
    captured = capsys.readouterr()
    assert "[1/1]" in captured.err
    report = json.loads(captured.out)
    assert report["fields"]["current"]["holdout_rmse_north_m_s"] < 0.1
    lat, lon = to_lat_lon(np.array([0.0]), np.array([0.0]))
    point = f"{lat[0]:.7f},{lon[0]:.7f}"
    assert main(["query", "forcemap", str(out), "--json", point, "0.0,0.0"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["inside"] for r in rows] == [True, False]
    assert main(["query", "forcemap", str(out), point]) == 0
    assert "current" in capsys.readouterr().out
    plan = tmp_path / "plan.json"
    plan.write_text(
        json.dumps([[float(lat[0]), float(lon[0])], [float(lat[0]) + 0.0005, float(lon[0])]])
    )
    png = tmp_path / "map.png"
    assert main(["plot", "forcemap", str(out), "-o", str(png), "--plan", str(plan)]) == 0
    assert png.read_bytes()[:4] == b"\x89PNG"
    # Bad input: clear errors, exit code 2, no traceback.
    (tmp_path / "bad.skops").write_bytes(b"junk")
    assert main(["query", "forcemap", str(tmp_path / "bad.skops"), point]) == 2
    assert "not a readable skops file" in capsys.readouterr().err
    assert main(["query", "forcemap", str(out), "91,0"]) == 2
    assert "not a valid latitude/longitude" in capsys.readouterr().err
    assert main(["plot", "forcemap", str(tmp_path / "bad.skops"), "-o", str(png)]) == 2
    assert "not a readable skops file" in capsys.readouterr().err
    assert main(["train", "forcemap", str(tmp_path / "none"), "-o", str(out)]) == 2
    assert "none: cannot open the log" in capsys.readouterr().err
