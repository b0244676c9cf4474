"""A throw-away MQTT broker on 127.0.0.1: mosquitto when installed, else amqtt embedded.

amqtt (pure Python, asyncio) speaks MQTT 3.1.1 only: clients of the embedded broker must use
protocol "3.1.1" (no response topics, no ACLs). It runs in its own process
(`python -m companiond.mqtt.broker PORT`) so that it is stopped, killed and restarted exactly
like mosquitto, and so that a busy broker does not slow the daemon's event loop.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import shutil
import socket
import sys
import time
from collections.abc import AsyncIterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from companiond.aio import dies_with_parent, stop_process

log = logging.getLogger(__name__)

START_TIMEOUT_S = 15.0
BrokerKind = Literal["mosquitto", "embedded"]


@dataclass(frozen=True, slots=True)
class BrokerInfo:
    """Where the broker listens and what it is."""

    port: int
    kind: BrokerKind

    @property
    def protocol(self) -> Literal["3.1.1", "5"]:
        """The MQTT version its clients should speak."""
        return "5" if self.kind == "mosquitto" else "3.1.1"


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def find_mosquitto() -> str | None:
    """The mosquitto binary on PATH, or None (then the embedded broker is used)."""
    return shutil.which("mosquitto")


def embedded_argv(port: int) -> list[str]:
    """The command line of the embedded broker on `port`."""
    return [sys.executable, "-m", "companiond.mqtt.broker", str(port)]


def mosquitto_config(port: int, workdir: Path) -> Path:
    """An anonymous, non-persistent mosquitto config on 127.0.0.1:`port`."""
    conf = workdir / "mosquitto.conf"
    conf.write_text(
        f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\n"
        f"log_dest file {workdir / 'mosquitto.log'}\n",
        encoding="utf-8",
    )
    return conf


async def wait_listening(proc: asyncio.subprocess.Process, port: int, what: str) -> None:
    """Return once 127.0.0.1:`port` accepts a connection; raise if `proc` exits first."""
    deadline = time.monotonic() + START_TIMEOUT_S
    while True:
        if proc.returncode is not None:
            raise RuntimeError(f"{what} exited at start with status {proc.returncode}")
        try:
            _, writer = await asyncio.open_connection("127.0.0.1", port)
        except OSError:
            if time.monotonic() > deadline:
                raise RuntimeError(f"{what} did not listen on 127.0.0.1:{port}") from None
            await asyncio.sleep(0.05)
            continue
        writer.close()
        with contextlib.suppress(OSError):
            await writer.wait_closed()
        return


@contextlib.asynccontextmanager
async def local_broker(workdir: Path, kind: BrokerKind | None = None) -> AsyncIterator[BrokerInfo]:
    """A broker process on a free 127.0.0.1 port, stopped at exit; mosquitto if on PATH."""
    binary = find_mosquitto()
    kind = kind or ("mosquitto" if binary else "embedded")
    port = free_tcp_port()
    logfile = (workdir / f"{kind}.log").open("ab")
    try:
        if kind == "mosquitto":
            if binary is None:
                raise RuntimeError("mosquitto is not on the PATH")
            argv = [binary, "-c", str(mosquitto_config(port, workdir))]
        else:
            argv = embedded_argv(port)
        proc = await asyncio.create_subprocess_exec(
            *argv,
            stdin=asyncio.subprocess.DEVNULL,
            stdout=logfile,
            stderr=logfile,
            preexec_fn=dies_with_parent(),
        )
    finally:
        logfile.close()
    try:
        await wait_listening(proc, port, kind)
        log.info("%s broker on 127.0.0.1:%d (pid %d)", kind, port, proc.pid)
        yield BrokerInfo(port, kind)
    finally:
        await stop_process(proc)


def amqtt_config(port: int) -> dict[str, object]:
    """amqtt's configuration: one anonymous TCP listener on 127.0.0.1, no $SYS topics."""
    return {
        "listeners": {"default": {"type": "tcp", "bind": f"127.0.0.1:{port}"}},
        "plugins": {"amqtt.plugins.authentication.AnonymousAuthPlugin": {"allow_anonymous": True}},
    }


async def serve_embedded(port: int) -> None:
    """Run amqtt on `port` until SIGTERM or SIGINT."""
    import signal

    from amqtt.broker import Broker

    broker = Broker(amqtt_config(port))
    await broker.start()
    print(f"embedded MQTT 3.1.1 broker (amqtt) on 127.0.0.1:{port}", flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    await stop.wait()
    await broker.shutdown()


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m companiond.mqtt.broker PORT`."""
    parser = argparse.ArgumentParser(prog="python -m companiond.mqtt.broker", description=__doc__)
    parser.add_argument("port", type=int, help="TCP port on 127.0.0.1")
    args = parser.parse_args(argv)
    if not 0 < args.port < 65536:
        parser.error(f"port must be 1-65535, got {args.port}")
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        asyncio.run(serve_embedded(args.port))
    except OSError as exc:
        print(f"broker: cannot listen on 127.0.0.1:{args.port}: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
