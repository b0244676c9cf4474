"""A water-speed wheel stuck at zero mid-leg, on the in-process simulated boat (issue 28,
point 8): the real ControlLoop, the daemon's NMEA parser and force estimator, the sim's
instruments and autopilot on one clock (as bench/hull.py flies them), no MAVLink."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import itertools
import math

from companiond.config import FailsafeConfig
from companiond.control.effect import DefaultEffectModel
from companiond.control.forces import ForceEstimator, ForceParams
from companiond.control.loop import ControlLoop
from companiond.control.mission import Mission
from companiond.control.reactive import ReactiveCorrector
from companiond.sensors.nmea import NmeaError, parse_sentence
from companiond.sensors.readings import WaterSpeed
from companiond.sim.autopilot import Mode
from companiond.sim.nmea import Instruments
from companiond.sim.runner import SimOptions, build_world
from companiond.sim.world import World
from companiond.state import VehicleState

DT = 0.02
SPEED_M_S = 3.0
LEG_M = 360.0
STUCK_AT_S, STUCK_FOR_S = 50.0, 20.0  # mid-leg


class _OverError(Exception):
    """The flight is over."""


class _Vehicle:
    """The `VehicleLink` the loop needs, on the in-process world."""

    def __init__(self, world: World) -> None:
        self.world = world
        self.sent: list[tuple[float, float]] = []  # (t, east of the setpoint)

    def snapshot(self) -> VehicleState:
        w, nav = self.world, self.world.nav
        lat, lon = w.origin.to_geodetic(nav.n, nav.e)
        return VehicleState(
            t=w.t,
            lat=lat,
            lon=lon,
            v_north_m_s=nav.vn,
            v_east_m_s=nav.ve,
            heading_rad=nav.psi,
            flight_mode=w.autopilot.mode.name,
            armed=True,
            position_t=w.t,
            position_changed_t=w.t,
            position_ok=True,
        )

    @property
    def connected(self) -> bool:
        return True

    async def send_setpoint(self, lat: float, lon: float, speed_m_s: float | None = None) -> None:
        n, e = self.world.origin.to_ned(lat, lon)
        self.sent.append((self.world.t, e))
        self.world.autopilot.set_position_target(n, e, speed_m_s, self.world.t)

    async def send_velocity(
        self, v_north_m_s: float, v_east_m_s: float, *, toward: tuple[float, float]
    ) -> None:
        """A velocity-only setpoint, as the loop sends every setpoint (issue 27); its
        carrot is recorded as a position's was."""
        self.sent.append((self.world.t, self.world.origin.to_ned(*toward)[1]))
        self.world.autopilot.set_velocity_target(v_north_m_s, v_east_m_s, self.world.t)

    async def hold(self) -> None:
        self.world.autopilot.set_mode(Mode.HOLD, self.world.t)

    def hold_soon(self) -> asyncio.Future[None]:
        self.world.autopilot.set_mode(Mode.HOLD, self.world.t)
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        fut.set_result(None)
        return fut

    async def return_to_launch(self) -> None:
        await self.hold()

    def kick(self) -> None:
        pass


class _Readings(Instruments):
    corrector: ReactiveCorrector | None = None
    stuck: bool = False  # the wheel is fouled: VBW/VHW read zero

    def _write(self, data: bytes) -> None:
        try:
            reading = parse_sentence(data, self.world.t, "sim")
        except NmeaError:
            return
        if self.stuck and isinstance(reading, WaterSpeed):
            trans = None if reading.transverse_m_s is None else 0.0
            reading = dataclasses.replace(reading, longitudinal_m_s=0.0, transverse_m_s=trans)
        if reading is not None and self.corrector is not None:
            self.corrector.on_reading(reading)


def test_a_wheel_stuck_at_zero_for_20_s_keeps_the_boat_on_the_line() -> None:
    # Fails on e5a0e61: the stuck wheel's zero was taken as a 3 m/s current (or, once
    # refused, the fallback to the plain waypoint stepped the setpoint), 3.3 m off the line.
    world = build_world(
        SimOptions(seed=5, heading_deg=0.0, current_m_s=0.5, current_to_deg=90.0, gusts=False)
    )
    world.advance(DT)
    ap = world.autopilot
    ap.arm(True)
    vehicle = _Vehicle(world)
    corrector = ReactiveCorrector(
        ForceEstimator(ForceParams()),
        DefaultEffectModel(),
        vehicle_state=vehicle.snapshot,
        clock=lambda: world.t,
    )
    instruments = _Readings(world=world, seed=5)
    instruments.corrector = corrector
    wps = [world.origin.to_geodetic(n, 0.0) for n in (0.0, LEG_M)]
    mission = Mission.from_waypoints(wps, speed_m_s=SPEED_M_S, max_waypoints=10)
    xte: list[tuple[float, float]] = []  # (t since start, |east| off the line)
    modes: set[str] = set()
    said: list[str] = []
    start: list[float] = []

    async def advance(delay: float) -> None:
        for _ in range(max(1, round(delay / DT))):
            world.advance(DT)
            instruments.tick(world)
        if start:
            t = world.t - start[0]
            stuck = STUCK_AT_S <= t < STUCK_AT_S + STUCK_FOR_S
            instruments.stuck = stuck
            xte.append((t, abs(world.state.e)))
            modes.add(ap.mode.name)
            st = loop.status(stats=False)
            if stuck and st.fallback_reason:
                said.append(st.fallback_reason)
        if mission.finished or world.t > 400.0:
            raise _OverError

    loop = ControlLoop(
        vehicle,
        mode="reactive",
        reactive=corrector,
        failsafe=FailsafeConfig(station_keep_s=0.0),
        clock=lambda: world.t,
        sleep=advance,
    )

    async def run() -> None:
        for _ in range(int(6.0 / DT)):
            world.advance(DT)
            instruments.tick(world)
        leg = mission.legs[0]
        await vehicle.send_setpoint(*world.origin.to_geodetic(leg.b_n, leg.b_e))
        ap.set_mode(Mode.OFFBOARD, world.t)
        mission.start()
        loop.attach(mission, "stuck")
        start.append(world.t)
        with contextlib.suppress(_OverError):
            await loop.run()

    asyncio.run(run())
    during = [e for t, e in xte if STUCK_AT_S - 5.0 <= t <= STUCK_AT_S + STUCK_FOR_S + 15.0]
    before = [e for t, e in xte if 25.0 <= t < STUCK_AT_S]
    assert before
    assert during
    # The setpoint never steps sideways: it moves by less than 0.3 m a tick all along.
    t0 = start[0]
    side = [e for t, e in vehicle.sent if 20.0 <= t - t0 <= STUCK_AT_S + STUCK_FOR_S + 15.0]
    jumps = [abs(b - a) for a, b in itertools.pairwise(side)]
    assert max(jumps) < 0.3, max(jumps)
    assert max(during) <= 1.5, (max(before), max(during))
    assert math.isfinite(max(during))
    assert mission.state.value == "done" or mission.finished
    assert modes <= {"OFFBOARD", "HOLD"}  # OFFBOARD all along; HOLD only at the end
    assert said
    assert "water speed from sim" in said[-1]
