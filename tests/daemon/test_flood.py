"""Admission control against a real mosquitto: a flood loses no command and delays no abort."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import sys
import time
from collections.abc import Callable
from typing import Any

import aiomqtt
import pytest

from companiond.config import MqttConfig
from companiond.mqtt.admission import SENDER_BUCKETS, Admission, TokenBucket
from companiond.mqtt.lanes import Inbox, RunQueue, Work
from companiond.mqtt.topics import Topics
from tests.daemon.broker import EMBEDDED, REPO, Broker, collector
from tests.daemon.conftest import serve

P = "companiond/t1"
# The flood: 1 000 commands a second for 10 s. COMPANIOND_FLOOD_S shortens it.
FLOOD_RATE = 1000.0
FLOOD_S = float(os.environ.get("COMPANIOND_FLOOD_S", "10"))


def _json(msg: aiomqtt.Message) -> Any:
    assert isinstance(msg.payload, bytes)
    return json.loads(msg.payload)


def test_token_bucket_admits_the_burst_then_the_rate() -> None:
    bucket = TokenBucket(rate_hz=10.0, burst=5)
    assert [bucket.take(0.0) for _ in range(6)] == [True] * 5 + [False]
    assert not bucket.take(0.05)  # half a token back
    assert bucket.take(0.1)
    assert [bucket.take(100.0) for _ in range(6)] == [True] * 5 + [False]  # capped at burst


def test_each_sender_has_its_own_bucket_under_a_ceiling_no_sender_can_fill() -> None:
    cfg = MqttConfig(
        command_rate_hz=1.0, command_burst=3, command_total_rate_hz=2.0, command_total_burst=5
    )
    admit = Admission(cfg)
    assert [admit.take("flood", 0.0) for _ in range(5)] == [None] * 3 + ["sender"] * 2
    # The flood's refusals took nothing from the ceiling: another sender still gets in.
    assert [admit.take("operator", 0.0) for _ in range(3)] == [None, None, "ceiling"]
    # A refusal by the ceiling gives the sender's token back.
    assert admit.take("operator", 1.0) is None
    # Senders rotating names fill the ceiling, never more.
    admit = Admission(cfg)
    assert [admit.take(f"s{i}", 0.0) for i in range(7)] == [None] * 5 + ["ceiling"] * 2
    for i in range(SENDER_BUCKETS + 10):
        admit.take(f"x{i}", 0.0)
    assert len(admit._senders) == SENDER_BUCKETS


def test_the_ceiling_must_be_above_one_senders_rate() -> None:
    with pytest.raises(ValueError, match="command_total_rate_hz"):
        MqttConfig(command_rate_hz=50.0, command_total_rate_hz=50.0)
    with pytest.raises(ValueError, match="command_total_burst"):
        MqttConfig(command_burst=50, command_total_burst=10)


def test_a_sender_is_the_topic_level_after_cmd_by() -> None:
    t = Topics("companiond/v")
    assert t.sender("companiond/v/cmd") == ""
    assert t.sender("companiond/v/cmd/by/operator") == "operator"
    assert t.sender("companiond/v/cmd/by/") is None
    assert t.sender("companiond/v/cmd/by/a/b") is None
    assert t.sender("companiond/v/cmd/result") is None
    assert t.sender("companiond/v/state") is None


async def test_one_senders_flood_does_not_rate_limit_another_sender(broker: Broker) -> None:
    async with (
        serve(broker.port, command_rate_hz=1.0, command_burst=3) as served,
        collector(broker.port, [f"{P}/cmd/result"]) as sub,
    ):
        for i in range(30):
            body = {"id": f"f{i}", "command": "ping"}
            await sub.client.publish(f"{P}/cmd/by/flooder", json.dumps(body).encode(), qos=1)
        waypoints = [{"lat": 47, "lon": 8}, {"lat": 47.001, "lon": 8}]
        start = {"id": "s1", "command": "mission.start", "mission": {"waypoints": waypoints}}
        await sub.client.publish(f"{P}/cmd/by/operator", json.dumps(start).encode(), qos=1)
        # The aborts are for the mission just started: the safety lane overtakes the
        # ordinary one by design, so wait for the start's answer before sending them.
        await sub.wait_for(f"{P}/cmd/result", where=lambda m: _json(m)["id"] == "s1")
        abort = {"id": "a1", "command": "mission.abort"}
        for i in range(5):  # abort is never limited, even past the sender's burst
            body = {**abort, "id": f"a{i}"}
            await sub.client.publish(f"{P}/cmd/by/flooder", json.dumps(body).encode(), qos=1)
        results = {(b := _json(m))["id"]: b for m in await sub.wait_for(f"{P}/cmd/result", 36)}
        assert results["s1"]["ok"] is True, results["s1"]
        flood = [results[f"f{i}"] for i in range(30)]
        assert sum(r["ok"] for r in flood) <= 4  # the burst and perhaps one refilled token
        limited = [r for r in flood if not r["ok"]]
        assert {r["error"]["code"] for r in limited} == {"rate_limited"}
        assert "sender 'flooder'" in limited[0]["error"]["message"]
        assert all(results[f"a{i}"]["ok"] or results[f"a{i}"]["error"]["code"] == "no_mission"
                   for i in range(5))  # fmt: skip
        assert served.flight.mission_state == "aborted"


def _message(payload: bytes, topic: str = f"{P}/cmd") -> aiomqtt.Message:
    return aiomqtt.Message(topic, payload, 0, False, 1, None)


def test_inbox_serves_safety_commands_first_and_never_fills() -> None:
    inbox = Inbox()
    for i in range(5000):
        inbox.put_nowait(_message(b'{"id": "p%d", "command": "ping"}' % i))
    inbox.put_nowait(_message(b'{"id": "a", "command": "mission.abort"}'))
    inbox.put_nowait(_message(b'{"id":"h","command":"hold"}'))
    assert inbox.qsize() == 5002
    assert inbox.ordinary_waiting == 5000
    assert [inbox.get_nowait().payload for _ in range(3)] == [
        b'{"id": "a", "command": "mission.abort"}',
        b'{"id":"h","command":"hold"}',
        b'{"id": "p0", "command": "ping"}',
    ]


def test_inbox_takes_turns_between_senders_behind_the_safety_lane() -> None:
    # main's inbox was one FIFO: the operator's ping came out after all 5 000 of the flood.
    inbox = Inbox()
    flood, operator = f"{P}/cmd", f"{P}/cmd/by/operator"
    for i in range(5000):
        inbox.put_nowait(_message(b'{"id": "p%d", "command": "ping"}' % i, flood))
    inbox.put_nowait(_message(b'{"id": "o1", "command": "ping"}', operator))
    inbox.put_nowait(_message(b'{"id": "o2", "command": "ping"}', operator))
    inbox.put_nowait(_message(b'{"id": "a", "command": "mission.abort"}', flood))
    got = [inbox.get_nowait() for _ in range(5)]
    assert [json.loads(_as(m.payload))["id"] for m in got] == ["a", "p0", "o1", "p1", "o2"]
    assert (inbox.waiting_from(flood), inbox.waiting_from(operator)) == (4998, 0)


def test_a_full_inbox_lets_the_largest_senders_oldest_go_and_keeps_the_others() -> None:
    from companiond.mqtt.lanes import MESSAGE_OVERHEAD

    inbox = Inbox()
    inbox.max_bytes = 10 * (MESSAGE_OVERHEAD + 100)  # room for ten 100-byte messages
    evicted: list[aiomqtt.Message] = []
    inbox.on_evict = evicted.append
    flood, operator = f"{P}/cmd", f"{P}/cmd/by/operator"
    body = b'{"id": "%s", "command": "ping", "pad": "%s"}'

    def msg(cid: str, topic: str) -> aiomqtt.Message:
        head = body % (cid.encode(), b"")
        return _message(body % (cid.encode(), b"x" * (100 - len(head))), topic)

    inbox.put_nowait(msg("o1", operator))
    for i in range(30):
        inbox.put_nowait(msg(f"f{i}", flood))
    inbox.put_nowait(_message(b'{"id": "a", "command": "mission.abort"}', flood))
    assert inbox.ordinary_bytes <= inbox.max_bytes
    assert (inbox.waiting_from(flood), inbox.waiting_from(operator)) == (9, 1)
    assert [json.loads(_as(m.payload))["id"] for m in evicted] == [f"f{i}" for i in range(21)]
    got = [json.loads(_as(inbox.get_nowait().payload))["id"] for _ in range(4)]
    assert got == ["a", "o1", "f21", "f22"]  # the safety lane is neither counted nor let go


async def test_commands_still_in_the_inbox_at_a_stop_are_answered_shutting_down() -> None:
    # Found on the embedded broker: a command paho had acknowledged, not yet read at a stop,
    # got no result. The stop answers what the inbox still holds, once each.
    link = _link()
    inbox = link._new_inbox()
    inbox.put_nowait(_message(b'{"id": "w-1", "command": "ping"}', f"{P}/cmd/by/op"))
    inbox.put_nowait(_message(b"not json", f"{P}/cmd"))
    inbox.put_nowait(_message(b"online", "homeassistant/status"))  # not a command
    link._refuse_unread_on_stop()
    results = [r.result for r in link.outbox.waiting]
    assert [r.id for r in results] == ["w-1", None]
    assert {r.error.code for r in results if r.error is not None} == {"shutting_down"}
    assert inbox.empty()
    link._refuse_unread_on_stop()  # nothing left: nothing answered twice
    assert len(link.outbox.waiting) == 2


async def test_a_message_the_full_inbox_lets_go_is_answered_busy() -> None:
    link = _link()
    inbox = link._new_inbox()
    inbox.max_bytes = 1
    inbox.put_nowait(_message(b'{"id": "big-1", "command": "ping"}', f"{P}/cmd/by/flooder"))
    inbox.put_nowait(_message(b"", f"{P}/cmd"))  # an empty (cleared retained) one: no answer
    inbox.put_nowait(_message(b"online", "homeassistant/status"))  # not a command: no answer
    results = [r.result for r in link.outbox.waiting]
    assert [r.id for r in results] == ["big-1"]
    assert results[0].error is not None
    assert results[0].error.code == "busy"
    assert "MiB of commands are waiting to be read" in results[0].error.message
    assert link.stats.shed == 1
    assert inbox.qsize() == 0


def _link(**cfg: Any) -> Any:
    from companiond.mqtt.client import MqttLink
    from tests.daemon.fakes import FakeFlight

    flight = FakeFlight()
    return MqttLink(MqttConfig(vehicle_id="t1", **cfg), flight, flight)


def _ids(replies: Any) -> list[str | None]:
    return [r.result.id for r in replies]


async def test_commands_wait_to_run_in_turns_and_one_sender_holds_a_share() -> None:
    from companiond.mqtt.lanes import COMMAND_QUEUE_SIZE, SENDER_RUN_SHARE

    link = _link(command_rate_hz=1000.0, command_burst=1000, command_total_rate_hz=2000.0,
                 command_total_burst=2000)  # fmt: skip
    for i in range(SENDER_RUN_SHARE + 2):  # no worker runs: they all wait
        link._on_command(b'{"id": "f%d", "command": "ping"}' % i, False, None, "flood")
    link._on_command(b'{"id": "o1", "command": "ping"}', False, None, "operator")
    assert link._queue.qsize() == SENDER_RUN_SHARE + 1
    refused = list(link.outbox.waiting)
    assert _ids(refused) == [f"f{SENDER_RUN_SHARE}", f"f{SENDER_RUN_SHARE + 1}"]
    error = refused[0].result.error
    assert error is not None
    assert error.code == "busy"
    assert f"at most {SENDER_RUN_SHARE} of {COMMAND_QUEUE_SIZE}" in error.message
    # The operator's command runs second, not behind the flood's share.
    order = [link._queue.get_nowait()[0].id for _ in range(3)]
    assert order == ["f0", "o1", "f1"]
    # Senders together still fill the queue, and then everyone is told.
    link = _link(command_rate_hz=1000.0, command_burst=1000, command_total_rate_hz=2000.0,
                 command_total_burst=2000)  # fmt: skip
    for i in range(COMMAND_QUEUE_SIZE + 1):
        link._on_command(b'{"id": "s%d", "command": "ping"}' % i, False, None, f"s{i}")
    full = list(link.outbox.waiting)[-1].result.error
    assert full is not None
    assert f"{COMMAND_QUEUE_SIZE} commands are already waiting" in full.message


def test_results_go_out_in_turns_and_a_full_outbox_drops_the_largest_senders() -> None:
    from companiond.messages import Result
    from companiond.mqtt.outbox import OUTBOX_SIZE

    link = _link()
    for i in range(OUTBOX_SIZE - 1):
        link._send(Result.failure(f"f{i}", "busy", "flood"), None, None, "flood")
    link._send(Result.success("o1", "ping"), None, None, "operator")
    assert link.stats.results_dropped == 0
    # Full: the next result of anyone costs the flood its oldest, never the operator's.
    link._send(Result.success("o2", "ping"), None, None, "operator")
    link._send(Result.failure("f-last", "busy", "flood"), None, None, "flood")
    assert link.stats.results_dropped == 2
    assert len(link.outbox.waiting) == OUTBOX_SIZE
    out = [link.outbox.waiting.pop().result.id for _ in range(5)]
    assert out == ["f2", "o1", "f3", "o2", "f4"]


# A flood faster than the link answers, so that a backlog builds (main's FIFO inbox made
# another sender's ping wait 2.7-4.8 s behind it here, growing with the flood). The embedded
# broker carries less: past about 2 000 a second it, not the link, is what falls behind.
OVERLOAD_RATE = 2000.0 if EMBEDDED else 3000.0
OVERLOAD_S = 4.0
# What the test holds is an order, not a speed (a loaded 2-core machine made a 1 s abort and
# a 2 s ping bound flaky): the abort is read before every ordinary message already waiting,
# and another sender's command waits behind one message of each other sender waiting, not
# behind the backlog (main's FIFO inbox: hundreds). The times are printed, never asserted;
# HANG_S only ends a test that would otherwise wait for ever.
HANG_S = 30.0
# Telemetry during the flood against the same run's rate before it (10 Hz configured).
TELEMETRY_KEPT = 0.7


class _Order:
    """What the link's queues did, in order: each message's arrival (`put`) and reading
    (`get`) in the inbox and each command's in the run queue, by sender."""

    def __init__(self) -> None:
        self.events: list[tuple[str, str, str]] = []  # (where+op, sender, tag)

    def spy(self, monkeypatch: pytest.MonkeyPatch, safety: RunQueue) -> None:
        """Record the inbox's and the run queues' puts and gets (their own logic runs);
        `safety` is the safety commands' run queue ("safety"), the other is "run"."""
        events = self.events

        def tag(payload: object) -> str:
            if isinstance(payload, bytes | bytearray) and b"abort-1" in payload:
                return "abort"
            return ""

        put, get = Inbox._put, Inbox._get

        def inbox_put(q: Inbox, item: aiomqtt.Message) -> None:
            events.append(("inbox.put", item.topic.value, tag(item.payload)))
            put(q, item)

        def inbox_get(q: Inbox) -> aiomqtt.Message:
            item = get(q)
            events.append(("inbox.get", item.topic.value, tag(item.payload)))
            return item

        rput, rget = RunQueue._put, RunQueue._get

        def run_put(q: RunQueue, item: Work) -> None:
            where = "safety" if q is safety else "run"
            events.append((f"{where}.put", item[2], "abort" if item[0].id == "abort-1" else ""))
            rput(q, item)

        def run_get(q: RunQueue) -> Work:
            item = rget(q)
            where = "safety" if q is safety else "run"
            events.append((f"{where}.get", item[2], "abort" if item[0].id == "abort-1" else ""))
            return item

        monkeypatch.setattr(Inbox, "_put", inbox_put)
        monkeypatch.setattr(Inbox, "_get", inbox_get)
        monkeypatch.setattr(RunQueue, "_put", run_put)
        monkeypatch.setattr(RunQueue, "_get", run_get)

    def ahead(self, where: str, mine: Callable[[str, str], bool]) -> list[int]:
        """For each of the messages `mine(sender, tag)` picks, in turn: how many of the
        others were taken out of `where` between its put and its get (the abort, read
        first by design, not counted)."""
        out: list[int] = []
        waiting: list[int] = []  # per message of mine put and not yet got: others got since
        for op, sender, t in self.events:
            if not op.startswith(where + "."):
                continue
            if mine(sender, t):
                if op.endswith("put"):
                    waiting.append(0)
                elif waiting:
                    out.append(waiting.pop(0))
            elif op.endswith("get") and t != "abort":
                waiting = [n + 1 for n in waiting]
        return out

    def backlog_at(self, mine: Callable[[str, str], bool]) -> int:
        """Ordinary messages waiting in the inbox when the first message `mine` picks came."""
        waiting = 0
        for op, sender, t in self.events:
            if not op.startswith("inbox."):
                continue
            if mine(sender, t):
                return waiting
            waiting += 1 if op.endswith("put") else -1
        return waiting


@pytest.mark.parametrize(
    ("rate", "seconds"),
    [(FLOOD_RATE, FLOOD_S), (OVERLOAD_RATE, OVERLOAD_S)],
    ids=["issue-1000-per-s", "overload"],
)
async def test_a_flood_loses_no_command_and_the_abort_goes_through(
    broker: Broker,
    rate: float,
    seconds: float,
    caplog: pytest.LogCaptureFixture,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    order = _Order()
    async with (
        serve(broker.port, telemetry_hz=10.0) as served,
        collector(broker.port, [f"{P}/cmd/result", f"{P}/telemetry"]) as sub,
    ):
        order.spy(monkeypatch, served.link._safety_queue)
        waypoints = [{"lat": 47, "lon": 8}, {"lat": 47.001, "lon": 8}]
        start = {"id": "s1", "command": "mission.start", "mission": {"waypoints": waypoints}}
        await sub.client.publish(f"{P}/cmd", json.dumps(start).encode(), qos=1)
        await sub.wait_for(f"{P}/cmd/result", where=lambda m: _json(m)["id"] == "s1")
        assert served.flight.mission_state == "running"
        # The same run's telemetry rate before the flood: the machine's load, measured.
        base_n, base_t = len(sub.on(f"{P}/telemetry")), time.monotonic()
        await asyncio.sleep(seconds / 2)
        base_hz = (len(sub.on(f"{P}/telemetry")) - base_n) / (time.monotonic() - base_t)
        flood = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "tests.daemon.flooder", str(broker.port), P,
            str(rate), str(seconds), cwd=REPO, stdout=asyncio.subprocess.PIPE,
        )  # fmt: skip
        operator = None
        try:
            # Another sender (cmd/by/operator, a process of its own): 4 pings from a quarter
            # of the way through the flood, one every eighth of it.
            await asyncio.sleep(seconds / 4)
            operator = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "tests.daemon.flooder", "operator", str(broker.port), P,
                "4", str(seconds / 8), cwd=REPO, stdout=asyncio.subprocess.PIPE,
            )  # fmt: skip
            # Into the thick of it: half way through the flood.
            await asyncio.sleep(seconds / 4)
            telemetry_before = len(sub.on(f"{P}/telemetry"))
            t_before = time.monotonic()
            abort = {"id": "abort-1", "command": "mission.abort"}
            sent = time.monotonic()
            await sub.client.publish(f"{P}/cmd", json.dumps(abort).encode(), qos=1)
            async with asyncio.timeout(HANG_S):
                # The fake records calls in a list: poll it (a 5 ms step).
                while not any(c.id == "abort-1" for c in served.flight.calls):  # noqa: ASYNC110
                    await asyncio.sleep(0.005)
            took_s = time.monotonic() - sent
            out, _ = await asyncio.wait_for(flood.communicate(), 60)
            op_out, _ = await asyncio.wait_for(operator.communicate(), 60)
        finally:
            for proc in (flood, operator):
                if proc is not None and proc.returncode is None:
                    proc.kill()
                    await proc.wait()
        t_after = time.monotonic()
        telemetry_during = len(sub.on(f"{P}/telemetry")) - telemetry_before
        report = json.loads(out)
        op_report = json.loads(op_out)
        is_abort = lambda _s, t: t == "abort"  # noqa: E731
        is_operator = lambda sender, _t: sender.endswith("/by/operator")  # noqa: E731
        abort_ahead = order.ahead("inbox", is_abort)
        backlog = order.backlog_at(is_abort)
        op_ahead = order.ahead("inbox", is_operator)
        op_run_ahead = order.ahead("run", lambda sender, _t: sender == "operator")
        print(
            "flood:", report, f"abort took {took_s * 1000:.0f} ms, read past {backlog} "
            f"ordinary messages waiting, {abort_ahead} read before it; operator:", op_report,
            f"messages read before each of its pings {op_ahead}, commands run before each "
            f"{op_run_ahead}; telemetry {base_hz:.1f} Hz before the flood",
        )  # fmt: skip
        # The abort was read before every message already waiting (safety lane first).
        assert abort_ahead == [0], (abort_ahead, backlog)
        assert served.flight.mission_state == "aborted"
        await sub.wait_for(f"{P}/cmd/result", where=lambda m: _json(m)["id"] == "abort-1")
        # Exactly one result for every command of the flood, most of them refused at once.
        assert report["once"] == report["sent"] == int(rate * seconds), report
        assert report["twice_or_more"] == 0
        assert report["none"] == 0
        assert set(report["codes"]) <= {"ok", "rate_limited", "busy"}
        assert report["codes"].get("rate_limited", 0) > 0
        stats = served.link.stats
        assert stats.results_dropped == 0
        # The other sender was neither refused nor kept waiting behind the flood.
        assert op_report["codes"] == {"ok": 4}, op_report
        # Each of its pings waited behind at most one message of the one other sender
        # waiting (turns by sender: a new sender takes the last turn), read and run.
        assert len(op_ahead) == 4, op_ahead
        assert max(op_ahead) <= 1, op_ahead
        assert len(op_run_ahead) == 4, op_run_ahead
        assert max(op_run_ahead) <= 1, op_run_ahead
        # The loop kept its rate: telemetry went on through the flood, against the same
        # run's rate before it.
        rate_hz = telemetry_during / (t_after - t_before)
        assert rate_hz >= TELEMETRY_KEPT * base_hz, (
            f"telemetry at {rate_hz:.1f} Hz during the flood, {base_hz:.1f} Hz before it"
        )
        # No message was discarded before the link saw it (aiomqtt's own queue, when bounded).
        assert "Message queue is full" not in caplog.text


@pytest.mark.parametrize("n", [3])
async def test_ordinary_commands_past_the_burst_are_rate_limited(broker: Broker, n: int) -> None:
    async with (
        serve(broker.port, command_rate_hz=0.01, command_burst=n) as served,
        collector(broker.port, [f"{P}/cmd/result"]) as sub,
    ):
        for i in range(n + 2):
            body = {"id": f"r{i}", "command": "ping"}
            await sub.client.publish(f"{P}/cmd", json.dumps(body).encode(), qos=1)
        abort = {"id": "a1", "command": "mission.abort"}
        await sub.client.publish(f"{P}/cmd", json.dumps(abort).encode(), qos=1)
        results = {(b := _json(m))["id"]: b for m in await sub.wait_for(f"{P}/cmd/result", n + 3)}
        assert [results[f"r{i}"]["ok"] for i in range(n + 2)] == [True] * n + [False] * 2
        refused = results[f"r{n}"]["error"]
        assert refused["code"] == "rate_limited"
        assert "mqtt.command_rate_hz" in refused["message"]
        assert results["a1"]["ok"] is True  # safety commands are never rate limited
        assert served.link.stats.rate_limited == 2


class _SlowClient:
    """Stands in for aiomqtt.Client: takes every publish, never acknowledges one."""

    def __init__(self) -> None:
        self.published: list[str] = []

    async def publish(self, topic: str, payload: bytes, **_kw: Any) -> None:
        self.published.append(topic)
        await asyncio.Event().wait()


async def test_a_result_awaiting_its_puback_at_stop_is_not_published_again() -> None:
    # SIGTERM while a result waits for its PUBACK: the stop's flush must not send it twice
    # on the same connection (paho still has it), but must on a new one.
    from companiond.messages import Result
    from companiond.mqtt.client import MqttLink
    from companiond.mqtt.outbox import Reply
    from tests.daemon.fakes import FakeFlight

    flight = FakeFlight()
    link = MqttLink(MqttConfig(vehicle_id="t1"), flight, flight)
    client = _SlowClient()
    result = Result.failure("c1", "preempted", "stopped")
    link.outbox.inflight[1] = reply = Reply(result, result.to_json())
    sending = asyncio.create_task(link.outbox.send_reply(client, 1, reply, asyncio.Semaphore(1)))  # type: ignore[arg-type]
    await asyncio.sleep(0.01)
    sending.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await sending
    await link.outbox.flush(client, 0.1)  # type: ignore[arg-type]
    assert client.published == ["companiond/t1/cmd/result"]
    # A reconnect is a new connection: there the result is sent again (at least once).
    link.outbox.inflight[2] = reply
    other = _SlowClient()
    await link.outbox.flush(other, 0.1)  # type: ignore[arg-type]
    assert other.published == ["companiond/t1/cmd/result"]


async def test_one_senders_backlog_gets_it_busy_answers_and_not_another_sender() -> None:
    from companiond.mqtt.client import MqttLink
    from companiond.mqtt.lanes import INBOX_SHED
    from tests.daemon.fakes import FakeFlight

    flight = FakeFlight()
    link = MqttLink(MqttConfig(vehicle_id="t1"), flight, flight)
    flood, operator = f"{P}/cmd/by/flooder", f"{P}/cmd/by/operator"
    link._inbox = inbox = Inbox()
    for i in range(INBOX_SHED + 100):
        inbox.put_nowait(_message(b'{"id": "f%d", "command": "ping"}' % i, flood))
    inbox.put_nowait(_message(b'{"id": "o1", "command": "ping"}', operator))
    assert (inbox.waiting_from(flood), inbox.waiting_from(operator)) == (INBOX_SHED + 100, 1)
    first = inbox.get_nowait()
    link._on_command(_as(first.payload), False, None, "flooder", flood)
    assert link.stats.shed == 1
    busy = list(link.outbox.waiting)[-1].result.error
    assert busy is not None
    assert busy.code == "busy"
    assert "on companiond/t1/cmd/by/flooder" in busy.message
    # The operator's one command is read next (not behind the backlog), and is not shed.
    mine = inbox.get_nowait()
    assert mine.topic.value == operator
    link._on_command(_as(mine.payload), False, None, "operator", operator)
    assert link.stats.shed == 1
    assert link.stats.commands == 1
    assert inbox.waiting_from(flood) == INBOX_SHED + 99


def _as(payload: Any) -> bytes:
    assert isinstance(payload, bytes)
    return payload


async def test_safety_messages_take_turns_by_sender_in_the_inbox() -> None:
    # Issue 28 point 5: the safety lane was first come, first read, so a sender's burst of
    # pauses put another sender's abort behind all of them.
    link = _link()
    inbox = link._new_inbox()
    flood, operator = f"{P}/cmd/by/flooder", f"{P}/cmd/by/operator"
    for i in range(50):
        inbox.put_nowait(_message(b'{"id": "p%d", "command": "mission.pause"}' % i, flood))
    inbox.put_nowait(_message(b'{"id": "a", "command": "mission.abort"}', operator))
    got = [json.loads(_as(inbox.get_nowait().payload))["id"] for _ in range(3)]
    assert got == ["p0", "a", "p1"]


async def test_one_senders_safety_burst_never_gets_anothers_abort_answered_busy() -> None:
    # Issue 28 point 5: the safety lane held 32 commands of anyone, so 32 pauses from one
    # sender got another sender's abort answered `busy`, and it ran behind all of them.
    from companiond.mqtt.lanes import SAFETY_QUEUE_SIZE, SENDER_RUN_SHARE

    link = _link()
    for i in range(40):  # no worker runs: they all wait
        link._on_command(b'{"id": "p%d", "command": "mission.pause"}' % i, False, None, "flood")
    link._on_command(b'{"id": "a1", "command": "mission.abort"}', False, None, "operator")
    assert link._safety_queue.qsize() == SENDER_RUN_SHARE + 1
    refused = [r.result for r in link.outbox.waiting]
    assert {r.id for r in refused} == {f"p{i}" for i in range(SENDER_RUN_SHARE, 40)}
    assert all(r.error is not None and r.error.code == "busy" for r in refused)
    assert f"at most {SENDER_RUN_SHARE} of {SAFETY_QUEUE_SIZE}" in str(refused[0].error)
    order = [link._safety_queue.get_nowait()[0].id for _ in range(3)]
    assert order == ["p0", "a1", "p1"]  # the abort runs second, not behind the burst
