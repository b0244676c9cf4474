"""The asyncio helpers: a wait on an event that never loses a cancellation, a stop that
ends a task even when it loses one."""

from __future__ import annotations

import asyncio
import contextlib

import pytest

from companiond.aio import next_on_grid, stop_task, wait_event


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


async def _swallows_one_cancel(ended: list[str]) -> None:
    # What Python 3.11's wait_for does (in aiomqtt's publish) when the cancellation comes in
    # the pass its awaitable completes: returns, the cancellation dropped. Done by hand here
    # so that it happens on every Python.
    with contextlib.suppress(asyncio.CancelledError):
        await asyncio.sleep(3600)
    try:
        await asyncio.sleep(3600)
    finally:
        ended.append("ended")


async def test_stop_task_cancels_again_a_task_that_lost_its_cancellation() -> None:
    ended: list[str] = []
    task = asyncio.create_task(_swallows_one_cancel(ended))
    await asyncio.sleep(0)
    async with asyncio.timeout(5.0):  # a plain cancel and await: an hour
        await stop_task(task, recancel_s=0.05)
    assert task.cancelled()
    assert ended == ["ended"]


async def test_stop_task_ends_the_task_before_its_own_cancellation_goes_on() -> None:
    ended: list[str] = []
    task = asyncio.create_task(_swallows_one_cancel(ended))
    await asyncio.sleep(0)
    stopper = asyncio.create_task(stop_task(task, recancel_s=0.2))
    await asyncio.sleep(0.05)
    stopper.cancel()  # the caller is cancelled while the task runs on
    with pytest.raises(asyncio.CancelledError):
        async with asyncio.timeout(5.0):
            await stopper
    assert task.done()
    assert ended == ["ended"]


async def test_stop_task_raises_what_the_task_failed_with() -> None:
    async def fails_on_cancel() -> None:
        try:
            await asyncio.sleep(3600)
        except asyncio.CancelledError:
            raise RuntimeError("cleanup failed") from None

    task = asyncio.create_task(fails_on_cancel())
    await asyncio.sleep(0)
    with pytest.raises(RuntimeError, match="cleanup failed"):
        await stop_task(task)


class _Clock:
    """Just the event loop's clock."""

    def __init__(self, now: float) -> None:
        self.now = now

    def time(self) -> float:
        return self.now


@pytest.mark.parametrize(
    ("now", "expected"),
    [
        (100.05, 100.2),  # the next multiple of 0.3 (100.2 = 334 × 0.3)
        (100.2 + 1e-6, 100.5),  # just past a grid point: the one after
        (100.5 - 1e-9, 100.8),  # fired a hair early for 100.5: that point is not next again
    ],
)
def test_next_on_grid_is_the_next_multiple_after_now(now: float, expected: float) -> None:
    assert next_on_grid(_Clock(now), 0.3) == pytest.approx(expected, abs=1e-9)  # type: ignore[arg-type]
