"""The in-process hull (`companiond.analysis.hullflight`) the benches and hull tests fly."""

from __future__ import annotations

import asyncio
import dataclasses
import math

import pytest

from companiond.analysis.hullflight import DT, HullRig, HullVehicle, Readings
from companiond.config import FailsafeConfig
from companiond.control.mission import Mission
from companiond.sensors.readings import Reading, WaterSpeed
from companiond.sim.autopilot import Mode
from companiond.sim.runner import SimOptions, build_world
from companiond.sim.world import World


def _world() -> World:
    world = build_world(SimOptions(seed=2, heading_deg=0.0, gusts=False))
    world.advance(DT)
    world.autopilot.arm(True)
    return world


def test_the_vehicle_refuses_what_the_real_vehicle_refuses_and_records_each_carrot() -> None:
    world = _world()
    v = HullVehicle(world)

    async def go() -> None:
        lat, lon = world.origin.to_geodetic(10.0, 5.0)
        with pytest.raises(ValueError, match="PX4's rover ignores it"):
            await v.send_setpoint(lat, lon, 2.0)
        with pytest.raises(ValueError, match="not finite"):
            await v.send_velocity(math.nan, 0.0, toward=(lat, lon))
        await v.send_setpoint(lat, lon)
        await v.send_velocity(1.0, 0.0, toward=(lat, lon))

    asyncio.run(go())
    assert (v.positions, v.velocities) == (1, 1)
    assert [(round(n, 6), round(e, 6)) for _, n, e in v.sent] == [(10.0, 5.0)] * 2
    assert world.autopilot.speed_ignored == 0  # nothing PX4 would ignore reached it


def test_hold_shows_at_once_and_needs_no_await() -> None:
    world = _world()
    v = HullVehicle(world)

    async def go() -> bool:
        await v.send_velocity(0.0, 0.0, toward=world.origin.to_geodetic(5.0, 0.0))
        world.autopilot.set_mode(Mode.OFFBOARD, world.t)
        held = v.hold_soon()
        return isinstance(held, asyncio.Future) and held.done()

    assert asyncio.run(go())
    snap = v.snapshot()
    assert snap.flight_mode == "HOLD"
    assert snap.gnss_fix_type == 3
    assert snap.position_ok


def test_readings_are_parsed_altered_and_handed_to_every_listener() -> None:
    world = _world()
    got: list[Reading] = []

    class Stuck(Readings):
        def alter(self, reading: Reading) -> Reading:
            if isinstance(reading, WaterSpeed):
                return dataclasses.replace(reading, longitudinal_m_s=0.0)
            return reading

    inst = Stuck(world=world, seed=2)
    inst.listeners = [got.append]
    for _ in range(int(3.0 / DT)):
        world.advance(DT)
        inst.tick(world)
    water = [r for r in got if isinstance(r, WaterSpeed)]
    assert water
    assert all(r.longitudinal_m_s == 0.0 for r in water)
    assert len({type(r) for r in got}) > 1  # wind and depth too, parsed by the daemon's parser


def test_the_rig_flies_the_real_loop_on_the_world_clock_until_it_is_over() -> None:
    world = _world()
    rig = HullRig(world, Readings(world=world, seed=2))
    wps = [world.origin.to_geodetic(n, 0.0) for n in (0.0, 40.0)]
    mission = Mission.from_waypoints(wps, speed_m_s=2.0, max_waypoints=5)
    rig.over = lambda: mission.finished or world.t > 120.0
    ticks: list[float] = []
    rig.on_tick.append(lambda: ticks.append(world.t))
    loop = rig.control_loop(mode="off", failsafe=FailsafeConfig(station_keep_s=0.0))

    async def go() -> None:
        rig.settle(1.0)
        await rig.engage(loop, mission, "t")
        assert world.autopilot.mode is Mode.OFFBOARD
        await rig.fly(loop)

    asyncio.run(go())
    assert mission.finished
    assert world.t < 60.0  # 40 m at 2 m/s, in sim time
    assert ticks[1] - ticks[0] == pytest.approx(0.1)  # the loop's 10 Hz, on the world's clock
    assert rig.vehicle.velocities > 100
    assert rig.vehicle.positions == 0
    assert world.state.n > 35.0
