"""One serial port of NMEA 0183: open, read, frame, parse, count, and reconnect forever.

`SerialLineSource` owns one configured port (`SensorConfig`): a device path such as
`/dev/ttyUSB0` or any pyserial URL (`socket://host:port`, `rfc2217://host:port`). It runs one
background task that opens the port with `serial_asyncio_fast`, feeds every read through a
`LineFramer` and `companiond.sensors.counting` (parse, deliver, count), hands each reading
to a callback, and when the device goes away (unplugged, rebooted, TCP peer closed, open
failed) waits with exponential backoff between `reconnect_min_s` and `reconnect_max_s` and
opens it again. Nothing it meets escapes the task: every failure is logged with the port's
name and counted.

Device paths are read by the event loop in batches: every `READ_BATCH_S` each port reads
whatever waits in the kernel's buffer, all ports on one shared tick, so the loop wakes about
three times a second for all instruments rather than once per line (a wakeup costs ten times the
parsing of a line). `socket://` is read by the event loop on readiness (`serial_asyncio_fast`
turns it into an asyncio TCP connection). Other pyserial URLs (`rfc2217://`, ...) have no
descriptor, so `serial_asyncio_fast` cannot read them at all; for those one small thread per
port blocks on `read()` and hands the bytes to the loop. All paths share framing, parsing,
counters and reconnection.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import os
import select
import threading
import time
import weakref
from collections.abc import Callable
from types import TracebackType
from typing import ClassVar, Self

import serial
import serial_asyncio_fast

from companiond.aio import next_on_grid, stop_task
from companiond.config import SensorConfig
from companiond.sensors.counting import LineCounter, PortCounters, ReadingSink
from companiond.sensors.nmea import LineFramer

log = logging.getLogger(__name__)

# How long the reader thread of an fd-less port blocks per read; bounds the time to stop.
_THREAD_READ_S = 0.2
# A device port is read on a shared tick this often: a line waits at most this long. The
# instruments read here (wind, water speed, depth) feed filtered estimates and failsafe
# checks on seconds, not the 10 Hz steering (the shallow-water failsafe waits
# `depth_delay_s`, 1 s, on top), and each wakeup costs about as much as the lines it reads.
# bench/nmea.py on a quiet machine here: 0.1 s -> ~35 µs of CPU a line, 0.2 s -> ~21,
# 0.3 s -> ~14. A multiple of the control loop's 0.1 s, so that in the daemon the reads
# share the loop's wakeups.
READ_BATCH_S = 0.3
# Bytes asked per read of a device port, and reads per port per tick at most.
_BATCH_READ = 65536
_MAX_READS = 16
# The tty layer hands out at most its line-discipline buffer (4 KiB, 4095 bytes from a pty)
# a read: a read shorter than this took all there was, so no second read is tried for it.
_FULL_READ = 4000

LineSink = Callable[[float, bytes], None]
"""Receives each framed line with its Unix receive time (for recording field data)."""


class _Protocol(asyncio.Protocol):
    """Bridges the transport's callbacks to the framer and counter."""

    def __init__(self, source: SerialLineSource) -> None:
        self._source = source
        self.lost: asyncio.Future[Exception | None] = asyncio.get_running_loop().create_future()

    def data_received(self, data: bytes) -> None:
        self._source._on_data(data)

    def eof_received(self) -> bool | None:
        return None  # close the transport: a TCP instrument hung up

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.lost.done():
            self.lost.set_result(exc)


class SerialLineSource:
    """Reads one NMEA port forever, reconnecting with backoff; see the module docstring."""

    def __init__(
        self,
        config: SensorConfig,
        sink: ReadingSink | None = None,
        on_line: LineSink | None = None,
    ) -> None:
        self.config = config
        self._on_line = on_line
        self._counter = LineCounter(config.name, sink)
        self._framer = LineFramer(on_overlong=self._overlong, on_cut_short=self._cut_short)
        self._connected = False
        self._opens = 0
        self._open_failures = 0
        self._outage_failures = 0  # failed opens since the last good one
        self._last_error: str | None = None
        self._record_failed = False
        self._task: asyncio.Task[None] | None = None

    @property
    def name(self) -> str:
        """The configured port name."""
        return self.config.name

    def counters(self) -> PortCounters:
        """A frozen snapshot of this port's counters."""
        return self._counter.snapshot(
            connected=self._connected,
            reconnects=max(0, self._opens - 1),
            open_failures=self._open_failures,
            last_error=self._last_error,
        )

    def liveness(self) -> tuple[bool, float | None, float | None]:
        """(connected, last line, last reading): what a port's status needs, without the
        full counter snapshot (monotonic times)."""
        c = self._counter
        return self._connected, c.last_seen, c.last_reading

    def _overlong(self, n: int) -> None:
        self._counter.count_error("overlong", f"a line of more than {n} bytes without an end")

    def _cut_short(self, n: int) -> None:
        self._counter.count_error(
            "malformed", f"a sentence cut short by the next one's start ({n} bytes)"
        )

    async def __aenter__(self) -> Self:
        self._task = asyncio.create_task(self.run(), name=f"nmea-{self.name}")
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        task, self._task = self._task, None
        if task is not None:
            await stop_task(task)

    async def run(self) -> None:
        """Open, read and reopen until cancelled; never raises anything else."""
        try:
            await self._reconnect_forever()
        finally:
            self._connected = False

    async def _reconnect_forever(self) -> None:
        cfg = self.config
        delay = cfg.reconnect_min_s
        while True:
            got_lines_before = self._counter.lines
            try:
                await self._session()
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                self._note_failure(exc)
            self._connected = False
            if self._counter.lines > got_lines_before:
                # It worked for a while: the next outage starts again from the short wait.
                delay = cfg.reconnect_min_s
            level = logging.INFO if self._outage_failures <= 1 else logging.DEBUG
            log.log(level, "%s: reopening %s in %.1f s", cfg.name, cfg.port, delay)
            await asyncio.sleep(delay)
            delay = min(delay * 2.0, cfg.reconnect_max_s)

    def _note_failure(self, exc: BaseException) -> None:
        self._last_error = f"{type(exc).__name__}: {exc}"
        if self._connected:
            log.warning("%s: %s lost: %s", self.name, self.config.port, self._last_error)
        else:
            self._open_failures += 1
            self._outage_failures += 1
            # Repeated failures of a missing device would flood the log; the first says it all.
            level = logging.WARNING if self._outage_failures == 1 else logging.DEBUG
            log.log(level, "%s: cannot open %s: %s", self.name, self.config.port, exc)

    def _on_data(self, data: bytes) -> None:
        """Bytes from the port, on the event loop: frame, record, parse, count, deliver."""
        lines = self._framer.feed(data)
        if not lines:
            return
        t = time.monotonic()
        if self._on_line is not None:
            self._record(lines)
        self._counter.handle(lines, t)

    def _record(self, lines: list[bytes]) -> None:
        assert self._on_line is not None
        now = time.time()
        try:
            for line in lines:
                self._on_line(now, line)
        except Exception:
            # A full disk must not stop the readings the boat steers by; say so once.
            if not self._record_failed:
                self._record_failed = True
                log.exception("%s: recording a line failed (logged once)", self.name)

    def _opened(self) -> None:
        cfg = self.config
        self._framer.reset()
        self._opens += 1
        self._outage_failures = 0
        self._connected = True
        if self._opens == 1:
            log.info("%s: reading %s at %d baud", cfg.name, cfg.port, cfg.baudrate)
        else:
            log.info("%s: %s is back (reconnect %d)", cfg.name, cfg.port, self._opens - 1)

    async def _session(self) -> None:
        """One connection: open, read until the device goes away, close."""
        if _has_no_fd(self.config.port):
            await self._threaded_session()
            return
        if "://" not in self.config.port and os.name == "posix":
            await self._batched_session()
            return
        protocol = _Protocol(self)
        opening: asyncio.Future[tuple[asyncio.BaseTransport, asyncio.Protocol]]
        opening = asyncio.ensure_future(self._open_transport(protocol))
        try:
            # The open runs in a worker thread and cannot be interrupted; shield it so a
            # stop during a slow open still gets the port back and closes it.
            transport, _ = await asyncio.shield(opening)
        except asyncio.CancelledError:
            opening.add_done_callback(_close_when_open)
            raise
        self._opened()
        try:
            exc = await asyncio.shield(protocol.lost)
        finally:
            if not protocol.lost.done():
                transport.close()
                # Let the transport release the fd even when we are being cancelled.
                with contextlib.suppress(Exception, asyncio.CancelledError):
                    await asyncio.wait_for(asyncio.shield(protocol.lost), 2.0)
        raise ConnectionError(str(exc) if exc else "the device closed the connection")

    async def _open_transport(
        self, protocol: _Protocol
    ) -> tuple[asyncio.BaseTransport, asyncio.Protocol]:
        loop = asyncio.get_running_loop()
        cfg = self.config
        # socket:// becomes a native asyncio TCP connection inside serial_asyncio_fast.
        return await serial_asyncio_fast.create_serial_connection(
            loop, lambda: protocol, cfg.port, baudrate=cfg.baudrate
        )

    async def _batched_session(self) -> None:
        """One connection to a device path, read in batches on the shared tick."""
        loop = asyncio.get_running_loop()
        cfg = self.config
        opening = loop.run_in_executor(
            None, functools.partial(_LoopSerial, cfg.port, baudrate=cfg.baudrate)
        )
        try:
            port: _LoopSerial = await asyncio.shield(opening)
        except asyncio.CancelledError:
            opening.add_done_callback(_close_serial_when_open)
            raise
        self._opened()
        reader = _BatchReader.of(loop)
        try:
            exc = await asyncio.shield(reader.add(port, self._on_data))
        finally:
            reader.remove(port)
            port.close()
        raise ConnectionError(str(exc))

    async def _threaded_session(self) -> None:
        """One connection to a pyserial URL without a file descriptor (rfc2217://, ...).

        serial_asyncio_fast needs a pollable fd, which pyserial's network-protocol ports do
        not have: their own thread reads the socket. A small reader thread blocks on
        `read()` with a short timeout and hands the bytes to the loop.
        """
        loop = asyncio.get_running_loop()
        cfg = self.config
        opening = loop.run_in_executor(
            None,
            functools.partial(
                serial.serial_for_url, cfg.port, baudrate=cfg.baudrate, timeout=_THREAD_READ_S
            ),
        )
        try:
            port: serial.SerialBase = await asyncio.shield(opening)
        except asyncio.CancelledError:
            opening.add_done_callback(_close_serial_when_open)
            raise
        lost: asyncio.Future[Exception | None] = loop.create_future()
        stop = threading.Event()

        def finish(exc: Exception | None) -> None:
            if not lost.done():
                lost.set_result(exc)

        def reader() -> None:
            result: Exception | None = None
            try:
                while not stop.is_set():
                    data = port.read(port.in_waiting or 1)
                    if data:
                        loop.call_soon_threadsafe(self._on_data, data)
            except Exception as exc:
                result = exc
            with contextlib.suppress(RuntimeError):  # the loop already closed
                loop.call_soon_threadsafe(finish, result)

        thread = threading.Thread(target=reader, name=f"nmea-{cfg.name}", daemon=True)
        self._opened()
        thread.start()
        try:
            exc = await asyncio.shield(lost)
        finally:
            stop.set()
            with contextlib.suppress(Exception, asyncio.CancelledError):
                await asyncio.wait_for(asyncio.to_thread(thread.join, 2.0), 3.0)
            with contextlib.suppress(Exception, asyncio.CancelledError):
                await asyncio.wait_for(asyncio.to_thread(port.close), 3.0)
        raise ConnectionError(str(exc) if exc else "the reader stopped")


class _BatchReader:
    """Reads every device port of one event loop on one tick: one wakeup for all.

    A task step costs ~0.1 ms of CPU here however little it does (a cold cache after the
    sleep), ten times the parsing of a line: so one task serves all ports. No poll() of every
    port either: each tick reads each port once, non-blocking, and again only while reads
    come back full; a tick costs one read per port with data (a poll() only for an empty
    one, to tell silence from a hang-up).
    """

    _of_loop: ClassVar[weakref.WeakKeyDictionary[asyncio.AbstractEventLoop, _BatchReader]] = (
        weakref.WeakKeyDictionary()
    )

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._ports: dict[int, tuple[_LoopSerial, Callable[[bytes], None], _Lost]] = {}
        # A timer callback rather than a task: a task's sleep is a timer, a future and a
        # task step each tick, a callback is the timer alone (~0.07 ms less a tick here).
        self._timer: asyncio.TimerHandle | None = None

    @classmethod
    def of(cls, loop: asyncio.AbstractEventLoop) -> _BatchReader:
        """The reader of `loop`."""
        reader = cls._of_loop.get(loop)
        if reader is None:
            reader = cls._of_loop[loop] = cls(loop)
        return reader

    def add(self, port: _LoopSerial, on_data: Callable[[bytes], None]) -> _Lost:
        """Read `port` from the next tick on; the future says why it stopped being read."""
        lost: _Lost = self._loop.create_future()
        self._ports[port.fd] = (port, on_data, lost)
        if self._timer is None:
            self._schedule()
        return lost

    def remove(self, port: _LoopSerial) -> None:
        """Stop reading `port` (before it is closed)."""
        fd = port.fd
        if fd is None or fd not in self._ports:
            return
        del self._ports[fd]
        if not self._ports and self._timer is not None:
            self._timer.cancel()
            self._timer = None

    def _schedule(self) -> None:
        self._timer = self._loop.call_at(next_on_grid(self._loop, READ_BATCH_S), self._tick)

    def _tick(self) -> None:
        """Read every port once (more while reads come back full); then the next tick."""
        self._schedule()  # first: nothing below can end the ticks (each port's errors are its own)
        for fd in tuple(self._ports):
            self._read(fd)

    def _read(self, fd: int) -> None:
        port, on_data, lost = self._ports[fd]
        try:
            # Nothing waiting is b""; a hang-up raises, as pyserial does: that ends the port.
            data = port.read_now(_BATCH_READ)
            # Drain what waits, up to a bound so that a flood cannot hold the loop.
            for _ in range(_MAX_READS):
                if not data:
                    return
                on_data(data)
                if len(data) < _FULL_READ:
                    return
                data = port.read_now(_BATCH_READ)
        except Exception as exc:
            # Unplugged, or a bug downstream: this port reconnects, the others read on.
            del self._ports[fd]
            if not lost.done():
                lost.set_result(exc)


_Lost = asyncio.Future[Exception]


class _LoopSerial(serial.Serial):  # type: ignore[misc]
    """pyserial's POSIX port, read without waiting: one os.read of what is already there.

    pyserial's read() select()s and builds Timeout objects: more than the read itself.
    Opening, termios setup and closing stay pyserial's (pyserial opens the port
    non-blocking); the errors are reported as pyserial reports them, including an unplugged
    adapter's "returned no data".
    """

    def read_now(self, size: int) -> bytes:
        """Up to `size` bytes that are already waiting; b"" when none are. A hung-up device
        raises SerialException, as pyserial's read does."""
        fd = self.fd
        try:
            data = os.read(fd, size)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError as exc:
            raise serial.SerialException(f"read failed: {exc}") from exc
        # pyserial's termios (VMIN 0) make an empty port read as b"", like a hang-up: only
        # then ask poll() which it is (readable and empty is hung up).
        if not data and _readable(fd):
            raise serial.SerialException(
                "device reports readiness to read but returned no data "
                "(device disconnected or multiple access on port?)"
            )
        return data

    def read(self, size: int = 1) -> bytes:
        """Up to `size` bytes that are already waiting; b"" when none are."""
        if not self.is_open:
            raise serial.PortNotOpenError()
        return self.read_now(size)


def _readable(fd: int) -> bool:
    """True when `fd` polls readable, or hung up, now."""
    poller = select.poll()
    poller.register(fd, select.POLLIN)
    return bool(poller.poll(0))


def _close_when_open(fut: asyncio.Future[tuple[asyncio.BaseTransport, asyncio.Protocol]]) -> None:
    if not fut.cancelled() and fut.exception() is None:
        fut.result()[0].close()


def _close_serial_when_open(fut: asyncio.Future[serial.SerialBase]) -> None:
    if not fut.cancelled() and fut.exception() is None:
        fut.result().close()


def _has_no_fd(port: str) -> bool:
    """True for pyserial URLs whose ports cannot be polled by the event loop."""
    scheme, sep, _ = port.partition("://")
    return bool(sep) and scheme.lower() not in ("socket",)
