"""The daemon's real ControlLoop on the in-process simulated world, on the world's clock.

A script beside the loop (pause, resume, ...) on `companiond.analysis.hullflight`'s rig,
the one in-process hull the benches fly too.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

from companiond.analysis.hullflight import DT, FlightOverError, HullRig, HullVehicle, Readings
from companiond.config import ControlMode, FailsafeConfig
from companiond.control.effect import DefaultEffectModel
from companiond.control.forces import ForceEstimator
from companiond.control.guidance import GuidanceParams
from companiond.control.loop import ControlLoop
from companiond.control.mission import Mission
from companiond.control.reactive import ReactiveCorrector
from companiond.sim.runner import SimOptions, build_world
from companiond.sim.world import World

__all__ = ["DT", "PAPER_WEATHER", "Run", "fly", "ground_speed", "until"]

PAPER_WEATHER: dict[str, Any] = {
    "wind_m_s": 7.0,
    "wind_from_deg": 45.0,
    "current_m_s": 0.5,
    "current_to_deg": 225.0,
}


@dataclass
class Run:
    """One flight: the world, the loop, the vehicle, and the truth every step."""

    world: World
    loop: ControlLoop
    vehicle: HullVehicle
    mission: Mission
    instruments: Readings
    truth: list[tuple[float, float, float, float, float, str]] = field(default_factory=list)
    # (t, n, e, vn, ve, mode) of the truth

    def at(self, t0: float, t1: float) -> list[tuple[float, float, float, float, float, str]]:
        """The truth between two sim times."""
        return [r for r in self.truth if t0 <= r[0] <= t1]


Script = Callable[[Run], Awaitable[None]]


def fly(
    waypoints_ned: list[tuple[float, float]],
    *,
    speed_m_s: float,
    script: Script,
    weather: dict[str, Any] | None = None,
    seed: int = 3,
    mode: ControlMode = "reactive",
    failsafe: FailsafeConfig | None = None,
    guidance: GuidanceParams | None = None,
    max_s: float = 600.0,
) -> Run:
    """Fly `waypoints_ned` with the daemon's loop; `script(run)` runs beside it (pause,
    resume, ...) and returns when the flight is over."""
    opts = SimOptions(seed=seed, **(weather if weather is not None else PAPER_WEATHER))
    world = build_world(opts)
    world.advance(DT)
    world.autopilot.arm(True)
    instruments = Readings(world=world, seed=seed)
    rig = HullRig(world, instruments, over=lambda: world.t > max_s)
    corrector = ReactiveCorrector(
        ForceEstimator(),
        DefaultEffectModel(),
        vehicle_state=rig.vehicle.snapshot,
        clock=lambda: world.t,
    )
    instruments.corrector = corrector
    wps = [world.origin.to_geodetic(n, e) for n, e in waypoints_ned]
    mission = Mission.from_waypoints(wps, speed_m_s=speed_m_s, max_waypoints=50)
    loop = rig.control_loop(
        mode=mode,
        guidance=guidance or GuidanceParams(),
        reactive=corrector,
        failsafe=failsafe or FailsafeConfig(),
    )
    run = Run(world, loop, rig.vehicle, mission, instruments)

    def record() -> None:
        tr = world.truth()
        run.truth.append((tr.t, tr.n, tr.e, tr.vn, tr.ve, tr.mode))

    rig.on_step.append(record)

    async def main() -> None:
        rig.settle(6.0)  # the estimate warms up at rest
        await rig.engage(loop, mission, "hullworld")
        task = asyncio.create_task(loop.run())
        try:
            await script(run)
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, FlightOverError):
                await task

    asyncio.run(main())
    return run


async def until(run: Run, cond: Callable[[], bool], timeout_s: float) -> None:
    """Wait (in sim time) until `cond`; AssertionError after `timeout_s` sim seconds."""
    t_end = run.world.t + timeout_s
    while not cond():
        if run.world.t > t_end:
            raise AssertionError(f"not within {timeout_s} s of sim time")
        await asyncio.sleep(0)


def ground_speed(rows: list[tuple[float, float, float, float, float, str]]) -> float:
    """The mean speed over ground of the truth rows."""
    return sum(math.hypot(r[3], r[4]) for r in rows) / max(1, len(rows))
