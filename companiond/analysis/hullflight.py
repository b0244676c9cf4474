"""The daemon's real ControlLoop on the in-process simulated hull, on the world's clock.

The one home of the in-process hull that benches (`bench/hull.py`, `bench/guidance.py`,
`bench/demo_turns.py`) and tests (`tests/support/hullworld.py`, the stuck-wheel and survey
flights) fly: no MAVLink, no real time; the loop's sleep steps the world, so a flight of
minutes takes seconds. The vehicle is the sim's autopilot itself, reading setpoints as PX4
main's rover does; it reports the autopilot's mode as it is (a commanded HOLD shows at
once; `tests/flight/fakes.py`'s kinematic fake is the one that shows it half a heartbeat
late). The instruments are the sim's NMEA sentences parsed by the daemon's own parser.

It lives in `analysis` (the shore's floor), not `sim`: it composes the loop (`control`),
the parser (`sensors`) and the setpoint checks (`vehicle`), which `sim` may not import.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

from companiond.control.loop import ControlLoop
from companiond.control.mission import Mission
from companiond.control.reactive import ReactiveCorrector
from companiond.control.velocity import velocity_toward
from companiond.sensors.nmea import NmeaError, parse_sentence
from companiond.sensors.readings import Reading
from companiond.sim.autopilot import Mode
from companiond.sim.nmea import Instruments
from companiond.sim.world import World
from companiond.state import VehicleState
from companiond.vehicle.setpoints import refuse_position_speed, validate_velocity

DT = 0.02  # the world's step (s): 50 Hz, as the sim runs


class FlightOverError(Exception):
    """The flight is over: ends the loop's run()."""


class HullVehicle:
    """The `VehicleLink` the loop needs, on the in-process world (no MAVLink)."""

    def __init__(self, world: World) -> None:
        self.world = world
        self.positions = 0  # position targets sent
        self.velocities = 0  # velocity setpoints sent
        self.sent: list[tuple[float, float, float]] = []  # (t, n, e) of each carrot sent

    def snapshot(self) -> VehicleState:
        """The autopilot's estimate, as the telemetry would give it (a healthy 3D fix)."""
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
        """A position target (a speed is refused, as the real Vehicle refuses it)."""
        refuse_position_speed(speed_m_s)
        self.positions += 1
        n, e = self.world.origin.to_ned(lat, lon)
        self.sent.append((self.world.t, n, e))
        self.world.autopilot.set_position_target(n, e, None, self.world.t)

    async def send_velocity(
        self, v_north_m_s: float, v_east_m_s: float, *, toward: tuple[float, float]
    ) -> None:
        """A velocity-only setpoint, straight to the autopilot; its carrot is recorded."""
        validate_velocity(v_north_m_s, v_east_m_s)
        self.velocities += 1
        self.sent.append((self.world.t, *self.world.origin.to_ned(*toward)))
        self.world.autopilot.set_velocity_target(v_north_m_s, v_east_m_s, self.world.t)

    def set_engaging(self, on: bool) -> None:
        """Nothing to guard here (the real Vehicle refuses setpoints in a pilot's mode)."""
        del on

    async def hold(self) -> None:
        """PX4 HOLD."""
        await self.hold_soon()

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
    """The sim's NMEA instruments, parsed by the daemon's parser into the corrector (and
    any other listener); `alter` is where a test fouls an instrument."""

    corrector: ReactiveCorrector | None = None
    listeners: list[Callable[[Reading], None]] | None = None

    def alter(self, reading: Reading) -> Reading:
        """The reading as the daemon receives it (unchanged here)."""
        return reading

    def _write(self, data: bytes) -> None:
        try:
            reading = parse_sentence(data, self.world.t, "sim")
        except NmeaError:
            return  # the daemon's source counts and drops these too
        if reading is None:
            return
        reading = self.alter(reading)
        if self.corrector is not None:
            self.corrector.on_reading(reading)
        for listener in self.listeners or ():
            listener(reading)


@dataclass
class HullRig:
    """One world, its vehicle and instruments, and the loop's sleep that steps them."""

    world: World
    instruments: Readings
    vehicle: HullVehicle = field(init=False)
    dt: float = DT
    # Called after every world step, and after every sleep (a control tick).
    on_step: list[Callable[[], None]] = field(default_factory=list)
    on_tick: list[Callable[[], None]] = field(default_factory=list)
    # Ends the flight (FlightOverError out of the loop's sleep) once true.
    over: Callable[[], bool] = lambda: False

    def __post_init__(self) -> None:
        self.vehicle = HullVehicle(self.world)

    def steps(self, n: int) -> None:
        """Step the world and its instruments `n` times."""
        for _ in range(n):
            self.world.advance(self.dt)
            self.instruments.tick(self.world)
            for cb in self.on_step:
                cb()

    def settle(self, seconds: float) -> None:
        """At rest, armed, before the start: the force estimate warms up."""
        for _ in range(int(seconds / self.dt)):
            self.world.advance(self.dt)
            self.instruments.tick(self.world)

    async def sleep(self, delay: float) -> None:
        """The loop's sleep: the world moves on by `delay`."""
        self.steps(max(1, round(delay / self.dt)))
        for cb in self.on_tick:
            cb()
        if self.over():
            raise FlightOverError
        await asyncio.sleep(0)  # a script beside the loop takes its turn

    def control_loop(self, **kw: Any) -> ControlLoop:
        """The daemon's loop on this world's clock and sleep."""
        return ControlLoop(self.vehicle, clock=lambda: self.world.t, sleep=self.sleep, **kw)

    async def engage(
        self, loop: ControlLoop, mission: Mission, mission_id: str, *, speed_m_s: float = 0.0
    ) -> None:
        """Start as the flight does: a velocity streams (at rest, or `speed_m_s` for a boat
        already under way), then OFFBOARD, then the mission is attached."""
        w = self.world
        nav = w.nav
        toward = mission.origin.to_geodetic(*mission.legs[0].b)  # the mission's own frame
        first = w.origin.to_ned(*toward)
        await self.vehicle.send_velocity(
            *velocity_toward((nav.n, nav.e), first, speed_m_s, nav.psi), toward=toward
        )
        w.autopilot.set_mode(Mode.OFFBOARD, w.t)
        mission.start()
        loop.attach(mission, mission_id)

    async def fly(self, loop: ControlLoop) -> None:
        """Run the loop until the flight is over."""
        with contextlib.suppress(FlightOverError):
            await loop.run()
