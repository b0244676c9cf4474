"""A queue that takes turns between keys (senders): one key's backlog cannot delay another's.

Round robin with a quantum of one item (deficit round robin where every item costs the
same: a message read, a command run, a result published). Within a key the order is kept;
across keys each active key gives one item per turn. An item pushed for a key that had
nothing waiting is popped after at most one item of every other key waiting at that time,
however long their backlogs are.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Hashable, Iterator
from typing import Generic, TypeVar

K = TypeVar("K", bound=Hashable)
T = TypeVar("T")


class FairQueue(Generic[K, T]):
    """FIFO per key; `pop` takes one item from each waiting key in turn."""

    __slots__ = ("_by_key", "_len", "_ring")

    def __init__(self) -> None:
        self._by_key: dict[K, deque[T]] = {}
        self._ring: deque[K] = deque()  # keys with something waiting, next turn first
        self._len = 0

    def push(self, key: K, item: T) -> None:
        """Add `item` behind `key`'s others; a key new to the queue takes the last turn."""
        items = self._by_key.get(key)
        if items is None:
            items = self._by_key[key] = deque()
            self._ring.append(key)
        items.append(item)
        self._len += 1

    def push_front(self, key: K, item: T) -> None:
        """Put `item` first of its key, and a key new to the queue first in turn (a retry)."""
        items = self._by_key.get(key)
        if items is None:
            items = self._by_key[key] = deque()
            self._ring.appendleft(key)
        items.appendleft(item)
        self._len += 1

    def pop(self) -> T:
        """The next item, taking turns between keys; IndexError when empty."""
        if not self._ring:
            raise IndexError("pop from an empty FairQueue")
        key = self._ring[0]
        return self._take(key, rotate=True)

    def pop_from(self, key: K) -> T:
        """The oldest item of `key` (out of turn); KeyError when it has none."""
        if key not in self._by_key:
            raise KeyError(key)
        return self._take(key, rotate=False)

    def _take(self, key: K, *, rotate: bool) -> T:
        items = self._by_key[key]
        item = items.popleft()
        self._len -= 1
        if not items:
            del self._by_key[key]
            if rotate:
                self._ring.popleft()  # it was first in turn
            else:
                self._ring.remove(key)
        elif rotate:
            self._ring.rotate(-1)  # this key's turn is over: to the back
        return item

    def waiting(self, key: K) -> int:
        """Items waiting for `key`."""
        items = self._by_key.get(key)
        return 0 if items is None else len(items)

    def largest(self) -> K | None:
        """The key with the most items waiting (None when empty)."""
        if not self._by_key:
            return None
        return max(self._by_key, key=lambda k: len(self._by_key[k]))

    @property
    def keys(self) -> int:
        """How many keys have something waiting."""
        return len(self._by_key)

    def __len__(self) -> int:
        return self._len

    def __bool__(self) -> bool:
        return self._len > 0

    def __iter__(self) -> Iterator[T]:
        """Every item, key by key in turn order (not the order `pop` would give)."""
        for key in self._ring:
            yield from self._by_key[key]
