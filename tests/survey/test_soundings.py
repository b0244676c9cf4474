"""Soundings from logs: position at the reading's time, reduction, every flag, bad input."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from shapely.geometry import Polygon, mapping

from companiond.cli import main
from companiond.geo import Origin
from companiond.samplelog import encode_record
from companiond.survey import gaps as gp
from companiond.survey import grid as gr
from companiond.survey.soundings import (
    FLAGS,
    SoundingParams,
    SurveyError,
    georeference,
    georeference_sentences,
    load,
    read_log,
)

ORIGIN = Origin(34.05, -81.21)
T0 = 1_800_000_000.0


def write_log(path: Path, records: list[dict[str, Any]]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    head = {"type": "header", "version": 1, "created": T0, "name": "t", "part": 0}
    path.write_bytes(b"".join(encode_record(r) for r in [head, *records]))
    return path


def track(duration: float = 20.0, speed: float = 2.0, rate: float = 10.0) -> list[dict[str, Any]]:
    """A boat going north at `speed` from the origin, one sample per tick."""
    out = []
    for i in range(int(duration * rate) + 1):
        t = i / rate
        lat, lon = ORIGIN.to_geodetic(speed * t, 0.0)
        out.append(
            {"type": "sample", "t": T0 + t, "lat": lat, "lon": lon, "vn": speed, "ve": 0.0,
             "heading_rad": 0.0, "position_age_s": 0.0, "leg": 0, "xte_m": 0.0}
        )  # fmt: skip
    return out


def sounding(t: float, depth: float | None, **kw: Any) -> dict[str, Any]:
    return {"type": "sounding", "t": T0 + t, "depth_m": depth, "offset_m": 0.3,
            "datum": "transducer", "sentence": "DPT", "port": "sonar", **kw}  # fmt: skip


def test_position_is_interpolated_at_the_reading_time_less_the_latency(tmp_path: Path) -> None:
    log = write_log(tmp_path / "a.jsonl", [*track(), sounding(5.05, 4.7)])
    s = georeference(read_log([log]))
    n, _ = ORIGIN.to_ned(s.lat[0], s.lon[0])
    assert n == pytest.approx(10.1, abs=0.01)
    assert s.depth_m[0] == pytest.approx(5.0)  # DPT: below the transducer + its offset
    assert s.sog_m_s[0] == pytest.approx(2.0)
    assert s.heading_deg[0] == pytest.approx(0.0)
    assert s.leg[0] == 0
    assert s.flags[0] == 0
    late = georeference(read_log([log]), SoundingParams(latency_s=0.5))
    n2, _ = ORIGIN.to_ned(late.lat[0], late.lon[0])
    assert n2 == pytest.approx(9.1, abs=0.01)  # the ping was half a second earlier


def test_reduction_draft_datum_water_level_and_one_sentence_per_port(tmp_path: Path) -> None:
    recs = [
        *track(),
        sounding(2.0, 4.0),  # DPT with its offset: 4.3
        sounding(2.0, 4.0, sentence="DBT", offset_m=None),  # the same ping: dropped
        sounding(3.0, 4.0, sentence="DBS", datum="surface", offset_m=None, port="b"),
        sounding(4.0, 4.0, sentence="DBT", offset_m=None, port="c"),  # + the draft
    ]
    log = write_log(tmp_path / "a.jsonl", recs)
    s = georeference(read_log([log]), SoundingParams(draft_m=0.5, water_level_m=0.2))
    assert len(s) == 3
    assert s.depth_m.tolist() == pytest.approx([4.3 - 0.2, 4.0 - 0.2, 4.5 - 0.2])
    gauge = tmp_path / "gauge.csv"
    gauge.write_text(f"t,level\n{T0},0.0\n{T0 + 10},1.0\n")
    g = georeference(read_log([log]), SoundingParams(draft_m=0.5, water_level_csv=gauge))
    assert g.depth_m.tolist() == pytest.approx([4.3 - 0.2, 4.0 - 0.3, 4.5 - 0.4])
    gauge.write_text(f"{T0 + 1e5},0.0\n")
    with pytest.raises(SurveyError, match="does not span"):
        georeference(read_log([log]), SoundingParams(water_level_csv=gauge))


def test_every_flag_is_raised_by_what_it_names(tmp_path: Path) -> None:
    recs = track(duration=60.0)
    # A turn: the heading swings 90° in a second around t = 20 s.
    for r in recs:
        t = r["t"] - T0
        if 19.5 <= t <= 20.5:
            r["heading_rad"] = math.radians(90.0 * (t - 19.5))
        elif t > 20.5:
            r["heading_rad"] = math.radians(90.0)
        if 30.0 <= t <= 31.0:
            r["xte_m"] = 5.0
        if 40.0 <= t <= 41.0:
            r["vn"] = 0.0
    recs = [r for r in recs if not 49.0 < r["t"] - T0 < 53.0]  # the fix lost for 4 s
    pings = [sounding(t, 5.0 + 0.02 * math.sin(t)) for t in np.arange(1.0, 59.0, 0.5)]
    by_t = {round(p["t"] - T0, 1): p for p in pings}
    by_t[10.0]["depth_m"] = 1.5  # a spike
    by_t[12.0]["depth_m"] = 0.0  # no depth
    by_t[14.0]["depth_m"] = None  # NaN on the boat: null in the log
    by_t[16.0]["depth_m"] = 150.0  # past the sonar's range
    log = write_log(tmp_path / "a.jsonl", recs + pings)
    s = georeference(read_log([log]))
    at = {round(float(t) - T0, 1): int(f) for t, f in zip(s.t, s.flags, strict=True)}
    assert at[10.0] & FLAGS["spike"]
    assert at[12.0] & FLAGS["invalid"]
    assert at[14.0] & FLAGS["invalid"]
    assert at[16.0] & FLAGS["range"]
    assert at[20.0] & FLAGS["turning"]
    assert at[30.5] & FLAGS["off_lane"]
    assert at[40.5] & FLAGS["speed"]
    assert at[51.0] & FLAGS["no_fix"]
    assert math.isnan(s.lat[list(at).index(51.0)])
    assert at[5.0] == 0
    assert at[45.0] == 0
    assert np.isnan(s.depth_m[list(at).index(12.0)])  # a bad depth never reaches a map
    counts = s.flag_counts()
    assert counts["spike"] == 1
    assert counts["invalid"] == 2
    assert counts["range"] == 1


def test_other_sentences_are_georeferenced_the_same_way(tmp_path: Path) -> None:
    mtw = {"type": "sentence", "t": T0 + 5.0, "port": "sonar", "sentence": "MTW",
           "line": "$YXMTW,17.5,C*hh"}  # fmt: skip
    log = write_log(tmp_path / "a.jsonl", [*track(), mtw])
    (rec,) = georeference_sentences(read_log([log]))
    n, _ = ORIGIN.to_ned(rec["lat"], rec["lon"])
    assert n == pytest.approx(10.0, abs=0.01)
    assert rec["sentence"] == "MTW"
    pings = [sounding(t, 4.7) for t in np.arange(1, 19, 0.5)]
    log2 = write_log(tmp_path / "b" / "a.jsonl", [*track(), mtw, *pings])
    out = tmp_path / "mtw.csv"
    assert main(["survey", "grid", str(log2), "-o", str(tmp_path / "g.tif"),
                 "--sentences", str(out)]) == 0  # fmt: skip
    head, row = csv.reader(out.read_text().splitlines())
    assert head == ["t", "lat", "lon", "port", "sentence", "line"]
    assert row[4:] == ["MTW", "$YXMTW,17.5,C*hh"]
    assert float(row[1]) == pytest.approx(rec["lat"])


def test_bad_input_gives_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    empty = write_log(tmp_path / "none" / "a.jsonl", track())
    with pytest.raises(SurveyError, match="no sounding records"):
        load([empty])
    nofix = write_log(tmp_path / "nofix" / "a.jsonl", [sounding(1.0, 5.0), sounding(2.0, 5.0)])
    with pytest.raises(SurveyError, match="has a position fix"):
        load([nofix])
    bad = write_log(
        tmp_path / "bad" / "a.jsonl", [*track(), sounding(5.0, 0.0), sounding(6.0, None)]
    )
    s = load([bad])
    with pytest.raises(SurveyError, match="no accepted sounding"):
        gr.make_grid(s)
    good = write_log(
        tmp_path / "good" / "a.jsonl",
        [*track(), *(sounding(t, 5.0) for t in np.arange(1, 19, 0.1))],
    )
    far = Polygon([(-81.0, 34.0), (-80.99, 34.0), (-80.99, 34.01), (-81.0, 34.01)])
    with pytest.raises(SurveyError, match="does not overlap the track"):
        gp.swept_coverage(load([good]), far)
    wpath = tmp_path / "far.geojson"
    wpath.write_text(json.dumps(mapping(far)))
    rc = main(["survey", "gaps", str(good), "--water", str(wpath), "-o", str(tmp_path / "r.plan")])
    assert rc == 2
    assert "does not overlap the track" in capsys.readouterr().err
    rc = main(["survey", "grid", str(empty), "-o", str(tmp_path / "g.tif")])
    assert rc == 2
    assert "no sounding records" in capsys.readouterr().err
    rc = main(["survey", "grid", str(good), "-o", str(tmp_path / "g.png")])
    assert rc == 2
    assert "GeoTIFF" in capsys.readouterr().err
    assert not (tmp_path / "g.tif").exists()


def test_a_straight_line_grids_under_its_footprint_only(tmp_path: Path) -> None:
    log = write_log(
        tmp_path / "a.jsonl", [*track(), *(sounding(t, 4.7) for t in np.arange(1, 19, 0.1))]
    )
    s = load([log])
    grid = gr.make_grid(s, gr.GridParams(cell_m=0.5, beam_deg=25.0))
    has = np.isfinite(grid.depth)
    # 5 m deep: a footprint of radius 1.1 m, so the data are about 2.2 m (4-5 nodes) wide.
    widths = has.sum(axis=1)
    assert 4 <= int(np.median(widths[widths > 0])) <= 6
    assert np.nanmax(np.abs(grid.depth - 5.0)) < 1e-9
    assert np.all(grid.count[has] >= 1)
    assert np.all(grid.count[~has] == 0)
    assert np.all(grid.tvu[has] > 0)


def test_a_wall_clock_step_mid_survey_moves_nothing(tmp_path: Path) -> None:
    recs = track()
    for r in recs:
        r["mono"] = r["t"] - T0 + 50.0
        if r["mono"] > 60.0:
            r["t"] += 3600.0  # the clock stepped an hour (NTP) ten seconds in
    ping = sounding(15.0, 4.7, mono=65.0)  # its receipt after the step
    ping["t"] += 3600.0
    log = write_log(tmp_path / "a.jsonl", [*recs, ping])
    s = georeference(read_log([log]))
    n, _ = ORIGIN.to_ned(s.lat[0], s.lon[0])
    assert n == pytest.approx(30.0, abs=0.01)
    assert s.flags[0] == 0


def test_a_density_asked_turns_thin_coverage_into_holidays(tmp_path: Path) -> None:
    pings = [sounding(t, 4.7) for t in np.arange(1, 19, 0.5)]  # a ping every metre
    log = write_log(tmp_path / "a.jsonl", [*track(), *pings])
    s = load([log])
    ring = [ORIGIN.to_geodetic(n, e) for n, e in [(0, -3), (40, -3), (40, 3), (0, 3)]]
    water = Polygon([(lon, lat) for lat, lon in ring])
    one = gp.swept_coverage(s, water, gp.GapParams(cell_m=0.25))
    # Footprints 2.2 m wide a metre apart: about two over each cell, three over none.
    two = gp.swept_coverage(s, water, gp.GapParams(cell_m=0.25, min_count=2))
    three = gp.swept_coverage(s, water, gp.GapParams(cell_m=0.25, min_count=3))
    assert 0.1 < two.fraction < one.fraction
    assert three.fraction < two.fraction


def test_bad_options_are_refused_by_name(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = write_log(tmp_path / "a.jsonl", [*track(), sounding(1.0, 4.0)])
    out = str(tmp_path / "g.tif")
    with pytest.raises(SystemExit) as exc:
        main(["survey", "grid", str(log), "-o", out, "--draft", "nan"])
    assert exc.value.code == 2
    assert "draft_m" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["survey", "grid", str(log), "-o", out, "--beam-deg", "200"])
    assert "beam width" in capsys.readouterr().err
