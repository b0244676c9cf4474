"""systemd's sd_notify protocol: datagrams of `KEY=value` lines to $NOTIFY_SOCKET.

A tiny client instead of a package: the protocol is one `sendto` on an AF_UNIX datagram
socket (see sd_notify(3)). A path starting with `@` names an abstract socket. Without
$NOTIFY_SOCKET (not started by systemd) every call is a no-op, so the daemon runs the same
way from a shell.
"""

from __future__ import annotations

import logging
import os
import socket

log = logging.getLogger(__name__)


class Notifier:
    """Sends READY, STATUS, WATCHDOG and STOPPING notifications to systemd, never blocking."""

    def __init__(self, address: str | None = None, *, env: dict[str, str] | None = None) -> None:
        environ = os.environ if env is None else env
        raw = address if address is not None else environ.get("NOTIFY_SOCKET")
        self._address: str | bytes | None = None
        if raw:
            # A leading '@' means the abstract namespace, spelled with a NUL byte.
            self._address = b"\0" + raw[1:].encode() if raw.startswith("@") else raw
        self._sock: socket.socket | None = None
        self._warned = False
        self._watchdog_s = _watchdog_interval(environ)

    @property
    def enabled(self) -> bool:
        """True when a notify socket is configured."""
        return self._address is not None

    @property
    def watchdog_s(self) -> float | None:
        """systemd's watchdog timeout for this process (WatchdogSec), or None when off."""
        return self._watchdog_s

    def notify(self, *lines: str) -> bool:
        """Send one datagram of `KEY=value` lines; True when it was sent."""
        if self._address is None:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            self._sock.sendto("\n".join(lines).encode(), self._address)
        except OSError as exc:
            # systemd gone or socket full: the service keeps running; say it once.
            if not self._warned:
                log.warning("cannot notify systemd at %r: %s", self._address, exc)
                self._warned = True
            return False
        return True

    def ready(self, status: str | None = None) -> bool:
        """READY=1: startup is complete."""
        return self.notify("READY=1", *([_status_line(status)] if status else []))

    def status(self, text: str) -> bool:
        """STATUS=...: one line for `systemctl status`."""
        return self.notify(_status_line(text))

    def watchdog(self) -> bool:
        """WATCHDOG=1: the service is alive."""
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str | None = None) -> bool:
        """STOPPING=1: an orderly stop has begun."""
        return self.notify("STOPPING=1", *([_status_line(status)] if status else []))

    def close(self) -> None:
        """Close the socket (later calls reopen it)."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _status_line(text: str) -> str:
    # One line only: a newline in the text would start another KEY=value assignment.
    return f"STATUS={text.splitlines()[0] if text else ''}"


def _watchdog_interval(environ: dict[str, str] | os._Environ[str]) -> float | None:
    usec = environ.get("WATCHDOG_USEC")
    if not usec:
        return None
    pid = environ.get("WATCHDOG_PID")
    # WATCHDOG_PID names the process systemd watches; a child that inherited it is not it.
    if pid and pid.isdigit() and int(pid) != os.getpid():
        return None
    try:
        value = int(usec)
    except ValueError:
        return None
    return value / 1e6 if value > 0 else None
