"""`companiond calibrate`: its output, its --write, and every way it refuses a log."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from companiond.cli import main
from companiond.sim.instrument_faults import InstrumentFaults
from tests.calibration.synthetic import Leg, samples, star, write_log

FAULTS = InstrumentFaults(wheel_long_scale=1.15, wind_angle_offset_deg=8.0)


def _log(tmp_path: Path, name: str = "cal-000.jsonl", **kw: object) -> Path:
    legs = kw.pop("legs", star(speeds=(1.5, 3.0)))
    return write_log(tmp_path / name, samples(legs, FAULTS, **kw))  # type: ignore[arg-type]


def test_prints_toml_with_uncertainty_and_writes_a_new_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out_file = tmp_path / "cal.toml"
    assert main(["calibrate", str(_log(tmp_path)), "--write", str(out_file)]) == 0
    out, err = capsys.readouterr()
    data = tomllib.loads(out)  # the report is TOML comments: the whole output parses
    assert data["calibration"]["wheel"]["water_longitudinal_scale"] == pytest.approx(
        1 / 1.15, abs=0.01
    )
    assert data["calibration"]["vane"]["wind_angle_offset_deg"] == pytest.approx(-8.0, abs=0.5)
    assert "(1σ)" in out
    assert "Not observable here" in out
    assert tomllib.loads(out_file.read_text()) == data
    assert f"wrote {out_file}" in err
    # A second --write to the same path refuses: it never edits a file in place.
    assert main(["calibrate", str(tmp_path / "cal-000.jsonl"), "--write", str(out_file)]) == 2
    assert "exists" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("make", "message"),
    [
        ("control_on", r"cal-000.jsonl:12: control_mode 'predictive'"),
        ("garbled", r"cal-000.jsonl:3: not a JSON record"),
        ("one_heading", "too little heading diversity"),
        ("empty", "no records"),
        ("missing", "cannot open the log"),
        ("no_readings", "no usable wind or water-speed readings"),
    ],
)
def test_refuses_logs_it_cannot_use_saying_why(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], make: str, message: str
) -> None:
    log = tmp_path / "cal-000.jsonl"
    if make == "control_on":
        recs = samples(star(), FAULTS)
        recs[10]["control_mode"] = "predictive"
        write_log(log, recs)
    elif make == "garbled":
        _log(tmp_path)
        lines = log.read_bytes().split(b"\n")
        lines[2] = b"\xff\xfe{garbage"
        log.write_bytes(b"\n".join(lines))
    elif make == "one_heading":
        _log(tmp_path, legs=[Leg(10.0, 3.0, duration_s=120.0)])
    elif make == "empty":
        log.write_text("")
    elif make == "no_readings":
        recs = samples(star(), FAULTS)
        for r in recs:
            r["wind_app"] = r["water_vbw"] = None
        write_log(log, recs)
    assert main(["calibrate", str(log)]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert message in err
    assert "Traceback" not in err


def test_bad_current_window_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["calibrate", str(_log(tmp_path)), "--current-window", "-5"]) == 2
    assert "--current-window" in capsys.readouterr().err


def test_current_window_gives_a_current_per_window(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # 16 legs of 40 s: 320 s windows see every heading of one speed each.
    assert main(["calibrate", str(_log(tmp_path)), "--current-window", "320"]) == 0
    out = capsys.readouterr().out
    assert "run 1: current" in out
    assert "run 2" not in out
