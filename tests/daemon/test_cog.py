"""Telemetry's `cog_deg`: the GNSS receiver's course where fresh and from a 3D fix (the rule
the sender flies by, `control.sender.course_velocity`), PX4's velocity estimate otherwise."""

from __future__ import annotations

import dataclasses
import math
import time
from types import SimpleNamespace
from typing import cast

import pytest
from mavsdk.plugins.telemetry.telemetry import RawGps

from companiond.boat.daemon import FlightAdapter
from companiond.boat.flight import Flight
from companiond.config import Settings
from companiond.state import VehicleState
from companiond.vehicle.telemetry import GNSS_COURSE_MAX_AGE_S, TelemetryCache
from tests.daemon.test_payloads import _Flight, snapshot

ESTIMATE = (1.5, -0.5)  # PX4's velocity estimate, north/east: 341.6°, wandered off the course


def _cache(fix_type: int, cog_deg: float, vel: float, age_s: float) -> TelemetryCache:
    now = time.monotonic()
    cache = TelemetryCache()
    cache.on_position(SimpleNamespace(latitude_deg=34.0, longitude_deg=-81.0), now)
    cache.on_velocity(SimpleNamespace(north_m_s=ESTIMATE[0], east_m_s=ESTIMATE[1]), now)
    cache.on_gps_info(SimpleNamespace(fix_type=fix_type, num_satellites=12), now)
    cache.on_raw_gps(
        RawGps(velocity_m_s=vel, cog_deg=cog_deg, horizontal_uncertainty_m=0.8), now - age_s
    )
    return cache


def _telemetry_cog(vehicle: VehicleState) -> float | None:
    adapter = FlightAdapter(Settings())
    adapter.flight = cast(Flight, _Flight(dataclasses.replace(snapshot(), vehicle=vehicle)))
    tel = adapter.telemetry()
    assert tel is not None
    return tel.cog_deg


def _vehicle(cache: TelemetryCache) -> VehicleState:
    v = cache.snapshot(True)
    assert v is not None
    return v


ESTIMATE_DEG = math.degrees(math.atan2(ESTIMATE[1], ESTIMATE[0])) % 360.0


def test_cog_is_the_receivers_course_when_fresh_and_from_a_3d_fix() -> None:
    assert _telemetry_cog(_vehicle(_cache(3, 12.0, 1.6, 0.0))) == pytest.approx(12.0)


@pytest.mark.parametrize(
    ("fix_type", "age_s"),
    [(2, 0.0), (0, 0.0), (3, GNSS_COURSE_MAX_AGE_S + 0.5)],
    ids=["2d-fix", "no-fix", "stale"],
)
def test_cog_is_the_estimate_without_a_fresh_3d_course(fix_type: int, age_s: float) -> None:
    assert _telemetry_cog(_vehicle(_cache(fix_type, 12.0, 1.6, age_s))) == pytest.approx(
        ESTIMATE_DEG
    )


def test_cog_is_the_estimate_when_the_receiver_does_not_know_its_course() -> None:
    # GPS_RAW_INT's UINT16_MAX, as MAVSDK hands it on.
    assert _telemetry_cog(_vehicle(_cache(3, 655.35, 1.6, 0.0))) == pytest.approx(ESTIMATE_DEG)


def test_cog_is_none_when_the_receiver_says_the_boat_is_still() -> None:
    # Its course at a standstill is noise; the estimate's drift is not taken instead.
    assert _telemetry_cog(_vehicle(_cache(3, 12.0, 0.01, 0.0))) is None
