"""MAVSDK helpers for the sim's end-to-end tests."""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import AsyncIterator
from dataclasses import dataclass
from typing import Any

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync


@dataclass
class Session:
    """One MAVSDK connection to the sim with the plugins the tests use."""

    mavsdk: Any
    system: Any
    telemetry: Any
    action: Any
    offboard: Any
    mission: Any

    async def flight_mode(self) -> Any:
        """The next flight mode report."""
        async for mode in self.telemetry.subscribe_flight_mode():
            return mode
        raise AssertionError("flight mode stream ended")

    async def wait_mode(self, mode: Any, timeout_s: float) -> None:
        """Wait until the autopilot reports `mode`."""

        async def _wait() -> None:
            async for m in self.telemetry.subscribe_flight_mode():
                if m == mode:
                    return

        await asyncio.wait_for(_wait(), timeout_s)

    async def position_ned(self) -> tuple[float, float]:
        """The next local NED position report (north, east)."""
        async for pv in self.telemetry.subscribe_position_velocity_ned():
            return float(pv.position.north_m), float(pv.position.east_m)
        raise AssertionError("position stream ended")

    async def wait_healthy(self, timeout_s: float = 10.0) -> Any:
        """Wait until global and home position are OK; returns that health report."""

        async def _wait() -> Any:
            async for h in self.telemetry.subscribe_health():
                if h.is_global_position_ok and h.is_home_position_ok:
                    return h
            return None

        return await asyncio.wait_for(_wait(), timeout_s)

    async def wait_near(
        self, target: tuple[float, float], radius: float, timeout_s: float
    ) -> float:
        """Wait until the reported position is within `radius` of `target`; the distance."""

        async def _wait() -> float:
            async for pv in self.telemetry.subscribe_position_velocity_ned():
                d = math.dist((pv.position.north_m, pv.position.east_m), target)
                if d < radius:
                    return d
            return math.inf

        return await asyncio.wait_for(_wait(), timeout_s)


@contextlib.asynccontextmanager
async def session(url: str) -> AsyncIterator[Session]:
    """Connect MAVSDK (as a ground station) to the sim at `url`."""
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as m:
        await m.add_any_connection(url)
        system = await m.first_autopilot(timeout_s=10.0)
        assert system is not None, f"no autopilot on {url}"
        yield Session(
            mavsdk=m,
            system=system,
            telemetry=TelemetryAsync(system),
            action=ActionAsync(system),
            offboard=OffboardAsync(system),
            mission=MissionRawAsync(system),
        )


__all__ = ["FlightMode", "Session", "session"]
