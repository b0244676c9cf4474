"""Replaying recorded logs through the live path, and recording them from a live port."""

from __future__ import annotations

import itertools
from collections.abc import Callable
from pathlib import Path

import pytest

from companiond.config import SensorConfig
from companiond.sensors.hub import SensorHub
from companiond.sensors.nmea import with_checksum
from companiond.sensors.readings import Depth, Reading, WaterSpeed, Wind
from companiond.sensors.replay import NmeaLogWriter, ReplaySource, describe_formats
from tests.sensors.conftest import Pty, wait_for

LOG = """\
# a short session: timestamps, an optional port name, the sentence as received
1734200000.000 $WIMWV,214.8,R,0.1,K,A*28
1734200000.250 weathershield $IIMWV,336,R,13.41,N,A*22
1734200000.500 paddlewheel $IIVBW,1.0,-1.5,A,1.0,0.5,A*6F

1734200001.000 $WIMWV,214.8,R,0.1,K,A*29
not-a-time $WIMWV,214.8,R,0.1,K,A*28
1734200001.500 sonar $IIDPT,4.1,0.0*45
"""


async def test_replay_as_fast_as_possible_keeps_log_intervals(tmp_path: Path) -> None:
    path = tmp_path / "session.nmea"
    path.write_text(LOG)
    got: list[Reading] = []
    src = ReplaySource(path, got.append, speed=None)
    await src.run()
    assert [type(r) for r in got] == [Wind, Wind, WaterSpeed, Depth]
    assert [r.port for r in got] == ["replay", "weathershield", "paddlewheel", "sonar"]
    gaps = [b.t - a.t for a, b in itertools.pairwise(got)]
    assert gaps == pytest.approx([0.25, 0.25, 1.0])
    c = src.counters()
    assert c["replay"].bad_checksum == 1
    assert c["replay"].malformed == 1  # the line without a valid time
    assert c["replay"].parsed == 1
    assert c["sonar"].parsed == 1


async def test_paced_replay_scales_time_and_caps_gaps(tmp_path: Path) -> None:
    path = tmp_path / "paced.nmea"
    path.write_text(
        "100.0 $IIDPT,4.1,0.0*45\n"
        "100.5 $IIDPT,4.1,0.0*45\n"
        "5000.0 $IIDPT,4.1,0.0*45\n"  # the sounder was off for over an hour
        "4999.0 $IIDPT,4.1,0.0*45\n"  # the clock stepped back
    )
    got: list[Reading] = []
    await ReplaySource(path, got.append, speed=10.0, max_gap_s=2.0).run()
    gaps = [b.t - a.t for a, b in itertools.pairwise(got)]
    assert gaps == pytest.approx([0.05, 0.2, 0.0])


async def test_bare_sentences_play_at_the_nominal_rate(tmp_path: Path) -> None:
    path = tmp_path / "bare.nmea"
    path.write_text("$IIDPT,4.1,0.0*45\n$IIDPT,4.1,1.0*44\n$IIDPT,4.1,-1.0*69\n")
    got: list[Reading] = []
    await ReplaySource(path, got.append, speed=None, nominal_rate_hz=4.0).run()
    assert [r.offset_m for r in got if isinstance(r, Depth)] == [0.0, 1.0, -1.0]
    assert [b.t - a.t for a, b in itertools.pairwise(got)] == pytest.approx([0.25, 0.25])


def test_replay_rejects_nonsense_speed(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="speed"):
        ReplaySource(tmp_path / "x", None, speed=0.0)
    with pytest.raises(ValueError, match="speed"):
        ReplaySource(tmp_path / "x", None, speed=float("nan"))


async def test_record_a_live_port_then_replay_it_into_a_hub(
    ptys: Callable[[], Pty], tmp_path: Path
) -> None:
    pty = ptys()
    log_path = tmp_path / "logs" / "field.nmea"
    cfg = SensorConfig(name="weathershield", port=pty.path)
    sentences = [
        with_checksum("WIMWV,10.0,R,5.0,M,A"),
        with_checksum("VWVBW,1.5,0.2,A,,,V"),
        "$WIMWV,10.0,R,5.0,M,A*00",  # recorded even though it is bad: field data is evidence
        with_checksum("SDDBT,,f,7.5,M,,F"),
    ]
    with NmeaLogWriter(log_path) as rec:
        async with SensorHub([cfg], on_line=rec) as hub:
            await wait_for(lambda: hub.counters()["weathershield"].connected, "the port")
            pty.write("".join(s + "\r\n" for s in sentences))
            await wait_for(lambda: rec.written == 4, "4 recorded lines")
    lines = log_path.read_text().splitlines()
    assert [ln.split(" ", 2)[2] for ln in lines] == sentences
    assert all(ln.split(" ")[1] == "weathershield" for ln in lines)

    replay_hub = SensorHub()
    got: list[Reading] = []
    replay_hub.add_listener(got.append)
    src = ReplaySource(log_path, replay_hub.ingest, speed=None)
    await src.run()
    assert [type(r) for r in got] == [Wind, WaterSpeed, Depth]
    assert src.counters()["weathershield"].bad_checksum == 1
    depth = replay_hub.latest_depth(now=got[-1].t)
    assert depth is not None
    assert depth.depth_m == 7.5


@pytest.mark.parametrize(
    ("stamp", "unix"),
    [
        ("2024-07-15T13:09:48.746+0000", 1721048988.746),
        ("2023-09-02T12:41:35.168370+00:00", 1693658495.16837),
        ("2024-07-15T15:09:48Z", 1721056188.0),
        ("2024-07-15 13:09:48.500", 1721048988.5),  # a space, no zone: UTC
        ("2024-07-15T15:09:48+02:00", 1721048988.0),
        ("1721048988746", 1721048988.746),  # milliseconds
        ("1721048988.746", 1721048988.746),  # seconds
    ],
)
async def test_capture_time_stamps_of_the_common_loggers(
    stamp: str, unix: float, tmp_path: Path
) -> None:
    path = tmp_path / "stamps.log"
    # The next line is stamped in Unix seconds, 1 s later: the interval shows the first
    # stamp was read as the right instant.
    path.write_text(
        f"{stamp}\t$WIMWV,214.8,R,0.1,K,A*28\n{unix + 1.0:.6f}\t$WIMWV,214.8,R,0.1,K,A*28\n"
    )
    got: list[Reading] = []
    src = ReplaySource(path, got.append, speed=None)
    await src.run()
    assert len(got) == 2
    assert got[1].t - got[0].t == pytest.approx(1.0, abs=1e-6)
    assert "TAB-separated (2 lines)" in describe_formats(src.detected)


def test_describe_formats_of_nothing() -> None:
    assert describe_formats({}) == "nothing recognisable"
