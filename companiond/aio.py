"""Small asyncio helpers shared by the rooms that run background tasks."""

from __future__ import annotations

import asyncio
import contextlib
from typing import Any


async def stop_task(task: asyncio.Task[Any]) -> None:
    """Cancel `task` and wait for it, without swallowing a cancellation of the caller."""
    task.cancel()
    try:
        await task
    except asyncio.CancelledError:
        me = asyncio.current_task()
        if me is not None and me.cancelling():
            raise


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


async def sleep_on_grid(period_s: float) -> None:
    """Sleep until the next multiple of `period_s` on the loop's clock.

    Periodic tasks on the same grid wake together, in one pass of the event loop: on these
    machines a wakeup costs more CPU than most of the work it wakes for.
    """
    loop = asyncio.get_running_loop()
    await asyncio.sleep(period_s - loop.time() % period_s)
