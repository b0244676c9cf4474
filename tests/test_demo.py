"""The one-command demo: broker, simulated boat and daemon, a survey over MQTT, a score."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import pytest

from companiond import geo
from companiond.demo import (
    DEFAULT_ORIGIN,
    DemoOptions,
    find_mosquitto,
    run_demo,
    survey_lines,
    unless_daemon_ends,
)


def test_survey_lines_are_a_boustrophedon() -> None:
    pts = survey_lines(DEFAULT_ORIGIN, 3, 100.0, 20.0)
    o = geo.Origin(*DEFAULT_ORIGIN)
    ned = [o.to_ned(lat, lon) for lat, lon in pts]
    assert len(ned) == 6
    # Lines alternate direction and step east by the spacing.
    assert ned[0] == pytest.approx((10.0, 0.0), abs=1e-6)
    assert ned[1] == pytest.approx((110.0, 0.0), abs=1e-6)
    assert ned[2] == pytest.approx((110.0, 20.0), abs=1e-6)
    assert ned[3] == pytest.approx((10.0, 20.0), abs=1e-6)
    assert ned[5] == pytest.approx((110.0, 40.0), abs=1e-6)
    with pytest.raises(ValueError, match="at least one line"):
        survey_lines(DEFAULT_ORIGIN, 0, 100.0, 20.0)


@pytest.mark.skipif(find_mosquitto() is None, reason="mosquitto is not installed")
async def test_demo_flies_a_line_over_mqtt_and_scores_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    opts = DemoOptions(out=tmp_path, lines=1, line_m=40.0, timeout_s=90.0)
    assert await run_demo(opts) == 0
    out = capsys.readouterr().out
    assert '"ok": true' in out  # the mission.start result came back over MQTT
    assert "demo: mission done; daemon exited 0" in out
    assert (tmp_path / "track.png").stat().st_size > 10_000
    truth = [json.loads(x) for x in (tmp_path / "truth.jsonl").read_text().splitlines()]
    assert truth[-1]["mode"] == "HOLD"  # the daemon left the boat holding
    assert any(r["mode"] == "OFFBOARD" for r in truth)
    assert list((tmp_path / "logs").iterdir())  # the recorder kept its log
    # The score table's overall row: a 40 m line in wind and current, held within 2 m.
    row = next(line.split() for line in out.splitlines() if line.strip().startswith("all"))
    assert float(row[2]) < 2.0


async def test_demo_gives_up_when_the_daemon_stops_first() -> None:
    async def daemon_that_exits() -> int:
        return 1

    run_task = asyncio.create_task(daemon_that_exits())
    never = asyncio.Event()
    with pytest.raises(RuntimeError, match="the daemon stopped during the mission"):
        await unless_daemon_ends(run_task, never.wait(), "during the mission")
    # And work that finishes first returns its result.
    run_forever = asyncio.create_task(asyncio.Event().wait())
    try:
        assert await unless_daemon_ends(run_forever, asyncio.sleep(0, "done"), "x") == "done"
    finally:
        run_forever.cancel()


async def test_demo_without_a_broker_commands_the_daemon_directly(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    opts = DemoOptions(out=tmp_path, lines=1, line_m=30.0, timeout_s=90.0, broker=False)
    assert await run_demo(opts) == 0
    out = capsys.readouterr().out
    assert "MQTT broker" not in out
    assert '"ok":true' in out.replace(" ", "")
    assert "demo: mission done; daemon exited 0" in out
    assert (tmp_path / "track.png").exists()
