"""`companiond fleet run`: what it refuses before it starts, each with a clear message."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from companiond.cli import main
from tests.support.net import free_tcp_port

LINE = {
    "type": "Feature",
    "properties": {},
    "geometry": {"type": "LineString", "coordinates": [[-81.21, 34.05], [-81.2, 34.05]]},
}


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str]:
    rc = main(["fleet", "run", *argv])
    return rc, capsys.readouterr().err


def test_it_needs_water_and_spacing_or_a_plan(capsys: pytest.CaptureFixture[str]) -> None:
    rc, err = _run(capsys, "--boats", "b1,b2")
    assert rc == 2
    assert "give WATER.geojson and --spacing, or --plan FILE" in err


def test_a_plan_with_another_number_of_pieces_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    line = LINE
    plan = tmp_path / "p.geojson"
    plan.write_text(json.dumps({"type": "FeatureCollection", "features": [line]}))
    rc, err = _run(capsys, "--plan", str(plan), "--boats", "b1,b2")
    assert rc == 2
    assert "has 1 pieces for 2 boats" in err
    plan.write_text("{}")
    rc, err = _run(capsys, "--plan", str(plan), "--boats", "b1")
    assert "not a plan" in err


def test_a_boat_named_twice_or_a_bad_config_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    line = LINE
    plan = tmp_path / "p.geojson"
    plan.write_text(json.dumps({"type": "FeatureCollection", "features": [line, line]}))
    rc, err = _run(capsys, "--plan", str(plan), "--boats", "b1,b1")
    assert rc == 2
    assert "named twice" in err
    bad = tmp_path / "shore.toml"
    bad.write_text("[fleet]\nmin_separation_m = -1\n")
    rc, err = _run(capsys, "--plan", str(plan), "--boats", "b1,b2", "--config", str(bad))
    assert rc == 2
    assert "fleet.min_separation_m" in err


def test_no_broker_is_said(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    line = LINE
    plan = tmp_path / "p.geojson"
    plan.write_text(json.dumps({"type": "FeatureCollection", "features": [line]}))
    shore = tmp_path / "shore.toml"
    shore.write_text(f"[mqtt]\nport = {free_tcp_port()}\n")
    rc, err = _run(capsys, "--plan", str(plan), "--boats", "b1", "--config", str(shore))
    assert rc == 2
    assert "cannot connect to the broker" in err


def test_fleet_forcemap_without_logs_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(["fleet", "forcemap", str(tmp_path / "none"), "-o", str(tmp_path / "m.skops")])
    assert rc == 2
    assert "fleet forcemap:" in capsys.readouterr().err
