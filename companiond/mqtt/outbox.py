"""The outbox: results waiting for the broker, in turns by sender, each published once.

Every result is one read message (commands only come in while connected), so the outbox
fills only when results pile up faster than the broker takes them. Results sent on a
connection that dropped before their PUBACK go out again first on the next one.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass

import aiomqtt
from aiomqtt import MqttCodeError, MqttError
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties

from companiond.messages import Result
from companiond.mqtt.fairqueue import FairQueue
from companiond.mqtt.stats import MqttStats

log = logging.getLogger(__name__)

# Results waiting for the broker, taking turns by sender; past it the oldest of the sender
# with the most waiting is dropped, counted and logged as an error.
OUTBOX_SIZE = 8192
# Results awaiting their PUBACK at once (paho keeps 20 in flight and queues the rest).
RESULT_WINDOW = 64


@dataclass(slots=True)
class Reply:
    """A result on its way: where it goes besides `cmd/result`, and for whom."""

    result: Result
    response_topic: str | None = None
    correlation: bytes | None = None
    sender: str = ""  # whose command: results take turns by sender
    sent_main: bool = False
    # The connection whose client took the main publish (paho sends and retries it there
    # even when our wait for its PUBACK is cancelled): never published twice on one.
    queued_on: object | None = None


class Outbox:
    """Results waiting to be published and those awaiting their PUBACK."""

    def __init__(self, result_topic: str, stats: MqttStats, *, v5: bool) -> None:
        self.result_topic = result_topic
        self.stats = stats
        self.v5 = v5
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
        self.waiting.push(sender, Reply(result, reply_topic, correlation, sender=sender))
        self._event.set()

    async def run(self, client: aiomqtt.Client) -> None:
        """Publish results on `client` as they come, until cancelled."""
        # Results sent before a connection dropped without their PUBACK go out again first.
        for seq in sorted(self.inflight, reverse=True):
            reply = self.inflight.pop(seq)
            self.waiting.push_front(reply.sender, reply)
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
            payload = reply.result.to_json()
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
