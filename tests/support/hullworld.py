"""The daemon's real ControlLoop on the in-process simulated world, on the world's clock.

As bench/hull.py does: no MAVLink, no real time; the loop's sleep steps the world, so a
flight of minutes takes seconds. The vehicle is the sim's autopilot itself, reading
setpoints as PX4 main's rover does (`offboard_contract="px4"`), and it counts what it was
sent: a position target that came with a speed, which PX4 would not have flown, is counted
by the autopilot (`speed_ignored`) and refused here before it gets there.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

from companiond.config import ControlMode, FailsafeConfig
from companiond.control.effect import DefaultEffectModel
from companiond.control.forces import ForceEstimator
from companiond.control.guidance import GuidanceParams
from companiond.control.loop import ControlLoop
from companiond.control.mission import Mission
from companiond.control.reactive import ReactiveCorrector
from companiond.control.velocity import velocity_toward
from companiond.sensors.nmea import NmeaError, parse_sentence
from companiond.sim.autopilot import Mode
from companiond.sim.nmea import Instruments
from companiond.sim.runner import SimOptions, build_world
from companiond.sim.world import World
from companiond.state import VehicleState
from companiond.vehicle.setpoints import refuse_position_speed, validate_velocity

DT = 0.02
PAPER_WEATHER: dict[str, Any] = {
    "wind_m_s": 7.0,
    "wind_from_deg": 45.0,
    "current_m_s": 0.5,
    "current_to_deg": 225.0,
}


class FlightOverError(Exception):
    """Ends the loop's run()."""


class WorldVehicle:
    """The `VehicleLink` the loop needs, on the in-process world."""

    def __init__(self, world: World) -> None:
        self.world = world
        self.positions = 0  # position targets sent
        self.velocities = 0  # velocity setpoints sent

    def snapshot(self) -> VehicleState | None:
        """The autopilot's estimate, as the telemetry would give it."""
        w = self.world
        nav = w.nav
        lat, lon = w.origin.to_geodetic(nav.n, nav.e)
        return VehicleState(
            t=w.t,
            lat=lat,
            lon=lon,
            v_north_m_s=nav.vn,
            v_east_m_s=nav.ve,
            heading_rad=nav.psi,
            flight_mode=w.autopilot.mode.name,
            armed=w.autopilot.armed,
            position_t=w.t,
            position_changed_t=w.t,
            position_ok=True,
            gnss_fix_type=3,
            gnss_satellites=14,
            gnss_eph_m=w.gps.sigma_m,
        )

    @property
    def connected(self) -> bool:
        """Always: there is no link to lose."""
        return True

    async def send_setpoint(self, lat: float, lon: float, speed_m_s: float | None = None) -> None:
        """A position target (a speed is refused: PX4's rover would not fly it)."""
        refuse_position_speed(speed_m_s)
        self.positions += 1
        n, e = self.world.origin.to_ned(lat, lon)
        self.world.autopilot.set_position_target(n, e, None, self.world.t)

    async def send_velocity(
        self, v_north_m_s: float, v_east_m_s: float, *, toward: tuple[float, float]
    ) -> None:
        """A velocity-only setpoint."""
        validate_velocity(v_north_m_s, v_east_m_s)
        self.velocities += 1
        self.world.autopilot.set_velocity_target(v_north_m_s, v_east_m_s, self.world.t)

    async def hold(self) -> None:
        """PX4 HOLD."""
        self.world.autopilot.set_mode(Mode.HOLD, self.world.t)

    def hold_soon(self) -> Awaitable[None]:
        """PX4 HOLD, at once (a future already done: nothing is left to await)."""
        self.world.autopilot.set_mode(Mode.HOLD, self.world.t)
        done: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        done.set_result(None)
        return done

    async def return_to_launch(self) -> None:
        """Not flown here: HOLD."""
        await self.hold()

    def kick(self) -> None:
        """No watchdog in-process."""


class Readings(Instruments):
    """The sim's NMEA instruments, parsed by the daemon's parser into the corrector."""

    corrector: ReactiveCorrector | None = None

    def _write(self, data: bytes) -> None:
        try:
            reading = parse_sentence(data, self.world.t, "sim")
        except NmeaError:
            return
        if reading is not None and self.corrector is not None:
            self.corrector.on_reading(reading)


@dataclass
class Run:
    """One flight: the world, the loop, the vehicle, and the truth every step."""

    world: World
    loop: ControlLoop
    vehicle: WorldVehicle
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
    vehicle = WorldVehicle(world)
    corrector = ReactiveCorrector(
        ForceEstimator(),
        DefaultEffectModel(),
        vehicle_state=vehicle.snapshot,
        clock=lambda: world.t,
    )
    instruments = Readings(world=world, seed=seed)
    instruments.corrector = corrector
    wps = [world.origin.to_geodetic(n, e) for n, e in waypoints_ned]
    mission = Mission.from_waypoints(wps, speed_m_s=speed_m_s, max_waypoints=50)
    loop: ControlLoop | None = None

    async def advance(delay: float) -> None:
        for _ in range(max(1, round(delay / DT))):
            world.advance(DT)
            instruments.tick(world)
            tr = world.truth()
            run.truth.append((tr.t, tr.n, tr.e, tr.vn, tr.ve, tr.mode))
        if world.t > max_s:
            raise FlightOverError
        await asyncio.sleep(0)  # the script's turn

    loop = ControlLoop(
        vehicle,
        mode=mode,
        guidance=guidance or GuidanceParams(),
        reactive=corrector,
        failsafe=failsafe or FailsafeConfig(),
        clock=lambda: world.t,
        sleep=advance,
    )
    run = Run(world, loop, vehicle, mission, instruments)

    async def main() -> None:
        for _ in range(int(6.0 / DT)):  # the estimate warms up at rest
            world.advance(DT)
            instruments.tick(world)
        nav = world.nav
        first = mission.legs[0].b
        await vehicle.send_velocity(
            *velocity_toward((nav.n, nav.e), first, 0.0, nav.psi),
            toward=world.origin.to_geodetic(*first),
        )
        world.autopilot.set_mode(Mode.OFFBOARD, world.t)
        mission.start()
        loop.attach(mission, "hullworld")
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
