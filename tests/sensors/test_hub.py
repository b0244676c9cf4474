"""SensorHub: newest reading per kind, staleness by port, listeners, silent and missing ports."""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import pytest

from companiond.config import SensorConfig
from companiond.sensors import hub as hub_module
from companiond.sensors.hub import SensorHub
from companiond.sensors.nmea import with_checksum
from companiond.sensors.readings import Depth, Reading, WaterSpeed, Wind
from tests.sensors.conftest import Pty, wait_for


def _cfg(name: str, port: str, max_age_s: float = 3.0) -> SensorConfig:
    return SensorConfig(
        name=name, port=port, max_age_s=max_age_s, reconnect_min_s=0.05, reconnect_max_s=0.2
    )


def test_staleness_uses_each_ports_max_age() -> None:
    hub = SensorHub([_cfg("wind", "/dev/null0", 1.0), _cfg("sonar", "/dev/null1", 5.0)])
    hub.ingest(Wind(1.0, 4.0, "R", t=100.0, port="wind"))
    hub.ingest(Depth(12.0, t=100.0, port="sonar"))
    assert hub.latest_wind(now=100.5) is not None
    assert hub.latest_wind(now=101.0) is not None  # exactly max_age old still counts
    assert hub.latest_wind(now=101.01) is None
    assert hub.latest_depth(now=104.9) is not None
    assert hub.latest_depth(now=105.1) is None
    assert hub.latest_water(now=100.0) is None  # never seen


def test_newest_reading_wins_across_ports_and_references() -> None:
    hub = SensorHub([_cfg("a", "/dev/a"), _cfg("b", "/dev/b")])
    hub.ingest(WaterSpeed(1.0, 0.1, t=10.0, port="a"))
    hub.ingest(WaterSpeed(2.0, None, t=11.0, port="b", sentence="VHW"))
    water = hub.latest_water(now=11.5)
    assert water is not None
    assert water.port == "b"
    hub.ingest(Wind(0.5, 3.0, "R", t=10.0, port="a"))
    hub.ingest(Wind(1.5, 6.0, "T", t=10.5, port="a"))
    apparent = hub.latest_wind(now=11.0, reference="R")
    assert apparent is not None
    assert apparent.reference == "R"
    newest = hub.latest_wind(now=11.0)
    assert newest is not None
    assert newest.reference == "T"
    assert hub.latest_wind(now=13.2, reference="R") is None  # 3.2 s old, max_age 3
    assert hub.latest_wind(now=13.2) == newest
    assert hub.latest_wind(now=13.6) is None


def test_unconfigured_port_uses_default_or_set_max_age() -> None:
    hub = SensorHub(default_max_age_s=2.0)
    hub.ingest(Depth(3.0, t=0.0, port="replay"))
    assert hub.latest_depth(now=1.9) is not None
    assert hub.latest_depth(now=2.1) is None
    hub.set_max_age("replay", 10.0)
    assert hub.latest_depth(now=9.0) is not None


def test_listeners_get_every_reading_and_a_broken_one_is_isolated(
    caplog: pytest.LogCaptureFixture,
) -> None:
    hub = SensorHub()
    seen: list[Reading] = []

    def broken(_r: Reading) -> None:
        raise ValueError("listener bug")

    hub.add_listener(broken)
    remove = hub.add_listener(seen.append)
    readings: list[Reading] = [
        Wind(0.1, 1.0, "R", 1.0, "p"),
        WaterSpeed(1.0, 0.0, 1.1, "p"),
        Depth(2.0, 1.2, "p"),
        Wind(0.2, 1.0, "R", 1.3, "p"),
    ]
    with caplog.at_level(logging.ERROR):
        for r in readings:
            hub.ingest(r)
    assert seen == readings
    assert sum("listener" in rec.message for rec in caplog.records) == 1  # logged once
    remove()
    hub.ingest(Depth(9.0, 2.0, "p"))
    assert len(seen) == 4


async def test_hub_reads_ports_and_reports_silent_and_missing_ones(
    ptys: Callable[[], Pty],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:
    monkeypatch.setattr(hub_module, "WATCH_INTERVAL_S", 0.05)
    live, quiet = ptys(), ptys()
    sensors = [
        _cfg("weathershield", live.path, max_age_s=0.5),
        _cfg("sonar", quiet.path, max_age_s=0.5),
        _cfg("paddlewheel", str(tmp_path / "ttyUSB9"), max_age_s=0.5),
    ]
    got: list[Reading] = []
    caplog.set_level(logging.INFO, logger="companiond.sensors")
    async with SensorHub(sensors) as hub:
        hub.add_listener(got.append)
        await wait_for(
            lambda: all(hub.counters()[n].connected for n in ("weathershield", "sonar")),
            "both ptys open",
        )
        live.write(with_checksum("WIMWV,45.0,R,5.0,M,A") + "\r\n")
        await wait_for(lambda: hub.latest_wind() is not None, "the wind")
        status = hub.port_status()
        assert status["weathershield"] == "ok"
        assert status["paddlewheel"] == "disconnected"
        await wait_for(lambda: hub.port_status()["sonar"] == "silent", "sonar reported silent")
        quiet.write("$SDDPT,4.5,0.3*00\r\n")  # wrong checksum: bytes but no reading
        await wait_for(lambda: hub.port_status()["sonar"] == "no_readings", "garbled sonar")
        await wait_for(
            lambda: any(
                "sonar" in r.message and "no_readings" in r.message for r in caplog.records
            ),
            "a warning about the sonar",
        )
        await wait_for(
            lambda: any(
                "paddlewheel" in r.message and "disconnected" in r.message for r in caplog.records
            ),
            "a warning about the missing paddle wheel",
        )
        counters = hub.counters()
        assert set(counters) == {"weathershield", "sonar", "paddlewheel"}
        assert counters["sonar"].bad_checksum == 1
        assert counters["paddlewheel"].open_failures >= 1
        assert {"sonar", "paddlewheel"} <= set(hub.silent_ports())
        # The wind goes stale after its max_age: it counts as absent.
        await wait_for(lambda: hub.latest_wind() is None, "the wind to go stale")
    assert len(got) == 1


def test_the_latest_water_of_one_sentence_survives_the_other() -> None:
    # A log with VBW then VHW in each burst must still show the two-axis VBW.
    hub = SensorHub([_cfg("a", "/dev/a")])
    hub.ingest(WaterSpeed(2.9, 0.2, t=10.0, port="a", sentence="VBW"))
    hub.ingest(WaterSpeed(2.9, None, t=10.0, port="a", sentence="VHW"))
    latest = hub.latest_water(now=10.5)
    vbw = hub.latest_water(now=10.5, sentence="VBW")
    assert latest is not None
    assert latest.sentence == "VHW"
    assert vbw is not None
    assert vbw.transverse_m_s == 0.2
    assert hub.latest_water(now=13.5, sentence="VBW") is None  # stale like any other
