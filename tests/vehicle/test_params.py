"""PX4 parameters end to end: the real MAVSDK Param plugin against the simulated autopilot."""

from __future__ import annotations

import math

import pytest
from mavsdk.asyncio.plugins.param import ParamAsync

from companiond.config import AutopilotConfig
from companiond.control.tuning import PX4_PARAMS, resolve_tuning
from companiond.vehicle import Vehicle
from tests.support.sim import sim_process
from tests.vehicle.conftest import vehicle_config


async def test_the_sims_tuning_reads_sets_and_lists_through_mavsdk() -> None:
    async with sim_process() as sim, Vehicle(vehicle_config(sim)) as v:
        reading = await v.read_params(PX4_PARAMS, timeout_s=5.0)
        assert reading.errors == {}
        # The sim's AutopilotParams under PX4's names and units (yaw rate in deg/s).
        assert reading.values["RO_DECEL_LIM"] == pytest.approx(0.4)
        assert reading.values["RO_YAW_RATE_LIM"] == pytest.approx(math.degrees(0.5), rel=1e-6)
        assert reading.values["NAV_ACC_RAD"] == pytest.approx(2.0)
        assert reading.values["PP_LOOKAHD_MAX"] == pytest.approx(10.0)
        plugin = ParamAsync(v._system)
        await plugin.set_param_float("RO_DECEL_LIM", 0.8)
        assert (await v.read_params(["RO_DECEL_LIM"])).values["RO_DECEL_LIM"] == pytest.approx(0.8)
        listed = {p.name: p.value for p in (await plugin.get_all_params()).float_params}
        assert listed["RO_DECEL_LIM"] == pytest.approx(0.8)
        assert set(PX4_PARAMS) <= set(listed)
        # What guidance makes of it: the vehicle's deceleration, the mismatch reported.
        t = resolve_tuning(AutopilotConfig(), 3.0, (await v.read_params(PX4_PARAMS)).values)
        assert t.decel_m_s2 == pytest.approx(0.8)
        assert any("RO_DECEL_LIM" in m for m in t.mismatches)
        assert t.turn_radius_m == pytest.approx(6.0, abs=0.01)


async def test_a_silent_vehicle_leaves_the_config() -> None:
    async with sim_process() as sim, Vehicle(vehicle_config(sim)) as v:
        # Nothing reaches the autopilot (its uplink is cut): every read goes unanswered.
        await sim.set_link_directions(downlink=True, uplink=False)
        reading = await v.read_params(PX4_PARAMS, timeout_s=4.0)
        await sim.set_link_directions(downlink=True, uplink=True)
    assert reading.values == {}
    assert set(reading.errors) == set(PX4_PARAMS)
    assert all("did not answer" in e for e in reading.errors.values())
    t = resolve_tuning(AutopilotConfig(), 3.0, reading.values, reading.errors)
    assert t.decel_m_s2 == AutopilotConfig().decel_m_s2
    assert t.sources["decel_m_s2"].startswith("config (RO_DECEL_LIM: ")
    assert t.mismatches == ()


async def test_an_unknown_name_is_not_answered() -> None:
    async with sim_process() as sim, Vehicle(vehicle_config(sim)) as v:
        reading = await v.read_params(["RO_DECEL_LIM", "NO_SUCH_PARAM"], timeout_s=6.0)
    assert reading.values == {"RO_DECEL_LIM": pytest.approx(0.4)}
    assert "did not answer" in reading.errors["NO_SUCH_PARAM"]
