"""The asyncio helpers: a wait on an event that never loses a cancellation."""

from __future__ import annotations

import asyncio

import pytest

from companiond.aio import wait_event


async def test_wait_event_says_whether_the_event_came() -> None:
    ev = asyncio.Event()
    assert await wait_event(ev, 0.01) is False
    ev.set()
    assert await wait_event(ev, 0.01) is True


async def test_a_cancel_that_comes_with_the_event_is_not_lost() -> None:
    # The shape of the hang it fixes: a loop that polls an event, cancelled in the same
    # pass of the event loop that sets the event. (3.11's wait_for returns there.)
    ev = asyncio.Event()
    rounds = 0

    async def poll() -> None:
        nonlocal rounds
        while True:
            await wait_event(ev, 10.0)
            ev.clear()
            rounds += 1

    task = asyncio.create_task(poll())
    await asyncio.sleep(0)
    ev.set()
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await asyncio.wait_for(task, 2.0)
    assert rounds == 0
