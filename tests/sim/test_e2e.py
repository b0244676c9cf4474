"""End-to-end: the real MAVSDK 4.x native binding flies the sim subprocess over loopback."""

from __future__ import annotations

import asyncio
import math
import time

from mavsdk.asyncio.plugins.mission_raw import MissionItem
from mavsdk.asyncio.plugins.offboard import PositionNedYaw

from companiond import geo
from tests.sim.mav import FlightMode, Session, session
from tests.support.sim import sim_process


async def test_connect_health_arm_offboard_reaches_target_then_hold_on_loss() -> None:
    async with sim_process(seed=1) as sim:
        async with session(sim.mavsdk_url) as s:
            health = await s.wait_healthy()
            assert health.is_global_position_ok
            assert health.is_home_position_ok
            assert health.is_armable
            origin = await s.telemetry.get_gps_global_origin()
            assert math.isclose(origin.latitude_deg, 34.05, abs_tol=1e-6)
            await s.action.arm()
            await s.offboard.set_position_ned(PositionNedYaw(50.0, 0.0, 0.0, 0.0))
            await s.offboard.start()
            await s.wait_mode(FlightMode.OFFBOARD, 3.0)
            await s.wait_near((50.0, 0.0), 2.0, 35.0)
            # Settle, then check the true position (not only the noisy estimate).
            await asyncio.sleep(3.0)
            truth = sim.last_truth()
            assert truth is not None
            assert truth["mode"] == "OFFBOARD"
            assert truth["armed"]
            assert math.dist((truth["n"], truth["e"]), (50.0, 0.0)) < 2.0
        # Destroying MAVSDK ends its 20 Hz setpoint stream: COM_OF_LOSS_T must bite.
        stopped = time.time()
        await asyncio.sleep(3.0)
        after = [r for r in sim.truth() if r["t"] > stopped]
        hold = next(r for r in after if r["mode"] == "HOLD")
        assert hold["t"] - stopped < 1.5, sim.stderr_text()
        assert math.dist((after[-1]["n"], after[-1]["e"]), (50.0, 0.0)) < 2.5


def waypoint_items(points: list[tuple[float, float]], speed: float) -> list[MissionItem]:
    """DO_CHANGE_SPEED then one NAV_WAYPOINT per local (n, e) point, as MissionRaw items."""
    origin = geo.Origin(34.05, -81.21)
    items = [MissionItem(0, 2, 178, 1, 1, 1.0, speed, -1.0, 0.0, 0, 0, 0.0, 0)]
    for seq, (n, e) in enumerate(points, 1):
        lat, lon = origin.to_geodetic(n, e)
        items.append(
            MissionItem(seq, 6, 16, 0, 1, 0.0, 0.0, 0.0, 0.0, round(lat * 1e7), round(lon * 1e7))
        )
    return items


async def fly_mission(s: Session, items: list[MissionItem], timeout_s: float) -> None:
    await s.mission.upload_mission(items)
    downloaded = await s.mission.download_mission()
    assert [it.command for it in downloaded] == [it.command for it in items]
    await s.action.arm()
    await s.mission.start_mission()
    await s.wait_mode(FlightMode.MISSION, 3.0)

    async def done() -> None:
        async for p in s.mission.subscribe_mission_progress():
            if p.total == len(items) and p.current == p.total:
                return

    await asyncio.wait_for(done(), timeout_s)
    waited = 0.0
    while not await s.mission.is_mission_finished():
        assert waited < 3.0, "progress says done but the mission is not finished"
        await asyncio.sleep(0.1)
        waited += 0.1
    print(f"finished after {waited:.1f} s")
    await s.wait_mode(FlightMode.HOLD, 3.0)


async def test_mission_uploads_and_runs_to_completion_then_holds() -> None:
    legs = [(20.0, 0.0), (20.0, 15.0)]
    async with sim_process(seed=4) as sim, session(sim.mavsdk_url) as s:
        await s.wait_healthy()
        await fly_mission(s, waypoint_items(legs, 3.0), 30.0)
        await asyncio.sleep(1.2)  # the truth log flushes once a second
        track = sim.truth()
    last = track[-1]
    assert last["mode"] == "HOLD"
    assert math.dist((last["n"], last["e"]), legs[-1]) < 4.0
    # It went round the corner: close to the first waypoint on the way.
    assert min(math.dist((r["n"], r["e"]), legs[0]) for r in track) < 3.0
    assert max(math.hypot(r["vn"], r["ve"]) for r in track) < 3.4


async def test_cross_current_pushes_the_boat_off_the_line_downstream() -> None:
    end = (50.0, 0.0)
    async with (
        sim_process(seed=5, current=0.5, current_to=90.0, uniform_current=True) as sim,
        session(sim.mavsdk_url) as s,
    ):
        await s.wait_healthy()
        await fly_mission(s, waypoint_items([end], 3.0), 38.0)
        await asyncio.sleep(1.2)
        track = sim.truth()
    legs = [
        geo.cross_track((0.0, 0.0), end, (r["n"], r["e"])) for r in track if r["mode"] == "MISSION"
    ]
    middle = [xte for xte, along in legs if 15.0 < along < 42.0]
    assert len(middle) > 40
    # The current flows east, to the right of a northbound leg: the boat sits right of it.
    assert sum(middle) / len(middle) > 0.2
    assert min(middle) > -0.3
    assert all(abs(r["current_e"] - 0.5) < 1e-6 for r in track)
