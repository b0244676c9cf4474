"""The boats' telemetry on an MQTT 3.1.1 connection of its own, read by a thread in batches.

200 boats at 5 Hz are 1 000 messages a second. Through aiomqtt on the supervisor's MQTT 5
connection each one costs an asyncio wake-up, an MQTT 5 `Properties` parsed by paho and an
aiomqtt `Message` (bench/fleet.py: the bare aiomqtt subscriber alone used 27 % of a core).
Here paho's documented external-loop calls (`loop_read`, `loop_write`, `loop_misc`) run on
a thread of this link's own, which reads whatever has arrived every `batch_s` (several
packets a wake-up) on a connection that needs nothing of MQTT 5: telemetry is QoS 0, with
no response topic, expiry or reason to read. The thread takes the GIL for a few ms at a
time, so telemetry is received while the supervisor's tick runs. Any MQTT broker speaks
3.1.1; nothing here is mosquitto's own.

Only paho is touched on the thread: `take(topic, payload)` is called there, and must be
quick and thread-safe (the supervisor keeps the payload as the boat's latest, under a lock).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import selectors
import ssl
import threading
import time
from collections.abc import Callable
from typing import Any

from paho.mqtt import client as paho
from paho.mqtt.enums import CallbackAPIVersion, MQTTErrorCode

from companiond.config import MqttConfig

log = logging.getLogger(__name__)

BATCH_S = 0.02  # read the socket this often: ~20 telemetry messages a wake-up at 1 000/s
SUBSCRIBE_BATCH = 50  # topics a SUBSCRIBE


class TelemetryRefusedError(RuntimeError):
    """The broker refused the telemetry connection (its account, password or ACL)."""


class TelemetryLink:
    """Subscribes to `topics` on a connection of its own and hands each message to `take`."""

    def __init__(
        self,
        mqtt: MqttConfig,
        *,
        client_id: str,
        username: str | None,
        password: str | None,
        take: Callable[[str, bytes], None],
        batch_s: float = BATCH_S,
    ) -> None:
        self.mqtt = mqtt
        self.client_id = client_id
        self.username = username
        self._password = password
        self._take = take
        self.batch_s = batch_s
        self._topics: list[str] = []
        self._new: list[str] = []  # topics not subscribed on this connection yet
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._connected = threading.Event()
        self.error: str | None = None  # why the last connection failed or ended
        self.connects = 0  # connections made (1 + reconnects)
        self._first: asyncio.Future[None] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None

    @property
    def connected(self) -> bool:
        """Whether the connection is up (its CONNACK accepted)."""
        return self._connected.is_set()

    def follow(self, topics: list[str]) -> None:
        """Subscribe to these topics too (now if connected, else at the connection)."""
        with self._lock:
            fresh = [t for t in topics if t not in self._topics]
            self._topics += fresh
            self._new += fresh

    async def start(self, timeout_s: float = 10.0) -> None:
        """Connect (on the thread) and return once connected; raise if refused or unreachable."""
        self._loop = asyncio.get_running_loop()
        self._first = self._loop.create_future()
        self._thread = threading.Thread(target=self._run, name="fleet-telemetry", daemon=True)
        self._thread.start()
        try:
            async with asyncio.timeout(timeout_s):
                await asyncio.shield(self._first)
        except TimeoutError:
            await self.stop()
            raise ConnectionError(
                f"the telemetry connection to {self.mqtt.host}:{self.mqtt.port} was not "
                f"made within {timeout_s:g} s"
            ) from None
        except BaseException:
            await self.stop()
            raise

    async def stop(self) -> None:
        """Disconnect and end the thread."""
        self._stop.set()
        th, self._thread = self._thread, None
        if th is not None and th.is_alive():
            # The thread sees the flag within one wait of its loop (<= 0.25 s).
            await asyncio.to_thread(th.join, 2.0)

    # -- the thread --------------------------------------------------------------------

    def _settle_first(self, exc: BaseException | None) -> None:
        """Tell `start` how the first connection went (from the thread)."""
        fut, loop = self._first, self._loop
        if fut is None or loop is None:
            return

        def settle() -> None:
            if not fut.done():
                if exc is None:
                    fut.set_result(None)
                else:
                    fut.set_exception(exc)

        with contextlib.suppress(RuntimeError):  # the loop is closed: nobody waits
            loop.call_soon_threadsafe(settle)

    def _client(self) -> paho.Client:
        m = self.mqtt
        c = paho.Client(
            CallbackAPIVersion.VERSION2, client_id=self.client_id, protocol=paho.MQTTv311
        )
        if self.username is not None:
            c.username_pw_set(self.username, self._password)
        if m.tls is not None:
            c.tls_set(
                ca_certs=str(m.tls.ca_certs) if m.tls.ca_certs else None,
                certfile=str(m.tls.certfile) if m.tls.certfile else None,
                keyfile=str(m.tls.keyfile) if m.tls.keyfile else None,
                cert_reqs=ssl.CERT_REQUIRED,
            )
            if m.tls.insecure:
                c.tls_insecure_set(True)
        take = self._take

        def on_message(_c: paho.Client, _u: Any, msg: paho.MQTTMessage) -> None:
            take(msg.topic, bytes(msg.payload))

        def on_connect(_c: paho.Client, _u: Any, _f: Any, rc: Any, _p: Any) -> None:
            if rc.is_failure:
                self.error = f"refused: {rc}"
            else:
                self.error = None
                self._connected.set()

        def on_disconnect(_c: paho.Client, _u: Any, _f: Any, rc: Any, _p: Any) -> None:
            self._connected.clear()
            if rc.is_failure and self.error is None:
                self.error = str(rc)

        c.on_message = on_message
        c.on_connect = on_connect
        c.on_disconnect = on_disconnect
        return c

    def _run(self) -> None:
        delay = self.mqtt.reconnect_min_s
        while not self._stop.is_set():
            try:
                self._session()
                delay = self.mqtt.reconnect_min_s
            except TelemetryRefusedError as exc:
                if self.connects == 0:
                    self._settle_first(exc)
                    return
                log.warning("%s; again in %.1f s", exc, delay)
            except (OSError, ssl.SSLError) as exc:
                self.error = str(exc) or type(exc).__name__
                if self.connects == 0:
                    self._settle_first(ConnectionError(self._why()))
                    return
                log.warning("%s; again in %.1f s", self._why(), delay)
            if self._stop.wait(delay):
                break
            delay = min(delay * 2, self.mqtt.reconnect_max_s)

    def _why(self) -> str:
        return (
            f"the telemetry connection to {self.mqtt.host}:{self.mqtt.port} failed ({self.error})"
        )

    def _session(self) -> None:
        """One connection: connect, subscribe, read in batches until lost or stopped."""
        c = self._client()
        self._connected.clear()
        self.error = None
        c.connect(self.mqtt.host, self.mqtt.port, keepalive=self.mqtt.keepalive_s)
        sock = c.socket()
        if sock is None:
            raise ConnectionError("no socket")
        sel = selectors.DefaultSelector()
        sel.register(sock, selectors.EVENT_READ)
        try:
            deadline = time.monotonic() + 10.0
            while not self._connected.is_set():
                up = self._step(c, sel, 0.25)
                if self.error is not None and self.error.startswith("refused"):
                    raise TelemetryRefusedError(
                        f"the broker refused the telemetry connection of account "
                        f"{self.username!r} ({self.error.removeprefix('refused: ')})"
                    )
                if not up:
                    raise ConnectionError(self.error or "closed by the broker")
                if time.monotonic() > deadline or self._stop.is_set():
                    raise TimeoutError("no CONNACK")
            with self._lock:
                self._new = list(self._topics)  # a new connection has none
            self.connects += 1
            if self.connects == 1:
                self._settle_first(None)
            else:
                log.info("the telemetry connection is up again")
            while not self._stop.is_set():
                self._subscribe(c)
                if not self._step(c, sel, 0.25):
                    raise ConnectionError(self.error or "lost")
                # Several packets a wake-up: what arrives meanwhile waits in the socket.
                time.sleep(self.batch_s)
        finally:
            self._connected.clear()
            with contextlib.suppress(Exception):
                c.disconnect()
            sel.close()
            with contextlib.suppress(OSError):
                sock.close()

    def _subscribe(self, c: paho.Client) -> None:
        with self._lock:
            new, self._new = self._new, []
        for i in range(0, len(new), SUBSCRIBE_BATCH):
            rc, _ = c.subscribe([(t, 0) for t in new[i : i + SUBSCRIBE_BATCH]])
            if rc != MQTTErrorCode.MQTT_ERR_SUCCESS:
                with self._lock:
                    self._new = new[i:] + self._new
                return

    def _step(self, c: paho.Client, sel: selectors.BaseSelector, wait_s: float) -> bool:
        """Read all that has arrived (waiting up to `wait_s` for the first byte), write what
        is queued, keep the connection alive. False: the connection is gone."""
        sock = c.socket()
        if sock is None:
            return False
        if sel.select(wait_s):
            while True:
                if c.loop_read() != MQTTErrorCode.MQTT_ERR_SUCCESS or c.socket() is None:
                    return False
                # paho reads one packet a call; TLS may hold decoded bytes the selector
                # does not see.
                pending = getattr(sock, "pending", None)
                if not (pending is not None and pending() > 0) and not sel.select(0):
                    break
        if c.want_write() and c.loop_write() != MQTTErrorCode.MQTT_ERR_SUCCESS:
            return False
        return c.loop_misc() == MQTTErrorCode.MQTT_ERR_SUCCESS
