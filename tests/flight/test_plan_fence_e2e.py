"""A plan's geofence goes to PX4 too (issue 28, point 9): Flight with the real MAVSDK against
the simulated boat, whose autopilot keeps the fence items it is given (MAVLink mission type 1)
as PX4 does.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

from mavsdk.asyncio.plugins.geofence import FenceType, GeofenceAsync

from companiond.boat.flight import Flight
from companiond.fence import Zone
from tests.flight.test_e2e import SIM_ORIGIN, _until, _wps
from tests.flight.test_failsafe_e2e import _settings
from tests.support.sim import sim_process

LINE = ((0.0, 0.0), (120.0, 0.0))
CONFIG_FENCE = [
    SIM_ORIGIN.to_geodetic(n, e) for n, e in ((-60, -60), (-60, 60), (200, 60), (200, -60))
]
ZONES = [
    Zone(True, polygon=tuple(SIM_ORIGIN.to_geodetic(n, e)
                             for n, e in ((-30, -30), (-30, 30), (160, 30), (160, -30)))),
    Zone(False, center=SIM_ORIGIN.to_geodetic(60.0, 20.0), radius_m=4.0),  # a rock off the line
]  # fmt: skip


async def _items(sim: object, want: int) -> None:
    async def count() -> int:
        return int((await sim.status())["fence"]["items"])  # type: ignore[attr-defined]

    for _ in range(100):
        if await count() == want:
            return
        await asyncio.sleep(0.05)
    raise AssertionError(f"PX4's fence has {await count()} items, not {want}")


async def test_a_plans_zones_are_uploaded_to_px4_with_the_config_fence(tmp_path: Path) -> None:
    async with sim_process(seed=51) as sim:
        settings = _settings(sim, tmp_path / "logs", mission={"geofence": CONFIG_FENCE})
        async with Flight(settings) as flight:
            await _items(sim, 4)  # the config's polygon, at the flight's start
            await flight.start_mission(flight.build_mission(_wps(*LINE)), zones=ZONES)
            await _items(sim, 4 + 4 + 1)
            back = await GeofenceAsync(flight.vehicle._system).download_geofence()
            kinds = sorted((len(p.points), p.fence_type) for p in back.polygons)
            assert kinds == [(4, FenceType.INCLUSION), (4, FenceType.INCLUSION)]
            assert [(c.fence_type, round(c.radius, 3)) for c in back.circles] == [
                (FenceType.EXCLUSION, 4.0)
            ]
            await asyncio.sleep(1.0)
            assert flight.snapshot().status.mission_state == "running"  # the upload held nothing up
            await flight.abort()
            # The next mission without a plan's zones: PX4 has the config's fence alone again.
            await _until(lambda: flight.vehicle.flight_mode == "HOLD", 5, "HOLD")
            await flight.start_mission(flight.build_mission(_wps(*LINE)))
            await _items(sim, 4)
            await flight.abort()


async def test_zones_without_a_config_fence_and_no_upload_when_it_is_off(tmp_path: Path) -> None:
    async with sim_process(seed=52) as sim:
        async with Flight(_settings(sim, tmp_path / "logs")) as flight:
            await flight.start_mission(flight.build_mission(_wps(*LINE)), zones=ZONES)
            await _items(sim, 4 + 1)
            await flight.abort()
            await _until(lambda: flight.vehicle.flight_mode == "HOLD", 5, "HOLD")
            await flight.start_mission(flight.build_mission(_wps(*LINE)))
            await _items(sim, 0)  # cleared: nothing is left to give PX4
            await flight.abort()
        off = _settings(sim, tmp_path / "logs2", failsafe={"upload_fence": False})
        async with Flight(off) as flight:
            await flight.start_mission(flight.build_mission(_wps(*LINE)), zones=ZONES)
            await asyncio.sleep(1.5)
            assert (await sim.status())["fence"]["items"] == 0
            await flight.abort()
