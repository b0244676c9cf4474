"""A real broker on a free 127.0.0.1 port, started and stopped per test.

mosquitto when installed; else (or with COMPANIOND_TEST_BROKER=embedded) the embedded amqtt
broker of `companiond.mqtt.broker`, which speaks MQTT 3.1.1 only and has no password file, ACL
or TLS: a test needing those is skipped on it, with that reason (CI has mosquitto).
"""

from __future__ import annotations

import asyncio
import contextlib
import getpass
import os
import shutil
import subprocess
from collections.abc import AsyncIterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import aiomqtt
import pytest

from companiond.mqtt.broker import embedded_argv
from tests.support.net import free_tcp_port

MOSQUITTO = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
# Present means runnable by this user: a mosquitto file without execute permission is none.
EMBEDDED = os.environ.get("COMPANIOND_TEST_BROKER") == "embedded" or not (
    Path(MOSQUITTO).is_file() and os.access(MOSQUITTO, os.X_OK)
)
PROTOCOL = aiomqtt.ProtocolVersion.V311 if EMBEDDED else aiomqtt.ProtocolVersion.V5
MQTT_PROTOCOL = "3.1.1" if EMBEDDED else "5"  # for MqttConfig
needs_mosquitto = pytest.mark.skipif(
    EMBEDDED, reason="needs mosquitto: the embedded broker (amqtt) speaks MQTT 3.1.1 only"
)


def embedded_differs(how: str) -> pytest.MarkDecorator:
    """Skip on the embedded broker, where amqtt 0.12 behaves otherwise than mosquitto: `how`."""
    return pytest.mark.skipif(EMBEDDED, reason=f"needs mosquitto: amqtt 0.12 {how}")


MOSQUITTO_PASSWD = "/usr/bin/mosquitto_passwd"
REPO = Path(__file__).resolve().parents[2]
ACL = REPO / "systemd" / "mosquitto" / "companiond.acl"


@dataclass
class Broker:
    """One mosquitto process; `kill()` and `start()` again keep the same port."""

    workdir: Path
    port: int = field(default_factory=free_tcp_port)
    users: dict[str, str] = field(default_factory=dict)
    allow_anonymous: bool = True
    acl: Path | None = None
    extra: list[str] = field(default_factory=list)  # more config lines (e.g. a TLS listener)
    proc: asyncio.subprocess.Process | None = None

    def _write_config(self) -> Path:
        lines = [
            "per_listener_settings false",
            # Run as whoever runs the tests: as root, mosquitto would switch to its own
            # user and could no longer read the password file in the test's tmp dir.
            f"user {getpass.getuser()}",
            f"listener {self.port} 127.0.0.1",
            f"allow_anonymous {'true' if self.allow_anonymous else 'false'}",
            "persistence false",
            "log_dest stderr",
            "log_type error",
            "log_type warning",
        ]
        if self.users:
            pw = self.workdir / "passwd"
            first = True
            for user, password in self.users.items():
                args = [MOSQUITTO_PASSWD, "-b"] + (["-c"] if first else [])
                subprocess.run([*args, str(pw), user, password], check=True, timeout=10)
                first = False
            lines.append(f"password_file {pw}")
        if self.acl is not None:
            lines.append(f"acl_file {self.acl}")
        lines += self.extra
        conf = self.workdir / "mosquitto.conf"
        conf.write_text("\n".join(lines) + "\n")
        return conf

    async def start(self) -> None:
        """Start the broker and wait until it accepts connections."""
        if EMBEDDED:
            if self.users or self.acl is not None or self.extra:
                pytest.skip("needs mosquitto: the embedded broker has no passwords, ACL or TLS")
            argv = embedded_argv(self.port)
        else:
            argv = [MOSQUITTO, "-c", str(self._write_config())]
        log = (self.workdir / "mosquitto.log").open("ab")
        self.proc = await asyncio.create_subprocess_exec(*argv, stdout=log, stderr=log)
        log.close()
        for _ in range(250):
            if self.proc.returncode is not None:
                raise RuntimeError(f"mosquitto exited with {self.proc.returncode}")
            try:
                _, writer = await asyncio.open_connection("127.0.0.1", self.port)
            except OSError:
                await asyncio.sleep(0.02)
                continue
            writer.close()
            with contextlib.suppress(OSError):
                await writer.wait_closed()
            return
        raise RuntimeError("mosquitto did not start listening")

    async def kill(self) -> None:
        """SIGKILL the broker and reap it."""
        if self.proc is not None and self.proc.returncode is None:
            self.proc.kill()
            await self.proc.wait()
        self.proc = None

    async def stop(self) -> None:
        """SIGTERM (then SIGKILL) and reap."""
        if self.proc is not None and self.proc.returncode is None:
            self.proc.terminate()
            try:
                await asyncio.wait_for(self.proc.wait(), 5)
            except TimeoutError:
                self.proc.kill()
                await self.proc.wait()
        self.proc = None


@contextlib.asynccontextmanager
async def running_broker(workdir: Path, **options: object) -> AsyncIterator[Broker]:
    """A started broker, stopped at exit."""
    broker = Broker(workdir, **options)  # type: ignore[arg-type]
    await broker.start()
    try:
        yield broker
    finally:
        await broker.stop()


class Collector:
    """A subscriber that gathers messages per topic."""

    def __init__(self, client: aiomqtt.Client) -> None:
        self.client = client
        self.messages: list[aiomqtt.Message] = []
        self._event = asyncio.Event()
        self._task: asyncio.Task[None] | None = None

    async def _run(self) -> None:
        async for msg in self.client.messages:
            self.messages.append(msg)
            self._event.set()

    def start(self) -> None:
        """Begin collecting."""
        self._task = asyncio.create_task(self._run())

    async def close(self) -> None:
        """Stop collecting."""
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError, aiomqtt.MqttError):
                await self._task

    def on(self, topic: str) -> list[aiomqtt.Message]:
        """The messages received on one topic."""
        return [m for m in self.messages if m.topic.matches(topic)]

    async def wait_for(
        self, topic: str, count: int = 1, within_s: float = 10.0, where: object = None
    ) -> list[aiomqtt.Message]:
        """Wait until `count` messages arrived on `topic` (optionally matching a predicate)."""

        def matching() -> list[aiomqtt.Message]:
            got = self.on(topic)
            if callable(where):
                got = [m for m in got if where(m)]
            return got

        async with asyncio.timeout(within_s):
            while len(matching()) < count:
                self._event.clear()
                await self._event.wait()
        return matching()


@contextlib.asynccontextmanager
async def collector(
    port: int, topics: Sequence[str], *, username: str | None = None, password: str | None = None
) -> AsyncIterator[Collector]:
    """A connected subscriber on `topics` (MQTT 5 on mosquitto, 3.1.1 on the embedded one)."""
    async with aiomqtt.Client(
        "127.0.0.1",
        port,
        username=username,
        password=password,
        protocol=PROTOCOL,
    ) as client:
        for t in topics:
            await client.subscribe(t, qos=1)
        c = Collector(client)
        c.start()
        try:
            yield c
        finally:
            await c.close()
