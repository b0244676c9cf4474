"""The crash-safe sample log's writer: JSON Lines, append-only, fsync'd at least once a second.

The format and its readers are in `companiond.samplelog`.

Durability: samples are buffered in memory and written, flushed and ``os.fsync``'d by a
worker thread at least every ``flush_interval_s`` (≤ 1 s), so ``kill -9`` or a power cut
loses at most that much. A write error (a full disk, a vanished USB stick) is logged and
reported in ``stats()``; the samples of that batch are kept and written again by the next
flush, to a new file (the failed one may end in a torn line, and may already hold some of
them: a reader can see a sample twice, never lose one it was given). The buffer is bounded
(``max_buffer`` records waiting, and as many kept for a retry): if the disk stays full, the
oldest samples are dropped (and counted) rather than letting memory grow. ``read_samples``
tolerates a torn last line, which is what a crash mid-write leaves behind.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import os
import threading
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from companiond import __version__
from companiond.samplelog import FORMAT_VERSION, encode_record

log = logging.getLogger(__name__)

# About 5 minutes at 10 Hz: enough to ride out a slow card, small enough to bound memory.
DEFAULT_MAX_BUFFER = 3000


@dataclass(frozen=True, slots=True)
class RecorderStats:
    """What the recorder has done so far, for the state and the logs."""

    path: str | None  # the file being written, or None before the first write
    files: int  # files opened so far
    records: int  # records durably written
    bytes: int  # bytes written to the current file
    dropped: int  # records lost to write errors or a full buffer
    buffered: int  # records waiting for the next flush
    error: str | None  # the last write error, cleared by the next good flush
    last_flush_mono: float | None

    def as_dict(self) -> dict[str, Any]:
        """A JSON-ready dict."""
        return {
            "path": self.path,
            "files": self.files,
            "records": self.records,
            "bytes": self.bytes,
            "dropped": self.dropped,
            "buffered": self.buffered,
            "error": self.error,
            "last_flush_mono": self.last_flush_mono,
        }


class Recorder:
    """Append-only JSON Lines sample log with periodic flush+fsync, rotation and bounded memory.

    Use as an async context manager (it runs its own flush task), or call ``run()`` inside
    a TaskGroup and ``close()`` at the end. ``write()`` never blocks and never raises on I/O.
    """

    def __init__(
        self,
        directory: Path,
        *,
        name: str | None = None,
        rotate_bytes: int = 64 * 1024 * 1024,
        flush_interval_s: float = 1.0,
        max_buffer: int = DEFAULT_MAX_BUFFER,
        metadata: Mapping[str, Any] | None = None,
    ) -> None:
        if not 0 < flush_interval_s <= 1.0:
            raise ValueError("flush_interval_s must be in (0, 1] so a crash loses at most 1 s")
        self.directory = Path(directory)
        self.name = name or time.strftime("companiond-%Y%m%dT%H%M%SZ", time.gmtime())
        self.rotate_bytes = rotate_bytes
        self.flush_interval_s = flush_interval_s
        self._metadata = dict(metadata or {})
        self._buffer: collections.deque[Mapping[str, Any]] = collections.deque()
        self._max_buffer = max_buffer
        self._io_lock = threading.Lock()  # one writer at a time: flush task vs close()
        self._file: IO[bytes] | None = None
        self._path: Path | None = None
        self._part = 0
        self._opened: list[Path] = []
        self._records = 0
        self._bytes = 0
        self._dropped = 0
        self._retry: list[bytes] = []  # encoded lines a failed write left, oldest first
        self._error: str | None = None
        self._last_flush: float | None = None
        self._task: asyncio.Task[None] | None = None
        self._closed = False

    # -- the tick side: cheap, never blocks ---------------------------------------------

    def write(self, record: Mapping[str, Any]) -> None:
        """Queue one record (a sample dict; ``type`` defaults to "sample"); never blocks."""
        if self._closed:
            return
        if len(self._buffer) >= self._max_buffer:
            self._buffer.popleft()
            self._dropped += 1
        if "type" not in record:
            record = {"type": "sample", **record}
        self._buffer.append(record)

    def stats(self) -> RecorderStats:
        """A snapshot of the counters."""
        return RecorderStats(
            path=str(self._path) if self._path is not None else None,
            files=len(self._opened),
            records=self._records,
            bytes=self._bytes,
            dropped=self._dropped,
            buffered=len(self._buffer) + len(self._retry),
            error=self._error,
            last_flush_mono=self._last_flush,
        )

    @property
    def paths(self) -> list[Path]:
        """Every file this recorder has written so far, in order."""
        return list(self._opened)

    # -- the flush side ------------------------------------------------------------------

    async def __aenter__(self) -> Recorder:
        self._task = asyncio.create_task(self.run(), name=f"recorder:{self.name}")
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()

    async def run(self) -> None:
        """Flush every ``flush_interval_s`` until cancelled; the final flush is ``close()``'s."""
        while True:
            await asyncio.sleep(self.flush_interval_s)
            await self.flush()

    async def flush(self) -> None:
        """Write, flush and fsync everything buffered, in a worker thread."""
        if not self._buffer:
            return
        batch = list(self._buffer)
        self._buffer.clear()
        # A cancellation here must not lose the batch: shield the thread's work.
        await asyncio.shield(asyncio.to_thread(self._write_batch, batch))

    async def close(self) -> None:
        """Stop the flush task, write what is left, close the file. Idempotent."""
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        if not self._closed:
            # Even when cancelled, the last samples matter: write them synchronously.
            batch = list(self._buffer)
            self._buffer.clear()
            self._closed = True
            await asyncio.to_thread(self._write_batch, batch, True)

    def close_sync(self) -> None:
        """Write what is left and close, from synchronous code (tests, atexit)."""
        batch = list(self._buffer)
        self._buffer.clear()
        self._closed = True
        self._write_batch(batch, True)

    # -- worker-thread I/O ----------------------------------------------------------------

    def _part_path(self, part: int) -> Path:
        return self.directory / f"{self.name}-{part:03d}.jsonl"

    def _header(self) -> dict[str, Any]:
        return {
            "type": "header",
            "version": FORMAT_VERSION,
            "created": time.time(),
            "name": self.name,
            "part": self._part,
            "companiond": __version__,
            **self._metadata,
        }

    def _open_next(self) -> IO[bytes]:
        self.directory.mkdir(parents=True, exist_ok=True)
        path = self._part_path(self._part)
        f = open(path, "ab")  # noqa: SIM115 - held open across flushes, closed in _close_file
        self._file, self._path = f, path
        self._opened.append(path)
        self._bytes = os.fstat(f.fileno()).st_size
        line = encode_record(self._header())
        f.write(line)
        self._bytes += len(line)
        return f

    def _close_file(self) -> None:
        f, self._file = self._file, None
        if f is not None:
            with contextlib.suppress(OSError):
                f.close()

    def _write_batch(self, batch: Iterable[Mapping[str, Any]], final: bool = False) -> None:
        with self._io_lock:
            lines, self._retry = self._retry, []
            for record in batch:
                try:
                    lines.append(encode_record(record))
                except (TypeError, ValueError):
                    # A caller bug (an unserialisable value) costs that record, not the batch.
                    log.exception("recorder: a record could not be encoded; dropped")
                    self._dropped += 1
            try:
                if lines:
                    f = self._file or self._open_next()
                    for line in lines:
                        if self._bytes >= self.rotate_bytes:
                            f = self._rotate()
                        f.write(line)
                        self._bytes += len(line)
                    f.flush()
                    os.fsync(f.fileno())
                    self._records += len(lines)
                    self._last_flush = time.monotonic()
                    if self._error is not None:
                        log.info("recorder: writing again to %s", self._path)
                    self._error = None
            except OSError as exc:
                # Keep them for the next flush, the newest `max_buffer` of them.
                over = max(0, len(lines) - self._max_buffer)
                self._dropped += over + (len(lines) - over if final else 0)
                self._retry = [] if final else lines[over:]
                message = f"{self._path or self.directory}: {exc.strerror or exc}"
                if message != self._error:
                    # A full disk is an operating condition, not a bug: no traceback.
                    log.error("recorder: cannot write the sample log: %s", message)  # noqa: TRY400
                # Start a fresh file after the first failure (the old one may end in a torn
                # line), but retry that same file while the failure lasts: a full disk must
                # not leave a trail of empty files behind.
                if self._error is None:
                    self._part += 1
                self._error = message
                self._close_file()
            if final:
                self._close_file()

    def _rotate(self) -> IO[bytes]:
        f = self._file
        if f is not None:
            f.flush()
            os.fsync(f.fileno())
        self._close_file()
        self._part += 1
        log.info("recorder: rotating to %s", self._part_path(self._part))
        return self._open_next()
