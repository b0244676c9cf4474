"""`companiond evaluate --water --swath`: the share of the water the sensor swath swept."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from shapely.geometry import box

from companiond.analysis.evaluate import EvaluateError, Track, swept_coverage
from companiond.boat.recorder import Recorder
from companiond.cli import main
from tests.coverage.shapes import ORIGIN, to_lon_lat, write_geojson

WATER = box(0, 0, 100, 40)  # local (east, north) metres around ORIGIN


def _lanes(norths: list[float]) -> Track:
    tr = Track(mission="m")
    t = 0.0
    for leg, n in enumerate(norths):
        es = range(0, 101) if leg % 2 == 0 else range(100, -1, -1)
        for e in es:
            tr.add(t, n, float(e), leg=leg, a=(n, 0.0), b=(n, 100.0))
            t += 1.0
    return tr


def _write_log(directory: Path, track: Track) -> None:
    rec = Recorder(directory, name="log")
    rec.write({"type": "mission", "mission": track.mission, "origin": [ORIGIN.lat, ORIGIN.lon]})
    for t, n, e, leg in zip(track.t, track.n, track.e, track.leg, strict=True):
        a, b = track.legs[leg]
        rec.write(
            {"t": t, "n": n, "e": e, "leg": leg, "leg_a": a, "leg_b": b,
             "mission": track.mission, "mission_state": "running"}
        )  # fmt: skip
    rec.close_sync()


def test_four_lanes_sweep_the_pond_and_three_sweep_three_quarters() -> None:
    water = to_lon_lat(WATER)
    full, _ = swept_coverage([(_lanes([5, 15, 25, 35]), ORIGIN)], water, 10.0)
    assert full == pytest.approx(1.0, abs=1e-3)
    part, (each,) = swept_coverage([(_lanes([5, 15, 25]), ORIGIN)], water, 10.0)
    assert part == pytest.approx(0.75, abs=0.01)
    assert each == part
    # Two boats' tracks count together.
    both, shares = swept_coverage(
        [(_lanes([5, 15]), ORIGIN), (_lanes([25, 35]), ORIGIN)], water, 10.0
    )
    assert both == pytest.approx(1.0, abs=1e-3)
    assert shares == pytest.approx([0.5, 0.5], abs=0.01)
    with pytest.raises(EvaluateError, match="swath"):
        swept_coverage([(_lanes([5]), ORIGIN)], water, 0.0)


def test_evaluate_prints_the_swept_coverage_of_a_log(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _write_log(tmp_path / "log", _lanes([5, 15, 25]))
    water = write_geojson(tmp_path / "pond.geojson", WATER)
    argv = ["evaluate", str(tmp_path / "log"), "--water", str(water), "--swath", "10"]
    assert main(argv) == 0
    assert "swept coverage: 75" in capsys.readouterr().out
    assert main([*argv, "--json"]) == 0
    (doc,) = json.loads(capsys.readouterr().out)
    assert doc["swept_coverage"] == pytest.approx(0.75, abs=0.01)
    assert main(argv[:-2]) == 2
    assert "--swath" in capsys.readouterr().err
    assert main([*argv[:3], str(tmp_path / "nope.geojson"), "--swath", "10"]) == 2
    assert "cannot read" in capsys.readouterr().err
