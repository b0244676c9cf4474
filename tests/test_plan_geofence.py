"""A QGroundControl plan's geofence (inclusion and exclusion polygons and circles) and rally
points: read, applied with mission.geofence, the route checked leg by leg, setpoints kept
out of every exclusion (issue 28, point 9)."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path
from typing import Any

import pytest
from shapely.geometry import Point

from companiond.config import ControlConfig, FailsafeConfig
from companiond.control.loop import ControlLoop
from companiond.control.mission import Mission
from companiond.fence import Fence, FenceError, Zone
from companiond.geo import Origin
from companiond.messages import PlanMission, resolve_mission
from companiond.plans import PlanError, read_plan
from tests.flight.fakes import ORIGIN, FakeTime, FakeVehicle, running, ticks

PLAN = Path(__file__).resolve().parent / "data" / "plans" / "px4-rover-mission.plan"


def _plan(**fence: Any) -> dict[str, Any]:
    plan: dict[str, Any] = json.loads(PLAN.read_text(encoding="utf-8"))
    plan["geoFence"] = {"circles": [], "polygons": [], "version": 2, **fence}
    return plan


def _square(o: Origin, n0: float, e0: float, half: float) -> list[list[float]]:
    return [
        list(o.to_geodetic(n0 + dn, e0 + de))
        for dn, de in ((-half, -half), (-half, half), (half, half), (half, -half))
    ]


def test_the_plans_zones_and_rally_points_are_read_and_reported() -> None:
    # Fails on e5a0e61: the plan's geofence and rally points were dropped without a note.
    plan = _plan(
        polygons=[{"inclusion": True, "polygon": [[47.40, 8.54], [47.40, 8.56], [47.39, 8.55]]}],
        circles=[{"inclusion": False, "circle": {"center": [47.3965, 8.5470], "radius": 25}}],
    )
    plan["rallyPoints"] = {"points": [[47.3970, 8.5480, 0.0]], "version": 2}
    route = read_plan(plan)
    assert [z.describe() for z in route.zones] == [
        "inclusion polygon of 3 vertices",
        "exclusion circle of 25 m",
    ]
    assert route.rally_points == [(47.3970, 8.5480)]
    assert any("geofence is applied" in n for n in route.notes)
    assert any("1 rally point(s) kept" in n for n in route.notes)
    req = resolve_mission(PlanMission(plan=plan), ControlConfig())
    assert len(req.zones) == 2
    assert req.rally_points == [(47.3970, 8.5480)]


@pytest.mark.parametrize(
    ("fence", "says"),
    [
        ({"polygons": [{"inclusion": True, "polygon": [[47.4, 8.5], [47.4, 8.6]]}]}, "2 vertices"),
        ({"polygons": [{"polygon": [[47.4, 8.5], [95.0, 8.6], [47.3, 8.6]]}]}, "vertex 1"),
        ({"circles": [{"circle": {"center": [47.4, 8.5], "radius": -3}}]}, "radius"),
        ({"circles": [{"inclusion": False}]}, "circle 0"),
    ],
)
def test_a_damaged_plan_fence_is_refused_saying_where(fence: dict[str, Any], says: str) -> None:
    with pytest.raises(PlanError, match=says):
        read_plan(_plan(**fence))


def test_a_leg_through_an_exclusion_is_named_and_setpoints_stay_out_of_it() -> None:
    o = ORIGIN
    base = Fence(_square(o, 0.0, 0.0, 400.0))  # type: ignore[arg-type]
    pond = Zone(False, center=o.to_geodetic(100.0, 0.0), radius_m=20.0)  # on the line
    fence = Fence.with_zones(base, [pond])
    assert fence is not None
    assert not fence.contains(*o.to_geodetic(100.0, 0.0))
    assert fence.contains(*o.to_geodetic(100.0, 30.0))
    assert not fence.covers_segment(o.to_geodetic(0.0, 0.0), o.to_geodetic(200.0, 0.0))
    assert fence.covers_segment(o.to_geodetic(0.0, 30.0), o.to_geodetic(200.0, 30.0))
    clip = fence.clip(*o.to_geodetic(105.0, 3.0), margin_m=2.0)
    assert clip.clipped
    assert fence.depth_m(clip.lat, clip.lon) >= 2.0 - 1e-6
    # Inclusions: inside at least one, and within the config's fence.
    inc = Zone(True, polygon=tuple(map(tuple, _square(o, 0.0, 0.0, 50.0))))  # type: ignore[arg-type]
    small = Fence.with_zones(base, [inc])
    assert small is not None
    assert small.contains(*o.to_geodetic(10.0, 10.0))
    assert not small.contains(*o.to_geodetic(80.0, 0.0))
    # Zones alone (no mission.geofence): the exclusions still hold.
    alone = Fence.with_zones(None, [pond])
    assert alone is not None
    assert not alone.contains(*o.to_geodetic(100.0, 0.0))
    assert alone.contains(*o.to_geodetic(5000.0, 0.0))
    with pytest.raises(FenceError, match="no water"):
        Fence.with_zones(base, [Zone(False, center=o.to_geodetic(0.0, 0.0), radius_m=5000.0)])


async def test_the_loop_never_puts_a_setpoint_inside_an_exclusion() -> None:
    ft = FakeTime()
    veh = FakeVehicle(ft)
    o = ORIGIN
    # A line passing 12 m beside a 10 m exclusion; the carrot cuts towards it at the end.
    pond = Zone(False, center=o.to_geodetic(60.0, 12.0), radius_m=10.0)
    fence = Fence.with_zones(None, [pond])
    loop = ControlLoop(
        veh,
        rate_hz=10.0,
        mode="off",
        failsafe=FailsafeConfig(fence_margin_m=2.0),
        fence=fence,
        clock=ft.clock,
        sleep=ft.sleep,
    )
    wps = [o.to_geodetic(n, e) for n, e in ((0, 0), (60, 0), (60, 40))]
    m = Mission.from_waypoints(wps, speed_m_s=3.0, max_waypoints=10, origin=o)
    m.start()
    async with running(loop):
        loop.attach(m, "m")
        await ticks(loop, 200)
    assert veh.sent
    assert fence is not None
    for lat, lon, _ in veh.sent:
        assert fence.depth_m(lat, lon) >= 2.0 - 1e-6


def test_copy_of_the_real_plan_is_unchanged_without_a_fence() -> None:
    plan = json.loads(PLAN.read_text(encoding="utf-8"))
    route = read_plan(copy.deepcopy(plan))
    assert route.zones == []
    assert route.rally_points == []


def test_a_start_names_the_leg_that_crosses_an_exclusion(tmp_path: Path) -> None:
    from companiond.boat.commands import Commands
    from companiond.boat.missionstate import MissionStore
    from companiond.config import Settings
    from companiond.control.mission import MissionError

    o = ORIGIN
    ft = FakeTime()
    veh = FakeVehicle(ft)
    loop = ControlLoop(veh, clock=ft.clock, sleep=ft.sleep)
    cmds = Commands(
        Settings(),
        vehicle=veh,  # type: ignore[arg-type]
        loop=loop,
        store=MissionStore(tmp_path / "s.json"),
        recorder=None,
        fence=None,
        relay=lambda _k, _t: None,
        started=lambda: True,
    )
    wps = [o.to_geodetic(n, e) for n, e in ((0, 0), (60, 0), (60, 40))]
    m = Mission.from_waypoints(wps, speed_m_s=3.0, max_waypoints=10, origin=o)
    pond = Zone(False, center=o.to_geodetic(60.0, 20.0), radius_m=5.0)
    with pytest.raises(MissionError, match=r"leg 1 \(waypoint 1 to 2\) leaves the plan's geofence"):
        cmds._mission_fence(m, [pond])
    fence = cmds._mission_fence(m, [Zone(False, center=o.to_geodetic(30.0, 30.0), radius_m=5.0)])
    assert fence is not None
    assert not fence.contains(*o.to_geodetic(30.0, 30.0))


async def test_a_failed_upload_of_the_plans_fence_is_tried_again_at_the_next_start(
    tmp_path: Path,
) -> None:
    from companiond.boat.commands import Commands
    from companiond.boat.missionstate import MissionStore
    from companiond.config import Settings
    from companiond.vehicle import VehicleError

    ft = FakeTime()
    veh = FakeVehicle(ft)
    uploads: list[tuple[Any, Any]] = []

    async def upload(vertices: Any, zones: Any) -> None:  # the fake vehicle: a mock of PX4
        uploads.append((tuple(vertices), tuple(zones)))
        if len(uploads) == 1:
            raise VehicleError("cannot upload the geofence: the autopilot link is down")

    veh.upload_geofence = upload  # type: ignore[attr-defined]
    cmds = Commands(
        Settings(),
        vehicle=veh,  # type: ignore[arg-type]
        loop=ControlLoop(veh, clock=ft.clock, sleep=ft.sleep),
        store=MissionStore(tmp_path / "s.json"),
        recorder=None,
        fence=None,
        relay=lambda _k, _t: None,
        started=lambda: True,
    )
    zones = (Zone(False, center=ORIGIN.to_geodetic(30.0, 30.0), radius_m=5.0),)
    for _ in range(3):  # refused, then given; the third start has the same zones: no upload
        cmds._give_px4_the_fence(zones)
        assert cmds._px4_fence is not None
        await cmds._px4_fence
    assert uploads == [((), zones), ((), zones)]
    cmds._give_px4_the_fence(())  # no zones: the config's fence alone (none: cleared)
    assert cmds._px4_fence is not None
    await cmds._px4_fence
    assert uploads[-1] == ((), ())


def test_the_fence_region_in_a_missions_frame_keeps_its_island_and_its_shape() -> None:
    # The re-fly plans in the mission's frame, not the fence's: same region, moved origin.
    o = Origin(47.397, 8.545)
    base = Fence(_square(o, 0.0, 0.0, 100.0))  # type: ignore[arg-type]
    island = Zone(False, center=o.to_geodetic(30.0, -20.0), radius_m=10.0)
    fence = Fence.with_zones(base, [island])
    assert fence is not None
    mission_origin = Origin(*o.to_geodetic(-80.0, 60.0))
    region = fence.region_en(mission_origin)
    assert region.area == pytest.approx(200.0 * 200.0 - math.pi * 100.0, rel=0.002)
    for n, e, inside in ((0.0, 0.0, True), (30.0, -20.0, False), (95.0, 95.0, True)):
        mn, me = mission_origin.to_ned(*o.to_geodetic(n, e))
        assert region.contains(Point(me, mn)) is inside, (n, e)
    bn, be = mission_origin.to_ned(*o.to_geodetic(105.0, 0.0))  # 5 m outside the square
    assert not region.contains(Point(be, bn))
