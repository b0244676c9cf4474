"""Real instrument logs (tests/data/nmea, sources in tests/data/README.md): counts and values.

Each log is replayed through the live path (`ReplaySource` -> `LineCounter` ->
`parse_sentence`), and every line's fate is counted by sentence type. The expected counts
were read off the files by eye and by `grep -c`; pynmeagps, an independent parser, checks
every value we decode (VWR, VWT, DBS and DBK, which it does not define, are given to it as
user-defined payloads, so it still does the splitting and the number conversion).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pytest
from pynmeagps import NMEAReader

from companiond.geo import KMH_M_S, KNOT_M_S
from companiond.sensors.counting import LineCounter
from companiond.sensors.nmea import LineFramer, NmeaError, checksum, parse_sentence
from companiond.sensors.readings import Depth, Reading, WaterSpeed, Wind
from companiond.sensors.replay import ReplaySource, describe_formats

DATA = Path(__file__).resolve().parents[1] / "data" / "nmea"

# file -> (lines, parsed, no_data, unknown, lines per sentence type)
EXPECTED: dict[str, tuple[int, int, int, int, dict[str, int]]] = {
    # canboat n2kd re-emitting NMEA 2000 as 0183: numeric talkers (N2K source addresses),
    # MWV without its status field, DBS and DBT with feet/metres/fathoms.
    "signalk-n2kd-merrimac.log": (
        100, 31, 0, 69, {"MWV": 26, "HDG": 23, "HDM": 46, "DBS": 3, "DBT": 2},
    ),
    # A Navico GoFree gateway: GPS, AIS, B&G-style SD/WI/II talkers, MWV R and T, MWD, and a
    # VLW mangled by the gateway itself (valid checksum, nonsense fields: unknown type VLW).
    "signalk-gofree-merrimac.log": (
        121, 18, 0, 103,
        {
            "VDM": 32, "GGA": 3, "GLL": 3, "GSA": 3, "GSV": 9, "RMC": 3, "VTG": 3, "ZDA": 3,
            "AAM": 3, "APB": 3, "BOD": 3, "RMB": 3, "XTE": 3, "DBT": 3, "DPT": 3, "MTW": 3,
            "VLW": 3, "VHW": 3, "HDG": 20, "MWD": 3, "MWV": 6, "XDR": 3,
        },
    ),
    # A Digital Yacht NAIS-300 AIS transponder: nothing companiond reads, all counted.
    "signalk-nais300-merrimac.log": (
        29, 0, 0, 29, {"VDM": 24, "VDO": 2, "SSD": 1, "VSD": 1, "TXT": 1},
    ),
    # One line per dialect from the SignalK parser's tests; `$PIVWR` has the proprietary
    # prefix P and is not read as VWR; DBK and MWD (magnetic only) with empty data are no_data.
    "signalk-parser-dialects.nmea": (
        11, 8, 2, 1, {"VWR": 1, "PIVWR": 1, "VWT": 4, "DBK": 2, "MWD": 3},
    ),
}  # fmt: skip


def _lines(name: str) -> list[bytes]:
    raw = (DATA / name).read_bytes().splitlines()
    return [line for line in raw if line and not line.startswith(b"#")]


async def _replay(path: Path) -> tuple[ReplaySource, list[Reading]]:
    got: list[Reading] = []
    src = ReplaySource(path, got.append, speed=None)
    await src.run()
    return src, got


@pytest.mark.parametrize("name", sorted(EXPECTED))
async def test_real_log_counts_per_sentence_type(name: str) -> None:
    lines, parsed, no_data, unknown, types = EXPECTED[name]
    src, got = await _replay(DATA / name)
    c = src.counters()["replay"]
    assert (c.lines, c.parsed, c.no_data, c.unknown_sentence) == (lines, parsed, no_data, unknown)
    assert (c.bad_checksum, c.malformed, c.overlong, c.non_ascii) == (0, 0, 0, 0)
    assert c.sentences == types
    assert len(got) == parsed
    # The unknown types are named, for the state; the read ones are not among them.
    assert set(c.unknown_types) <= set(types)
    assert not {"MWV", "MWD", "VWR", "VWT", "DBT", "DBS", "DBK", "DPT", "VHW"} & set(
        c.unknown_types
    )
    assert src.detected == {"bare": lines}


_USER = {
    "VWR": {
        "angle": "DE", "side": "CH", "speedN": "DE", "speedNu": "CH", "speedM": "DE",
        "speedMu": "CH", "speedK": "DE", "speedKu": "CH",
    },
    "DBS": {"ft": "DE", "ftu": "CH", "m": "DE", "mu": "CH", "fa": "DE", "fau": "CH"},
}  # fmt: skip
_USER["VWT"] = _USER["VWR"]
_USER["DBK"] = _USER["DBS"]
_SPEED = {"N": KNOT_M_S, "M": 1.0, "K": KMH_M_S}


def _oracle(line: bytes) -> Any:
    return NMEAReader.parse(line, userdefined=_USER)


def _check_wind(ours: Wind, msg: Any) -> None:
    kind = msg.msgID
    if kind == "MWV":
        assert math.degrees(ours.angle_rad) == pytest.approx(float(msg.angle) % 360.0)
        assert ours.speed_m_s == pytest.approx(float(msg.speed) * _SPEED[msg.speedu])
        assert ours.reference == msg.reference
    elif kind == "MWD":
        assert math.degrees(ours.angle_rad) == pytest.approx(float(msg.dirT))
        speed = msg.speedM if msg.speedM != "" else float(msg.speedN) * KNOT_M_S
        assert ours.speed_m_s == pytest.approx(float(speed))
        assert ours.reference == "N"
    else:
        off = float(msg.angle) if msg.side == "R" else 360.0 - float(msg.angle)
        assert math.degrees(ours.angle_rad) == pytest.approx(off % 360.0)
        for unit in ("M", "N", "K"):
            value = getattr(msg, f"speed{unit}")
            if value != "":
                assert ours.speed_m_s == pytest.approx(float(value) * _SPEED[unit])
                break
        assert ours.reference == ("R" if kind == "VWR" else "T")


def _check_depth(ours: Depth, msg: Any) -> None:
    if msg.msgID == "DPT":
        assert ours.depth_m == pytest.approx(float(msg.depth))
    elif msg.msgID == "DBT":
        assert ours.depth_m == pytest.approx(float(msg.depthm))
    else:
        assert ours.depth_m == pytest.approx(float(msg.m))
        assert ours.datum == ("surface" if msg.msgID == "DBS" else "keel")


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_every_value_of_the_real_logs_agrees_with_pynmeagps(name: str) -> None:
    checked = 0
    for line in _lines(name):
        ours = _reading(line)
        if ours is None:
            continue
        msg = _oracle(line)
        assert msg is not None
        if isinstance(ours, Wind):
            _check_wind(ours, msg)
        elif isinstance(ours, Depth):
            _check_depth(ours, msg)
        else:
            assert isinstance(ours, WaterSpeed)
            assert ours.longitudinal_m_s == pytest.approx(float(msg.spdN) * KNOT_M_S)
        checked += 1
    assert checked == EXPECTED[name][1]


def _reading(line: bytes) -> Reading | None:
    try:
        return parse_sentence(line, 0.0, "p")
    except NmeaError:
        return None


def test_serial_path_reads_the_log_with_spaces_after_the_checksum() -> None:
    """Gateways that pad the checksum with a space lose no line on the serial path."""
    lines = _lines("signalk-n2kd-merrimac.log")
    stream = b"".join(line + b" \r\n" for line in lines)
    framer = LineFramer()
    counter = LineCounter("serial", None)
    # Bytes arrive in odd-sized reads, as from a UART.
    for i in range(0, len(stream), 37):
        counter.handle(framer.feed(stream[i : i + 37]), 0.0)
    c = counter.snapshot(connected=True)
    assert (c.lines, c.parsed, c.unknown_sentence, c.bad_checksum) == (100, 31, 69, 0)


# -- the capture formats of the common loggers, wrapped around the real n2kd lines --------

T0 = 1721048988.683  # 2024-07-15T13:09:48.683Z
STEP = 0.125


def _iso(t: float) -> str:
    return datetime.fromtimestamp(t, UTC).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "+0000"


def _tag(t: float) -> str:
    body = f"s:N2K1,c:{round(t)}"
    return f"\\{body}*{checksum(body):02X}\\"


Wrap = Callable[[float, str], str]
FORMATS: dict[str, tuple[Wrap, set[str]]] = {
    # nmealogger (Kplex on a Raspberry Pi): ISO-8601 with a +0000 zone, then a TAB.
    "iso8601_tab": (lambda t, s: f"{_iso(t)}\t{s}", {"iso8601", "tab"}),
    # Loggers that stamp Unix milliseconds.
    "unix_ms": (lambda t, s: f"{round(t * 1000)} {s}", {"unix_ms", "space"}),
    # NMEA 4.10 / IEC 61162-450 tag blocks carrying the time (whole seconds).
    "tag_block": (lambda t, s: f"{_tag(t)}{s}", {"tag_block", "tag_block_time"}),
    # companiond's own recorder: Unix seconds and a port name.
    "recorder": (lambda t, s: f"{t:.3f} n2k {s}", {"unix_s", "space", "port"}),
}


@pytest.mark.parametrize("fmt", sorted(FORMATS))
async def test_capture_formats_replay_the_same_readings_and_say_which(
    fmt: str, tmp_path: Path
) -> None:
    wrap, kinds = FORMATS[fmt]
    lines = [line.decode() for line in _lines("signalk-n2kd-merrimac.log")]
    path = tmp_path / f"{fmt}.log"
    path.write_text("".join(wrap(T0 + i * STEP, s) + "\n" for i, s in enumerate(lines)))
    src, got = await _replay(path)
    _, bare = await _replay(DATA / "signalk-n2kd-merrimac.log")
    assert [(type(r), r.sentence) for r in got] == [(type(r), r.sentence) for r in bare]
    assert set(src.detected) == kinds
    assert all(n == len(lines) for n in src.detected.values())
    counts = next(iter(src.counters().values()))
    assert (counts.parsed, counts.unknown_sentence) == (31, 69)
    # Intervals are the log's: 2.5 s from the first reading to the last (whole seconds for
    # tag blocks, whose c: carries no fraction).
    span = got[-1].t - got[0].t
    index = [i for i, s in enumerate(lines) if _reading(s.encode()) is not None]
    want = (index[-1] - index[0]) * STEP
    assert span == pytest.approx(want, abs=1.0 if fmt == "tag_block" else 1e-3)
    text = describe_formats(src.detected)
    assert str(len(lines)) in text


async def test_a_damaged_tag_block_drops_its_line_and_is_counted(tmp_path: Path) -> None:
    good = "\\s:N2K1,c:1721048989*" + f"{checksum('s:N2K1,c:1721048989'):02X}"
    path = tmp_path / "tags.log"
    path.write_text(
        f"{good}\\$02MWV,327.6,R,1.89,N*62\n"
        "\\s:N2K1,c:1721048990*00\\$02MWV,327.6,R,1.89,N*62\n"  # wrong tag checksum
        "\\s:N2K1,c:1721048990$02MWV,327.6,R,1.89,N*62\n"  # never closed
        "2024-13-45T99:00:00Z $02MWV,327.6,R,1.89,N*62\n"  # not a date
    )
    src, got = await _replay(path)
    assert len(got) == 1
    c = src.counters()["replay"]
    assert c.bad_checksum == 1
    assert c.malformed == 2
