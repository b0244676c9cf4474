"""De-duplication by (sender, id, payload digest): a repeat is answered, never run twice.

A sender is the topic level after `cmd/by/` (the broker's account name under the example
ACL; "" for plain `cmd`), so two senders' ids never collide. Under one sender:

- the same payload again (a QoS 1 redelivery, a retry) gets the first result, not a second
  run; a safety command, though, only while no mission was started or resumed since it was
  taken: after that the same abort is a new press of the button and runs again;
- a different payload under a used id is refused `duplicate_id` (never a stale `ok`),
  except a safety command, which is never swallowed: it runs, and the id is its now.

The cache is shared, but a full one forgets the oldest id of the sender that holds the most,
so a flooding sender pushes out its own ids, never another's.
"""

from __future__ import annotations

import asyncio
import hashlib
from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import dataclass
from enum import Enum

from companiond.messages import SAFETY_COMMANDS, Result

ID_CACHE_SIZE = 1024
# Commands after which a repeated safety command means something again.
_REARMING = frozenset({"mission.start", "mission.resume"})


def digest(payload: bytes) -> bytes:
    """The payload's fingerprint: a repeat with other bytes is not the same command."""
    return hashlib.blake2b(payload, digest_size=16).digest()


@dataclass(slots=True)
class Seen:
    """A command taken to run: its payload's digest, its (future) result, the epoch then."""

    digest: bytes
    future: asyncio.Future[Result]
    epoch: int = 0


class Verdict(Enum):
    """What to do with a command whose (sender, id) may have been seen."""

    NEW = "new"  # run it
    REPEAT = "repeat"  # answer with the first result
    REUSED = "reused"  # refuse: duplicate_id
    RERUN = "rerun"  # a safety command seen before: run it again


class SeenCommands:
    """The last `size` (sender, id) pairs taken to run, most recently seen last per sender."""

    def __init__(self, size: int = ID_CACHE_SIZE) -> None:
        self.size = size
        self._by_sender: dict[str, OrderedDict[str, Seen]] = {}
        self._count = 0
        # Missions started or resumed so far: a safety command's repeat is a new one past it.
        self._epoch = 0
        # Pending commands whose (sender, id) a safety command took over: still answered.
        self._superseded: list[tuple[tuple[str, str], Seen]] = []

    def __len__(self) -> int:
        return self._count

    def get(self, sender: str, cmd_id: str) -> Seen | None:
        """The command `sender` sent under `cmd_id` (now the most recent), or None."""
        ids = self._by_sender.get(sender)
        seen = None if ids is None else ids.get(cmd_id)
        if seen is not None and ids is not None:
            ids.move_to_end(cmd_id)
        return seen

    def judge(
        self, sender: str, cmd_id: str, command: str, fingerprint: bytes
    ) -> tuple[Verdict, Seen | None]:
        """Whether a command is new, a repeat, an id reused, or a safety command to run
        again; and the command seen before under its (sender, id), if any."""
        seen = self.get(sender, cmd_id)
        if seen is None:
            return Verdict.NEW, None
        if command in SAFETY_COMMANDS:
            same = seen.digest == fingerprint and seen.epoch == self._epoch
            return (Verdict.REPEAT if same else Verdict.RERUN), seen
        return (Verdict.REPEAT if seen.digest == fingerprint else Verdict.REUSED), seen

    def remember(
        self,
        sender: str,
        cmd_id: str,
        command: str,
        fingerprint: bytes,
        future: asyncio.Future[Result],
    ) -> None:
        """Remember a command taken to run; the oldest past `size` is forgotten."""
        if command in _REARMING:
            self._epoch += 1
        ids = self._by_sender.setdefault(sender, OrderedDict())
        old = ids.get(cmd_id)
        self._superseded = [(k, s) for k, s in self._superseded if not s.future.done()]
        if old is None:
            self._count += 1
        elif not old.future.done():
            self._superseded.append(((sender, cmd_id), old))
        ids[cmd_id] = Seen(fingerprint, future, self._epoch)
        ids.move_to_end(cmd_id)
        while self._count > self.size:
            self._forget_one()

    def _forget_one(self) -> None:
        """Forget the oldest id of the sender holding the most (ties: the first seen)."""
        sender = max(self._by_sender, key=lambda k: len(self._by_sender[k]))
        ids = self._by_sender[sender]
        _, oldest = ids.popitem(last=False)
        self._count -= 1
        if not ids:
            del self._by_sender[sender]
        # Still pending is impossible here (the queue is far shorter than the cache).
        if not oldest.future.done():  # pragma: no cover
            oldest.future.cancel()

    def items(self) -> Iterator[tuple[tuple[str, str], Seen]]:
        """Every (sender, id) remembered and its command, oldest first per sender (and those
        pending that a safety command under the same id took over)."""
        kept = [((k, i), s) for k, ids in self._by_sender.items() for i, s in ids.items()]
        return iter([*self._superseded, *kept])

    def cancel_all(self) -> None:
        """Cancel every result still pending (the link has stopped)."""
        for _, seen in self.items():  # noqa: PERF102 (items() holds the superseded too)
            seen.future.cancel()
