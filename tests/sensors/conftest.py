"""Pseudo-terminals standing in for serial instruments, and small async helpers."""

from __future__ import annotations

import asyncio
import os
import time
import tty
from collections.abc import AsyncIterator, Callable, Iterator
from typing import Any

import pytest


class Pty:
    """A pseudo-terminal: the test writes to the master, the reader opens `path` (the slave)."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.master)
        self.path = os.ttyname(self.slave)
        self.closed = False

    def write(self, data: bytes | str) -> None:
        """Send bytes as the instrument would."""
        os.write(self.master, data.encode("ascii") if isinstance(data, str) else data)

    def close(self) -> None:
        """The instrument goes away (unplugged): the reader's next read fails."""
        if not self.closed:
            self.closed = True
            os.close(self.master)
            os.close(self.slave)


@pytest.fixture
def ptys() -> Iterator[Callable[[], Pty]]:
    """A factory of pseudo-terminals, all closed at teardown."""
    made: list[Pty] = []

    def make() -> Pty:
        p = Pty()
        made.append(p)
        return p

    yield make
    for p in made:
        p.close()


async def wait_for(pred: Callable[[], bool], what: str = "", limit_s: float = 10.0) -> None:
    """Poll `pred` until true; fail the test, naming `what`, after `limit_s` seconds."""
    deadline = time.monotonic() + limit_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what or pred}")
        await asyncio.sleep(0.01)


@pytest.fixture
async def loop_errors() -> AsyncIterator[list[dict[str, Any]]]:
    """Everything that reaches the event loop's exception handler (must stay empty)."""
    errors: list[dict[str, Any]] = []
    loop = asyncio.get_running_loop()
    old = loop.get_exception_handler()
    loop.set_exception_handler(lambda _loop, ctx: errors.append(ctx))
    yield errors
    loop.set_exception_handler(old)
