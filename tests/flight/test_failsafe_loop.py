"""The failsafe policy carried out by the control loop, on a fake clock and a fake vehicle.

Each condition is made to happen while a mission flies, and the loop is checked for what it
then commands (or does not): setpoints stop, the mission pauses with the reason, HOLD or RTL
is commanded until it takes, station is kept, and nothing resumes by itself.
"""

from __future__ import annotations

import asyncio
import math
from typing import Literal

import pytest

from companiond.config import FailsafeConfig
from companiond.control.loop import ControlLoop
from companiond.control.mission import Mission, MissionState
from companiond.fence import Fence
from companiond.sensors.readings import Depth, WaterSpeed, Wind
from tests.flight.fakes import MODE_TICKS, ORIGIN, FakeTime, FakeVehicle, running, ticks


class FakeReadings:
    """Instruments with only a sonar, whose depth the test sets."""

    def __init__(self, ft: FakeTime) -> None:
        self.ft = ft
        self.depth: float | None = 10.0

    def latest_wind(self, now: float | None = None) -> Wind | None:
        return None

    def latest_water(
        self, now: float | None = None, sentence: Literal["VBW", "VHW"] | None = None
    ) -> WaterSpeed | None:
        return None

    def latest_depth(self, now: float | None = None) -> Depth | None:
        if self.depth is None:
            return None
        return Depth(self.depth, self.ft.clock(), "fake")


def _mission(*points_ne: tuple[float, float]) -> Mission:
    wps = [ORIGIN.to_geodetic(n, e) for n, e in points_ne]
    m = Mission.from_waypoints(wps, speed_m_s=3.0, max_waypoints=100, origin=ORIGIN)
    m.start()
    return m


def _loop(
    ft: FakeTime,
    veh: FakeVehicle,
    *,
    fence: Fence | None = None,
    readings: FakeReadings | None = None,
    **failsafe: object,
) -> ControlLoop:
    return ControlLoop(
        veh,
        rate_hz=10.0,
        mode="off",
        readings=readings,
        failsafe=FailsafeConfig(**failsafe),
        fence=fence,
        clock=ft.clock,
        sleep=ft.sleep,
    )


def _state(m: Mission) -> MissionState:
    return m.state


def _events(loop: ControlLoop) -> list[tuple[str, str]]:
    out: list[tuple[str, str]] = []
    loop.on_event(lambda k, t: out.append((k, t)))
    return out


async def _fly_then(loop: ControlLoop, veh: FakeVehicle, m: Mission, n: int = 5) -> tuple[int, int]:
    loop.attach(m, "m")
    await ticks(loop, n)
    assert _state(m) is MissionState.RUNNING
    return len(veh.sent), veh.kicks


async def test_a_stale_position_stops_commanding_and_holds() -> None:
    ft = FakeTime()
    veh = FakeVehicle(ft)
    loop = _loop(ft, veh, max_position_age_s=1.0)
    m = _mission((0, 0), (500, 0))
    async with running(loop):
        await _fly_then(loop, veh, m)
        frozen = veh.frozen_at = ft.clock()  # no more position samples; the link stays up
        await ticks(loop, 9)
        assert _state(m) is MissionState.RUNNING  # 0.9 s: still within the limit
        await ticks(loop, 5)
        assert _state(m) is MissionState.PAUSED
        assert "position_stale" in (loop.status().interrupted or "")
        await ticks(loop, MODE_TICKS)  # PX4 shows HOLD with its next heartbeat
        assert veh.flight_mode == "HOLD"
        # No setpoint went out on a position older than the limit.
        assert max(veh.send_times) - frozen <= 1.0 + 1e-9
        sent = len(veh.sent)
        veh.frozen_at = None  # the fix returns: the mission stays paused for a person
        await ticks(loop, 40)
    assert len(veh.sent) == sent
    assert _state(m) is MissionState.PAUSED


async def test_a_frozen_fix_that_keeps_arriving_is_stale_too() -> None:
    ft = FakeTime()
    veh = FakeVehicle(ft)
    loop = _loop(ft, veh, max_position_age_s=1.0)
    m = _mission((0, 0), (500, 0))
    async with running(loop):
        await _fly_then(loop, veh, m)
        veh.frozen_at, veh.freeze_value = ft.clock(), True  # same value, fresh timestamps
        await ticks(loop, 20)
    assert _state(m) is MissionState.PAUSED
    assert "position_stale" in (loop.status().interrupted or "")


async def test_an_unhealthy_position_holds() -> None:
    ft = FakeTime()
    veh = FakeVehicle(ft)
    loop = _loop(ft, veh)
    m = _mission((0, 0), (500, 0))
    async with running(loop):
        await _fly_then(loop, veh, m)
        veh.position_ok = False
        await ticks(loop, 3 + MODE_TICKS)
    assert _state(m) is MissionState.PAUSED
    assert veh.flight_mode == "HOLD"
    assert "position_unhealthy" in (loop.status().interrupted or "")


async def test_a_refused_hold_is_retried_and_the_watchdog_is_never_kicked_meanwhile() -> None:
    ft = FakeTime()
    veh = FakeVehicle(ft)
    loop = _loop(ft, veh, max_position_age_s=1.0)
    m = _mission((0, 0), (500, 0))
    async with running(loop):
        await _fly_then(loop, veh, m)
        veh.hold_failures = 3  # PX4 busy: three refusals
        veh.frozen_at = ft.clock()
        await ticks(loop, 15)
        kicks = veh.kicks
        assert veh.flight_mode == "OFFBOARD"  # not yet
        await ticks(loop, 80)
    assert veh.flight_mode == "HOLD"
    assert veh.holds >= 4
    assert veh.kicks == kicks  # commanding stopped: the vehicle's watchdog is free to trip


async def test_pause_keeps_station_against_the_drift_then_holds() -> None:
    ft = FakeTime()
    # A drift the fake's kinematics lets it come to rest in (< 0.3 m/s over ground).
    veh = FakeVehicle(ft, drift=(0.0, 0.2))
    loop = _loop(ft, veh, station_keep_s=20.0)
    events = _events(loop)
    m = _mission((0, 0), (500, 0))
    async with running(loop):
        await _fly_then(loop, veh, m, n=20)
        loop.pause_mission("paused by the operator")
        assert _state(m) is MissionState.PAUSED
        await ticks(loop, 150)
        st = loop.status()
        assert st.keeping is not None
        assert st.keeping.reason == "paused by the operator"
        assert veh.flight_mode == "OFFBOARD"
        assert st.drift_since_hold_m is not None
        assert st.drift_since_hold_m < 10.0
        assert not st.drift_alarm
        assert veh.kicks == len(veh.sent)
        await ticks(loop, 80)  # past station_keep_s
    assert loop.status().keeping is None
    assert veh.flight_mode == "HOLD"
    assert any(k == "keep" and "over" in t for k, t in events)


async def test_a_holding_boat_that_drifts_raises_the_alarm() -> None:
    ft = FakeTime()
    veh = FakeVehicle(ft, drift=(0.0, 1.0))
    loop = _loop(ft, veh, station_keep_s=0.0, drift_alarm_m=5.0, on_mission_end="hold")
    events = _events(loop)
    m = _mission((0, 0), (500, 0))
    loop.on_tick(lambda: veh.drift_tick() if veh.flight_mode == "HOLD" else None)
    async with running(loop):
        await _fly_then(loop, veh, m)
        loop.pause_mission("paused by the operator")  # no keeping configured: HOLD
        await ticks(loop, 80)
    st = loop.status()
    assert veh.flight_mode == "HOLD"
    assert st.drift_since_hold_m is not None
    assert st.drift_since_hold_m > 5.0
    assert st.drift_alarm
    assert [k for k, _ in events].count("alarm") == 1


async def test_setpoints_are_clipped_to_the_fence_and_a_breach_holds() -> None:
    ft = FakeTime()
    veh = FakeVehicle(ft)
    corners = [(-50, -50), (-50, 50), (6, 50), (6, -50)]
    fence = Fence([ORIGIN.to_geodetic(n, e) for n, e in corners])
    loop = _loop(ft, veh, fence=fence, fence_margin_m=2.0)
    events = _events(loop)
    # The plan was checked against no fence: its end lies 94 m outside this one, and the
    # carrot control off flies (10 m ahead on the line) 4 m outside.
    m = _mission((0, 0), (100, 0))
    async with running(loop):
        await _fly_then(loop, veh, m, n=3)
        for lat, lon, _ in veh.sent:
            assert fence.depth_m(lat, lon) >= 2.0 - 1e-6
        assert loop.stats().fence_clipped >= 3
        # The boat itself is pushed out (a current the fake cannot fight).
        veh.n = 70.0
        await ticks(loop, 3 + MODE_TICKS)
    assert _state(m) is MissionState.PAUSED
    assert "fence_breach" in (loop.status().interrupted or "")
    assert veh.flight_mode == "HOLD"
    assert any(k == "failsafe" and "fence_breach" in t for k, t in events)


@pytest.mark.parametrize(("boat_n", "named"), [(3.0, "px4_failsafe"), (-22.0, "pilot")])
async def test_px4_taking_hold_near_the_fences_edge_is_named_its_geofence(
    boat_n: float, named: str
) -> None:
    ft = FakeTime()
    veh = FakeVehicle(ft)
    corners = [(-50, -50), (-50, 50), (6, 50), (6, -50)]
    fence = Fence([ORIGIN.to_geodetic(n, e) for n, e in corners])
    loop = _loop(ft, veh, fence=fence, fence_margin_m=2.0)
    m = _mission((-45, 0), (-45, 40))
    async with running(loop):
        await _fly_then(loop, veh, m, n=3)
        veh.n = boat_n  # 3 m inside the fence's edge, or 28 m
        await ticks(loop, 2)
        veh.flight_mode = "HOLD"  # PX4 left OFFBOARD by itself (GF_ACTION: Hold)
        sent = len(veh.sent)
        await ticks(loop, 5)
    assert _state(m) is MissionState.PAUSED
    reason = loop.status().interrupted or ""
    assert reason.startswith(named), reason
    assert ("PX4's geofence" in reason) is (named == "px4_failsafe")
    assert len(veh.sent) == sent  # hands off either way


async def test_low_battery_returns_to_launch_and_a_refused_rtl_holds() -> None:
    for refuse, mode in ((False, "RTL"), (True, "HOLD")):
        ft = FakeTime()
        veh = FakeVehicle(ft)
        veh.refuse_rtl = refuse
        loop = _loop(ft, veh, battery_reserve=0.2, battery_delay_s=1.0)
        m = _mission((0, 0), (500, 0))
        async with running(loop):
            await _fly_then(loop, veh, m)
            veh.battery = 0.1
            await ticks(loop, 8)
            assert _state(m) is MissionState.RUNNING  # within the delay
            await ticks(loop, 10)
        assert _state(m) is MissionState.PAUSED
        assert veh.rtls == 1
        assert veh.flight_mode == mode
        assert "battery_low" in (loop.status().interrupted or "")


async def test_shallow_water_holds() -> None:
    ft = FakeTime()
    veh = FakeVehicle(ft)
    readings = FakeReadings(ft)
    loop = _loop(ft, veh, readings=readings, min_depth_m=1.5, depth_delay_s=0.5)
    m = _mission((0, 0), (500, 0))
    async with running(loop):
        await _fly_then(loop, veh, m)
        readings.depth = 0.9
        await ticks(loop, 10)
    assert _state(m) is MissionState.PAUSED
    assert veh.flight_mode == "HOLD"
    assert "shallow_water" in (loop.status().interrupted or "")


async def test_a_silent_operator_makes_the_boat_keep_station() -> None:
    ft = FakeTime()
    veh = FakeVehicle(ft)
    loop = _loop(ft, veh, operator_timeout_s=3.0)
    m = _mission((0, 0), (500, 0))
    async with running(loop):
        await _fly_then(loop, veh, m)
        for _ in range(5):  # an operator who pings keeps it flying
            loop.note_operator()
            await ticks(loop, 20)
        assert _state(m) is MissionState.RUNNING
        await ticks(loop, 40)
    assert _state(m) is MissionState.PAUSED
    st = loop.status()
    assert "operator_silent" in (st.interrupted or "")
    assert st.keeping is not None


async def test_stopping_holds() -> None:
    ft = FakeTime()
    veh = FakeVehicle(ft)
    loop = _loop(ft, veh)
    m = _mission((0, 0), (500, 0))
    async with running(loop):
        await _fly_then(loop, veh, m)
        loop.set_stopping()
        await ticks(loop, 3 + MODE_TICKS)
    assert veh.flight_mode == "HOLD"
    assert _state(m) is MissionState.PAUSED


async def test_a_pilot_who_takes_over_during_station_keeping_is_left_alone() -> None:
    ft = FakeTime()
    veh = FakeVehicle(ft)
    loop = _loop(ft, veh)
    m = _mission((0, 0), (500, 0))
    async with running(loop):
        await _fly_then(loop, veh, m)
        loop.pause_mission("paused by the operator")
        await ticks(loop, 5)
        veh.flight_mode = "POSCTL"
        sent = len(veh.sent)
        await ticks(loop, 20)
    assert len(veh.sent) == sent
    assert veh.holds == 0
    assert veh.flight_mode == "POSCTL"
    assert loop.status().keeping is None


async def test_a_new_mission_ends_station_keeping_and_its_hold() -> None:
    ft = FakeTime()
    veh = FakeVehicle(ft)
    loop = _loop(ft, veh, station_keep_s=1.0)
    m = _mission((0, 0), (20, 0))
    async with running(loop):
        loop.attach(m, "m1")
        await asyncio.wait_for(loop.wait_ended(), 5)
        assert loop.status().keeping is not None  # the end of a mission keeps station
        veh.hold_failures = 10**6
        await ticks(loop, 30)  # keeping over: HOLD, refused again and again
        assert loop.status().holding is not None
        holds = veh.holds
        m2 = _mission((20, 0), (500, 0))
        loop.attach(m2, "m2")
        await ticks(loop, 60)
    assert veh.holds == holds
    assert _state(m2) is MissionState.RUNNING
    assert loop.status().holding is None


async def test_a_non_finite_position_never_becomes_a_setpoint() -> None:
    ft = FakeTime()
    veh = FakeVehicle(ft)
    loop = _loop(ft, veh)
    m = _mission((0, 0), (500, 0))
    async with running(loop):
        await _fly_then(loop, veh, m)
        sent = len(veh.sent)
        veh.n = math.nan
        await ticks(loop, 5)
    assert all(math.isfinite(v) for sp in veh.sent for v in sp[:2])
    assert len(veh.sent) == sent
    assert _state(m) is MissionState.PAUSED
    assert "position_stale" in (loop.status().interrupted or "")


async def _shadow_until_hold(at_n: float) -> tuple[Mission, ControlLoop]:
    ft = FakeTime()
    veh = FakeVehicle(ft)
    veh.flight_mode = "MISSION"
    loop = _loop(ft, veh)
    m = _mission((0, 0), (50, 0))
    async with running(loop):
        loop.attach(m, "m", px4_flies=True)
        await ticks(loop, 3)
        veh.n = at_n  # PX4 flew the line itself, then held
        veh.flight_mode = "HOLD"
        await ticks(loop, 3)
    assert veh.sent == []  # shadow mode sends nothing, whatever happens
    return m, loop


async def test_shadow_px4_holding_at_the_last_waypoint_ends_the_mission_done() -> None:
    m, loop = await _shadow_until_hold(46.0)  # 4 m short: outside our 3 m, PX4 stopped
    assert _state(m) is MissionState.DONE
    assert loop.status().interrupted is None


async def test_shadow_px4_holding_mid_leg_is_a_pilot_not_the_end() -> None:
    m, loop = await _shadow_until_hold(20.0)
    assert _state(m) is MissionState.PAUSED
    assert "HOLD" in (loop.status().interrupted or "")


async def test_a_lasting_stale_fix_is_reported_once_not_every_tick() -> None:
    # Fails before: the reason's age ("1.6 s old", "1.7 s old", ...) changed every tick and
    # each change went out as a new failsafe event and WARNING line, 10 a second.
    ft = FakeTime()
    veh = FakeVehicle(ft)
    loop = _loop(ft, veh, max_position_age_s=1.0)
    events = _events(loop)
    m = _mission((0, 0), (500, 0))
    async with running(loop):
        await _fly_then(loop, veh, m)
        veh.frozen_at = ft.clock()
        await ticks(loop, 40)  # stale for 3 s after the HOLD
        assert loop.status().failsafe.reason.startswith("position_stale")  # type: ignore[union-attr]
    failsafe = [t for k, t in events if k == "failsafe"]
    assert len(failsafe) == 1, failsafe
    assert failsafe[0].startswith("hold: position_stale")
