"""Waiting in a test for a condition that has no event to wait on."""

from __future__ import annotations

import asyncio
from collections.abc import Callable


async def until(ok: Callable[[], bool], within_s: float, what: str) -> None:
    """Poll `ok` every 50 ms; fail the test naming `what` if it is not true within `within_s`."""
    loop = asyncio.get_running_loop()
    end = loop.time() + within_s
    # Polling: a model read by a thread or a tick has no event to wait on.
    while not ok() and loop.time() < end:  # noqa: ASYNC110
        await asyncio.sleep(0.05)
    assert ok(), f"not within {within_s:g} s: {what}"
