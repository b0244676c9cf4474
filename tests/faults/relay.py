"""A pseudo-terminal between an NMEA source and the daemon: unplug, replug, inject garbage.

    async with PtyRelay(sim.pty_path, tmp / "nmea") as relay:
        # the daemon reads relay.link (a symlink to the current pty)
        relay.unplug()          # the pty goes away: its reader gets a hangup, the path is gone
        relay.replug()          # a new pty at the same path, as a USB adapter re-enumerates
        relay.garbage = True    # junk bytes between the instrument's sentences

Forwarding runs on the event loop (`add_reader`); nothing is buffered while unplugged.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import random
import termios
import tty
from pathlib import Path
from types import TracebackType
from typing import Self


def _raw(fd: int) -> None:
    # No echo, no line editing, no CR/LF mapping: bytes through as they are.
    tty.setraw(fd, termios.TCSANOW)


class PtyRelay:
    """Reads `source` (a tty path) and writes every byte to a pty of its own at `link`."""

    def __init__(self, source: str | Path | None, link: Path, *, seed: int = 0) -> None:
        self.source = None if source is None else str(source)
        self.link = link
        self.garbage = False
        self.forwarded = 0  # bytes written to the daemon's side
        self.dropped = 0  # bytes lost: unplugged, or the daemon's side full
        self.injected = 0  # garbage bytes written
        self.unplugs = 0
        self._rng = random.Random(seed)
        self._src: int | None = None
        self._master: int | None = None
        self._slave: int | None = None
        self._loop: asyncio.AbstractEventLoop | None = None

    async def __aenter__(self) -> Self:
        self._loop = asyncio.get_running_loop()
        self.replug()
        if self.source is not None:
            self._src = os.open(self.source, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
            _raw(self._src)
            self._loop.add_reader(self._src, self._on_source)
        return self

    async def __aexit__(
        self,
        et: type[BaseException] | None,
        e: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._src is not None:
            assert self._loop is not None
            self._loop.remove_reader(self._src)
            os.close(self._src)
            self._src = None
        self.unplug()

    @property
    def plugged(self) -> bool:
        """True while a pty is at `link`."""
        return self._master is not None

    def unplug(self) -> None:
        """Close the pty (its reader sees a hangup) and remove the path."""
        if self._master is None:
            return
        self.unplugs += 1
        with contextlib.suppress(FileNotFoundError):
            self.link.unlink()
        for fd in (self._master, self._slave):
            if fd is not None:
                os.close(fd)
        self._master = self._slave = None

    def replug(self) -> None:
        """A new pty at `link` (a new device node, as after a USB re-enumeration)."""
        if self._master is not None:
            return
        master, slave = os.openpty()
        _raw(slave)
        os.set_blocking(master, False)
        tmp = self.link.with_name(self.link.name + ".new")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        tmp.symlink_to(os.ttyname(slave))
        tmp.replace(self.link)
        self._master, self._slave = master, slave

    def write(self, data: bytes) -> int:
        """Write to the daemon's side now; the bytes written (the rest is dropped)."""
        if self._master is None or not data:
            self.dropped += len(data)
            return 0
        try:
            n = os.write(self._master, data)
        except BlockingIOError:
            n = 0
        except OSError:
            n = 0
        self.dropped += len(data) - n
        return n

    async def send(self, data: bytes, within_s: float = 5.0) -> None:
        """Write all of `data`, waiting while the pty is full (the reader is behind)."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + within_s
        view = memoryview(data)
        while view:
            if self._master is None:
                raise OSError("the relay is unplugged")
            try:
                n = os.write(self._master, view)
            except BlockingIOError:
                n = 0
            view = view[n:]
            if view:
                if loop.time() > deadline:
                    raise TimeoutError(f"{len(view)} bytes not taken by the reader")
                await asyncio.sleep(0.001)
        self.forwarded += len(data)

    def _on_source(self) -> None:
        assert self._src is not None
        try:
            data = os.read(self._src, 65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            return  # the source hung up (the sim is stopping)
        if self.garbage:
            junk = self._rng.randbytes(self._rng.randint(8, 200))
            self.injected += self.write(junk)
        self.forwarded += self.write(data)
