"""The autopilot's tuning read from the vehicle by `Flight`, and a mismatch reported."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import pytest

from companiond.boat.flight import Flight
from companiond.config import load_settings
from tests.support.sim import sim_process


async def test_flight_flies_the_vehicles_tuning_and_reports_the_mismatch(tmp_path: Path) -> None:
    async with sim_process() as sim:
        settings = load_settings(
            None,
            vehicle={"connection": sim.mavsdk_url, "connect_timeout_s": 15.0},
            recorder={"dir": str(tmp_path)},
            mqtt={"enabled": False},
            # The sim's autopilot plans 0.4 m/s² and turns at 0.5 rad/s (28.6°/s).
            autopilot={"decel_m_s2": 0.8, "yaw_rate_max_deg_s": 28.6},
        )
        events: list[tuple[str, str]] = []
        flight = Flight(settings)
        flight.on_event(lambda kind, text: events.append((kind, text)))
        # Before the vehicle answers: the config's.
        assert flight.loop.guidance.autopilot_decel_m_s2 == 0.8
        async with flight:
            deadline = time.monotonic() + 10.0
            while flight.tuning.sources["decel_m_s2"] != "vehicle RO_DECEL_LIM":
                assert time.monotonic() < deadline, flight.tuning
                await asyncio.sleep(0.1)
            snap = flight.snapshot()
    assert flight.loop.guidance.autopilot_decel_m_s2 == pytest.approx(0.4)
    assert flight.loop.turn_radius_m == pytest.approx(6.0, abs=0.01)
    # The corners' yaw rate is the vehicle's too (RO_YAW_RATE_LIM), not cruise over radius.
    assert flight.loop.steer.yaw_rate_max_rad_s == pytest.approx(flight.tuning.yaw_rate_rad_s)
    assert flight.loop.steer.yaw_rate_max_rad_s == pytest.approx(0.5, abs=0.01)
    tuning = snap.as_dict()["autopilot_tuning"]
    assert tuning["vehicle"]["RO_DECEL_LIM"] == pytest.approx(0.4)
    assert tuning["mismatches"] == [
        "RO_DECEL_LIM is 0.4 m/s² on the vehicle, 0.8 m/s² in the config: flying the vehicle's"
    ]
    assert ("tuning", tuning["mismatches"][0]) in events
    # The adaptation is on by default and says so in the telemetry's effect model.
    assert snap.effect_model["adaptive"]["enabled"] is True
    assert snap.effect_model["name"] == "default"
