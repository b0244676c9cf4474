"""sd_notify: datagrams reach a socket bound like systemd's, path or abstract."""

from __future__ import annotations

import os
import socket
from collections.abc import Iterator
from pathlib import Path

import pytest

from companiond.boat.notify import Notifier


@pytest.fixture
def notify_socket(tmp_path: Path) -> Iterator[tuple[socket.socket, str]]:
    """A bound AF_UNIX datagram socket and the NOTIFY_SOCKET value naming it."""
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(2.0)
    try:
        yield sock, path
    finally:
        sock.close()


def test_messages_arrive_on_a_path_socket(notify_socket: tuple[socket.socket, str]) -> None:
    sock, path = notify_socket
    n = Notifier(env={"NOTIFY_SOCKET": path})
    assert n.enabled
    assert n.ready("up")
    assert sock.recv(4096) == b"READY=1\nSTATUS=up"
    assert n.watchdog()
    assert sock.recv(4096) == b"WATCHDOG=1"
    assert n.status("line one\nline two")
    assert sock.recv(4096) == b"STATUS=line one"
    assert n.stopping()
    assert sock.recv(4096) == b"STOPPING=1"
    # A status never adds a line: the next one would be read as another assignment.
    assert n.ready("up\nWATCHDOG=trigger")
    assert sock.recv(4096) == b"READY=1\nSTATUS=up"
    assert n.stopping("bye\nREADY=1")
    assert sock.recv(4096) == b"STOPPING=1\nSTATUS=bye"
    n.close()


def test_abstract_socket() -> None:
    name = f"companiond-test-{os.getpid()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(b"\0" + name.encode())
    sock.settimeout(2.0)
    try:
        n = Notifier(env={"NOTIFY_SOCKET": "@" + name})
        assert n.ready()
        assert sock.recv(4096) == b"READY=1"
        n.close()
    finally:
        sock.close()


def test_without_systemd_everything_is_a_quiet_no_op(tmp_path: Path) -> None:
    n = Notifier(env={})
    assert not n.enabled
    assert not n.ready()
    assert n.watchdog_s is None
    # A socket that went away is reported once and never raises.
    gone = Notifier(env={"NOTIFY_SOCKET": str(tmp_path / "missing.sock")})
    assert not gone.watchdog()
    assert not gone.watchdog()


def test_watchdog_interval_belongs_to_the_watched_pid() -> None:
    mine = Notifier(env={"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": str(os.getpid())})
    assert mine.watchdog_s == 5.0
    assert Notifier(env={"WATCHDOG_USEC": "5000000"}).watchdog_s == 5.0
    other = Notifier(env={"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": "1"})
    assert other.watchdog_s is None
