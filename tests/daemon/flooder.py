"""A command flood from a process of its own.

`python -m tests.daemon.flooder PORT PREFIX RATE SECONDS`

Publishes `ping` commands at QoS 0 at RATE a second for SECONDS, collects the results on
`<prefix>/cmd/result` and prints one JSON line: how many were sent, how many ids got one
result, two or more, or none, and the error codes seen.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from collections import Counter

from paho.mqtt import client as paho
from paho.mqtt.enums import CallbackAPIVersion

from tests.daemon.broker import EMBEDDED


def main() -> None:
    """Flood, wait for the results, report."""
    port, prefix, rate, seconds = (
        int(sys.argv[1]),
        sys.argv[2],
        float(sys.argv[3]),
        float(sys.argv[4]),
    )
    counts: Counter[str] = Counter()
    codes: Counter[str] = Counter()
    lock = threading.Lock()
    subscribed = threading.Event()

    def on_message(_c: paho.Client, _u: object, msg: paho.MQTTMessage) -> None:
        body = json.loads(msg.payload)
        with lock:
            counts[str(body.get("id"))] += 1
            codes["ok" if body.get("ok") else body["error"]["code"]] += 1

    # The embedded broker (no mosquitto here) speaks MQTT 3.1.1 only: an MQTT 5 client is
    # refused and the flood would never arrive.
    protocol = paho.MQTTv311 if EMBEDDED else paho.MQTTv5
    client = paho.Client(CallbackAPIVersion.VERSION2, protocol=protocol)
    client.on_message = on_message
    client.on_subscribe = lambda *_a: subscribed.set()
    client.max_queued_messages_set(0)
    client.connect("127.0.0.1", port)
    client.loop_start()
    client.subscribe(f"{prefix}/cmd/result", qos=1)
    subscribed.wait(10)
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
