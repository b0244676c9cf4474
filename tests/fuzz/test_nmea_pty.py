"""NMEA fuzzing on a live pseudo-terminal: hostile bytes into a real pty that SensorHub reads.

Each case writes hypothesis-made bytes (garbage, NULs, non-UTF-8, truncated sentences, bad
checksums, huge lines, valid sentences with hostile fields: inf, nan, negative, huge) into
the pty, then one valid marker sentence. The reader must stay up, read the marker, deliver
no reading that is non-finite or out of range, and count what it dropped. Cases:
COMPANIOND_NMEA_PTY_CASES (default 300).
"""

from __future__ import annotations

import asyncio
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from companiond.config import SensorConfig
from companiond.sensors import SensorHub
from companiond.sensors.counting import PortCounters
from companiond.sensors.nmea import with_checksum
from companiond.sensors.readings import Depth, Reading, WaterSpeed, Wind
from tests.faults.relay import PtyRelay

CASES = int(os.environ.get("COMPANIOND_NMEA_PTY_CASES", "300"))
HOSTILE = ["inf", "-inf", "nan", "NaN", "-1", "-0.5", "1e308", "9" * 400, "1" * 40, "0x1F",
           "1_0", " 5", "", "--1", "+", "."]  # fmt: skip
TEMPLATES = [
    "WIMWV,{0},R,{1},N,A",
    "WIMWV,{0},T,{1},K,A",
    "WIMWV,10,R,{0},M,A",
    "VWVHW,,T,,M,{0},N,{1},K",
    "VWVHW,,T,,M,,N,{0},K",
    "VWVBW,{0},{1},A,,,V",
    "SDDPT,{0},{1}",
    "SDDBT,{0},f,{1},M,,F",
    "WIMWD,{0},T,,M,{1},N,,M",
]


# VBW speeds are signed (astern, to port): a negative pair, or a negative speed ahead with no
# transverse one, is a reading; every other hostile draw is a drop.
_SIGNED = {"-1", "-0.5"}


@st.composite
def _hostile_sentence(draw: st.DrawFn) -> tuple[bool, bytes]:
    template = draw(st.sampled_from(TEMPLATES))
    values = [draw(st.sampled_from(HOSTILE)), draw(st.sampled_from(HOSTILE))]
    line = with_checksum(template.format(*values)).encode("latin-1") + b"\r\n"
    ok_vbw = template.startswith("VWVBW") and values[0] in _SIGNED and values[1] in _SIGNED | {""}
    return not ok_vbw, line


def _valid(speed: float) -> bytes:
    return with_checksum(f"WIMWV,45.0,R,{speed:.2f},M,A").encode() + b"\r\n"


# Each chunk comes with whether it must be counted as a drop (bytes that are no sentence
# at all are framed as whatever lines they make, so no count is certain for them).
_truncated = st.builds(
    lambda cut, s: (False, _valid(s)[:cut]),
    st.integers(1, 25),
    st.floats(0, 30),
)
_bad_checksum = st.builds(
    lambda s, c: (True, _valid(s)[:-4] + c + b"\r\n"),
    st.floats(0, 30),
    st.sampled_from([b"00", b"ZZ", b"", b"1", b"GG"]),
)
_huge = st.builds(
    lambda n, end: (True, b"$WIMWV," + b"9" * n + end),
    st.integers(100, 20_000),
    st.sampled_from([b"", b"\r\n", b"*00\r\n"]),
)
_chunk = st.one_of(
    st.binary(max_size=300).map(lambda b: (False, b)),
    st.integers(1, 2000).map(lambda n: (False, b"\0" * n)),
    st.binary(min_size=1, max_size=100).map(lambda b: (False, bytes(x | 0x80 for x in b))),
    _truncated,
    _bad_checksum,
    _huge,
    _hostile_sentence(),
)


@dataclass
class _Live:
    runner: asyncio.Runner
    hub: SensorHub
    relay: PtyRelay
    task: asyncio.Task[None]
    readings: list[Reading] = field(default_factory=list)
    cases: int = 0


def _dropped(c: PortCounters) -> int:
    return c.bad_checksum + c.malformed + c.overlong + c.non_ascii + c.no_data


def _short(chunks: list[tuple[bool, bytes]]) -> str:
    return repr([c if len(c) < 120 else c[:60] + b"..." + c[-20:] for _, c in chunks])


def _sane(r: Reading) -> bool:
    if isinstance(r, Wind):
        return math.isfinite(r.speed_m_s) and 0 <= r.speed_m_s <= 100 and 0 <= r.angle_rad < 7
    if isinstance(r, WaterSpeed):
        t = r.transverse_m_s
        return (
            math.isfinite(r.longitudinal_m_s)
            and abs(r.longitudinal_m_s) <= 100
            and (t is None or (math.isfinite(t) and abs(t) <= 100))
            and (r.sentence != "VHW" or r.longitudinal_m_s >= 0)
        )
    assert isinstance(r, Depth)
    return math.isfinite(r.depth_m) and r.depth_m >= 0


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[_Live]:
    """One pty, one SensorHub reading it, kept across the cases on one event loop."""
    tmp: Path = tmp_path_factory.mktemp("nmea-pty")
    runner = asyncio.Runner()
    relay = PtyRelay(None, tmp / "nmea")
    runner.run(relay.__aenter__())
    hub = SensorHub([SensorConfig(name="fuzz", port=str(relay.link), baudrate=115200)])

    async def start() -> asyncio.Task[None]:
        task = asyncio.create_task(hub.run())
        for _ in range(100):
            if hub.counters()["fuzz"].connected:
                break
            await asyncio.sleep(0.02)
        return task

    task = runner.run(start())
    state = _Live(runner, hub, relay, task)
    hub.add_listener(state.readings.append)
    try:
        yield state
    finally:
        task.cancel()
        runner.run(asyncio.sleep(0.05))
        runner.run(relay.__aexit__(None, None, None))
        runner.close()


async def _marker_read(live: _Live, speed: float, within_s: float = 5.0) -> bool:
    deadline = asyncio.get_running_loop().time() + within_s
    while asyncio.get_running_loop().time() < deadline:
        if any(
            isinstance(r, Wind) and abs(r.speed_m_s - round(speed, 2)) < 1e-9
            for r in live.readings[-50:]
        ):
            return True
        await asyncio.sleep(0.005)
    return False


@settings(
    max_examples=CASES,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(chunks=st.lists(_chunk, min_size=1, max_size=6))
# Found by the full suite: a sentence begun, then cut off by the next one's `$` (not counted).
@example(chunks=[(True, b"$WIMWV," + b"9" * 120), (False, _valid(0.0))])
def test_hostile_bytes_on_a_live_pty_never_kill_the_reader(
    live: _Live, chunks: list[tuple[bool, bytes]]
) -> None:
    live.cases += 1
    marker = 50.0 + (live.cases % 4000) / 100.0  # m/s, distinct from the last 50 markers
    before = live.hub.counters()["fuzz"]
    # A drop is certain when the next chunk cannot glue itself onto it (no `$` to resync
    # on would be lost): the last chunk, or one followed by a line end or a `$`.
    must_drop = any(
        drop and (i == len(chunks) - 1 or chunks[i + 1][1][:1] in (b"$", b"\r", b"\n"))
        for i, (drop, _) in enumerate(chunks)
    )

    async def case() -> bool:
        for _, c in chunks:
            await live.relay.send(c)
        await live.relay.send(b"\r\n" + _valid(marker))
        return await _marker_read(live, marker)

    n_before = len(live.readings)
    assert live.runner.run(case()), f"the marker sentence after {_short(chunks)} was not read"
    assert not live.task.done(), "the hub's reader task ended"
    after = live.hub.counters()["fuzz"]
    assert after.connected
    assert after.reconnects == before.reconnects
    bad = [r for r in live.readings[n_before:] if not _sane(r)]
    assert not bad, f"insane readings from {_short(chunks)}: {bad}"
    if must_drop:
        assert _dropped(after) > _dropped(before), _short(chunks)


def test_a_negative_vhw_and_an_infinite_kmh_field_are_drops_not_readings(live: _Live) -> None:
    before = live.hub.counters()["fuzz"]
    n = len(live.readings)
    lines = [
        with_checksum("VWVHW,,T,,M,-2.0,N,,K"),
        with_checksum("VWVHW,,T,,M,,N,inf,K"),
        with_checksum("VWVHW,,T,,M,,N," + "9" * 400 + ",K"),
        with_checksum("WIMWV,45,R,inf,K,A"),
    ]

    async def send() -> bool:
        await live.relay.send("".join(line + "\r\n" for line in lines).encode())
        await live.relay.send(_valid(42.42))
        return await _marker_read(live, 42.42)

    assert live.runner.run(send())
    after = live.hub.counters()["fuzz"]
    # The 400-digit line is past the framer's line limit: overlong, not framed.
    assert (after.malformed - before.malformed, after.overlong - before.overlong) == (3, 1)
    assert [r for r in live.readings[n:] if not isinstance(r, Wind)] == []
