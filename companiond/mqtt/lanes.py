"""The queues a command waits in: the inbox (read) and the run queue, in turns by sender.

Safety commands (abort, pause, hold) are read ahead of every ordinary message and run in a
lane of their own; the ordinary ones take turns by sender, so one sender's flood delays
another's command by one of its own messages, not by its backlog.
"""

from __future__ import annotations

import asyncio
import re
from collections.abc import Callable

import aiomqtt

from companiond.messages import SAFETY_MAX_BYTES, Command, Result, safety_command
from companiond.mqtt.fairqueue import FairQueue

# Commands waiting to run, taking turns by sender; one sender holds at most SENDER_RUN_SHARE
# places, so a sender's slow commands (a start arming) leave room for another's.
COMMAND_QUEUE_SIZE = 32
SENDER_RUN_SHARE = 8
# Safety commands wait in their own lane, also in turns by sender and also with a share per
# sender, but with more room: one sender's burst of pauses must never get another sender's
# abort answered `busy` (it takes SAFETY_QUEUE_SIZE / SENDER_RUN_SHARE senders to fill it).
SAFETY_QUEUE_SIZE = 128
# Ordinary commands waiting to be read past this many are answered `busy` unparsed (the
# id read from the head); safety commands are read first whatever the backlog, the others
# in turns by sender (topic). Only a sender with SENDER_SHED or more of them waiting is
# shed: one sender's flood neither gets another's few commands answered `busy` nor delays
# them by more than one of its messages.
INBOX_SHED = 1024
SENDER_SHED = 64
# What the ordinary messages waiting to be read may hold (their payloads, and about
# MESSAGE_OVERHEAD each for the rest): past it the oldest message of the sender with the
# most waiting is answered `busy` unread, so that no flood (of large commands, or faster
# than they are read) can take the memory; the safety lane is not counted.
INBOX_MAX_BYTES = 16 * 1024 * 1024
MESSAGE_OVERHEAD = 512
# A cheap first look at a raw payload: only one that names a safety command somewhere is
# parsed (strictly, like parse_command) to see whether its top-level command is one.
_SAFETY_HEAD = re.compile(rb'"command"\s*:\s*"(?:mission\.abort|mission\.pause|hold)"')


def is_safety(payload: bytes | bytearray) -> bool:
    """True when the payload's top-level command is a safety one (read first, never shed).

    The same reading as the parser's: a mission.start whose plan holds `"command": "hold"`
    is ordinary, and so is a payload with a duplicate key (which the parser refuses).
    """
    return (
        len(payload) <= SAFETY_MAX_BYTES
        and _SAFETY_HEAD.search(payload) is not None
        and safety_command(payload) is not None
    )


def _size(msg: aiomqtt.Message) -> int:
    payload = msg.payload
    return MESSAGE_OVERHEAD + (len(payload) if isinstance(payload, bytes | bytearray) else 0)


class Inbox(asyncio.Queue[aiomqtt.Message]):
    """aiomqtt's incoming queue: never full (a full one discards), safety commands first.

    Both kinds take turns by topic (by sender): one sender's backlog delays another's
    next command by one message of each sender waiting, not by the whole backlog. Past
    `max_bytes` waiting, the oldest of the sender with the most waiting goes to `on_evict`
    (which answers it `busy`) instead of being kept.
    """

    max_bytes = INBOX_MAX_BYTES
    on_evict: Callable[[aiomqtt.Message], None] | None = None
    on_urgent: Callable[[], None] | None = None  # a message taken into the safety lane

    def _init(self, maxsize: int) -> None:
        self._fair: FairQueue[str, aiomqtt.Message] = FairQueue()
        # Safety messages, read first and in turns by topic (by sender) too.
        self._urgent: FairQueue[str, aiomqtt.Message] = FairQueue()
        self._bytes = 0  # what the ordinary messages waiting hold

    def _put(self, item: aiomqtt.Message) -> None:
        payload = item.payload
        if isinstance(payload, bytes | bytearray) and is_safety(payload):
            self._urgent.push(item.topic.value, item)
            if self.on_urgent is not None:
                self.on_urgent()
            return
        self._fair.push(item.topic.value, item)
        self._bytes += _size(item)
        while self._bytes > self.max_bytes:
            hog = self._fair.largest()
            if hog is None:  # pragma: no cover (the item just pushed is there)
                break
            victim = self._fair.pop_from(hog)
            self._bytes -= _size(victim)
            if self.on_evict is not None:
                self.on_evict(victim)

    def _get(self) -> aiomqtt.Message:
        if self._urgent:
            return self._urgent.pop()
        item = self._fair.pop()
        self._bytes -= _size(item)
        return item

    @property
    def ordinary_bytes(self) -> int:
        """What the ordinary messages waiting hold (payloads and MESSAGE_OVERHEAD each)."""
        return self._bytes

    def waiting_from(self, topic: str) -> int:
        """Ordinary messages waiting that came on `topic` (one sender's backlog)."""
        return self._fair.waiting(topic)

    def qsize(self) -> int:
        """Messages waiting, both kinds."""
        return len(self._fair) + len(self._urgent)

    def empty(self) -> bool:
        """True when nothing waits."""
        return not self._fair and not self._urgent

    @property
    def ordinary_waiting(self) -> int:
        """Ordinary messages waiting behind the safety ones."""
        return len(self._fair)


# A command waiting to run: the command, its future, its sender.
Work = tuple[Command, "asyncio.Future[Result]", str]


class RunQueue(asyncio.Queue[Work]):
    """Commands waiting to run (at most `maxsize`), taking turns by sender."""

    def _init(self, maxsize: int) -> None:
        self._fair: FairQueue[str, Work] = FairQueue()

    def _put(self, item: Work) -> None:
        self._fair.push(item[2], item)

    def _get(self) -> Work:
        return self._fair.pop()

    def qsize(self) -> int:
        """Commands waiting."""
        return len(self._fair)

    def empty(self) -> bool:
        """True when nothing waits."""
        return not self._fair

    def waiting_from(self, sender: str) -> int:
        """Commands of `sender` waiting to run."""
        return self._fair.waiting(sender)
