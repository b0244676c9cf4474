"""The asyncio helpers: a wait on an event that never loses a cancellation."""

from __future__ import annotations

import asyncio

import pytest

from companiond.aio import next_on_grid, wait_event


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
