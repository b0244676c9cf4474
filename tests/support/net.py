"""Free loopback ports for test servers (bound to 127.0.0.1 only)."""

from __future__ import annotations

import socket

from companiond.sim.process import free_udp_port

__all__ = ["free_tcp_port", "free_udp_port"]


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
