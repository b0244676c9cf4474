"""Missions checked for sense before arming: limits from the configuration, with codes."""

from __future__ import annotations

import pytest

from companiond.boat.flight import Flight
from companiond.config import Settings
from companiond.control.mission import MissionError
from companiond.geo import Origin
from companiond.state import VehicleState

ORIGIN = Origin(47.0, 8.0)


def _flight(**mission: float) -> Flight:
    return Flight(Settings.model_validate({"mission": mission}))


def _boat(n: float, e: float) -> VehicleState:
    lat, lon = ORIGIN.to_geodetic(n, e)
    return VehicleState(t=0.0, lat=lat, lon=lon, v_north_m_s=0.0, v_east_m_s=0.0,
                        heading_rad=0.0, flight_mode="HOLD", armed=False)  # fmt: skip


def _square(flight: Flight, size: float) -> list[tuple[float, float]]:
    return [ORIGIN.to_geodetic(n, e) for n, e in ((0, 0), (size, 0), (size, size))]


def test_a_start_far_from_the_boat_is_refused_before_arming() -> None:
    flight = _flight(max_start_distance_m=500.0)
    mission = flight.build_mission(_square(flight, 100.0))
    flight.commands.check_run_in(_boat(-300.0, 0.0), mission)  # 300 m: fine
    with pytest.raises(MissionError) as info:
        flight.commands.check_run_in(_boat(-20_000.0, 0.0), mission)
    assert info.value.code == "start_too_far"
    assert "20.000 km" in info.value.message
    assert "mission.max_start_distance_m" in info.value.message


def test_the_configured_leg_and_total_limits_reach_the_mission() -> None:
    flight = _flight(max_leg_m=150.0, max_total_m=250.0, pass_distance_m=7.0)
    assert flight.build_mission(_square(flight, 100.0)).pass_distance_m == 7.0
    with pytest.raises(MissionError) as info:
        flight.build_mission(_square(flight, 200.0))
    assert info.value.code == "leg_too_long"
    with pytest.raises(MissionError) as info:
        flight.build_mission(_square(flight, 140.0))
    assert info.value.code == "mission_too_long"


@pytest.mark.parametrize("key", ["max_leg_m", "max_total_m", "max_start_distance_m"])
def test_limits_must_be_finite_and_positive(key: str) -> None:
    for bad in (0.0, -1.0, float("inf")):
        with pytest.raises(ValueError, match=key):
            _flight(**{key: bad})
