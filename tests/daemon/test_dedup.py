"""The de-duplication cache: repeats answered, reused ids refused, and a flood forgets its own."""

from __future__ import annotations

import asyncio
from collections import Counter

import pytest

from companiond.messages import Result
from companiond.mqtt.dedup import SeenCommands, Verdict, digest


def _take(
    seen: SeenCommands, sender: str, cmd_id: str, payload: bytes, command: str = "ping"
) -> asyncio.Future[Result]:
    fut: asyncio.Future[Result] = asyncio.get_running_loop().create_future()
    fut.set_result(Result.success(cmd_id, command))
    seen.remember(sender, cmd_id, command, digest(payload), fut)
    return fut


async def test_a_repeat_is_answered_and_a_reused_id_refused() -> None:
    seen = SeenCommands(size=8)
    first = _take(seen, "op", "1", b"a")
    verdict, old = seen.judge("op", "1", "ping", digest(b"a"))
    assert verdict is Verdict.REPEAT
    assert old is not None
    assert old.future is first
    assert seen.judge("op", "1", "ping", digest(b"b"))[0] is Verdict.REUSED
    assert seen.judge("other", "1", "ping", digest(b"a"))[0] is Verdict.NEW


async def test_a_flooding_sender_forgets_its_own_ids_not_anothers() -> None:
    seen = SeenCommands(size=16)
    _take(seen, "operator", "start-1", b"start", "mission.start")
    _take(seen, "operator", "pause-1", b"pause", "mission.pause")
    for i in range(1000):
        _take(seen, "flooder", f"x{i}", b"ping")
    assert len(seen) == 16
    # The operator's retry is still a repeat (answered, not run twice) ...
    assert seen.judge("operator", "start-1", "mission.start", digest(b"start"))[0] is (
        Verdict.REPEAT
    )
    assert seen.judge("operator", "pause-1", "mission.pause", digest(b"pause"))[0] is (
        Verdict.REPEAT
    )
    # ... while the flooder's oldest are gone and its newest kept.
    assert seen.judge("flooder", "x0", "ping", digest(b"ping"))[0] is Verdict.NEW
    assert seen.judge("flooder", "x999", "ping", digest(b"ping"))[0] is Verdict.REPEAT
    assert {k for (k, _), _ in seen.items()} == {"operator", "flooder"}


async def test_the_cache_stays_within_its_size_across_many_senders() -> None:
    seen = SeenCommands(size=10)
    for s in range(30):
        for i in range(3):
            _take(seen, f"s{s}", str(i), b"p")
    assert len(seen) == 10 == sum(1 for _ in seen.items())
    # A sender with a single id left is never emptied while others hold more.
    counts = Counter(key[0] for key, _ in seen.items())
    assert max(counts.values()) - min(counts.values()) <= 1


@pytest.mark.parametrize("size", [1, 2])
async def test_a_tiny_cache_still_answers_the_last_command(size: int) -> None:
    seen = SeenCommands(size=size)
    _take(seen, "a", "1", b"x")
    _take(seen, "b", "2", b"y")
    assert seen.judge("b", "2", "ping", digest(b"y"))[0] is Verdict.REPEAT
