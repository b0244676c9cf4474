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
copy that arrives on (re)subscribing can be recognised. A command repeated under its `id`
by its sender (also a QoS 1 redelivery) is answered with the first result and executed
once; another payload under a used id is refused `duplicate_id`, except a safety command,
which is never swallowed (`dedup`). The session is clean: commands sent while the daemon was
away are not run late.

This module is the link: the connection's life (connect, serve, reconnect, an orderly
stop) and the intake that classifies each command. The rest lives next door, one job a
module: `transport` (aiomqtt's client and the hook it hides), `topics`, `admission`
(rate limits), `lanes` (the inbox and the run queue), `dedup`, `worker` (runs commands),
`outbox` (results), `publishers` (telemetry, state), `discovery` (Home Assistant).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import random
from typing import Any

import aiomqtt
from aiomqtt import MqttError
from paho.mqtt.properties import Properties
from paho.mqtt.subscribeoptions import SubscribeOptions

from companiond.aio import stop_task, wait_event
from companiond.config import MqttConfig
from companiond.messages import (
    SAFETY_COMMANDS,
    CommandError,
    ErrorCode,
    Result,
    parse_command,
    peek_head_id,
    peek_id,
    truncated_note,
)
from companiond.mqtt.admission import Admission
from companiond.mqtt.dedup import SeenCommands, Verdict, digest
from companiond.mqtt.discovery import publish_discovery
from companiond.mqtt.lanes import (
    COMMAND_QUEUE_SIZE,
    INBOX_MAX_BYTES,
    INBOX_SHED,
    SAFETY_QUEUE_SIZE,
    SENDER_RUN_SHARE,
    SENDER_SHED,
    Inbox,
    RunQueue,
    Work,
    is_safety,
)
from companiond.mqtt.outbox import RESULT_WINDOW, Outbox
from companiond.mqtt.periodic import Periodic
from companiond.mqtt.publishers import Provider, Publishers
from companiond.mqtt.stats import MqttStats
from companiond.mqtt.topics import Topics, as_bytes, reply_to
from companiond.mqtt.transport import (
    PACKET_TOO_LARGE,
    Client,
    default_client_id,
    make_client,
    refused,
)
from companiond.mqtt.worker import COMMAND_TIMEOUT_S, CommandHandler, run_commands

__all__ = ["CommandHandler", "MqttLink", "MqttStats", "Provider", "Topics"]

log = logging.getLogger(__name__)

# On an orderly stop, the connection's tasks are cancelled again this often until they end.
STOP_RECANCEL_S = 0.5
# On an orderly stop, the reader gets this long to read up to the stop's marker.
STOP_READ_S = 1.0
# On an orderly stop, how long the last results may take to go out.
STOP_FLUSH_S = 1.0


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
        self._client_id = client_id or default_client_id(cfg)
        self._v5 = cfg.protocol == "5"
        self._queue = RunQueue(COMMAND_QUEUE_SIZE)
        # abort, pause and hold: never behind a start still arming.
        self._safety_queue = RunQueue(SAFETY_QUEUE_SIZE)
        self._seen = SeenCommands()
        self._admission = Admission(cfg)
        self._denied_publish: str | None = None
        self._denied_subscribe: str | None = None
        self._inbox: Inbox | None = None
        # Put in the inbox at a stop, behind every command read so far (`_end_reading`).
        self._end_marker = aiomqtt.Message(
            self.topics.status, b"", qos=0, retain=False, mid=0, properties=None
        )
        self._background: set[asyncio.Task[None]] = set()
        # Low-rate retained documents on their own topics (the survey's `soundings`).
        self.periodic: list[Periodic] = []
        # Results waiting to be published, taking turns by sender like the commands.
        self.outbox = Outbox(
            self.topics.result, self.stats, v5=self._v5, max_bytes=cfg.max_result_bytes
        )
        self.publishers = Publishers(cfg, provider, self.stats, self.health)
        self._stop = asyncio.Event()
        self._connected = asyncio.Event()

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
        return self.publishers.sample_wanted()

    def sample_ready(self, t: float | None = None) -> None:
        """Tell the link a fresh vehicle sample exists, received at monotonic `t` (default
        now): telemetry goes out now if it was due by then."""
        self.publishers.sample_ready(t)

    def state_changed(self) -> None:
        """Ask for the state to be compared and, if changed, published now."""
        self.publishers.state_changed()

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
                    await stop_task(worker, recancel_s=STOP_RECANCEL_S)
            self._seen.cancel_all()

    # --- connection -----------------------------------------------------------------

    def _publish_denied(self, reason: str) -> None:
        self.stats.publishes_denied += 1
        first = self._denied_publish is None
        self._denied_publish = reason
        self.publishers.state_changed()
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

    def _new_inbox(self, maxsize: int = 0) -> Inbox:
        self._inbox = Inbox()
        self._inbox.on_evict = self._evicted
        self._inbox.on_urgent = self._took_urgent
        return self._inbox

    def _took_urgent(self) -> None:
        self.stats.safety_lane += 1

    def _evicted(self, msg: aiomqtt.Message) -> None:
        """Answer `busy` a message the full inbox let go unread (the largest sender's oldest)."""
        payload = as_bytes(msg.payload)
        sender = self.topics.sender(msg.topic.value)
        if sender is None or not payload:  # not a command, or a retained one cleared
            return
        self.stats.shed += 1
        cmd_id, cut = peek_head_id(payload)
        reply_topic, correlation = reply_to(msg.properties, self.topics.result)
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
            client: Client | None = None
            try:
                client = self._client()
                async with client:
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
            # What was in flight goes out again on the next connection, except what broke it.
            reason = client.disconnect_reason if client is not None else None
            self.outbox.connection_lost(too_large=reason == PACKET_TOO_LARGE)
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
            if refused(granted):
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
            await publish_discovery(client, self.cfg)
        self.publishers.forget_state()  # republish the state on every (re)connect
        await self.publishers.publish_state(client)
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
                tg.create_task(self.publishers.telemetry_loop(client), name="mqtt-telemetry"),
                tg.create_task(self.publishers.state_loop(client), name="mqtt-state"),
                tg.create_task(self.outbox.run(client), name="mqtt-results"),
                *(
                    tg.create_task(p.run(client, topics.prefix), name=f"mqtt-{p.suffix}")
                    for p in self.periodic
                ),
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
            await self.outbox.flush(client, STOP_FLUSH_S)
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
            payload = as_bytes(msg.payload)
            if sender is None or (msg.retain and not payload):
                continue  # not a command, or a retained command cleared
            too_big = len(payload) > self.cfg.max_payload_bytes
            cmd_id, _ = peek_head_id(payload) if too_big else peek_id(payload)
            reply_topic, correlation = reply_to(msg.properties, self.topics.result)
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
        for (_, cmd_id), seen in self._seen.items():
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

    # --- incoming -------------------------------------------------------------------

    async def _reader(self, client: aiomqtt.Client) -> None:
        ha_status = f"{self.cfg.homeassistant_prefix}/status"
        # Never awaits between messages (except to publish discovery, in a task of its own):
        # each command is classified and queued or answered at once, so the inbox drains
        # as fast as messages come.
        async for msg in client.messages:
            if msg is self._end_marker:
                return  # the stop's: what follows it stays in the inbox, answered there
            payload = as_bytes(msg.payload)
            sender = self.topics.sender(msg.topic.value)
            if sender is not None:
                self._on_command(payload, msg.retain, msg.properties, sender, msg.topic.value)
            elif (
                self.cfg.homeassistant_discovery
                and msg.topic.matches(ha_status)
                and payload == b"online"
            ):
                task = asyncio.create_task(publish_discovery(client, self.cfg))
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
        reply_topic, correlation = reply_to(props, self.topics.result)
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
            and not is_safety(payload)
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
        fingerprint = digest(payload)
        verdict, seen = self._seen.judge(sender, command.id, command.command, fingerprint)
        if verdict is Verdict.REPEAT and seen is not None:
            self.stats.duplicates += 1
            log.info("duplicate command id %r: answering again, not running it", command.id)
            self._answer_when_done(seen.future, reply_topic, correlation, sender)
            return
        if verdict is Verdict.REUSED:
            self.stats.duplicates += 1
            log.warning(
                "command id %r reused by sender %r with a different payload: refused",
                command.id,
                sender,
            )
            self._reject(
                command.id,
                ErrorCode.DUPLICATE_ID,
                f"the id {command.id!r} was already used for another command by this sender "
                "(an id names one command: the same payload again gets the first result); "
                "send this one under a new id",
                reply_topic,
                correlation,
                sender=sender,
            )
            return
        if verdict is Verdict.RERUN:
            log.warning(
                "safety command %s under the used id %r (sender %r): running it again",
                command.command,
                command.id,
                sender,
            )
        loop = asyncio.get_running_loop()
        safety = command.command in SAFETY_COMMANDS
        limited = None if safety else self._admission.take(sender, loop.time())
        if limited is not None:
            self.stats.rate_limited += 1
            self._reject(
                command.id,
                ErrorCode.RATE_LIMITED,
                self._admission.why(limited, sender, self.topics.cmd),
                reply_topic,
                correlation,
                sender=sender,
            )
            return
        future: asyncio.Future[Result] = loop.create_future()
        queue = self._safety_queue if safety else self._queue
        queued = queue.waiting_from(sender)
        if queue.full() or queued >= SENDER_RUN_SHARE:
            size = queue.maxsize
            self._reject(
                command.id,
                ErrorCode.BUSY,
                (
                    f"{queued} commands of this sender are already waiting to run (at most "
                    f"{SENDER_RUN_SHARE} of {size}); try again shortly"
                    if queued >= SENDER_RUN_SHARE
                    else f"{size} commands are already waiting; try again shortly"
                ),
                reply_topic,
                correlation,
                sender=sender,
            )
            return
        queue.put_nowait((command, future, sender))
        self.stats.commands += 1
        self._seen.remember(sender, command.id, command.command, fingerprint, future)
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
        self.outbox.send(result, reply_topic, correlation, sender)

    async def _command_worker(self, queue: asyncio.Queue[Work]) -> None:
        await run_commands(queue, self._handler, self.command_timeout_s, self.state_changed)

    def _client(self) -> Client:
        client = make_client(
            self.cfg, self._client_id, self._new_inbox, pending_calls=2 * RESULT_WINDOW + 16
        )
        client.on_denied = self._publish_denied
        return client
