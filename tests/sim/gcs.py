"""A tiny pymavlink ground station for protocol tests against the in-process sim."""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator
from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from companiond.sim.runner import SimBoat, SimOptions
from tests.support.net import free_udp_port


class Gcs:
    """Receives what the sim sends (udpin) and talks back, as system 255/190, MAVLink 2."""

    def __init__(self, port: int) -> None:
        self.conn: Any = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{port}", source_system=255, source_component=190
        )
        self.conn.mav = mavlink2.MAVLink(self.conn, srcSystem=255, srcComponent=190)
        self.mav: Any = self.conn.mav

    def close(self) -> None:
        """Close the socket."""
        self.conn.close()

    async def recv(self, kind: str, timeout_s: float = 3.0, **match: Any) -> Any:
        """The next message of type `kind` whose fields equal `match`; None on timeout."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.conn.recv_match(type=kind, blocking=False)
            if msg is None:
                await asyncio.sleep(0.005)
                continue
            if all(getattr(msg, k) == v for k, v in match.items()):
                return msg
        return None

    async def drain(self, seconds: float) -> list[Any]:
        """Everything received for `seconds`."""
        out: list[Any] = []
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            msg = self.conn.recv_msg()
            if msg is None:
                await asyncio.sleep(0.005)
            else:
                out.append(msg)
        return out

    def command_long(self, command: int, *params: float) -> None:
        """Send a COMMAND_LONG to the sim (1/1)."""
        p = [*params, *([0.0] * (7 - len(params)))]
        self.mav.command_long_send(1, 1, command, 0, *p)

    async def command(self, command: int, *params: float) -> Any:
        """Send a COMMAND_LONG and return its COMMAND_ACK."""
        self.command_long(command, *params)
        return await self.recv("COMMAND_ACK", command=command)

    def setpoint_local(
        self, n: float, e: float, type_mask: int = 2552, frame: int = 1, vx: float = 0.0
    ) -> None:
        """SET_POSITION_TARGET_LOCAL_NED as MAVSDK sends it (position + yaw by default)."""
        self.mav.set_position_target_local_ned_send(
            0, 1, 1, frame, type_mask, n, e, 0.0, vx, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        )


@contextlib.asynccontextmanager
async def sim_and_gcs(**options: Any) -> AsyncIterator[tuple[SimBoat, Gcs]]:
    """An in-process SimBoat talking to a pymavlink GCS on a free loopback port."""
    port = free_udp_port()
    gcs = Gcs(port)
    try:
        async with SimBoat(SimOptions(mavlink=f"udpout:127.0.0.1:{port}", **options)) as boat:
            assert await gcs.recv("HEARTBEAT") is not None
            yield boat, gcs
    finally:
        gcs.close()
