"""Small asyncio helpers shared by the rooms that run background tasks."""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import ctypes.util
import logging
import os
import signal
import sys
from collections.abc import Callable
from typing import Any

PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
# A task that has not ended this long after its cancellation is cancelled again.
RECANCEL_S = 5.0

log = logging.getLogger(__name__)


async def stop_task(task: asyncio.Task[Any], recancel_s: float = RECANCEL_S) -> None:
    """Cancel `task` and wait for it to end, without swallowing a cancellation of the caller.

    A task still running `recancel_s` after its cancellation is cancelled again: Python
    3.11's `asyncio.wait_for` (inside aiomqtt's publish, for one) drops a cancellation that
    comes in the same pass as what it waited for, and the task would run on for ever.
    """
    interrupted = False
    while not task.done():
        task.cancel()
        try:
            done, _ = await asyncio.wait({task}, timeout=recancel_s)
        except asyncio.CancelledError:
            interrupted = True  # the caller's own: the task still ends first
            continue
        if not done:
            log.warning(
                "task %s still runs %.1f s after its cancellation: cancelling it again",
                task.get_name(), recancel_s,
            )  # fmt: skip
    me = asyncio.current_task()
    if interrupted or (me is not None and me.cancelling()):
        raise asyncio.CancelledError
    if not task.cancelled() and (exc := task.exception()) is not None:
        raise exc


async def wait_event(event: asyncio.Event, timeout_s: float) -> bool:
    """True once `event` is set, False after `timeout_s`; a cancellation is never lost.

    Python 3.11's `asyncio.wait_for` returns normally when it is cancelled just as the event
    is set, dropping the cancellation: a loop polling an event that way may never stop.
    """
    try:
        async with asyncio.timeout(timeout_s):
            await event.wait()
    except TimeoutError:
        return False
    return True


async def stop_process(proc: asyncio.subprocess.Process, grace_s: float = 5.0) -> None:
    """SIGTERM, then SIGKILL after `grace_s`; reaped either way."""
    if proc.returncode is None:
        with contextlib.suppress(ProcessLookupError):
            proc.terminate()
        try:
            await asyncio.wait_for(proc.wait(), grace_s)
        except TimeoutError:
            with contextlib.suppress(ProcessLookupError):
                proc.kill()
            await proc.wait()


def dies_with_parent() -> Callable[[], None] | None:
    """A `preexec_fn` that has the child SIGKILLed when this process dies (Linux only).

    prctl(PR_SET_PDEATHSIG) in the child between fork and exec, so that a parent killed
    outright (SIGKILL, no cleanup) leaves no broker or sim behind. The signal comes when the
    forking *thread* ends: spawn from the event loop's thread. None off Linux.
    """
    if not sys.platform.startswith("linux"):
        return None
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    parent = os.getpid()

    def preexec() -> None:
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        if os.getppid() != parent:  # the parent died before the prctl took effect
            os._exit(1)

    return preexec


def next_on_grid(loop: asyncio.AbstractEventLoop, period_s: float) -> float:
    """The next multiple of `period_s` on the loop's clock (for `loop.call_at`).

    A timer may fire a hair before its time (the loop's clock resolution): the grid point
    it fired for is not "next" again.
    """
    now = loop.time()
    delay = period_s - now % period_s
    if delay < period_s * 1e-3:
        delay += period_s
    return now + delay


async def sleep_on_grid(period_s: float) -> None:
    """Sleep until the next multiple of `period_s` on the loop's clock.

    Periodic tasks on the same grid wake together, in one pass of the event loop: on these
    machines a wakeup costs more CPU than most of the work it wakes for.
    """
    loop = asyncio.get_running_loop()
    await asyncio.sleep(next_on_grid(loop, period_s) - loop.time())
