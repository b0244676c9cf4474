"""`companiond plan …`: files written, figures printed, bad input refused with a clear line."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from shapely.geometry import LineString, Polygon, box

from companiond.cli import main
from companiond.coverage.calibration import calibration_route, relative_headings
from companiond.coverage.geometry import CoverageError
from companiond.messages import plan_waypoints
from tests.coverage.shapes import islands, meander, write_geojson


def test_plan_lake_writes_a_plan_and_prints_its_figures(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    water = write_geojson(tmp_path / "pond.geojson", islands())
    out = tmp_path / "pond.plan"
    code = main(
        ["plan", "lake", str(water), "--spacing", "10", "--margin", "3", "--angle", "auto",
         "--turn-radius", "4", "--start", "34.05,-81.21", "-o", str(out),
         "--plot", str(tmp_path / "pond.png")]
    )  # fmt: skip
    printed = capsys.readouterr()
    assert code == 0, printed.err
    assert "coverage" in printed.out
    assert "bound" in printed.out
    assert "turns" in printed.out
    assert "angle search" in printed.err  # progress
    doc = json.loads(out.read_text())
    waypoints, _ = plan_waypoints(doc)
    assert len(waypoints) > 20
    assert doc["mission"]["plannedHomePosition"][:2] == pytest.approx([34.05, -81.21])
    assert (tmp_path / "pond.png").stat().st_size > 10_000


def test_plan_lake_json_output_and_three_boats(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    water = write_geojson(tmp_path / "pond.geojson", islands(), feature=False)
    code = main(
        ["plan", "lake", str(water), "--spacing", "10", "--boats", "3", "--split", "path",
         "--speed", "2", "-o", str(tmp_path / "pond.json"), "--json"]
    )  # fmt: skip
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert len(summary["boats"]) == 3
    assert summary["longest_m"] >= summary["shortest_m"]
    assert summary["coverage"] >= 0.995
    assert all((tmp_path / f"pond-{k}.json").exists() for k in (1, 2, 3))


def test_plan_river_writes_geojson(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    poly, line = meander()
    water = write_geojson(tmp_path / "river.geojson", poly)
    centre = write_geojson(tmp_path / "centre.geojson", line)
    out = tmp_path / "river.geojson.out.geojson"
    code = main(
        ["plan", "river", str(water), "--centreline", str(centre), "--pattern", "T",
         "--spacing", "10", "--margin", "2", "--current-to", "90", "--current", "0.4",
         "-o", str(out)]
    )  # fmt: skip
    printed = capsys.readouterr()
    assert code == 0, printed.err
    assert "river T" in printed.out
    assert "in the current" in printed.out
    assert json.loads(out.read_text())["features"][0]["properties"]["boat"] == 1


def test_plan_river_with_a_turn_radius_reports_the_route_flown(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    poly, line = meander()
    water = write_geojson(tmp_path / "river.geojson", poly)
    centre = write_geojson(tmp_path / "centre.geojson", line)
    out = tmp_path / "r.json"
    args = ["plan", "river", str(water), "--centreline", str(centre), "--pattern", "T",
            "--spacing", "10", "--margin", "2", "--json", "-o", str(out)]  # fmt: skip
    assert main(args) == 0
    plain = json.loads(capsys.readouterr().out)
    assert "flown_off_margin_m" not in plain  # no turn radius: not flown, as before
    # T transects end at the banks in corners no boat of R 4 m flies inside a 2 m margin.
    assert main([*args, "--turn-radius", "4"]) == 0
    flown = json.loads(capsys.readouterr().out)
    assert flown["overshoot_m"] == pytest.approx(4.5)  # 3 m/s x 1.5 s, as plan lake's
    assert flown["flown_off_margin_m"] > 1.0
    assert any("strays" in n for n in flown["notes"])
    assert flown["total_m"] == plain["total_m"]  # the route is the same, only flown
    assert main([*args, "--turn-radius", "4", "--overshoot", "-1"]) == 2
    assert "overshoot" in capsys.readouterr().err


def test_plan_calibration_flies_legs_at_45_degree_steps(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "cal.plan"
    code = main(
        ["plan", "calibration", "--at", "34.05,-81.21", "--leg", "100", "--force-from", "30",
         "-o", str(out), "--json"]
    )  # fmt: skip
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["leg_headings_deg"] == [(30 + h) % 360 for h in relative_headings()]
    waypoints, _ = plan_waypoints(json.loads(out.read_text()))
    assert len(waypoints) == 12  # 4 lines out and back, 3 hops between them


def test_the_calibration_star_legs_are_straight_full_length_and_45_degrees_apart() -> None:
    route, headings = calibration_route(80.0, 350.0)
    legs = [p for p in route.pieces if p.kind == "lane"]
    assert len(legs) == 8
    for leg, heading in zip(legs, headings, strict=True):
        (x0, y0), (x1, y1) = leg.xy
        assert math.hypot(x1 - x0, y1 - y0) == pytest.approx(80.0)
        assert math.degrees(math.atan2(x1 - x0, y1 - y0)) % 360 == pytest.approx(heading)
    assert sorted(h % 360 for h in headings) == sorted((350 + 45 * k) % 360 for k in range(8))
    with pytest.raises(CoverageError, match="leg length"):
        calibration_route(0.0, 0.0)


BOWTIE = [[-81.2, 34.0], [-81.1, 34.1], [-81.2, 34.1], [-81.1, 34.0], [-81.2, 34.0]]
UTM = [[500000, 3700000], [500100, 3700000], [500100, 3700100], [500000, 3700000]]


@pytest.mark.parametrize(
    ("doc", "extra", "message"),
    [
        ({"type": "Polygon", "coordinates": [BOWTIE]}, [], "Self-intersection"),
        ({"type": "Polygon", "coordinates": [UTM]}, [], "not lon/lat"),
        ({"type": "Polygon", "coordinates": []}, [], "empty"),
        ({"type": "FeatureCollection", "features": []}, [], "no Polygon"),
        ({"type": "Point", "coordinates": [-81.2, 34.0]}, [], "no Polygon"),
        (None, ["--spacing", "0"], "spacing"),
        (None, ["--spacing", "-3"], "spacing"),
        (None, ["--margin", "200"], "too narrow"),
        (None, ["--speed", "0"], "speed"),
        (None, ["--boats", "0"], "boats"),
    ],
)  # fmt: skip
def test_bad_input_is_refused_with_what_and_where(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    doc: dict[str, object] | None,
    extra: list[str],
    message: str,
) -> None:
    path = tmp_path / "water.geojson"
    if doc is None:
        write_geojson(path, islands())
    else:
        path.write_text(json.dumps(doc))
    argv = ["plan", "lake", str(path), "--spacing", "10", *extra, "-o", str(tmp_path / "o.plan")]
    if "--spacing" in extra:
        argv = ["plan", "lake", str(path), *extra, "-o", str(tmp_path / "o.plan")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("plan: ")
    assert message in err
    assert "Traceback" not in err


def test_unreadable_inputs_and_separate_waters_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert (
        main(["plan", "lake", str(tmp_path / "nope.geojson"), "--spacing", "5", "-o", "x.plan"])
        == 2
    )
    assert "cannot read" in capsys.readouterr().err
    (tmp_path / "bad.geojson").write_text("{not json")
    assert (
        main(["plan", "lake", str(tmp_path / "bad.geojson"), "--spacing", "5", "-o", "x.plan"]) == 2
    )
    assert "not JSON" in capsys.readouterr().err
    two = write_geojson(tmp_path / "two.geojson", box(0, 0, 100, 100).union(box(150, 0, 250, 100)))
    assert main(["plan", "lake", str(two), "--spacing", "5", "-o", str(tmp_path / "o.plan")]) == 2
    assert "separate pieces" in capsys.readouterr().err
    water = write_geojson(tmp_path / "w.geojson", islands())
    assert main(["plan", "lake", str(water), "--spacing", "5", "-o", str(tmp_path / "o.kml")]) == 2
    assert "extension" in capsys.readouterr().err


def test_a_centreline_that_is_not_a_line_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    poly, _ = meander()
    water = write_geojson(tmp_path / "river.geojson", poly)
    not_line = write_geojson(tmp_path / "c.geojson", Polygon([(0, 0), (1, 0), (1, 1)]))
    argv = ["plan", "river", str(water), "--centreline", str(not_line), "--pattern", "L",
            "--spacing", "5", "-o", str(tmp_path / "r.plan")]  # fmt: skip
    assert main(argv) == 2
    assert "LineString" in capsys.readouterr().err
    short = write_geojson(tmp_path / "s.geojson", LineString([(0, 0), (0, 0)]))
    argv[4] = str(short)
    assert main(argv) == 2
    assert "plan: " in capsys.readouterr().err


def test_plan_lake_takes_the_turn_radius_from_a_config(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    water = write_geojson(tmp_path / "pond.geojson", islands())
    config = tmp_path / "boat.toml"
    config.write_text("[autopilot]\nyaw_rate_max_deg_s = 28.6479\n")  # 0.5 rad/s: 6 m at 3 m/s
    out = tmp_path / "pond.json"
    code = main(
        ["plan", "lake", str(water), "--spacing", "10", "--margin", "3", "--config", str(config),
         "--json", "-o", str(out)]
    )  # fmt: skip
    printed = capsys.readouterr()
    assert code == 0, printed.err
    assert "turn radius 6.00 m: 3 m/s over [autopilot] yaw_rate_max_deg_s" in printed.err
    assert json.loads(printed.out)["tightest_turn_m"] >= 6.0 * 0.94
    # A bad config is refused with the key that is wrong, exit 2.
    config.write_text("[autopilot]\nyaw_rate_max_deg_s = -1\n")
    code = main(["plan", "lake", str(water), "--spacing", "10", "--config", str(config),
                 "-o", str(out)])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2
    assert "yaw_rate_max_deg_s" in err
    assert "Traceback" not in err


def test_plan_lake_takes_the_overshoot_and_reports_the_route_flown(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    water = write_geojson(tmp_path / "pond.geojson", islands())
    out = tmp_path / "pond.plan"
    args = ["plan", "lake", str(water), "--spacing", "10", "--margin", "3", "--turn-radius",
            "4", "--json", "-o", str(out)]  # fmt: skip
    assert main([*args, "--overshoot", "2.5"]) == 0
    figures = json.loads(capsys.readouterr().out)
    assert figures["overshoot_m"] == 2.5
    assert figures["flown_off_margin_m"] <= 0.75
    assert figures["lane_ends_shortened"] >= 0
    # The default: --speed (3 m/s) times [autopilot] turn_lag_s (1.5 s without --config).
    assert main(args) == 0
    assert json.loads(capsys.readouterr().out)["overshoot_m"] == pytest.approx(4.5)
    # The plan file carries the water as its fence.
    doc = json.loads(out.read_text())
    assert [p["inclusion"] for p in doc["geoFence"]["polygons"]] == [True, False, False]
    # A negative overshoot is refused in one line, exit 2.
    assert main([*args, "--overshoot", "-1"]) == 2
    err = capsys.readouterr().err
    assert "overshoot" in err
    assert "Traceback" not in err
