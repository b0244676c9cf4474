"""The fair queue: turns between keys, FIFO within one, and the bound on another key's wait."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from companiond.mqtt.fairqueue import FairQueue


def test_keys_take_turns_and_each_keeps_its_order() -> None:
    q: FairQueue[str, str] = FairQueue()
    for i in range(4):
        q.push("flood", f"f{i}")
    q.push("op", "o0")
    q.push("op", "o1")
    q.push("third", "t0")
    assert (len(q), q.keys, q.waiting("flood"), q.waiting("op"), q.waiting("x")) == (7, 3, 4, 2, 0)
    assert [q.pop() for _ in range(7)] == ["f0", "o0", "t0", "f1", "o1", "f2", "f3"]
    assert not q
    assert q.keys == 0
    with pytest.raises(IndexError, match="empty FairQueue"):
        q.pop()


def test_a_key_new_to_the_queue_waits_one_item_of_each_other_key() -> None:
    q: FairQueue[str, int] = FairQueue()
    for i in range(10_000):
        q.push("flood", i)
    q.pop()  # the flood is being served...
    q.push("op", -1)  # ...when the operator's one item arrives
    assert [q.pop(), q.pop()] == [1, -1]  # one more of the flood's, then the operator's


def test_push_front_puts_a_retry_first_of_its_key_and_first_in_turn() -> None:
    q: FairQueue[str, str] = FairQueue()
    q.push("a", "a1")
    q.push_front("a", "a0")
    q.push_front("b", "b0")  # a key new to the queue: its retry goes first
    assert list(q) == ["b0", "a0", "a1"]
    assert [q.pop() for _ in range(3)] == ["b0", "a0", "a1"]


def test_the_largest_key_loses_its_oldest_out_of_turn() -> None:
    q: FairQueue[str, str] = FairQueue()
    assert q.largest() is None
    q.push("op", "o0")
    for i in range(3):
        q.push("flood", f"f{i}")
    hog = q.largest()
    assert hog == "flood"
    assert q.pop_from(hog) == "f0"
    assert q.pop_from("op") == "o0"  # its last: the key leaves the turns
    assert q.keys == 1
    with pytest.raises(KeyError):
        q.pop_from("op")
    assert [q.pop(), q.pop()] == ["f1", "f2"]


@given(st.lists(st.tuples(st.sampled_from("abcde"), st.booleans()), max_size=200))
def test_no_item_waits_more_than_one_turn_of_each_key_ahead(ops: list[tuple[str, bool]]) -> None:
    # Pushes and pops in any order: an item pushed for a key with nothing waiting is popped
    # after at most one item of every other key waiting when it came; order within a key
    # is kept, and nothing is lost or made up.
    q: FairQueue[str, int] = FairQueue()
    pushed: dict[str, list[int]] = {}
    popped: dict[str, list[int]] = {}
    owner: dict[int, str] = {}
    bound: dict[int, int] = {}  # an item pushed to an idle key -> the pops it may wait
    waited: dict[int, int] = {}

    def pop() -> None:
        item = q.pop()
        popped.setdefault(owner[item], []).append(item)
        assert waited.pop(item) <= bound.pop(item, len(ops))
        for other in waited:
            waited[other] += 1

    for n, (key, push) in enumerate(ops):
        if push or not q:
            if q.waiting(key) == 0:
                bound[n] = q.keys
            q.push(key, n)
            pushed.setdefault(key, []).append(n)
            owner[n] = key
            waited[n] = 0
        else:
            pop()
    while q:
        pop()
    assert popped == pushed
