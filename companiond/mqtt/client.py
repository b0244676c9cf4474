"""The MQTT side of the daemon: status, telemetry, state, commands and their results.

Topics under `<prefix>` = `<topic_root>/<vehicle_id>` (see `docs/interfaces.md`):

- `status`: `online` (retained, QoS 1) on every connect; `offline` as the Last Will and
  on an orderly stop.
- `telemetry`: one `Telemetry` JSON object at `mqtt.telemetry_hz`, QoS 0. While the broker
  is away nothing is queued: telemetry of that time is dropped and counted.
- `state`: the `State` JSON, retained QoS 1, when it changes and after every reconnect.
- `cmd` (subscribed QoS 1) and `cmd/result` (QoS 1): every command gets exactly one result.
  Results wait in a bounded outbox while the broker is away, so a command finished during
  an outage is still answered. An MQTT 5 command with a response topic gets its result
  there as well, with its correlation data.

Commands run one at a time through a `CommandHandler`, in arrival order for each sender
(`cmd/by/<sender>`; plain `cmd` is one sender) and taking turns between senders, as their
results do: one sender's flood delays another's command or result by one of its own, not
by its backlog. This module never touches the vehicle. A retained command is never acted
on: it is answered with `retained_command` so that the sender learns why nothing happened
(clear it by publishing an empty retained payload to `cmd`). With MQTT 5 the daemon
subscribes with retain-as-published, which flags a retained publish even to a live
subscriber; MQTT 3.1.1 brokers clear that flag for live subscribers, so only the retained
copy that arrives on (re)subscribing can be recognised. A repeated `id` (also a QoS 1
redelivery) is answered with the first result and executed once; the last `ID_CACHE_SIZE`
ids are remembered. The session is clean: commands sent while the daemon was away are not
run late.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import json
import logging
import math
import random
import re
import ssl
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, cast

import aiomqtt
from aiomqtt import MqttCodeError, MqttError
from paho.mqtt import client as paho
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties
from paho.mqtt.reasoncodes import ReasonCode
from paho.mqtt.subscribeoptions import SubscribeOptions

from companiond import __version__
from companiond.aio import wait_event
from companiond.config import MqttConfig
from companiond.messages import (
    SAFETY_COMMANDS,
    Command,
    CommandError,
    ErrorCode,
    Result,
    State,
    Telemetry,
    parse_command,
    peek_head_id,
    peek_id,
    truncated_note,
)
from companiond.mqtt.fairqueue import FairQueue

log = logging.getLogger(__name__)

# On an orderly stop, the connection's tasks are cancelled again this often until they end.
STOP_RECANCEL_S = 0.5
# On an orderly stop, the reader gets this long to read up to the stop's marker.
STOP_READ_S = 1.0

ID_CACHE_SIZE = 1024
# Commands waiting to run, taking turns by sender; one sender holds at most SENDER_RUN_SHARE
# places, so a sender's slow commands (a start arming) leave room for another's.
COMMAND_QUEUE_SIZE = 32
SENDER_RUN_SHARE = 8
# Results waiting for the broker, taking turns by sender. Every result is one read message
# (commands only come in while connected), so this fills only when results pile up faster
# than the broker takes them; past it the oldest of the sender with the most waiting is
# dropped, counted and logged as an error.
OUTBOX_SIZE = 8192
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
# Results awaiting their PUBACK at once (paho keeps 20 in flight and queues the rest).
RESULT_WINDOW = 64
# paho's own outgoing queue; a bound here keeps a stalled socket from eating memory.
MAX_QUEUED_OUTGOING = 256
# Flight events, commands and reconnects publish the state at once; the poll only catches
# what changes without an event (armed by the pilot, a port's status, the recorder's error),
# which telemetry carries at its own rate where it matters: once a second is enough.
STATE_POLL_S = 1.0
# On an orderly stop, how long the last results may take to go out.
STOP_FLUSH_S = 1.0
# A command that takes longer is abandoned (Flight aborts and holds on cancellation).
COMMAND_TIMEOUT_S = 60.0
# A cheap look at a raw payload, only to put it at the head of the inbox: the command is
# still parsed in full (and routed by its parsed name) when read.
_SAFETY_HEAD = re.compile(rb'"command"\s*:\s*"(?:mission\.abort|mission\.pause|hold)"')


def _size(msg: aiomqtt.Message) -> int:
    payload = msg.payload
    return MESSAGE_OVERHEAD + (len(payload) if isinstance(payload, bytes | bytearray) else 0)


class _Inbox(asyncio.Queue[aiomqtt.Message]):
    """aiomqtt's incoming queue: never full (a full one discards), safety commands first.

    Ordinary messages take turns by topic (by sender): one sender's backlog delays another's
    next command by one message of each sender waiting, not by the whole backlog. Past
    `max_bytes` waiting, the oldest of the sender with the most waiting goes to `on_evict`
    (which answers it `busy`) instead of being kept.
    """

    max_bytes = INBOX_MAX_BYTES
    on_evict: Callable[[aiomqtt.Message], None] | None = None

    def _init(self, maxsize: int) -> None:
        self._fair: FairQueue[str, aiomqtt.Message] = FairQueue()
        self._urgent: deque[aiomqtt.Message] = deque()
        self._bytes = 0  # what the ordinary messages waiting hold

    def _put(self, item: aiomqtt.Message) -> None:
        payload = item.payload
        if isinstance(payload, bytes | bytearray) and _SAFETY_HEAD.search(payload[:4096]):
            self._urgent.append(item)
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
            return self._urgent.popleft()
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
_Work = tuple[Command, "asyncio.Future[Result]", str]


class _RunQueue(asyncio.Queue[_Work]):
    """Commands waiting to run (at most `maxsize`), taking turns by sender."""

    def _init(self, maxsize: int) -> None:
        self._fair: FairQueue[str, _Work] = FairQueue()

    def _put(self, item: _Work) -> None:
        self._fair.push(item[2], item)

    def _get(self) -> _Work:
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


class _Client(aiomqtt.Client):
    """aiomqtt's client, reporting what aiomqtt ignores: a PUBACK that refuses a publish."""

    on_denied: Callable[[str], None] | None = None

    def _on_publish(
        self,
        client: paho.Client,
        userdata: Any,
        mid: int,
        reason_code: ReasonCode,
        properties: Properties,
    ) -> None:
        # MQTT 5 only: a 3.1.1 broker acknowledges a denied publish like any other.
        if getattr(reason_code, "is_failure", False) and self.on_denied is not None:
            self.on_denied(str(reason_code))
        super()._on_publish(client, userdata, mid, reason_code, properties)


class _TokenBucket:
    """Admission of ordinary commands: `rate_hz` sustained, `burst` at once."""

    def __init__(self, rate_hz: float, burst: int) -> None:
        self.rate_hz = rate_hz
        self.burst = float(burst)
        self._tokens = float(burst)
        self._last: float | None = None

    def take(self, now: float) -> bool:
        """Take one token if there is one."""
        if self._last is not None:
            self._tokens = min(self.burst, self._tokens + (now - self._last) * self.rate_hz)
        self._last = now
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return True
        return False

    def give_back(self) -> None:
        """Return the token just taken (another bucket refused the command)."""
        self._tokens = min(self.burst, self._tokens + 1.0)


# Senders remembered at once; a new sender past this replaces the longest idle one.
SENDER_BUCKETS = 256


class _Admission:
    """One token bucket per sender, all under a ceiling bucket that no one sender can fill.

    A sender is the topic level after `cmd/by/`: the example broker ACL lets each account
    write only `cmd/by/<its username>` (mosquitto's `pattern ... %u`), so there the name is
    the broker's, not the sender's word. Everything on plain `cmd` is one sender, "".
    """

    def __init__(self, cfg: MqttConfig) -> None:
        self._rate, self._burst = cfg.command_rate_hz, cfg.command_burst
        self.ceiling = _TokenBucket(cfg.command_total_rate_hz, cfg.command_total_burst)
        self._senders: OrderedDict[str, _TokenBucket] = OrderedDict()

    def take(self, sender: str, now: float) -> str | None:
        """None when admitted; else which limit refused it ("sender" or "ceiling")."""
        bucket = self._senders.get(sender)
        if bucket is None:
            bucket = self._senders[sender] = _TokenBucket(self._rate, self._burst)
            while len(self._senders) > SENDER_BUCKETS:
                self._senders.popitem(last=False)
        self._senders.move_to_end(sender)
        if not bucket.take(now):
            return "sender"
        if not self.ceiling.take(now):
            bucket.give_back()
            return "ceiling"
        return None


class CommandHandler(Protocol):
    """Carries out one validated command; raise CommandError for a refusal."""

    async def handle(self, command: Command) -> Result:
        """Run the command and return its result."""
        ...


class Provider(Protocol):
    """What the MQTT side publishes: the latest telemetry and the current state."""

    def telemetry(self) -> Telemetry | None:
        """The latest telemetry, or None when there is nothing to say yet."""
        ...

    def state(self) -> State:
        """The current state (mission, control, health)."""
        ...


@dataclass(frozen=True, slots=True)
class Topics:
    """The topic names of one vehicle."""

    prefix: str

    @property
    def status(self) -> str:
        """`online` / `offline`."""
        return f"{self.prefix}/status"

    @property
    def telemetry(self) -> str:
        """The telemetry stream."""
        return f"{self.prefix}/telemetry"

    @property
    def state(self) -> str:
        """The retained state."""
        return f"{self.prefix}/state"

    @property
    def cmd(self) -> str:
        """Incoming commands."""
        return f"{self.prefix}/cmd"

    @property
    def result(self) -> str:
        """Command results."""
        return f"{self.prefix}/cmd/result"

    @property
    def cmd_by(self) -> str:
        """Incoming commands of named senders: `cmd/by/<sender>` (a filter)."""
        return f"{self.prefix}/cmd/by/+"

    def sender(self, topic: str) -> str | None:
        """The sender a command topic names ("" for plain `cmd`); None: not a command topic."""
        if topic == self.cmd:
            return ""
        head = f"{self.prefix}/cmd/by/"
        if topic.startswith(head) and "/" not in topic[len(head) :] and len(topic) > len(head):
            return topic[len(head) :]
        return None


@dataclass(slots=True)
class MqttStats:
    """Counters of the link; not in the state, where each telemetry would count as a change."""

    connects: int = 0
    disconnects: int = 0
    telemetry_sent: int = 0
    telemetry_dropped: int = 0
    commands: int = 0
    duplicates: int = 0
    rejected: int = 0
    rate_limited: int = 0
    publishes_denied: int = 0
    shed: int = 0
    results_sent: int = 0
    results_dropped: int = 0
    state_sent: int = 0
    provider_errors: int = 0


@dataclass(slots=True)
class _Reply:
    result: Result
    response_topic: str | None = None
    correlation: bytes | None = None
    sender: str = ""  # whose command: results take turns by sender
    sent_main: bool = False
    # The connection whose client took the main publish (paho sends and retries it there
    # even when our wait for its PUBACK is cancelled): never published twice on one.
    queued_on: object | None = None


@dataclass(slots=True)
class _Seen:
    digest: bytes
    future: asyncio.Future[Result]


class MqttLink:
    """One broker connection, kept up with backoff; run with `run()` and end with `stop()`."""

    def __init__(
        self,
        cfg: MqttConfig,
        handler: CommandHandler,
        provider: Provider,
        *,
        client_id: str | None = None,
        command_timeout_s: float = COMMAND_TIMEOUT_S,
    ) -> None:
        self.cfg = cfg
        self.command_timeout_s = command_timeout_s
        self.topics = Topics(cfg.prefix)
        self.stats = MqttStats()
        self._handler = handler
        self._provider = provider
        self._client_id = client_id or default_client_id(cfg)
        self._v5 = cfg.protocol == "5"
        self._queue = _RunQueue(COMMAND_QUEUE_SIZE)
        # abort, pause and hold: never behind a start still arming.
        self._safety_queue: asyncio.Queue[_Work] = asyncio.Queue(COMMAND_QUEUE_SIZE)
        self._seen: OrderedDict[str, _Seen] = OrderedDict()
        self._admission = _Admission(cfg)
        self._denied_publish: str | None = None
        self._denied_subscribe: str | None = None
        self._inbox: _Inbox | None = None
        # Put in the inbox at a stop, behind every command read so far (`_end_reading`).
        self._end_marker = aiomqtt.Message(
            self.topics.status, b"", qos=0, retain=False, mid=0, properties=None
        )
        self._background: set[asyncio.Task[None]] = set()
        # Results waiting to be published, taking turns by sender like the commands.
        self._outbox: FairQueue[str, _Reply] = FairQueue()
        self._inflight: dict[int, _Reply] = {}
        self._seq = 0
        self._outbox_event = asyncio.Event()
        self._state_event = asyncio.Event()
        self._sample_event = asyncio.Event()
        self._sample_due = -math.inf  # monotonic time before which a fresh sample waits
        self._stop = asyncio.Event()
        self._connected = asyncio.Event()
        self._last_state: bytes | None = None

    # --- public ---------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        """True while a broker connection is up."""
        return self._connected.is_set()

    async def wait_connected(self) -> None:
        """Return once the broker connection is up."""
        await self._connected.wait()

    def sample_wanted(self) -> bool:
        """True when a fresh vehicle sample would go out as telemetry now (any thread)."""
        return time.monotonic() >= self._sample_due

    def sample_ready(self, t: float | None = None) -> None:
        """Tell the link a fresh vehicle sample exists, received at monotonic `t` (default
        now): telemetry goes out now if it was due by then."""
        # Not due yet (fixes come faster than telemetry): no wakeup for a sample it would skip.
        # Judged by the receipt: a fix handed over late must not take the place of the next.
        if (time.monotonic() if t is None else t) >= self._sample_due:
            self._sample_event.set()

    def state_changed(self) -> None:
        """Ask for the state to be compared and, if changed, published now."""
        self._state_event.set()

    async def stop(self) -> None:
        """Publish `offline` (if connected), disconnect cleanly and let `run()` return."""
        self._stop.set()

    async def run(self) -> None:
        """Connect, reconnect with backoff, serve until `stop()`; cancellation-safe."""
        workers = [
            asyncio.create_task(self._command_worker(self._queue), name="mqtt-commands"),
            asyncio.create_task(
                self._command_worker(self._safety_queue), name="mqtt-safety-commands"
            ),
        ]
        try:
            await self._connection_loop()
        finally:
            for worker in workers:
                worker.cancel()
            for worker in workers:
                with contextlib.suppress(asyncio.CancelledError):
                    await worker
            for seen in self._seen.values():
                seen.future.cancel()

    # --- connection -----------------------------------------------------------------

    def _client(self) -> aiomqtt.Client:
        cfg = self.cfg
        tls_params = None
        if cfg.tls is not None:
            tls_params = aiomqtt.TLSParameters(
                ca_certs=str(cfg.tls.ca_certs) if cfg.tls.ca_certs else None,
                certfile=str(cfg.tls.certfile) if cfg.tls.certfile else None,
                keyfile=str(cfg.tls.keyfile) if cfg.tls.keyfile else None,
                cert_reqs=ssl.CERT_REQUIRED,
            )
        client = _Client(
            cfg.host,
            cfg.port,
            username=cfg.username,
            password=cfg.password.get_secret_value() if cfg.password is not None else None,
            identifier=self._client_id,
            protocol=aiomqtt.ProtocolVersion.V5 if self._v5 else aiomqtt.ProtocolVersion.V311,
            will=aiomqtt.Will(self.topics.status, b"offline", qos=1, retain=True),
            clean_session=None if self._v5 else True,
            keepalive=cfg.keepalive_s,
            timeout=10.0,
            # aiomqtt builds its queue as queue_type(maxsize=...): a factory keeps a handle.
            queue_type=cast("type[asyncio.Queue[aiomqtt.Message]]", self._new_inbox),
            max_queued_outgoing_messages=MAX_QUEUED_OUTGOING,
            tls_params=tls_params,
            tls_insecure=cfg.tls.insecure if cfg.tls is not None else None,
            logger=logging.getLogger(f"{__name__}.paho"),
        )
        client.on_denied = self._publish_denied
        # aiomqtt warns past 10 publishes awaiting their acknowledgement; the result window
        # (and telemetry and state beside it) is more by design.
        client.pending_calls_threshold = 2 * RESULT_WINDOW + 16
        return client

    def _publish_denied(self, reason: str) -> None:
        self.stats.publishes_denied += 1
        first = self._denied_publish is None
        self._denied_publish = reason
        self._state_event.set()
        # The first refusal loudly, then one line per hundred: results, state or status
        # are not reaching anyone.
        if first or self.stats.publishes_denied % 100 == 0:
            log.error(
                "the broker refused a publish (%s; %d so far): results or state are not "
                "reaching anyone; check the broker's ACL for %s under %s/",
                reason,
                self.stats.publishes_denied,
                repr(self.cfg.username) if self.cfg.username else "this (anonymous) client",
                self.topics.prefix,
            )

    def health(self) -> dict[str, Any]:
        """The link's part of the state's health: what the broker refused, if anything."""
        return {
            "publish_denied": self._denied_publish,
            "subscribe_denied": self._denied_subscribe,
        }

    def _new_inbox(self, maxsize: int = 0) -> _Inbox:
        self._inbox = _Inbox()
        self._inbox.on_evict = self._evicted
        return self._inbox

    def _evicted(self, msg: aiomqtt.Message) -> None:
        """Answer `busy` a message the full inbox let go unread (the largest sender's oldest)."""
        payload = _as_bytes(msg.payload)
        sender = self.topics.sender(msg.topic.value)
        if sender is None or not payload:  # not a command, or a retained one cleared
            return
        self.stats.shed += 1
        cmd_id, cut = peek_head_id(payload)
        reply_topic, correlation = _reply_to(msg.properties, self.topics.result)
        self._reject(
            cmd_id,
            ErrorCode.BUSY,
            f"more than {INBOX_MAX_BYTES // (1024 * 1024)} MiB of commands are waiting to be "
            f"read, most of them on {msg.topic.value}; try again shortly" + truncated_note(cut),
            reply_topic,
            correlation,
            sender=sender,
        )

    async def _connection_loop(self) -> None:
        delay = self.cfg.reconnect_min_s
        where = f"{self.cfg.host}:{self.cfg.port}"
        who = f" as {self.cfg.username!r}" if self.cfg.username else ""
        tls = " over TLS" if self.cfg.tls is not None else ""
        while not self._stop.is_set():
            try:
                async with self._client() as client:
                    # A connection made resets the backoff at once: the next outage starts
                    # again from the shortest delay. (A client id per account keeps two
                    # daemons from taking the session over from each other in a loop.)
                    delay = self.cfg.reconnect_min_s
                    self.stats.connects += 1
                    log.info(
                        "MQTT connected to %s%s%s (prefix %s)", where, who, tls, self.topics.prefix
                    )
                    await self._serve(client)
            except* MqttError as group:
                self.stats.disconnects += 1
                log.warning(
                    "MQTT broker %s unavailable (%s); retrying in %.1f s",
                    where,
                    group.exceptions[0],
                    delay,
                )
            except* Exception:
                # A bug must not end telemetry for good: log it, reconnect, carry on.
                self.stats.disconnects += 1
                log.exception("MQTT link failed; reconnecting in %.1f s", delay)
            finally:
                self._connected.clear()
            if self._stop.is_set():
                return
            await wait_event(self._stop, delay * random.uniform(0.8, 1.0))
            delay = min(delay * 2.0, self.cfg.reconnect_max_s)

    async def _serve(self, client: aiomqtt.Client) -> None:
        topics = self.topics
        await client.publish(topics.status, b"online", qos=1, retain=True)
        denied: list[str] = []
        for topic in (topics.cmd, topics.cmd_by):
            if self._v5:
                # retain-as-published lets a live retained publish be recognised and refused.
                options = SubscribeOptions(qos=1, retainAsPublished=True)
                granted = await client.subscribe(topic, options=options)
            else:
                granted = await client.subscribe(topic, qos=1)
            if _refused(granted):
                denied.append(f"{topic}: {granted}")
                # Telemetry still flows, so stay connected, but say loudly why commands cannot.
                log.error(
                    "the broker refused the subscription to %s (%s): no command will arrive "
                    "there; check the broker's ACL for this account",
                    topic,
                    granted,
                )
        self._denied_subscribe = "; ".join(denied) or None
        if self.cfg.homeassistant_discovery:
            await client.subscribe(f"{self.cfg.homeassistant_prefix}/status", qos=1)
            await self._publish_discovery(client)
        self._last_state = None  # republish the state on every (re)connect
        await self._publish_state(client)
        self._connected.set()
        try:
            await self._serve_tasks(client)
        except asyncio.CancelledError:
            # Cancelled from outside (not an orderly stop): a clean disconnect follows, which
            # never fires the Last Will, so say `offline` here while the socket is up.
            with contextlib.suppress(Exception):
                await asyncio.wait_for(
                    client.publish(topics.status, b"offline", qos=1, retain=True), 1.0
                )
            raise

    async def _serve_tasks(self, client: aiomqtt.Client) -> None:
        topics = self.topics
        async with asyncio.TaskGroup() as tg:
            tasks = [
                tg.create_task(self._reader(client), name="mqtt-reader"),
                tg.create_task(self._telemetry_loop(client), name="mqtt-telemetry"),
                tg.create_task(self._state_loop(client), name="mqtt-state"),
                tg.create_task(self._result_sender(client), name="mqtt-results"),
            ]
            await self._stop.wait()
            # An orderly stop: say so, since a clean disconnect never fires the Last Will.
            self._connected.clear()
            await self._end_reading(client, tasks[0])
            pending = {t for t in tasks if not t.done()}
            while pending:
                for task in pending:
                    task.cancel()
                # Again until they end: Python 3.11 can drop a cancellation (a `wait_for`
                # whose awaitable completes in the same pass, in aiomqtt's publish too).
                _, pending = await asyncio.wait(pending, timeout=STOP_RECANCEL_S)
            # Every command still waiting or running gets its one result before we go, and
            # so does each one paho took (and acknowledged) that the reader had not read.
            self._refuse_unread_on_stop()
            self._answer_pending_on_stop()
            await asyncio.sleep(0)  # the futures' callbacks put their results in the outbox
            await self._flush_results(client, STOP_FLUSH_S)
            try:
                await client.publish(topics.status, b"offline", qos=1, retain=True, timeout=2.0)
            except MqttError as exc:
                log.warning("could not publish offline: %s", exc)

    async def _end_reading(self, client: aiomqtt.Client, reader: asyncio.Task[None]) -> None:
        """Stop taking commands without losing one: unsubscribe (what the broker had on its
        way arrives before the UNSUBACK), then let the reader run to a marker put behind it.

        The reader is not cancelled while it waits: aiomqtt's message iterator loses the
        message its inner queue task has just taken when it is cancelled at that moment
        (seen on the embedded broker: a command acknowledged by paho, never answered).
        """
        try:
            await client.unsubscribe([self.topics.cmd, self.topics.cmd_by], timeout=1.0)
        except MqttError as exc:
            log.warning("could not unsubscribe from commands at stop: %s", exc)
        if self._inbox is None or reader.done():
            return
        self._inbox.put_nowait(self._end_marker)
        # wait(), not await: a reader that fails now (the link lost) must not skip the
        # answers and the flush that follow; the stop cancels it if it is still running.
        await asyncio.wait({reader}, timeout=STOP_READ_S)

    def _refuse_unread_on_stop(self) -> None:
        """Answer `shutting_down` each command still in the inbox: the broker has delivered
        it and paho has acknowledged it, so it is ours to answer (found on the embedded
        broker, where a command right before a stop was lost without a result)."""
        inbox = self._inbox
        while inbox is not None and not inbox.empty():
            msg = inbox.get_nowait()
            sender = self.topics.sender(msg.topic.value)
            payload = _as_bytes(msg.payload)
            if sender is None or (msg.retain and not payload):
                continue  # not a command, or a retained command cleared
            too_big = len(payload) > self.cfg.max_payload_bytes
            cmd_id, _ = peek_head_id(payload) if too_big else peek_id(payload)
            reply_topic, correlation = _reply_to(msg.properties, self.topics.result)
            log.warning("command %r unread at stop: answered shutting_down", cmd_id)
            self._reject(
                cmd_id,
                ErrorCode.SHUTTING_DOWN,
                "the daemon stopped before it read the command; send it again once it is "
                "back (the boat is left in HOLD)",
                reply_topic,
                correlation,
                sender=sender,
            )

    def _answer_pending_on_stop(self) -> None:
        for cmd_id, seen in self._seen.items():
            if not seen.future.done():
                log.warning("command %r unfinished at stop: answered shutting_down", cmd_id)
                seen.future.set_result(
                    Result.failure(
                        cmd_id,
                        ErrorCode.SHUTTING_DOWN,
                        "the daemon stopped before the command finished (the boat is left "
                        "in HOLD); check the state topic once it is back",
                    )
                )

    async def _flush_results(self, client: aiomqtt.Client, budget_s: float) -> None:
        """Send what the outbox holds, within `budget_s`; the rest is left (and logged)."""
        # Results whose PUBACK wait was cancelled by the stop are still with paho on this
        # connection and go out before the DISCONNECT: sending them again would answer
        # their commands twice.
        for seq in sorted(self._inflight, reverse=True):
            reply = self._inflight.pop(seq)
            if reply.queued_on is not client or reply.response_topic is not None:
                self._outbox.push_front(reply.sender, reply)
        window = asyncio.Semaphore(1)
        try:
            async with asyncio.timeout(budget_s):
                while self._outbox:
                    await window.acquire()
                    reply = self._outbox.pop()
                    self._seq += 1
                    self._inflight[self._seq] = reply
                    await self._send_reply(client, self._seq, reply, window)
        except (TimeoutError, MqttError) as exc:
            left = len(self._outbox) + len(self._inflight)
            log.warning("could not send %d result(s) before stopping: %s", left, exc)

    # --- incoming -------------------------------------------------------------------

    async def _reader(self, client: aiomqtt.Client) -> None:
        ha_status = f"{self.cfg.homeassistant_prefix}/status"
        # Never awaits between messages (except to publish discovery, in a task of its own):
        # each command is classified and queued or answered at once, so the inbox drains
        # as fast as messages come.
        async for msg in client.messages:
            if msg is self._end_marker:
                return  # the stop's: what follows it stays in the inbox, answered there
            payload = _as_bytes(msg.payload)
            sender = self.topics.sender(msg.topic.value)
            if sender is not None:
                self._on_command(payload, msg.retain, msg.properties, sender, msg.topic.value)
            elif (
                self.cfg.homeassistant_discovery
                and msg.topic.matches(ha_status)
                and payload == b"online"
            ):
                task = asyncio.create_task(self._publish_discovery(client))
                self._background.add(task)
                task.add_done_callback(self._background.discard)

    def _on_command(
        self,
        payload: bytes,
        retain: bool,
        props: Properties | None,
        sender: str = "",
        topic: str | None = None,
    ) -> None:
        reply_topic, correlation = _reply_to(props, self.topics.result)
        limit = self.cfg.max_payload_bytes
        if len(payload) > limit:
            cmd_id, cut = peek_head_id(payload)
            log.warning("refused a %d-byte command (limit %d)", len(payload), limit)
            self._reject(
                cmd_id,
                ErrorCode.PAYLOAD_TOO_LARGE,
                f"the command is {len(payload)} bytes; the limit is {limit} bytes "
                "(mqtt.max_payload_bytes)" + truncated_note(cut),
                reply_topic,
                correlation,
                sender=sender,
            )
            return
        if retain:
            if not payload:
                log.debug("retained command cleared")
                return
            cmd_id, _ = peek_id(payload)
            log.warning("ignored a retained command (id %r): commands are never retained", cmd_id)
            self._reject(
                cmd_id,
                ErrorCode.RETAINED_COMMAND,
                "retained commands are never acted on; publish commands without the retain "
                "flag, and clear this one by publishing an empty retained message to "
                f"{self.topics.cmd}",
                reply_topic,
                correlation,
                sender=sender,
            )
            return
        inbox = self._inbox
        if (
            inbox is not None
            and inbox.ordinary_waiting > INBOX_SHED
            and (topic is None or inbox.waiting_from(topic) >= SENDER_SHED)
            and not _SAFETY_HEAD.search(payload[:4096])
        ):
            self.stats.shed += 1
            cmd_id, cut = peek_head_id(payload)
            mine = "" if topic is None else f", {inbox.waiting_from(topic)} of them on {topic}"
            self._reject(
                cmd_id,
                ErrorCode.BUSY,
                f"more than {INBOX_SHED} commands are waiting to be read{mine}; try again "
                "shortly" + truncated_note(cut),
                reply_topic,
                correlation,
                sender=sender,
            )
            return
        try:
            command = parse_command(payload)
        except CommandError as exc:
            cmd_id, cut = peek_id(payload)
            log.warning("refused command %r: %s", cmd_id, exc)
            message = exc.message + truncated_note(cut)
            self._reject(cmd_id, exc.code, message, reply_topic, correlation, sender=sender)
            return
        digest = hashlib.blake2b(payload, digest_size=16).digest()
        seen = self._seen.get(command.id)
        if seen is not None:
            self._seen.move_to_end(command.id)
            self.stats.duplicates += 1
            if seen.digest != digest:
                log.warning(
                    "command id %r reused with a different payload; answering with the "
                    "first result, not running it",
                    command.id,
                )
            else:
                log.info("duplicate command id %r: answering again, not running it", command.id)
            self._answer_when_done(seen.future, reply_topic, correlation, sender)
            return
        loop = asyncio.get_running_loop()
        safety = command.command in SAFETY_COMMANDS
        refused = None if safety else self._admission.take(sender, loop.time())
        if refused is not None:
            self.stats.rate_limited += 1
            cfg = self.cfg
            who = f"sender {sender!r}" if sender else f"senders on {self.topics.cmd}"
            why = (
                f"more than {cfg.command_rate_hz:g} commands a second from {who} "
                f"(burst {cfg.command_burst}; mqtt.command_rate_hz, mqtt.command_burst)"
                if refused == "sender"
                else f"more than {cfg.command_total_rate_hz:g} commands a second from all "
                f"senders (burst {cfg.command_total_burst}; mqtt.command_total_rate_hz, "
                "mqtt.command_total_burst)"
            )
            self._reject(
                command.id,
                ErrorCode.RATE_LIMITED,
                why + "; try again shortly",
                reply_topic,
                correlation,
                sender=sender,
            )
            return
        future: asyncio.Future[Result] = loop.create_future()
        queue = self._safety_queue if safety else self._queue
        queued = 0 if safety else self._queue.waiting_from(sender)
        if queue.full() or queued >= SENDER_RUN_SHARE:
            self._reject(
                command.id,
                ErrorCode.BUSY,
                (
                    f"{queued} commands of this sender are already waiting to run (at most "
                    f"{SENDER_RUN_SHARE} of {COMMAND_QUEUE_SIZE}); try again shortly"
                    if queued >= SENDER_RUN_SHARE
                    else f"{COMMAND_QUEUE_SIZE} commands are already waiting; try again shortly"
                ),
                reply_topic,
                correlation,
                sender=sender,
            )
            return
        queue.put_nowait((command, future, sender))
        self.stats.commands += 1
        self._seen[command.id] = _Seen(digest, future)
        while len(self._seen) > ID_CACHE_SIZE:
            _, oldest = self._seen.popitem(last=False)
            # Still pending is impossible here (the queue is far shorter than the cache).
            if not oldest.future.done():  # pragma: no cover
                oldest.future.cancel()
        log.info("command %s %r queued", command.command, command.id)
        self._answer_when_done(future, reply_topic, correlation, sender)

    def _reject(
        self,
        cmd_id: str | None,
        code: str,
        message: str,
        reply_topic: str | None,
        correlation: bytes | None,
        *,
        sender: str = "",
    ) -> None:
        self.stats.rejected += 1
        self._send(Result.failure(cmd_id, code, message), reply_topic, correlation, sender)

    def _answer_when_done(
        self,
        future: asyncio.Future[Result],
        reply_topic: str | None,
        correlation: bytes | None,
        sender: str = "",
    ) -> None:
        def done(f: asyncio.Future[Result]) -> None:
            if not f.cancelled():
                self._send(f.result(), reply_topic, correlation, sender)

        future.add_done_callback(done)

    def _send(
        self,
        result: Result,
        reply_topic: str | None,
        correlation: bytes | None,
        sender: str = "",
    ) -> None:
        if len(self._outbox) >= OUTBOX_SIZE:
            # The sender with the most results waiting loses its oldest: it is the one
            # over its share, and another sender's few results are never dropped for it.
            hog = self._outbox.largest()
            dropped = self._outbox.pop_from(hog) if hog is not None else None
            self.stats.results_dropped += 1
            log.error(
                "result outbox full: dropped the result of %r (sender %r)",
                dropped.result.id if dropped is not None else None,
                hog,
            )
        self._outbox.push(sender, _Reply(result, reply_topic, correlation, sender=sender))
        self._outbox_event.set()

    async def _command_worker(self, queue: asyncio.Queue[_Work]) -> None:
        while True:
            command, future, _ = await queue.get()
            # Its own task, so that a safety command can pre-empt it (cancel it) without
            # touching this worker.
            work = asyncio.create_task(
                self._handler.handle(command), name=f"mqtt {command.command} {command.id}"
            )
            try:
                async with asyncio.timeout(self.command_timeout_s):
                    result = await work
            except TimeoutError:
                log.error("command %s %r timed out", command.command, command.id)  # noqa: TRY400
                result = Result.failure(
                    command.id,
                    ErrorCode.TIMEOUT,
                    f"the command did not finish within {self.command_timeout_s:g} s; "
                    "check the vehicle and the state topic before retrying",
                    command.command,
                )
            except CommandError as exc:
                result = Result.failure(command.id, exc.code, exc.message, command.command)
            except asyncio.CancelledError:
                me = asyncio.current_task()
                if me is not None and me.cancelling():
                    work.cancel()
                    raise
                # The command was cancelled under it, not this worker: pre-empted by a safety
                # command, or the flight torn down. Answer it and go on serving.
                log.error("command %s %r was cancelled", command.command, command.id)  # noqa: TRY400
                result = Result.failure(
                    command.id,
                    ErrorCode.PREEMPTED,
                    "the command was interrupted (pre-empted by mission.abort, mission.pause "
                    "or hold, or the flight stopped); check the state topic",
                    command.command,
                )
            except Exception:
                log.exception("command %s %r failed", command.command, command.id)
                result = Result.failure(
                    command.id,
                    ErrorCode.INTERNAL_ERROR,
                    "the daemon failed to carry out the command; see its log",
                    command.command,
                )
            if result.ok:
                log.info("command %s %r done", command.command, command.id)
            else:
                err = result.error
                log.warning(
                    "command %s %r refused: %s",
                    command.command,
                    command.id,
                    f"{err.code}: {err.message}" if err else "?",
                )
            if not future.done():
                future.set_result(result)
            self._state_event.set()

    # --- outgoing -------------------------------------------------------------------

    async def _result_sender(self, client: aiomqtt.Client) -> None:
        # Results sent before a connection dropped without their PUBACK go out again first.
        for seq in sorted(self._inflight, reverse=True):
            reply = self._inflight.pop(seq)
            self._outbox.push_front(reply.sender, reply)
        # Up to RESULT_WINDOW results await their PUBACK at once: one at a time, a round
        # trip each, falls behind a flood of commands answered at once.
        window = asyncio.Semaphore(RESULT_WINDOW)
        async with asyncio.TaskGroup() as tg:
            while True:
                await self._outbox_event.wait()
                self._outbox_event.clear()
                while self._outbox:
                    await window.acquire()
                    if not self._outbox:
                        window.release()
                        break
                    reply = self._outbox.pop()
                    self._seq += 1
                    self._inflight[self._seq] = reply
                    tg.create_task(self._send_reply(client, self._seq, reply, window))

    async def _send_reply(
        self, client: aiomqtt.Client, seq: int, reply: _Reply, window: asyncio.Semaphore
    ) -> None:
        try:
            payload = reply.result.to_json()
            props = None
            if self._v5 and reply.correlation is not None:
                props = Properties(PacketTypes.PUBLISH)  # type: ignore[no-untyped-call]
                props.CorrelationData = reply.correlation
            if not reply.sent_main and reply.queued_on is not client:
                reply.queued_on = client
                await client.publish(self.topics.result, payload, qos=1, properties=props)
                reply.sent_main = True
            if reply.response_topic is not None:
                try:
                    await client.publish(reply.response_topic, payload, qos=1, properties=props)
                except (ValueError, MqttCodeError) as exc:
                    log.warning("cannot answer on response topic %r: %s", reply.response_topic, exc)
            del self._inflight[seq]
            self.stats.results_sent += 1
        finally:
            window.release()

    async def _telemetry_loop(self, client: aiomqtt.Client) -> None:
        loop = asyncio.get_running_loop()
        period = 1.0 / self.cfg.telemetry_hz
        last = -float("inf")
        deadline = loop.time() + period
        while True:
            nudged = False
            timeout = max(0.0, deadline - loop.time())
            nudged = await wait_event(self._sample_event, timeout)
            self._sample_event.clear()
            now = loop.time()
            if nudged:
                if now - last < 0.9 * period:
                    continue
                # Driven by samples: the timer only covers a pause in them.
                deadline = now + 1.5 * period
            else:
                deadline += period
                if deadline <= now:  # fell behind: skip the missed slots, do not burst
                    deadline = now + period
            try:
                telemetry = self._provider.telemetry()
            except Exception:
                # The provider's bug must not take the connection (and the commands) down.
                self._provider_failed("telemetry")
                continue
            if telemetry is None:
                continue
            last = now
            self._sample_due = time.monotonic() + 0.9 * period
            try:
                await client.publish(
                    self.topics.telemetry, telemetry.to_json(), qos=0, timeout=period
                )
                self.stats.telemetry_sent += 1
            except MqttCodeError as exc:
                if exc.rc in (paho.MQTT_ERR_NO_CONN, paho.MQTT_ERR_CONN_LOST):
                    raise
                self.stats.telemetry_dropped += 1
            except MqttError:
                # A slow socket: this sample is dropped, the next one is fresher anyway.
                self.stats.telemetry_dropped += 1

    async def _state_loop(self, client: aiomqtt.Client) -> None:
        loop = asyncio.get_running_loop()
        while True:
            # The poll on the grid of aio.sleep_on_grid: it wakes with the other ticks.
            await wait_event(self._state_event, STATE_POLL_S - loop.time() % STATE_POLL_S)
            self._state_event.clear()
            await self._publish_state(client)

    async def _publish_state(self, client: aiomqtt.Client) -> None:
        try:
            state = self._provider.state()
            health = {**state.health, "mqtt": self.health()}
            payload = state.model_copy(update={"health": health}).to_json()
        except Exception:
            self._provider_failed("state")
            return
        if payload == self._last_state:
            return
        await client.publish(self.topics.state, payload, qos=1, retain=True)
        self._last_state = payload
        self.stats.state_sent += 1

    def _provider_failed(self, what: str) -> None:
        self.stats.provider_errors += 1
        # The first failure with its traceback, then one line per hundred.
        if self.stats.provider_errors == 1:
            log.exception("building the %s failed", what)
        elif self.stats.provider_errors % 100 == 0:
            log.error("building the %s keeps failing (%d times)", what, self.stats.provider_errors)

    async def _publish_discovery(self, client: aiomqtt.Client) -> None:
        for topic, config in homeassistant_configs(self.cfg).items():
            await client.publish(topic, json.dumps(config).encode(), qos=1, retain=True)
        log.info("published Home Assistant discovery under %s/", self.cfg.homeassistant_prefix)


def _refused(granted: Any) -> bool:
    """True when a SUBACK refused the subscription (MQTT 3.1.1: 0x80; MQTT 5: codes >= 0x80)."""
    for code in granted if isinstance(granted, list | tuple) else ():
        value = getattr(code, "value", code)
        if isinstance(value, int) and value >= 0x80:
            return True
    return False


def default_client_id(cfg: MqttConfig) -> str:
    """`companiond-<vehicle_id>[-<username>]`: another account cannot take this session over."""
    base = f"companiond-{cfg.vehicle_id}"
    return f"{base}-{cfg.username}" if cfg.username else base


def _as_bytes(payload: Any) -> bytes:
    if isinstance(payload, bytes):
        return payload
    if isinstance(payload, bytearray):
        return bytes(payload)
    if payload is None:
        return b""
    return str(payload).encode()


def _reply_to(props: Properties | None, results: str) -> tuple[str | None, bytes | None]:
    """The response topic (only under `results/`) and correlation data of an MQTT 5 command."""
    if props is None:
        return None, None
    topic = getattr(props, "ResponseTopic", None)
    correlation = getattr(props, "CorrelationData", None)
    if isinstance(topic, str) and (not topic or any(c in topic for c in "+#")):
        log.warning("ignored response topic %r: wildcards are not allowed", topic)
        topic = None
    elif isinstance(topic, str) and not topic.startswith(f"{results}/"):
        # Anywhere else a result could overwrite the status, the state or another
        # system's topics (a Home Assistant config): answered on `results` only.
        log.warning("ignored response topic %r: it must lie under %s/", topic, results)
        topic = None
    return (
        topic if isinstance(topic, str) else None,
        bytes(correlation) if isinstance(correlation, bytes | bytearray) else None,
    )


def homeassistant_configs(cfg: MqttConfig) -> dict[str, dict[str, Any]]:
    """Home Assistant MQTT discovery configs (topic → payload) for the telemetry entities."""
    topics = Topics(cfg.prefix)
    node = f"companiond_{re.sub(r'[^A-Za-z0-9_-]', '_', cfg.vehicle_id)}"
    device = {
        "identifiers": [node],
        "name": f"companiond {cfg.vehicle_id}",
        "manufacturer": "companiond",
        "model": "surface vehicle companion",
        "sw_version": __version__,
    }

    def field_of(path: str) -> str:
        # Absent values are null in the telemetry; None renders as "unknown" in HA.
        head, _, tail = path.partition(".")
        if tail:
            return f"{{{{ value_json.{head}.{tail} if value_json.{head} is not none else none }}}}"
        return f"{{{{ value_json.{head} }}}}"

    entities: list[tuple[str, str, str, dict[str, Any]]] = [
        (
            "wind_speed",
            "Wind speed",
            "wind.speed_m_s",
            {
                "unit_of_measurement": "m/s",
                "device_class": "wind_speed",
                "state_class": "measurement",
            },
        ),
        (
            "wind_from",
            "Wind direction (from)",
            "wind.from_deg",
            {"unit_of_measurement": "°", "icon": "mdi:weather-windy"},
        ),
        (
            "current_speed",
            "Current speed",
            "current.speed_m_s",
            {"unit_of_measurement": "m/s", "device_class": "speed", "state_class": "measurement"},
        ),
        (
            "current_to",
            "Current direction (to)",
            "current.to_deg",
            {"unit_of_measurement": "°", "icon": "mdi:waves-arrow-right"},
        ),
        (
            "xte",
            "Cross-track error",
            "xte_m",
            {"unit_of_measurement": "m", "device_class": "distance", "state_class": "measurement"},
        ),
        (
            "battery",
            "Battery",
            "battery_pct",
            {"unit_of_measurement": "%", "device_class": "battery", "state_class": "measurement"},
        ),
        ("flight_mode", "Flight mode", "flight_mode", {"icon": "mdi:steering"}),
        ("control_mode", "Control mode", "control_mode", {"icon": "mdi:tune"}),
    ]
    out: dict[str, dict[str, Any]] = {}
    for key, name, path, extra in entities:
        out[f"{cfg.homeassistant_prefix}/sensor/{node}/{key}/config"] = {
            "name": name,
            "unique_id": f"{node}_{key}",
            "object_id": f"{node}_{key}",
            "state_topic": topics.telemetry,
            "value_template": field_of(path),
            "availability_topic": topics.status,
            "payload_available": "online",
            "payload_not_available": "offline",
            "expire_after": 30,
            "device": device,
            **extra,
        }
    return out
