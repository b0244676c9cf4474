"""Cross-track evaluation on synthetic tracks with answers worked out by hand."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from companiond.analysis.evaluate import (
    EvaluateError,
    Track,
    evaluate_log,
    evaluate_truth,
    past_corner,
    sequential_track,
)
from companiond.boat.recorder import Recorder
from companiond.cli import main
from companiond.control.xte import _frac_over
from companiond.geo import Origin

A, B, C = (0.0, 0.0), (100.0, 0.0), (100.0, 100.0)
ORIGIN = Origin(34.05, -81.21)


def _ramp_track() -> Track:
    """Leg 0 north along e=0: on the line to n=50, then ramping 0.1 m/m to 5 m east.

    Leg 1 east along n=100: a steady 3 m south (right of track), 1 s per metre.
    """
    tr = Track(mission="m1")
    for k in range(101):
        e = 0.0 if k <= 50 else 0.1 * (k - 50)
        tr.add(float(k), float(k), e, leg=0, a=A, b=B)
    for k in range(101):
        tr.add(200.0 + k, 97.0, float(k), leg=1, a=B, b=C)
    return tr


def test_known_figures_per_leg_and_overall() -> None:
    ev = _ramp_track().evaluate()
    leg0, leg1 = ev.legs
    assert leg0.samples == 101
    assert leg0.max_abs_xte_m == pytest.approx(5.0)
    assert leg0.mean_abs_xte_m == pytest.approx(0.1 * 1275 / 101)
    # 51 zeros then 0.1 … 5.0: numpy's linear p95 of 101 values is element 95 = 4.5.
    assert leg0.p95_abs_xte_m == pytest.approx(4.5)
    slope = math.sqrt(1.01)
    assert leg0.path_m == pytest.approx(50 + 50 * slope)
    # |xte| > 1 m beyond n = 60: 40 sloped metres of the path, exactly (linear error).
    assert leg0.frac_over == pytest.approx(40 * slope / (50 + 50 * slope))
    assert leg0.duration_s == pytest.approx(100.0)
    assert leg1.max_abs_xte_m == pytest.approx(3.0)
    assert leg1.mean_abs_xte_m == pytest.approx(3.0)
    assert leg1.frac_over == pytest.approx(1.0)
    assert leg1.path_m == pytest.approx(100.0)
    o = ev.overall
    assert o.samples == 202
    assert o.max_abs_xte_m == pytest.approx(5.0)
    assert o.path_m == pytest.approx(leg0.path_m + 100.0)
    assert o.frac_over == pytest.approx((40 * slope + 100.0) / (50 + 50 * slope + 100.0))
    # The jump from leg 0's end to leg 1's start is not a segment of either leg.
    assert o.duration_s == pytest.approx(200.0)


def test_skip_after_turn_drops_the_first_metres_of_every_leg() -> None:
    ev = _ramp_track().evaluate(skip_m=10.0)
    leg0, leg1 = ev.legs
    assert leg0.samples == 91
    assert leg1.samples == 91
    assert leg1.path_m == pytest.approx(90.0)
    assert leg0.path_m == pytest.approx(40 + 50 * math.sqrt(1.01))


def test_sign_changes_within_a_segment() -> None:
    assert _frac_over(-2.0, 2.0, 1.0) == pytest.approx(0.5)
    assert _frac_over(0.0, 2.0, 1.0) == pytest.approx(0.5)
    assert _frac_over(0.5, 0.9, 1.0) == 0.0
    assert _frac_over(-3.0, -3.0, 1.0) == 1.0


def test_non_finite_points_are_ignored_and_empty_legs_are_nan() -> None:
    tr = Track()
    tr.add(0.0, math.nan, 0.0, leg=0, a=A, b=B)
    tr.add(1.0, 5.0, 0.5, leg=0, a=A, b=B)
    assert len(tr) == 1
    ev = tr.evaluate(skip_m=10.0)
    assert ev.overall.samples == 0
    assert math.isnan(ev.overall.max_abs_xte_m)
    with pytest.raises(ValueError, match="threshold"):
        tr.evaluate(threshold_m=0.0)


def _write_log(directory: Path, track: Track) -> None:
    rec = Recorder(directory, name="log")
    rec.write(
        {
            "type": "mission",
            "mission": track.mission,
            "origin": [ORIGIN.lat, ORIGIN.lon],
            "legs": [[*a, *b] for _, (a, b) in sorted(track.legs.items())],
        }
    )
    # Samples of a paused mission, or of no mission, must not count.
    pause = {"t": -1.0, "n": 50.0, "e": 50.0, "leg": 0, "leg_a": A, "leg_b": B}
    rec.write({**pause, "mission": track.mission, "mission_state": "paused"})
    rec.write({**pause, "leg": None, "leg_a": None, "leg_b": None})
    for t, n, e, leg in zip(track.t, track.n, track.e, track.leg, strict=True):
        a, b = track.legs[leg]
        lat, lon = ORIGIN.to_geodetic(n, e)
        rec.write(
            {
                "t": t,
                "n": n,
                "e": e,
                "lat": lat,
                "lon": lon,
                "leg": leg,
                "leg_a": a,
                "leg_b": b,
                "mission": track.mission,
                "mission_state": "running",
            }
        )
    rec.close_sync()


def test_log_replay_gives_the_same_figures(tmp_path: Path) -> None:
    track = _ramp_track()
    _write_log(tmp_path, track)
    (replayed,) = evaluate_log([tmp_path], skip_m=10.0)
    assert replayed == track.evaluate(skip_m=10.0)


def test_truth_file_is_placed_in_the_mission_frame(tmp_path: Path) -> None:
    track = _ramp_track()
    _write_log(tmp_path / "log", track)
    truth = tmp_path / "truth.jsonl"
    with truth.open("w") as f:
        # The truth runs at twice the log's rate, 1 m east of the logged track, and beyond
        # the log's running stretch on both ends (those points must not count).
        for k in range(-20, 2 * 301 + 20):
            t = k / 2
            if t <= 100:
                n, e = t, (0.0 if t <= 50 else 0.1 * (t - 50))
            elif t < 200:
                continue
            else:
                n, e = 97.0, t - 200
            lat, lon = ORIGIN.to_geodetic(n, e + 1.0)
            f.write(json.dumps({"t": t, "lat": lat, "lon": lon, "mode": "OFFBOARD"}) + "\n")
        f.write('{"t": 999, "lat": 34.0')  # torn last line
    (ev,) = evaluate_truth(truth, [tmp_path / "log"])
    leg0, leg1 = ev.legs
    assert leg0.samples == 201
    assert leg0.max_abs_xte_m == pytest.approx(6.0, abs=1e-3)
    # Leg 1 runs east: 1 m east of the track moves along it, not across.
    assert leg1.max_abs_xte_m == pytest.approx(3.0, abs=1e-3)
    assert leg1.samples == 201


def test_empty_log_is_a_clear_error(tmp_path: Path) -> None:
    Recorder(tmp_path, name="empty").close_sync()
    with pytest.raises(EvaluateError, match="no running mission"):
        evaluate_log([tmp_path])


def test_command_prints_json_and_plots(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _write_log(tmp_path / "log", _ramp_track())
    png = tmp_path / "out.png"
    rc = main(["evaluate", str(tmp_path / "log"), "--json", "--skip-m", "10", "--plot", str(png)])
    assert rc == 0
    (doc,) = json.loads(capsys.readouterr().out)
    assert doc["skip_m"] == 10.0
    assert doc["overall"]["max_abs_xte_m"] == pytest.approx(5.0)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["evaluate", str(tmp_path / "log")]) == 0
    assert "all" in capsys.readouterr().out
    assert main(["evaluate", str(tmp_path / "missing.jsonl")]) == 2
    assert "cannot open" in capsys.readouterr().err


def test_sequential_assignment_follows_the_mission_rule() -> None:
    legs = [(A, B), (B, C)]
    pts = [(float(k), float(k), 0.5) for k in range(0, 99)]  # up leg 0, 1 m off
    pts += [(100.0 + k, 99.0, float(k)) for k in range(0, 100)]  # along leg 1, 1 m off
    pts += [(300.0, 150.0, 150.0)]  # after the end: dropped
    tr = sequential_track(legs, pts, acceptance_radius_m=3.0)
    # Leg 0 ends at the first point within 3 m of B, (98, 0.5); leg 1 at (99, 98), and
    # everything after the last leg is dropped.
    assert tr.leg.count(0) == 98
    assert tr.leg[98] == 1
    assert len(tr) == 98 + 1 + 98
    ev = tr.evaluate(skip_m=10.0)
    assert ev.legs[1].max_abs_xte_m == pytest.approx(1.0)


def test_past_corner_is_the_bisector_and_ignores_hairpins() -> None:
    # A 90° left turn at B=(100, 0) from north to west... here north then east (right turn).
    assert not past_corner(A, B, C, (95.0, 0.0))
    assert not past_corner(A, B, C, (97.0, 2.0))  # inside the corner, before the bisector
    assert past_corner(A, B, C, (99.0, 2.0))
    assert past_corner(A, B, C, (101.0, 0.0))
    # Straight on: the bisector is B's perpendicular.
    assert past_corner(A, B, (200.0, 0.0), (100.5, 3.0))
    # A hairpin never counts as passed by the bisector.
    assert not past_corner(A, B, (0.0, 0.0), (50.0, 0.0))
    # Cutting a 90° corner without coming within 3 m of B still ends the leg.
    cut = [(float(k), float(k), 0.0) for k in range(90)]
    cut += [(90.0 + k, 90.0 + k / 2, float(k)) for k in range(1, 60)]
    tr = sequential_track([(A, B), (B, C)], cut, acceptance_radius_m=3.0)
    assert 1 in tr.leg


def test_a_leg_with_no_samples_after_the_skip_is_null_in_json() -> None:
    import json

    from companiond.analysis.evaluate import Track

    tr = Track(mission="m")
    a, b, c = (0.0, 0.0), (100.0, 0.0), (100.0, 5.0)  # leg 1 is shorter than the skip
    for k in range(101):
        tr.add(float(k), float(k), 0.5, leg=0, a=a, b=b)
    for k in range(6):
        tr.add(101.0 + k, 100.0, float(k), leg=1, a=b, b=c)
    ev = tr.evaluate(skip_m=10.0)
    text = json.dumps(ev.as_dict(), allow_nan=False)
    short = json.loads(text)["legs"][1]
    assert short["samples"] == 0
    assert short["max_abs_xte_m"] is None
    assert json.loads(text)["overall"]["max_abs_xte_m"] == 0.5


def test_the_setpoint_audit_finds_stale_non_finite_and_fenced_out_setpoints(
    tmp_path: Path,
) -> None:
    from companiond.analysis.evaluate import audit_setpoints

    fence = [[34.0, -81.3], [34.0, -81.1], [34.1, -81.1], [34.1, -81.3]]
    good = {"lat": 34.05, "lon": -81.2, "n": 0, "e": 0, "speed_m_s": 3.0}
    vel = {**good, "kind": "velocity", "v_north_m_s": 3.0, "v_east_m_s": 0.0}
    lines = [
        {"type": "header", "version": 1, "companiond": "x", "fence": fence,
         "max_position_age_s": 1.5},
        {"type": "sample", "t": 1, "position_age_s": 0.1, "setpoint": good},
        {"type": "sample", "t": 2, "position_age_s": 0.1, "setpoint": None},
        {"type": "sample", "t": 3, "position_age_s": 4.0, "setpoint": good},
        {"type": "sample", "t": 4, "position_age_s": 0.1, "setpoint": {**good, "lat": None}},
        {"type": "sample", "t": 5, "position_age_s": 0.1, "setpoint": {**good, "lat": 34.2}},
        {"type": "sample", "t": 6, "position_age_s": 0.1, "setpoint": vel},
        {"type": "sample", "t": 7, "position_age_s": 0.1,
         "setpoint": {**vel, "v_east_m_s": None}},
        {"type": "sample", "t": 8, "position_age_s": 0.1,
         "setpoint": {**vel, "v_north_m_s": 30.0}},
    ]  # fmt: skip
    (tmp_path / "run-000.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    audit = audit_setpoints([tmp_path])
    assert audit.logs == 1
    assert audit.setpoints == 7
    assert len(audit.problems) == 5
    assert "4.0 s old" in audit.problems[0]
    assert "not finite" in audit.problems[1]
    assert "outside the fence" in audit.problems[2]
    assert "not finite" in audit.problems[3]  # a velocity setpoint's vector is checked too
    assert "velocity 30.0 m/s" in audit.problems[4]
    # Removed, or the suite's own audit of tmp_path (tests/conftest.py) would rightly fail:
    # its header is the daemon's kind (it names max_position_age_s).
    (tmp_path / "run-000.jsonl").unlink()
