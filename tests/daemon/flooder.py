"""A command flood, and another sender beside it, each from a process of its own.

`python -m tests.daemon.flooder PORT PREFIX RATE SECONDS`

Publishes `ping` commands at QoS 0 at RATE a second for SECONDS, collects the results on
`<prefix>/cmd/result` and prints one JSON line: how many were sent, how many ids got one
result, two or more, or none, and the error codes seen.

`python -m tests.daemon.flooder operator PORT PREFIX COUNT EVERY_S`

Another sender: COUNT `ping`s at QoS 1 on `<prefix>/cmd/by/operator`, one every EVERY_S
seconds, each timed from before its publish to its result (taken on arrival, in paho's
network thread: a process of its own, so a swamped event loop elsewhere adds nothing). With
MQTT 5 it asks for its results on the response topic `<prefix>/cmd/result/operator` and
subscribes to that alone, as an operator's client should during another's flood.
Prints one JSON line: the latencies in seconds (null: no result within 30 s) and the codes.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable

from paho.mqtt import client as paho
from paho.mqtt.enums import CallbackAPIVersion
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties

from tests.daemon.broker import EMBEDDED


def _client(port: int, results: str, on_message: Callable[[paho.MQTTMessage], None]) -> paho.Client:
    """A connected client subscribed to `results`, its network thread running."""
    subscribed = threading.Event()
    # The embedded broker (no mosquitto here) speaks MQTT 3.1.1 only: an MQTT 5 client is
    # refused and the flood would never arrive.
    protocol = paho.MQTTv311 if EMBEDDED else paho.MQTTv5
    client = paho.Client(CallbackAPIVersion.VERSION2, protocol=protocol)
    client.on_message = lambda _c, _u, msg: on_message(msg)
    client.on_subscribe = lambda *_a: subscribed.set()
    client.max_queued_messages_set(0)
    client.connect("127.0.0.1", port)
    client.loop_start()
    client.subscribe(results, qos=1)
    subscribed.wait(10)
    return client


def _body(msg: paho.MQTTMessage) -> dict[str, object] | None:
    """A result's JSON, or None for a payload that is not one (reported, never fatal: an
    exception here would end paho's network thread and every result after it)."""
    try:
        body = json.loads(msg.payload)
    except ValueError:
        body = None
    if not isinstance(body, dict):
        print(f"flooder: not a result on {msg.topic}: {msg.payload[:80]!r}", file=sys.stderr)
        return None
    return body


def _code(body: dict[str, object]) -> str:
    """`ok`, or the result's error code."""
    if body.get("ok"):
        return "ok"
    error = body.get("error")
    return str(error.get("code")) if isinstance(error, dict) else "no_error_code"


def operator(port: int, prefix: str, count: int, every_s: float) -> None:
    """A few pings from another sender, each timed to its result; report."""
    sent: dict[str, float] = {}
    took: dict[str, float] = {}
    codes: Counter[str] = Counter()
    lock = threading.Lock()
    done = threading.Event()

    def on_message(msg: paho.MQTTMessage) -> None:
        if b'"op-' not in msg.payload:  # the flood's results: not ours, skip them cheaply
            return
        now = time.monotonic()
        body = _body(msg)
        if body is None:
            return
        with lock:
            cid = str(body.get("id"))
            if cid in sent and cid not in took:
                took[cid] = now - sent[cid]
                codes[_code(body)] += 1
                if len(took) == count:
                    done.set()

    # With MQTT 5 the answer comes on a response topic of its own, which carries no one
    # else's results; on MQTT 3.1.1 it is read out of everyone's on `cmd/result`.
    results = f"{prefix}/cmd/result" if EMBEDDED else f"{prefix}/cmd/result/operator"
    props = None
    if not EMBEDDED:
        props = Properties(PacketTypes.PUBLISH)  # type: ignore[no-untyped-call]
        props.ResponseTopic = results
    client = _client(port, results, on_message)
    start = time.monotonic()
    for i in range(count):
        pause = start + i * every_s - time.monotonic()
        if pause > 0:
            time.sleep(pause)
        cid = f"op-{i}"
        with lock:
            sent[cid] = time.monotonic()
        body = json.dumps({"id": cid, "command": "ping"})
        client.publish(f"{prefix}/cmd/by/operator", body, qos=1, properties=props)
    done.wait(30.0)
    client.loop_stop()
    client.disconnect()
    with lock:
        latencies = [took.get(f"op-{i}") for i in range(count)]
    print(json.dumps({"latencies_s": latencies, "codes": dict(codes)}), flush=True)


def main() -> None:
    """Flood, wait for the results, report (or, with `operator`, be the other sender)."""
    if sys.argv[1] == "operator":
        operator(int(sys.argv[2]), sys.argv[3], int(sys.argv[4]), float(sys.argv[5]))
        return
    port, prefix, rate, seconds = (
        int(sys.argv[1]),
        sys.argv[2],
        float(sys.argv[3]),
        float(sys.argv[4]),
    )
    counts: Counter[str] = Counter()
    codes: Counter[str] = Counter()
    lock = threading.Lock()

    def on_message(msg: paho.MQTTMessage) -> None:
        body = _body(msg)
        if body is None:
            codes["not_a_result"] += 1
            return
        with lock:
            counts[str(body.get("id"))] += 1
            codes[_code(body)] += 1

    client = _client(port, f"{prefix}/cmd/result", on_message)
    total = int(rate * seconds)
    start = time.monotonic()
    for i in range(total):
        # Paced in small batches: 1 000/s is a publish every millisecond.
        due = start + i / rate
        pause = due - time.monotonic()
        if pause > 0.002:
            time.sleep(pause)
        client.publish(f"{prefix}/cmd", json.dumps({"id": f"f{i}", "command": "ping"}), qos=0)
    sent_s = time.monotonic() - start
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:
        with lock:
            if sum(1 for i in range(total) if counts[f"f{i}"]) == total:
                break
        time.sleep(0.1)
    client.loop_stop()
    client.disconnect()
    with lock:
        per_id = [counts[f"f{i}"] for i in range(total)]
    report = {
        "sent": total,
        "sent_s": round(sent_s, 3),
        "once": sum(1 for n in per_id if n == 1),
        "twice_or_more": sum(1 for n in per_id if n > 1),
        "none": sum(1 for n in per_id if n == 0),
        "codes": dict(codes),
    }
    print(json.dumps(report), flush=True)


if __name__ == "__main__":
    main()
