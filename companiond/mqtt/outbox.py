"""The outbox: results waiting for the broker, in turns by sender, each published once.

Every result is one read message (commands only come in while connected), so the outbox
fills only when results pile up faster than the broker takes them. Results sent on a
connection that dropped before their PUBACK go out again first on the next one.

Every result is bounded: its JSON within `mqtt.max_result_bytes` (long texts and lists
cut, each cut marked) and within the connection's maximum packet size when the broker says
one (MQTT 5). A result the broker refused as too large anyway (its DISCONNECT says so, or
the connection was lost under it RESULT_LOSSES times) is dropped, logged and counted in
`results_too_large`, never sent again and again: it would take every later result with it.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass

import aiomqtt
from aiomqtt import MqttCodeError, MqttError
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties

from companiond.messages import Result, bounded_payload
from companiond.mqtt.fairqueue import FairQueue
from companiond.mqtt.stats import MqttStats

log = logging.getLogger(__name__)

# Results waiting for the broker, taking turns by sender; past it the oldest of the sender
# with the most waiting is dropped, counted and logged as an error.
OUTBOX_SIZE = 8192
# Results awaiting their PUBACK at once (paho keeps 20 in flight and queues the rest).
RESULT_WINDOW = 64
# A result in flight at this many lost connections is taken for the cause, and dropped.
RESULT_LOSSES = 3
# A PUBLISH's bytes besides its payload, its topic and its correlation data, at most.
PUBLISH_OVERHEAD = 16


@dataclass(slots=True)
class Reply:
    """A result on its way: where it goes besides `cmd/result`, and for whom."""

    result: Result
    payload: bytes  # the result's JSON, bounded
    response_topic: str | None = None
    correlation: bytes | None = None
    sender: str = ""  # whose command: results take turns by sender
    sent_main: bool = False
    # The connection whose client took the main publish (paho sends and retries it there
    # even when our wait for its PUBACK is cancelled): never published twice on one.
    queued_on: object | None = None
    losses: int = 0  # connections lost while it was in flight


class Outbox:
    """Results waiting to be published and those awaiting their PUBACK."""

    def __init__(
        self, result_topic: str, stats: MqttStats, *, v5: bool, max_bytes: int = 64 * 1024
    ) -> None:
        self.result_topic = result_topic
        self.stats = stats
        self.v5 = v5
        self.max_bytes = max_bytes
        self.waiting: FairQueue[str, Reply] = FairQueue()
        self.inflight: dict[int, Reply] = {}
        self._seq = 0
        self._event = asyncio.Event()

    def send(
        self,
        result: Result,
        reply_topic: str | None,
        correlation: bytes | None,
        sender: str = "",
    ) -> None:
        """Queue `result` for `cmd/result` (and the response topic, if any)."""
        if len(self.waiting) >= OUTBOX_SIZE:
            # The sender with the most results waiting loses its oldest: it is the one
            # over its share, and another sender's few results are never dropped for it.
            hog = self.waiting.largest()
            dropped = self.waiting.pop_from(hog) if hog is not None else None
            self.stats.results_dropped += 1
            log.error(
                "result outbox full: dropped the result of %r (sender %r)",
                dropped.result.id if dropped is not None else None,
                hog,
            )
        payload = bounded_payload(result, self.max_bytes)
        self.waiting.push(sender, Reply(result, payload, reply_topic, correlation, sender=sender))
        self._event.set()

    def connection_lost(self, *, too_large: bool) -> None:
        """The connection ended (`too_large`: the broker said a packet was too large): the
        results in flight are sent again on the next one, but not a result that broke it."""
        for reply in self.inflight.values():
            reply.losses += 1
        culprits = [seq for seq, r in self.inflight.items() if r.losses >= RESULT_LOSSES]
        if too_large and self.inflight:
            culprits.append(max(self.inflight, key=lambda seq: len(self.inflight[seq].payload)))
        for seq in set(culprits):
            reply = self.inflight.pop(seq)
            self.stats.results_too_large += 1
            log.error(
                "dropped the result of %r (%d bytes): the broker refused it as too large "
                "or the connection broke under it %d times; it is not sent again",
                reply.result.id,
                len(reply.payload),
                reply.losses,
            )

    def _fit(self, client: aiomqtt.Client, reply: Reply) -> bytes | None:
        """The reply's payload within the connection's maximum packet size; None: cannot."""
        limit = getattr(client, "max_packet_size", None)
        if not isinstance(limit, int):
            return reply.payload
        topics = [self.result_topic, reply.response_topic or ""]
        extra = PUBLISH_OVERHEAD + max(len(t.encode()) for t in topics)
        extra += 3 + len(reply.correlation) if reply.correlation is not None else 0
        room = limit - extra
        if len(reply.payload) <= room:
            return reply.payload
        payload = bounded_payload(reply.result, room)
        return payload if len(payload) <= room else None

    async def run(self, client: aiomqtt.Client) -> None:
        """Publish results on `client` as they come, until cancelled."""
        # Results sent before a connection dropped without their PUBACK go out again first.
        for seq in sorted(self.inflight, reverse=True):
            reply = self.inflight.pop(seq)
            self.waiting.push_front(reply.sender, reply)
        if self.waiting:
            self._event.set()  # what waits goes out now, not with the next result
        # Up to RESULT_WINDOW results await their PUBACK at once: one at a time, a round
        # trip each, falls behind a flood of commands answered at once.
        window = asyncio.Semaphore(RESULT_WINDOW)
        async with asyncio.TaskGroup() as tg:
            while True:
                await self._event.wait()
                self._event.clear()
                while self.waiting:
                    await window.acquire()
                    if not self.waiting:
                        window.release()
                        break
                    reply = self.waiting.pop()
                    self._seq += 1
                    self.inflight[self._seq] = reply
                    tg.create_task(self.send_reply(client, self._seq, reply, window))

    async def send_reply(
        self, client: aiomqtt.Client, seq: int, reply: Reply, window: asyncio.Semaphore
    ) -> None:
        """Publish one result (in flight as `seq`), then free its place in `window`."""
        try:
            payload = self._fit(client, reply)
            if payload is None:
                del self.inflight[seq]
                self.stats.results_too_large += 1
                log.error(
                    "dropped the result of %r: even cut short it is over the broker's "
                    "maximum packet size",
                    reply.result.id,
                )
                return
            props = None
            if self.v5 and reply.correlation is not None:
                props = Properties(PacketTypes.PUBLISH)  # type: ignore[no-untyped-call]
                props.CorrelationData = reply.correlation
            if not reply.sent_main and reply.queued_on is not client:
                reply.queued_on = client
                await client.publish(self.result_topic, payload, qos=1, properties=props)
                reply.sent_main = True
            if reply.response_topic is not None:
                try:
                    await client.publish(reply.response_topic, payload, qos=1, properties=props)
                except (ValueError, MqttCodeError) as exc:
                    log.warning("cannot answer on response topic %r: %s", reply.response_topic, exc)
            del self.inflight[seq]
            self.stats.results_sent += 1
        finally:
            window.release()

    async def flush(self, client: aiomqtt.Client, budget_s: float) -> None:
        """Send what the outbox holds, within `budget_s`; the rest is left (and logged)."""
        # Results whose PUBACK wait was cancelled by the stop are still with paho on this
        # connection and go out before the DISCONNECT: sending them again would answer
        # their commands twice.
        for seq in sorted(self.inflight, reverse=True):
            reply = self.inflight.pop(seq)
            if reply.queued_on is not client or reply.response_topic is not None:
                self.waiting.push_front(reply.sender, reply)
        window = asyncio.Semaphore(1)
        try:
            async with asyncio.timeout(budget_s):
                while self.waiting:
                    await window.acquire()
                    reply = self.waiting.pop()
                    self._seq += 1
                    self.inflight[self._seq] = reply
                    await self.send_reply(client, self._seq, reply, window)
        except (TimeoutError, MqttError) as exc:
            left = len(self.waiting) + len(self.inflight)
            log.warning("could not send %d result(s) before stopping: %s", left, exc)
