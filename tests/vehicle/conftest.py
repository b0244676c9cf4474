"""Fixtures for the vehicle tests: the simulated boat as a subprocess, and a loop that flies it."""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from typing import Any

import pytest_asyncio

from companiond.config import VehicleConfig
from companiond.control.velocity import velocity_from
from companiond.vehicle import Vehicle, VehicleError
from tests.support.sim import SimProcess, sim_process


@pytest_asyncio.fixture
async def sim() -> AsyncIterator[SimProcess]:
    """A fresh simulated boat in calm water (the link is under test here, not the physics)."""
    async with sim_process() as s:
        yield s


def vehicle_config(sim: SimProcess, **kw: Any) -> VehicleConfig:
    """A VehicleConfig pointing at the sim."""
    return VehicleConfig(connection=sim.mavsdk_url, **kw)


@dataclass
class Events:
    """Records a Vehicle's events."""

    seen: list[tuple[str, str]] = field(default_factory=list)

    def __call__(self, kind: str, text: str) -> None:
        self.seen.append((kind, text))

    def kinds(self) -> list[str]:
        """The event kinds in order."""
        return [k for k, _ in self.seen]

    async def wait_for(self, kind: str, timeout_s: float) -> str:
        """Wait for an event of this kind; return its text."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for k, text in self.seen:
                if k == kind:
                    return text
            await asyncio.sleep(0.05)
        raise AssertionError(f"no {kind!r} event within {timeout_s} s; saw {self.seen}")


@dataclass
class Flyer:
    """A minimal stand-in for the control loop: kicks and sends one target at 10 Hz."""

    vehicle: Vehicle
    target: tuple[float, float]
    speed_m_s: float | None = 2.0
    ticks: int = 0
    refused: int = 0
    _task: asyncio.Task[None] | None = None

    async def _run(self) -> None:
        while True:
            self.vehicle.kick()
            try:
                await send_toward(self.vehicle, self.target, self.speed_m_s)
            except VehicleError:
                self.refused += 1
            self.ticks += 1
            await asyncio.sleep(0.1)

    def start(self) -> None:
        """Start ticking in the background."""
        self._task = asyncio.create_task(self._run())

    async def stop(self) -> None:
        """Stop ticking."""
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None


async def send_toward(v: Vehicle, target: tuple[float, float], speed_m_s: float | None) -> None:
    """A speed as PX4 flies it, a velocity toward `target` from where the boat is now (the
    control loop's way); no speed: a position target (PX4 at its own cruise)."""
    snap = v.snapshot()
    if speed_m_s is None or snap is None:
        await v.send_setpoint(*target)
        return
    vel = velocity_from(snap.lat, snap.lon, snap.heading_rad, target, speed_m_s)
    await v.send_velocity(*vel, toward=target)


async def wait_until(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    """Poll `cond` until true; fail with `what` after the timeout."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.05)


async def truth_after(
    sim: SimProcess, t_unix: float, timeout_s: float = 5.0
) -> list[dict[str, Any]]:
    """The sim's truth records from `t_unix` on, waiting until the log has reached past it."""
    deadline = time.monotonic() + timeout_s
    while True:
        recs = [r for r in sim.truth() if float(r["t"]) >= t_unix]
        if recs and float(recs[-1]["t"]) >= t_unix + 1.0:
            return recs
        if time.monotonic() > deadline:
            raise AssertionError(f"the sim's truth log did not reach t={t_unix:.1f}")
        await asyncio.sleep(0.2)


async def truth_mode_now(sim: SimProcess) -> str:
    """The mode in the sim's truth log from a moment after now."""
    recs = await truth_after(sim, time.time())
    return str(recs[-1]["mode"])
