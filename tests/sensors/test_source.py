"""SerialLineSource over real pseudo-terminals and a real TCP socket."""

from __future__ import annotations

import asyncio
import dataclasses
import os
import random
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from companiond.config import SensorConfig
from companiond.sensors.nmea import parse_sentence, with_checksum
from companiond.sensors.readings import Depth, Reading, WaterSpeed, Wind
from companiond.sensors.source import READ_BATCH_S, SerialLineSource
from tests.sensors.conftest import Pty, wait_for

MWV = with_checksum("WIMWV,214.8,R,10.0,N,A") + "\r\n"
VBW = with_checksum("VWVBW,2.50,-0.30,A,,,V") + "\r\n"
DPT = with_checksum("SDDPT,4.5,0.3") + "\r\n"


def _cfg(port: str, **kw: Any) -> SensorConfig:
    kw.setdefault("reconnect_min_s", 0.05)
    kw.setdefault("reconnect_max_s", 0.2)
    return SensorConfig(name="weathershield", port=port, baudrate=4800, **kw)


def _repoint(link: Path, target: str) -> None:
    """Atomically re-point a symlink, as udev does when a USB adapter comes back."""
    tmp = link.with_suffix(".new")
    os.symlink(target, tmp)
    os.replace(tmp, link)


async def test_realistic_rates_arrive_as_readings(
    ptys: Callable[[], Pty], loop_errors: list[dict[str, Any]]
) -> None:
    pty = ptys()
    got: list[Reading] = []
    async with SerialLineSource(_cfg(pty.path), got.append) as src:
        await wait_for(lambda: src.counters().connected, "the port to open")
        # 2 s of a weather station and paddle wheels: MWV 4 Hz, VBW 2 Hz, DPT 1 Hz.
        for tick in range(8):
            pty.write(MWV)
            if tick % 2 == 0:
                pty.write(VBW)
            if tick % 4 == 0:
                pty.write(DPT)
            await asyncio.sleep(0.25)
        await wait_for(lambda: len(got) == 14, "14 readings")
        c = src.counters()
    assert not src.counters().connected
    winds = [r for r in got if isinstance(r, Wind)]
    waters = [r for r in got if isinstance(r, WaterSpeed)]
    depths = [r for r in got if isinstance(r, Depth)]
    assert (len(winds), len(waters), len(depths)) == (8, 4, 2)
    assert winds[0].speed_m_s == 10.0 * 1852 / 3600
    assert waters[0].transverse_m_s is not None
    assert waters[0].transverse_m_s < 0  # to port
    assert depths[0].depth_m == 4.5
    assert all(r.port == "weathershield" for r in got)
    times = [r.t for r in got]
    assert times == sorted(times)
    assert (c.lines, c.parsed, c.bad_checksum, c.reconnects) == (14, 14, 0, 0)
    assert c.last_seen is not None
    assert c.last_seen == c.last_reading
    assert loop_errors == []


async def test_bytes_split_across_reads_and_bad_lines_counted(ptys: Callable[[], Pty]) -> None:
    pty = ptys()
    got: list[Reading] = []
    async with SerialLineSource(_cfg(pty.path), got.append) as src:
        await wait_for(lambda: src.counters().connected, "the port to open")
        for i in range(0, len(MWV), 3):
            pty.write(MWV[i : i + 3])
            await asyncio.sleep(0.005)
        pty.write("noise$WIMWV,214.8,R,0.1,K,A*29\r\n")  # bad checksum
        pty.write(with_checksum("GPGGA,1,2") + "\r\n")  # unknown
        pty.write(b"$WIMWV,\xff\xfe,R*00\r\n")  # salt water in the connector
        pty.write("$" + "X" * 400 + "\r\n")  # overlong
        pty.write(with_checksum("WIMWV,999,R,1,N,A") + "\r\n")  # malformed
        pty.write(with_checksum("WIMWV,1,R,1,N,V") + "\r\n")  # void
        pty.write(DPT)
        await wait_for(lambda: src.counters().lines == 7, "7 framed lines")
        c = src.counters()
    assert [type(r) for r in got] == [Wind, Depth]
    assert c.parsed == 2
    assert (c.bad_checksum, c.unknown_sentence, c.non_ascii, c.overlong, c.malformed) == (
        1,
        1,
        1,
        1,
        1,
    )
    assert c.no_data == 1
    d = c.as_dict()
    assert d["overlong"] == 1
    assert d["connected"] is True


async def test_device_replaced_at_same_path_reconnects_and_resumes(
    ptys: Callable[[], Pty], tmp_path: Path, loop_errors: list[dict[str, Any]]
) -> None:
    link = tmp_path / "ttyWeather"
    first = ptys()
    os.symlink(first.path, link)
    got: list[Reading] = []
    async with SerialLineSource(_cfg(str(link)), got.append) as src:
        await wait_for(lambda: src.counters().connected, "the first open")
        for _ in range(3):
            first.write(MWV)
        await wait_for(lambda: len(got) == 3, "3 readings from the first device")

        first.write("$WIMWV,214.8,R,1")  # the cable comes out mid-sentence
        await asyncio.sleep(0.05)
        first.close()
        await wait_for(lambda: not src.counters().connected, "the loss to be noticed")
        assert src.counters().last_error is not None

        second = ptys()
        _repoint(link, second.path)
        await wait_for(lambda: src.counters().reconnects == 1, "the reconnect")
        await wait_for(lambda: src.counters().connected, "connected again")
        for _ in range(3):
            second.write(DPT)
        await wait_for(lambda: len(got) == 6, "3 readings from the new device")
        task = src._task
        assert task is not None
        assert not task.done()  # nothing escaped the reader
        c = src.counters()
    assert [type(r) for r in got] == [Wind] * 3 + [Depth] * 3
    assert c.reconnects == 1
    assert c.bad_checksum == 0  # the half sentence was not glued to the new device's first line
    assert c.malformed == 0
    assert loop_errors == []


async def test_missing_device_is_retried_until_it_appears(
    ptys: Callable[[], Pty], tmp_path: Path
) -> None:
    link = tmp_path / "ttyUSB7"
    got: list[Reading] = []
    async with SerialLineSource(_cfg(str(link)), got.append) as src:
        await wait_for(lambda: src.counters().open_failures >= 3, "repeated open attempts")
        c = src.counters()
        assert not c.connected
        assert c.last_error is not None
        assert "ttyUSB7" in c.last_error
        pty = ptys()
        os.symlink(pty.path, link)
        await wait_for(lambda: src.counters().connected, "the device to be found")
        pty.write(MWV)
        await wait_for(lambda: len(got) == 1, "a reading")
    assert src.counters().reconnects == 0  # the first successful open is not a reconnect


async def test_socket_url_source_reads_and_reconnects(
    loop_errors: list[dict[str, Any]],
) -> None:
    """A `socket://` pyserial URL (a serial-to-TCP bridge) behaves like a serial port."""
    writers: list[asyncio.StreamWriter] = []

    async def instrument(_r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        writers.append(w)
        w.write((MWV + VBW).encode())
        await w.drain()

    server = await asyncio.start_server(instrument, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    got: list[Reading] = []
    try:
        async with SerialLineSource(_cfg(f"socket://127.0.0.1:{port}"), got.append) as src:
            await wait_for(lambda: len(got) == 2, "2 readings over TCP")
            writers[0].close()  # the bridge drops the connection
            await wait_for(lambda: src.counters().reconnects == 1, "the TCP reconnect")
            await wait_for(lambda: len(got) == 4, "readings after reconnecting")
    finally:
        for w in writers:
            w.close()
        server.close()
        await server.wait_closed()
    assert [type(r) for r in got] == [Wind, WaterSpeed, Wind, WaterSpeed]
    assert loop_errors == []


async def test_refused_socket_is_retried_with_backoff() -> None:
    from tests.support.net import free_tcp_port

    src = SerialLineSource(_cfg(f"socket://127.0.0.1:{free_tcp_port()}", reconnect_max_s=0.1))
    async with src:
        await wait_for(lambda: src.counters().open_failures >= 3, "retries")
    c = src.counters()
    assert not c.connected
    assert c.last_error is not None
    assert "refused" in c.last_error.lower()


async def test_a_failing_consumer_does_not_stop_the_reader(ptys: Callable[[], Pty]) -> None:
    pty = ptys()
    calls: list[Reading] = []

    def broken(r: Reading) -> None:
        calls.append(r)
        raise RuntimeError("consumer bug")

    async with SerialLineSource(_cfg(pty.path), broken) as src:
        await wait_for(lambda: src.counters().connected, "the port to open")
        pty.write(MWV + MWV + MWV)
        await wait_for(lambda: len(calls) == 3, "3 deliveries")
        assert src.counters().parsed == 3


async def test_stopping_during_open_leaks_no_file_descriptor(ptys: Callable[[], Pty]) -> None:
    pty = ptys()
    before = len(os.listdir("/proc/self/fd"))
    for _ in range(20):
        async with SerialLineSource(_cfg(pty.path)):
            await asyncio.sleep(0)  # stop while the open is still in its worker thread
    await wait_for(lambda: len(os.listdir("/proc/self/fd")) <= before, "every port closed")


# pyserial's own RFC 2217 client still calls Thread.setDaemon/setName.
@pytest.mark.filterwarnings("ignore:set(Daemon|Name)\\(\\) is deprecated:DeprecationWarning")
async def test_rfc2217_url_source_reads_and_reconnects(
    ptys: Callable[[], Pty], loop_errors: list[dict[str, Any]]
) -> None:
    """An `rfc2217://` port (a networked serial server) is read, and survives a hang-up."""
    from tests.sensors.rfc2217 import Rfc2217Server

    pty = ptys()
    server = Rfc2217Server(pty.path)
    got: list[Reading] = []
    try:
        async with SerialLineSource(_cfg(f"rfc2217://127.0.0.1:{server.port}"), got.append) as src:
            await wait_for(lambda: src.counters().connected, "the RFC 2217 negotiation")
            await asyncio.sleep(0.2)  # the server opens its side of the pty
            pty.write(MWV + DPT)
            await wait_for(lambda: len(got) == 2, "2 readings over RFC 2217")
            await asyncio.to_thread(server.drop_clients)
            await wait_for(lambda: src.counters().reconnects == 1, "the RFC 2217 reconnect")
            await asyncio.sleep(0.2)
            pty.write(VBW)
            await wait_for(lambda: len(got) == 3, "a reading after reconnecting")
    finally:
        await asyncio.to_thread(server.close)
    assert [type(r) for r in got] == [Wind, Depth, WaterSpeed]
    assert loop_errors == []


async def test_a_failing_recorder_does_not_stop_the_readings(
    ptys: Callable[[], Pty], caplog: pytest.LogCaptureFixture
) -> None:
    pty = ptys()
    got: list[Reading] = []

    def disk_full(_t: float, _line: bytes) -> None:
        raise OSError(28, "No space left on device")

    async with SerialLineSource(_cfg(pty.path), got.append, on_line=disk_full) as src:
        await wait_for(lambda: src.counters().connected, "the port to open")
        for _ in range(3):
            pty.write(MWV)
            await asyncio.sleep(0.02)
        await wait_for(lambda: len(got) == 3, "3 readings despite the recorder")
    assert sum("recording a line failed" in r.message for r in caplog.records) == 1


async def test_salt_water_bit_flips_are_never_accepted(ptys: Callable[[], Pty]) -> None:
    """Single-bit errors anywhere in a sentence: every intact line arrives, no damaged one."""
    rng = random.Random(20261214)
    originals = [
        with_checksum(f"WIMWV,{rng.uniform(0, 359):.1f},R,{rng.uniform(0, 30):.1f},N,A").encode()
        if i % 3
        else with_checksum(
            f"VWVBW,{rng.uniform(-1, 5):.2f},{rng.uniform(-1, 1):.2f},A,,,V"
        ).encode()
        for i in range(600)
    ]
    damaged = set(rng.sample(range(len(originals)), 200))
    stream = bytearray()
    for i, original in enumerate(originals):
        line = bytearray(original)
        if i in damaged:
            pos = rng.randrange(len(line))  # anywhere from '$' to the checksum's last digit
            line[pos] ^= 1 << rng.randrange(8)
        stream += line + b"\r\n"
    want = [
        parse_sentence(line, 0.0, "weathershield")
        for i, line in enumerate(originals)
        if i not in damaged
    ]

    pty = ptys()
    got: list[Reading] = []
    async with SerialLineSource(_cfg(pty.path), got.append) as src:
        await wait_for(lambda: src.counters().connected, "the port to open")
        for i in range(0, len(stream), 512):
            pty.write(bytes(stream[i : i + 512]))
            await asyncio.sleep(0.005)  # let the reader drain the pty's 4 KiB buffer
        await wait_for(lambda: len(got) >= len(want), f"{len(want)} readings")
        await asyncio.sleep(0.1)
        c = src.counters()
    assert [dataclasses.replace(r, t=0.0) for r in got] == want
    assert c.parsed == len(want)
    rejected = c.bad_checksum + c.non_ascii + c.malformed + c.unknown_sentence
    assert rejected <= len(damaged)
    # A flipped '$' turns a line into noise before any start delimiter: dropped, not a line.
    assert rejected >= len(damaged) - 20


async def test_ports_share_one_batched_reader_and_one_unplugged_spares_the_others(
    ptys: Callable[[], Pty], loop_errors: list[dict[str, Any]], monkeypatch: pytest.MonkeyPatch
) -> None:
    a, b = ptys(), ptys()
    got_a: list[Reading] = []
    got_b: list[Reading] = []
    chunks: list[int] = []
    real = SerialLineSource._on_data

    def counted(self: SerialLineSource, data: bytes) -> None:
        if self.config.port == b.path:
            chunks.append(len(data))
        real(self, data)

    monkeypatch.setattr(SerialLineSource, "_on_data", counted)
    async with (
        SerialLineSource(_cfg(a.path), got_a.append) as src_a,
        SerialLineSource(_cfg(b.path), got_b.append) as src_b,
    ):
        await wait_for(lambda: src_a.counters().connected and src_b.counters().connected)
        # 3000 lines in 2 KiB writes as fast as the pty takes them: all arrive, in reads of
        # many lines each (one per line would be 3000 loop wakeups).
        burst = (MWV * 3000).encode()
        os.set_blocking(b.master, False)
        sent = 0
        while sent < len(burst):
            try:
                sent += os.write(b.master, burst[sent : sent + 2048])
            except BlockingIOError:
                await asyncio.sleep(0.01)  # the pty is full until the next batch
        await wait_for(lambda: len(got_b) == 3000, "3000 readings from b")
        assert sum(chunks) == len(burst)
        # An instrument's pace, a line every 5 ms: read on the batch tick, not line by line.
        chunks.clear()
        t0 = time.monotonic()
        for _ in range(50):
            b.write(MWV)
            await asyncio.sleep(0.005)
        await wait_for(lambda: len(got_b) == 3050, "50 more readings from b")
        ticks = (time.monotonic() - t0) / READ_BATCH_S + 2
        assert len(chunks) <= ticks < 50
        a.write(MWV)
        await wait_for(lambda: len(got_a) == 1, "a reading from a")
        a.close()
        await wait_for(lambda: not src_a.counters().connected, "a's loss to be noticed")
        for _ in range(5):
            b.write(DPT)
        await wait_for(lambda: len(got_b) == 3055, "b to read on after a was unplugged")
        assert src_b.counters().reconnects == 0
    assert loop_errors == []
