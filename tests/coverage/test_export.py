"""Plan files: `.plan` and mission JSON read back by the daemon's own parser; GeoJSON valid."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import shape

from companiond.config import ControlConfig
from companiond.control.mission import Mission
from companiond.coverage.export import boat_lat_lon, write_plan
from companiond.coverage.geometry import CoverageError
from companiond.coverage.plan import CoveragePlan, plan_lake
from companiond.messages import MissionStart, parse_command, plan_waypoints, resolve_mission
from tests.coverage.shapes import islands, to_lon_lat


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
    # DO_CHANGE_SPEED is skipped with a note, or applied; nothing else is noted.
    assert all("178" in n or "DO_CHANGE_SPEED" in n for n in notes)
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
