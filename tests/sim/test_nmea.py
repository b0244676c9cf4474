"""The sim's instruments on a real pseudo-terminal, parsed with pynmeagps."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import os
import time
from pathlib import Path
from typing import Any

import pytest
from pynmeagps import NMEAReader, exceptions

from companiond import geo
from companiond.sim.nmea import MAX_PENDING, checksum, corrupt, mwv, sentence
from companiond.sim.runner import SimBoat, SimOptions
from tests.support.net import free_udp_port


def options(**kw: object) -> SimOptions:
    return SimOptions(mavlink=f"udpout:127.0.0.1:{free_udp_port()}", **kw)  # type: ignore[arg-type]


async def read_lines(path: str, seconds: float) -> list[tuple[float, bytes]]:
    """(arrival time, line) for every line read from the serial device in `seconds`."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY)
    buf, out = b"", []
    try:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            try:
                chunk = os.read(fd, 4096)
            except BlockingIOError:
                chunk = b""
            if not chunk:
                await asyncio.sleep(0.01)
                continue
            buf += chunk
            *lines, buf = buf.split(b"\n")
            now = time.monotonic()
            out += [(now, line + b"\n") for line in lines]
    finally:
        os.close(fd)
    return out


def parse(line: bytes) -> Any:
    return NMEAReader.parse(line, validate=1)  # VALCKSUM


def test_checksum_is_the_xor_of_the_body() -> None:
    assert checksum("GPGLL,4916.45,N,12311.12,W,225444,A") == "31"
    line = sentence(mwv(45.0, 7.0))
    assert line.endswith(b"\r\n")
    msg = parse(line)
    assert msg.msgID == "MWV"
    assert msg.speed == pytest.approx(geo.m_s_to_knots(7.0), abs=0.05)


def test_corrupt_lines_do_not_pass_as_good_ones() -> None:
    import numpy as np

    rng = np.random.default_rng(1)
    good = sentence(mwv(45.0, 7.0))
    for _ in range(50):
        bad = corrupt(good, rng)
        assert bad != good
        with contextlib.suppress(exceptions.NMEAParseError, exceptions.NMEAMessageError):
            msg = parse(bad)
            assert msg is None or msg.speed != "13.6"


async def test_pty_lines_parse_with_valid_checksums_and_match_the_truth(tmp_path: Path) -> None:
    link = tmp_path / "ttyNMEA"
    opts = options(wind_m_s=7.0, wind_from_deg=90.0, gusts=False, serial_link=link)
    async with SimBoat(opts) as boat:
        assert link.is_symlink()
        assert os.readlink(link) == boat.pty_path
        lines = await read_lines(str(link), 2.6)
    assert not link.exists()
    kinds: dict[str, list[Any]] = {}
    for _, line in lines:
        msg = parse(line)
        assert msg is not None, line
        kinds.setdefault(msg.msgID, []).append(msg)
    assert set(kinds) == {"MWV", "VBW", "VHW", "DPT", "DBT"}
    assert 8 <= len(kinds["MWV"]) <= 12  # 4 Hz
    assert 4 <= len(kinds["VBW"]) <= 6  # 2 Hz
    assert 2 <= len(kinds["DPT"]) <= 3  # 1 Hz
    # At rest, heading north, wind from the east: apparent wind from 90° off the bow.
    angles = [float(m.angle) for m in kinds["MWV"]]
    speeds = [float(m.speed) for m in kinds["MWV"]]
    assert abs(sum(angles) / len(angles) - 90.0) < 5.0
    assert abs(sum(speeds) / len(speeds) - geo.m_s_to_knots(7.0)) < 0.8
    assert all(m.reference == "R" for m in kinds["MWV"])
    water = [float(m.longwaterspd) for m in kinds["VBW"]]
    assert max(abs(w) for w in water) < 0.4  # knots; the hull barely moves
    dpt = kinds["DPT"][0]
    water_depth = float(dpt.depth) + float(dpt.offset)
    assert water_depth == pytest.approx(boat.truth().depth, abs=0.3)


async def test_corrupt_lines_and_dropouts_are_injected_and_the_sim_keeps_going() -> None:
    async with SimBoat(options(corrupt_rate=0.4, dropout_every_s=2.0, dropout_s=1.0, seed=3)) as b:
        lines = await read_lines(b.pty_path, 4.2)
        steps = b.steps
        await asyncio.sleep(0.2)
        assert b.steps > steps
    bad = 0
    for _, line in lines:
        try:
            parse(line)
        except (exceptions.NMEAParseError, exceptions.NMEAMessageError, UnicodeDecodeError):
            bad += 1
    assert bad >= 3
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(lines)]
    assert max(gaps) > 0.7  # the silences


async def test_a_reader_that_never_reads_costs_nothing_and_gets_recent_data() -> None:
    async with SimBoat(options()) as boat:
        await asyncio.sleep(6.0)  # ~1.3 kB written, nobody reading
        assert boat.instruments.lines_written >= 50
        steps = boat.steps
        lines = await read_lines(boat.pty_path, 0.3)
        assert boat.steps > steps
    # What was waiting is at most a UART's worth, not six seconds of backlog.
    assert sum(len(line) for _, line in lines) < MAX_PENDING + 600


async def test_mwv_in_metres_per_second() -> None:
    async with SimBoat(options(wind_m_s=7.0, wind_from_deg=90.0, gusts=False, mwv_unit="M")) as b:
        lines = await read_lines(b.pty_path, 1.2)
    mwvs = [m for m in (parse(line) for _, line in lines) if m.msgID == "MWV"]
    assert mwvs
    assert all(m.speedu == "M" for m in mwvs)
    assert sum(float(m.speed) for m in mwvs) / len(mwvs) == pytest.approx(7.0, abs=0.5)


async def test_wind_and_current_change_live() -> None:
    async with SimBoat(options(gusts=False, uniform_current=True)) as boat:
        boat.set_current(0.4, 90.0)
        boat.set_wind(6.0, 0.0)
        await asyncio.sleep(0.3)
        truth = boat.truth()
        assert (truth.current_n, truth.current_e) == pytest.approx((0.0, 0.4), abs=1e-9)
        assert (truth.wind_n, truth.wind_e) == pytest.approx((-6.0, 0.0), abs=1e-9)
        with pytest.raises(ValueError, match="current"):
            boat.set_current(float("nan"), 0.0)
        await asyncio.sleep(1.0)
        assert boat.truth().e > 0.2  # engine off: it drifts with the water
