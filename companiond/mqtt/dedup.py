"""De-duplication: a command id seen again is answered with the first result, not run again."""

from __future__ import annotations

import asyncio
import hashlib
from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import dataclass

from companiond.messages import Result

ID_CACHE_SIZE = 1024


def digest(payload: bytes) -> bytes:
    """The payload's fingerprint: a repeat with other bytes is not the same command."""
    return hashlib.blake2b(payload, digest_size=16).digest()


@dataclass(slots=True)
class Seen:
    """A command taken to run: its payload's digest and its (future) result."""

    digest: bytes
    future: asyncio.Future[Result]


class SeenCommands:
    """The last `size` command ids taken to run, most recently seen last."""

    def __init__(self, size: int = ID_CACHE_SIZE) -> None:
        self.size = size
        self._seen: OrderedDict[str, Seen] = OrderedDict()

    def get(self, cmd_id: str) -> Seen | None:
        """The command seen under `cmd_id` (now the most recent), or None."""
        seen = self._seen.get(cmd_id)
        if seen is not None:
            self._seen.move_to_end(cmd_id)
        return seen

    def remember(self, cmd_id: str, payload_digest: bytes, future: asyncio.Future[Result]) -> None:
        """Remember a command taken to run; the oldest past `size` is forgotten."""
        self._seen[cmd_id] = Seen(payload_digest, future)
        while len(self._seen) > self.size:
            _, oldest = self._seen.popitem(last=False)
            # Still pending is impossible here (the queue is far shorter than the cache).
            if not oldest.future.done():  # pragma: no cover
                oldest.future.cancel()

    def items(self) -> Iterator[tuple[str, Seen]]:
        """Every id remembered and its command, oldest first."""
        return iter(list(self._seen.items()))

    def cancel_all(self) -> None:
        """Cancel every result still pending (the link has stopped)."""
        for seen in self._seen.values():
            seen.future.cancel()
