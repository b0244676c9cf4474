"""Plan files: `.plan` and mission JSON read back by the daemon's own parser; GeoJSON valid."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import Polygon, shape
from shapely.geometry.base import BaseGeometry
from shapely.ops import unary_union

from companiond.config import ControlConfig
from companiond.control.mission import Mission
from companiond.coverage.export import boat_lat_lon, write_plan
from companiond.coverage.geometry import CoverageError
from companiond.coverage.plan import CoveragePlan, plan_lake
from companiond.coverage.river import plan_river
from companiond.fence import Fence, Zone
from companiond.messages import MissionStart, parse_command, plan_waypoints, resolve_mission
from companiond.plans import read_plan
from tests.coverage.shapes import islands, meander, to_lon_lat


@pytest.fixture(scope="module")
def plan() -> CoveragePlan:
    return plan_lake(to_lon_lat(islands()), spacing=10.0, margin=3.0, turn_radius=4.0)


@pytest.fixture(scope="module")
def plan3() -> CoveragePlan:
    return plan_lake(to_lon_lat(islands()), spacing=10.0, margin=3.0, boats=3)


def _start(mission: dict[str, object]) -> MissionStart:
    cmd = parse_command(
        json.dumps({"id": "t", "command": "mission.start", "mission": mission}).encode()
    )
    assert isinstance(cmd, MissionStart)
    return cmd


def test_a_plan_file_parses_back_to_the_same_waypoints_and_mission_start_takes_it(
    plan: CoveragePlan, tmp_path: Path
) -> None:
    (path,) = write_plan(plan, tmp_path / "pond.plan")
    doc = json.loads(path.read_text())
    assert doc["fileType"] == "Plan"
    assert doc["mission"]["vehicleType"] == 11  # MAV_TYPE_SURFACE_BOAT
    assert doc["mission"]["firmwareType"] == 12  # PX4
    assert all(item["type"] == "SimpleItem" for item in doc["mission"]["items"])
    waypoints, notes = plan_waypoints(doc)
    expected = boat_lat_lon(plan, 0)
    np.testing.assert_allclose(waypoints, expected, rtol=0, atol=1e-12)
    # DO_CHANGE_SPEED is skipped with a note, or applied; the water's fence is noted.
    assert all("178" in n or "DO_CHANGE_SPEED" in n or "geofence" in n for n in notes)
    request = resolve_mission(_start({"plan": doc}).mission, ControlConfig())
    assert request.waypoints == waypoints
    # The daemon builds legs from them (every leg longer than its 0.5 m minimum).
    mission = Mission.from_waypoints(
        request.waypoints, speed_m_s=request.speed_m_s, max_waypoints=len(waypoints)
    )
    assert len(mission.legs) == len(waypoints) - 1


def test_mission_json_is_the_daemons_waypoint_mission(plan: CoveragePlan, tmp_path: Path) -> None:
    (path,) = write_plan(plan, tmp_path / "pond.json")
    doc = json.loads(path.read_text())
    request = resolve_mission(_start(doc).mission, ControlConfig())
    np.testing.assert_allclose(request.waypoints, boat_lat_lon(plan, 0), rtol=0, atol=1e-12)
    assert request.speed_m_s == plan.speed_m_s


def test_geojson_has_one_valid_linestring_per_boat(plan3: CoveragePlan, tmp_path: Path) -> None:
    (path,) = write_plan(plan3, tmp_path / "pond.geojson")
    doc = json.loads(path.read_text())
    assert doc["type"] == "FeatureCollection"
    assert [f["properties"]["boat"] for f in doc["features"]] == [1, 2, 3]
    for f in doc["features"]:
        line = shape(f["geometry"])
        assert line.geom_type == "LineString"
        assert line.is_valid
        lon, lat = line.coords[0]
        assert -82 < lon < -81
        assert 34 < lat < 34.1


@pytest.mark.parametrize("suffix", [".plan", ".json"])
def test_several_boats_write_one_file_each(
    plan3: CoveragePlan, tmp_path: Path, suffix: str
) -> None:
    paths = write_plan(plan3, tmp_path / f"pond{suffix}")
    assert [p.name for p in paths] == [f"pond-{k}{suffix}" for k in (1, 2, 3)]
    for k, p in enumerate(paths):
        doc = json.loads(p.read_text())
        mission = {"plan": doc} if suffix == ".plan" else doc
        request = resolve_mission(_start(mission).mission, ControlConfig())
        np.testing.assert_allclose(request.waypoints, boat_lat_lon(plan3, k), rtol=0, atol=1e-12)


def test_an_unknown_extension_or_an_unwritable_place_is_an_error(
    plan: CoveragePlan, tmp_path: Path
) -> None:
    with pytest.raises(CoverageError, match="extension"):
        write_plan(plan, tmp_path / "pond.kml")
    with pytest.raises(CoverageError, match="cannot write"):
        write_plan(plan, tmp_path / "missing" / "pond.plan")


def _zones_local(zones: list[Zone], plan: CoveragePlan) -> tuple[BaseGeometry, list[Zone]]:
    """The plan's fence (its inclusions less its exclusions) in the plan's local metres."""
    inc = [z for z in zones if z.inclusion]
    exc = [z for z in zones if not z.inclusion]

    def local(z: Zone) -> Polygon:
        return Polygon([plan.frame.point_to_local(lat, lon) for lat, lon in z.polygon])

    region = unary_union([local(z) for z in inc]).difference(unary_union([local(z) for z in exc]))
    return region, inc


def test_a_plan_file_carries_the_water_as_its_geofence_and_reads_back_the_same_zones(
    plan: CoveragePlan, tmp_path: Path
) -> None:
    (path,) = write_plan(plan, tmp_path / "pond.plan")
    doc = json.loads(path.read_text())
    fence = doc["geoFence"]
    assert fence["version"] == 2
    assert fence["circles"] == []
    # QGroundControl's polygon items: the shore an inclusion, each of the two islands not.
    assert [p["inclusion"] for p in fence["polygons"]] == [True, False, False]
    assert all(p["version"] == 1 and len(p["polygon"]) >= 3 for p in fence["polygons"])
    route = read_plan(doc)
    assert [z.inclusion for z in route.zones] == [True, False, False]
    # The same vertices as written, and together the water the plan was made on.
    for z, item in zip(route.zones, fence["polygons"], strict=True):
        assert [list(v) for v in z.polygon] == item["polygon"]
    region, _ = _zones_local(route.zones, plan)
    assert region.symmetric_difference(plan.water).area < 1e-3
    assert any("geofence" in n for n in route.notes)


def test_a_planned_survey_lies_inside_its_own_fence(tmp_path: Path) -> None:
    # No margin: the headland loop runs at the shore itself, the tightest case for the fence.
    for margin, radius in ((0.0, 0.0), (3.0, 4.0)):
        p = plan_lake(to_lon_lat(islands()), spacing=10.0, margin=margin, turn_radius=radius)
        (path,) = write_plan(p, tmp_path / f"m{margin:g}.plan")
        doc = json.loads(path.read_text())
        route = read_plan(doc)
        fence = Fence.with_zones(None, route.zones)
        assert fence is not None
        wps = route.waypoints
        outside = [i for i in range(len(wps) - 1) if not fence.covers_segment(wps[i], wps[i + 1])]
        assert outside == [], f"margin {margin}: legs {outside[:5]} leave the plan's own fence"


def test_the_fence_is_the_daemons_mission_fence_and_a_leg_outside_it_is_refused(
    plan: CoveragePlan, tmp_path: Path
) -> None:
    (path,) = write_plan(plan, tmp_path / "pond.plan")
    doc = json.loads(path.read_text())
    route = read_plan(doc)
    fence = Fence.with_zones(None, route.zones)
    assert fence is not None
    # A leg across an island is outside the water; the plan's first leg is not.
    island = Polygon(plan.water.interiors[0]).centroid
    a = plan.frame.to_lat_lon([(island.x - 40.0, island.y), (island.x + 40.0, island.y)])
    assert not fence.covers_segment(a[0], a[1])
    assert fence.covers_segment(route.waypoints[0], route.waypoints[1])


def test_a_river_plan_carries_its_water_as_the_fence(tmp_path: Path) -> None:
    poly, line = meander()
    p = plan_river(to_lon_lat(poly), to_lon_lat(line), pattern="T", spacing=6.0, margin=1.0)
    (path,) = write_plan(p, tmp_path / "river.plan")
    route = read_plan(json.loads(path.read_text()))
    assert [z.inclusion for z in route.zones] == [True]
    region, _ = _zones_local(route.zones, p)
    assert region.symmetric_difference(p.water).area < 1e-3
    fence = Fence.with_zones(None, route.zones)
    assert fence is not None
    wps = route.waypoints
    assert all(fence.covers_segment(wps[i], wps[i + 1]) for i in range(len(wps) - 1))
