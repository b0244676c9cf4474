"""The sample log: format, rotation, torn lines, durability under kill -9, and a full disk."""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import sys
import time
from pathlib import Path

import pytest

from companiond.boat.recorder import Recorder
from companiond.samplelog import RecorderError, read_records, read_samples


def _files(directory: Path, pattern: str = "*.jsonl") -> list[Path]:
    return sorted(directory.glob(pattern))


def _sample(i: int) -> dict[str, object]:
    return {"t": 1_700_000_000.0 + i, "mono": float(i), "n": float(i), "e": -float(i), "leg": 0}


async def test_round_trip_with_header_and_null_for_nan(tmp_path: Path) -> None:
    async with Recorder(tmp_path, name="run", metadata={"rate_hz": 10.0}) as rec:
        rec.write(_sample(0))
        rec.write({**_sample(1), "xte_m": math.nan, "setpoint": {"n": math.inf, "e": 1.0}})
    files = _files(tmp_path)
    assert [f.name for f in files] == ["run-000.jsonl"]
    records = list(read_records(files))
    assert records[0]["type"] == "header"
    assert records[0]["version"] == 1
    assert records[0]["rate_hz"] == 10.0
    samples = list(read_samples([tmp_path]))
    assert [s["n"] for s in samples] == [0.0, 1.0]
    assert all(s["type"] == "sample" for s in samples)
    assert samples[1]["xte_m"] is None
    assert samples[1]["setpoint"] == {"n": None, "e": 1.0}
    assert rec.stats().records == 2
    assert rec.stats().error is None


async def test_rotation_by_size_keeps_every_sample_in_order(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, name="rot", rotate_bytes=2000)
    async with rec:
        for i in range(200):
            rec.write(_sample(i))
            if i % 50 == 49:
                await rec.flush()
    files = _files(tmp_path, "rot-*.jsonl")
    assert len(files) >= 5
    assert rec.paths == files
    for f in files:
        first = json.loads(f.read_text().splitlines()[0])
        assert first["type"] == "header"
        assert first["part"] == int(f.stem.rsplit("-", 1)[1])
        # Rotation happens at the first record past the size, so a file overshoots by one line.
        assert f.stat().st_size < 2000 + 200
    assert [s["mono"] for s in read_samples(files)] == [float(i) for i in range(200)]


def test_torn_last_line_is_skipped_and_a_bad_middle_line_too(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, name="torn")
    for i in range(3):
        rec.write(_sample(i))
    rec.close_sync()
    path = tmp_path / "torn-000.jsonl"
    text = path.read_text().splitlines(keepends=True)
    path.write_text(text[0] + "{garbage\n" + "".join(text[1:]) + '{"type": "sample", "n": 9')
    assert [s["n"] for s in read_samples([path])] == [0.0, 1.0, 2.0]


def test_missing_file_and_newer_version_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(RecorderError, match="cannot open"):
        list(read_samples([tmp_path / "nope.jsonl"]))
    future = tmp_path / "future.jsonl"
    future.write_text('{"type": "header", "version": 99}\n')
    with pytest.raises(RecorderError, match="version 99"):
        list(read_samples([future]))


_CHILD = """
import asyncio, sys, time
from pathlib import Path
from companiond.boat.recorder import Recorder

async def main() -> None:
    async with Recorder(Path(sys.argv[1]), name="crash", flush_interval_s=1.0) as rec:
        print("ready", flush=True)
        while True:
            rec.write({"mono": time.monotonic(), "n": 0.0, "e": 0.0})
            await asyncio.sleep(0.1)

asyncio.run(main())
"""


async def test_kill_9_loses_at_most_one_second(tmp_path: Path) -> None:
    child = await asyncio.create_subprocess_exec(
        sys.executable, "-c", _CHILD, str(tmp_path), stdout=asyncio.subprocess.PIPE
    )
    try:
        assert child.stdout is not None
        assert (await child.stdout.readline()).strip() == b"ready"
        await asyncio.sleep(2.7)
        killed_at = time.monotonic()
        child.send_signal(signal.SIGKILL)
        await asyncio.wait_for(child.wait(), 10)
    finally:
        if child.returncode is None:
            child.kill()
            await child.wait()
    samples = list(read_samples([tmp_path]))
    assert len(samples) >= 10
    # CLOCK_MONOTONIC is system-wide, so the child's stamps compare with ours. One flush
    # period plus one 0.1 s sample period is the most a kill may cost.
    lost_s = killed_at - samples[-1]["mono"]
    assert 0.0 <= lost_s <= 1.1 + 0.15


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="/dev/full is not available")
async def test_full_disk_is_reported_and_never_raises(tmp_path: Path) -> None:
    # The first part file is /dev/full: every write to it fails with ENOSPC.
    (tmp_path / "full-000.jsonl").symlink_to("/dev/full")
    rec = Recorder(tmp_path, name="full")
    async with rec:
        rec.write(_sample(0))
        await rec.flush()
        stats = rec.stats()
        assert stats.error is not None
        assert "space" in stats.error.lower()
        assert stats.dropped == 0  # kept for the next flush, not lost
        assert stats.buffered == 1
        assert stats.records == 0
        # The next flush moves to a fresh file, recovers, and writes the kept sample too.
        rec.write(_sample(1))
        await rec.flush()
        assert rec.stats().error is None
        assert rec.stats().dropped == 0
    assert [s["n"] for s in read_samples([tmp_path / "full-001.jsonl"])] == [0.0, 1.0]


def test_a_disk_that_stays_full_keeps_only_the_newest_samples(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    rec = Recorder(blocker / "logs", name="x", max_buffer=10)
    for i in range(25):  # a flush a sample, each failing (the directory cannot exist)
        rec._write_batch([_sample(i)])
    stats = rec.stats()
    assert stats.error is not None
    assert stats.buffered == 10  # kept for a retry, the newest
    assert stats.dropped == 15  # the oldest, counted
    rec.close_sync()  # the last try fails too: what was kept is lost, and counted
    assert rec.stats().dropped == 25
    assert rec.stats().buffered == 0


async def test_unwritable_directory_is_reported(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    async with Recorder(blocker / "logs", name="x") as rec:
        rec.write(_sample(0))
        await rec.flush()
        assert rec.stats().error is not None
        assert rec.stats().dropped == 0
    assert rec.stats().dropped == 1  # the close's last try failed too


def test_buffer_is_bounded(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, name="b", max_buffer=10)
    for i in range(25):
        rec.write(_sample(i))
    assert rec.stats().buffered == 10
    assert rec.stats().dropped == 15
    rec.close_sync()
    assert [s["mono"] for s in read_samples([tmp_path])] == [float(i) for i in range(15, 25)]


def test_flush_interval_over_one_second_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="at most 1 s"):
        Recorder(tmp_path, flush_interval_s=2.0)
    assert os.listdir(tmp_path) == []
