"""A water-speed wheel stuck at zero mid-leg, on the in-process simulated boat (issue 28,
point 8): the real ControlLoop, the daemon's NMEA parser and force estimator, the sim's
instruments and autopilot on one clock (`companiond.analysis.hullflight`, as bench/hull.py
flies them), no MAVLink."""

from __future__ import annotations

import asyncio
import dataclasses
import itertools
import math

from companiond.analysis.hullflight import DT, HullRig, Readings
from companiond.config import FailsafeConfig
from companiond.control.effect import DefaultEffectModel
from companiond.control.forces import ForceEstimator, ForceParams
from companiond.control.mission import Mission
from companiond.control.reactive import ReactiveCorrector
from companiond.sensors.readings import Reading, WaterSpeed
from companiond.sim.runner import SimOptions, build_world

SPEED_M_S = 3.0
LEG_M = 360.0
STUCK_AT_S, STUCK_FOR_S = 50.0, 20.0  # mid-leg


class _Readings(Readings):
    stuck: bool = False  # the wheel is fouled: VBW/VHW read zero

    def alter(self, reading: Reading) -> Reading:
        if self.stuck and isinstance(reading, WaterSpeed):
            trans = None if reading.transverse_m_s is None else 0.0
            return dataclasses.replace(reading, longitudinal_m_s=0.0, transverse_m_s=trans)
        return reading


def test_a_wheel_stuck_at_zero_for_20_s_keeps_the_boat_on_the_line() -> None:
    # Fails on e5a0e61: the stuck wheel's zero was taken as a 3 m/s current (or, once
    # refused, the fallback to the plain waypoint stepped the setpoint), 3.3 m off the line.
    world = build_world(
        SimOptions(seed=5, heading_deg=0.0, current_m_s=0.5, current_to_deg=90.0, gusts=False)
    )
    world.advance(DT)
    ap = world.autopilot
    ap.arm(True)
    instruments = _Readings(world=world, seed=5)
    wps = [world.origin.to_geodetic(n, 0.0) for n in (0.0, LEG_M)]
    mission = Mission.from_waypoints(wps, speed_m_s=SPEED_M_S, max_waypoints=10)
    rig = HullRig(world, instruments, over=lambda: mission.finished or world.t > 400.0)
    vehicle = rig.vehicle
    corrector = ReactiveCorrector(
        ForceEstimator(ForceParams()),
        DefaultEffectModel(),
        vehicle_state=vehicle.snapshot,
        clock=lambda: world.t,
    )
    instruments.corrector = corrector
    xte: list[tuple[float, float]] = []  # (t since start, |east| off the line)
    modes: set[str] = set()
    said: list[str] = []
    start: list[float] = []

    def tick() -> None:
        if start:
            t = world.t - start[0]
            stuck = STUCK_AT_S <= t < STUCK_AT_S + STUCK_FOR_S
            instruments.stuck = stuck
            xte.append((t, abs(world.state.e)))
            modes.add(ap.mode.name)
            st = loop.status(stats=False)
            if stuck and st.fallback_reason:
                said.append(st.fallback_reason)

    rig.on_tick.append(tick)
    loop = rig.control_loop(
        mode="reactive", reactive=corrector, failsafe=FailsafeConfig(station_keep_s=0.0)
    )

    async def run() -> None:
        rig.settle(6.0)
        await rig.engage(loop, mission, "stuck")
        start.append(world.t)
        await rig.fly(loop)

    asyncio.run(run())
    during = [e for t, e in xte if STUCK_AT_S - 5.0 <= t <= STUCK_AT_S + STUCK_FOR_S + 15.0]
    before = [e for t, e in xte if 25.0 <= t < STUCK_AT_S]
    assert before
    assert during
    # The setpoint never steps sideways: it moves by less than 0.3 m a tick all along.
    t0 = start[0]
    side = [e for t, _, e in vehicle.sent if 20.0 <= t - t0 <= STUCK_AT_S + STUCK_FOR_S + 15.0]
    jumps = [abs(b - a) for a, b in itertools.pairwise(side)]
    assert max(jumps) < 0.3, max(jumps)
    assert max(during) <= 1.5, (max(before), max(during))
    assert math.isfinite(max(during))
    assert mission.state.value == "done" or mission.finished
    assert modes <= {"OFFBOARD", "HOLD"}  # OFFBOARD all along; HOLD only at the end
    assert said
    assert "water speed from sim" in said[-1]
