"""The control loop on a fake clock and a kinematic fake vehicle: scheduling, modes, safety."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable

import pytest

from companiond.config import FailsafeConfig
from companiond.control.forces import ForceEstimator
from companiond.control.loop import ControlLoop, Scheduler
from companiond.control.mission import Mission, MissionState
from companiond.control.reactive import ReactiveCorrector
from companiond.sensors.readings import WaterSpeed, Wind
from tests.flight.fakes import ORIGIN, FakeTime, FakeVehicle, running, ticks


def test_scheduler_deadlines_are_absolute_and_overruns_skip() -> None:
    s = Scheduler(0.1, 100.0)
    deadlines = []
    for _ in range(5):
        deadlines.append(s.deadline)
        # Each tick takes 30 ms: the next deadline must not drift by it.
        assert s.advance(s.deadline + 0.03) == 0
    assert deadlines == pytest.approx([100.0 + 0.1 * k for k in range(5)], abs=1e-12)
    assert s.deadline == pytest.approx(100.5)
    # A 350 ms tick: 100.6 and 100.7 are skipped, 100.8 (50 ms late) runs at once.
    assert s.advance(100.5 + 0.35) == 2
    assert s.deadline == pytest.approx(100.8)
    assert s.missed == 2
    # A tick a little late (less than a period) is not skipped.
    assert s.advance(100.8 + 0.15) == 0
    assert s.deadline == pytest.approx(100.9)
    # After a thousand ticks the grid is still exact: no accumulated error.
    for _ in range(1000):
        s.advance(s.deadline + 0.001)
    assert s.deadline == pytest.approx(100.0 + 0.1 * (s.index), abs=1e-9)
    with pytest.raises(ValueError, match="positive"):
        Scheduler(0.0, 0.0)


def _mission(*points_ne: tuple[float, float], speed: float = 3.0) -> Mission:
    wps = [ORIGIN.to_geodetic(n, e) for n, e in points_ne]
    m = Mission.from_waypoints(wps, speed_m_s=speed, max_waypoints=100, origin=ORIGIN)
    m.start()
    return m


def _loop(
    ft: FakeTime,
    veh: FakeVehicle,
    *,
    mode: str = "off",
    reactive: ReactiveCorrector | None = None,
    **failsafe: object,
) -> ControlLoop:
    return ControlLoop(
        veh,
        rate_hz=10.0,
        mode=mode,  # type: ignore[arg-type]
        reactive=reactive,
        failsafe=FailsafeConfig(**failsafe),
        clock=ft.clock,
        sleep=ft.sleep,
    )


async def test_ticks_land_on_absolute_deadlines_and_overruns_are_counted() -> None:
    ft = FakeTime(1000.0)
    veh = FakeVehicle(ft)
    loop = _loop(ft, veh)
    loop.attach(_mission((0, 0), (2000, 0)), "m")
    veh.cost_at[20] = 0.25  # one slow tick
    async with running(loop):
        await ticks(loop, 41)
    times = veh.send_times
    # The first 21 ticks sit exactly on the 10 Hz grid from the start.
    assert times[:21] == pytest.approx([1000.0 + 0.1 * k for k in range(21)], abs=1e-9)
    # The slow tick (at 1002.0) ended at 1002.25: 1002.1 was skipped, 1002.2 ran late at
    # once, and from 1002.3 on the ticks are back on the same grid.
    assert times[21] == pytest.approx(1002.25, abs=1e-9)
    assert times[22:30] == pytest.approx([1002.3 + 0.1 * k for k in range(8)], abs=1e-9)
    stats = loop.stats()
    assert stats.missed_ticks == 1
    assert stats.ticks >= 41
    # Every setpoint that went out, and only those, kicked the watchdog.
    assert veh.kicks == len(veh.sent) == stats.setpoints_sent
    assert stats.period_error_p50_s == pytest.approx(0.0, abs=1e-9)


async def test_off_flies_to_the_leg_end_and_holds_when_done() -> None:
    ft = FakeTime()
    veh = FakeVehicle(ft)
    loop = _loop(ft, veh, on_mission_end="hold")
    m = _mission((0, 0), (20, 0), (20, 20))
    loop.attach(m, "m")
    async with running(loop):
        end = await asyncio.wait_for(loop.wait_ended(), 5)
        await asyncio.sleep(0)
    assert end is MissionState.DONE
    assert veh.holds == 1
    # Off flies the plain carrot on the first leg's line (docs/tracking.md, session 8).
    n0, e0 = ORIGIN.to_ned(*veh.sent[0][:2])
    assert 0.0 < n0 <= 20.0 + 1e-6
    assert e0 == pytest.approx(0.0, abs=0.01)
    assert veh.sent[0][2] == 3.0
    assert veh.sent[-1][:2] == pytest.approx(ORIGIN.to_geodetic(20, 20))
    ev = loop.track.evaluate() if loop.track is not None else None
    assert ev is not None
    assert [leg.leg for leg in ev.legs] == [0, 1]


def _feed(ft: FakeTime, veh: FakeVehicle, est: ReactiveCorrector) -> Callable[[], None]:
    """Instruments that see the fake vehicle's true motion in a current of `veh.drift`."""

    def on_tick() -> None:
        if not feeding[0]:
            return
        t = ft.clock()
        h = veh.heading
        # Water-relative velocity = ground velocity minus the current, in the hull frame.
        wn, we = veh.vn - veh.drift[0], veh.ve - veh.drift[1]
        fwd = wn * math.cos(h) + we * math.sin(h)
        stb = -wn * math.sin(h) + we * math.cos(h)
        est.on_reading(WaterSpeed(fwd, stb, t, "fake"))
        # Calm air: the apparent wind is the boat's own motion through still air, from ahead.
        sog = math.hypot(veh.vn, veh.ve)
        rel = math.atan2(veh.ve, veh.vn) - h
        est.on_reading(Wind(rel % (2 * math.pi), sog, "R", t, "fake"))

    feeding = [True]
    on_tick.feeding = feeding  # type: ignore[attr-defined]
    return on_tick


async def test_reactive_falls_back_to_off_without_an_estimate_and_back() -> None:
    ft = FakeTime()
    veh = FakeVehicle(ft, drift=(0.0, 0.5))
    reactive = ReactiveCorrector(ForceEstimator(), vehicle_state=veh.snapshot, clock=ft.clock)
    loop = _loop(ft, veh, mode="reactive", reactive=reactive)
    events: list[tuple[str, str]] = []
    loop.on_event(lambda k, t: events.append((k, t)))
    loop.attach(_mission((0, 0), (3000, 0)), "m")
    async with running(loop):
        await ticks(loop, 3)
        st = loop.status()
        assert st.mode_requested == "reactive"
        assert st.mode_active == "off"
        assert st.fallback_reason is not None
        assert "current estimate absent" in st.fallback_reason
        # Off flies the plain carrot on the line: no drift allowed for.
        n_off, e_off = ORIGIN.to_ned(*veh.sent[-1][:2])
        assert 0.0 < n_off < 3000.0
        assert e_off == pytest.approx(0.0, abs=0.5)  # pushed on past the braking distance
        feed = _feed(ft, veh, reactive)
        loop.on_tick(feed)
        await ticks(loop, 100)
        st = loop.status()
        assert st.mode_active == "reactive", st.fallback_reason
        assert st.fallback_reason is None
        assert st.drift is not None
        assert st.drift[1] == pytest.approx(0.5, abs=0.1)
        # The carrot sits upstream (west) of the line against the eastward drift.
        assert st.setpoint is not None
        assert st.setpoint.e < -1.0
        assert abs(st.xte_m or 0.0) < 1.0
        east = st.setpoint.e
        # The instruments fall silent: after max_age the estimate is absent again, and the
        # loop flies on the last good one, fading (issue 28), not stepping to the waypoint.
        feed.feeding[0] = False  # type: ignore[attr-defined]
        await ticks(loop, 40)
        st = loop.status()
        assert st.mode_active == "reactive"
        assert st.fallback_reason is not None
        assert "silent" in st.fallback_reason
        assert "flying on the last good current estimate, fading" in st.fallback_reason
        assert st.setpoint is not None
        assert st.setpoint.e == pytest.approx(east, abs=0.5)
    kinds = [k for k, _ in events]
    assert kinds.count("fallback") >= 3


async def test_reactive_holds_the_line_better_than_off_in_a_cross_drift() -> None:
    results = {}
    for mode in ("off", "reactive"):
        ft = FakeTime()
        veh = FakeVehicle(ft, drift=(0.0, 0.5))
        reactive = ReactiveCorrector(ForceEstimator(), vehicle_state=veh.snapshot, clock=ft.clock)
        loop = _loop(ft, veh, mode=mode, reactive=reactive)
        loop.on_tick(_feed(ft, veh, reactive))
        loop.attach(_mission((0, 0), (150, 0)), mode)
        async with running(loop):
            await asyncio.wait_for(loop.wait_ended(), 10)
        assert loop.track is not None
        results[mode] = loop.track.evaluate(skip_m=10.0).overall.max_abs_xte_m
    assert results["reactive"] < 0.4 * results["off"]


async def test_leaving_offboard_pauses_the_mission_without_commanding() -> None:
    ft = FakeTime()
    veh = FakeVehicle(ft)
    loop = _loop(ft, veh)
    events: list[tuple[str, str]] = []
    loop.on_event(lambda k, t: events.append((k, t)))
    m = _mission((0, 0), (500, 0))
    loop.attach(m, "m")
    async with running(loop):
        await ticks(loop, 5)
        veh.flight_mode = "MANUAL"  # an operator took over
        sent = len(veh.sent)
        state = await asyncio.wait_for(loop.wait_ended(or_interrupted=True), 5)
        await ticks(loop, 5)
    assert state is MissionState.PAUSED
    assert len(veh.sent) == sent
    assert veh.holds == 0
    st = loop.status()
    assert st.interrupted == "pilot: PX4 left OFFBOARD for MANUAL: a pilot has the boat"
    assert ("interrupted", st.interrupted) in events
    # The pilot still has the boat: the state says so (it does not "clear").
    assert st.failsafe.action.slug == "hands_off"
    assert st.failsafe.primary is not None
    assert st.failsafe.primary.name == "pilot"
    # The pilot flips the switch back to OFFBOARD while the mission shows `paused`: the
    # daemon commands nothing, so that OFFBOARD is nobody's and ends in HOLD.
    async with running(loop):
        veh.flight_mode = "OFFBOARD"
        await ticks(loop, 3 + round(veh.mode_delay_s * 10))  # PX4 shows HOLD a beat later
    assert veh.holds == 1
    assert veh.flight_mode == "HOLD"
    assert len(veh.sent) == sent
    assert m.state is MissionState.PAUSED


async def test_link_down_pauses_the_mission_and_holds_once_the_link_is_back() -> None:
    ft = FakeTime()
    veh = FakeVehicle(ft)
    loop = _loop(ft, veh)
    m = _mission((0, 0), (500, 0))
    loop.attach(m, "m")
    async with running(loop):
        await ticks(loop, 3)
        veh.connected = False
        sent, kicks = len(veh.sent), veh.kicks
        await ticks(loop, 10)
        assert len(veh.sent) == sent
        assert veh.kicks == kicks  # the vehicle's watchdog is left to trip
        assert m.state is MissionState.PAUSED
        assert "downlink_lost" in (loop.status().interrupted or "")
        assert veh.flight_mode == "OFFBOARD"  # HOLD cannot get through yet
        veh.connected = True
        await ticks(loop, 60)  # the HOLD retries back off up to a few seconds
    assert veh.flight_mode == "HOLD"
    assert len(veh.sent) == sent
    assert m.state is MissionState.PAUSED  # never resumed by itself


async def test_a_refused_setpoint_pauses_and_holds() -> None:
    ft = FakeTime()
    veh = FakeVehicle(ft)
    loop = _loop(ft, veh)
    m = _mission((0, 0), (500, 0))
    loop.attach(m, "m")
    async with running(loop):
        await ticks(loop, 3)
        veh.refuse_next = True
        await asyncio.wait_for(loop.wait_ended(or_interrupted=True), 5)
        await ticks(loop, 2)
    assert m.state is MissionState.PAUSED
    assert veh.holds == 1
    assert loop.stats().refused_setpoints == 1
    assert (loop.status().interrupted or "").startswith("setpoint refused")


async def test_a_failed_hold_at_the_end_is_retried_until_the_boat_holds() -> None:
    ft = FakeTime()
    veh = FakeVehicle(ft)
    veh.hold_failures = 2
    loop = _loop(ft, veh, on_mission_end="hold")
    loop.attach(_mission((0, 0), (20, 0)), "m")
    async with running(loop):
        end = await asyncio.wait_for(loop.wait_ended(), 5)
        for _ in range(200):
            if veh.flight_mode == "HOLD":
                break
            await asyncio.sleep(0)
    assert end is MissionState.DONE
    assert veh.holds == 3
    assert veh.flight_mode == "HOLD"


async def test_a_new_mission_ends_the_hold_retries() -> None:
    ft = FakeTime()
    veh = FakeVehicle(ft)
    veh.hold_failures = 10**6
    loop = _loop(ft, veh, on_mission_end="hold")
    loop.attach(_mission((0, 0), (20, 0)), "m1")
    async with running(loop):
        await asyncio.wait_for(loop.wait_ended(), 5)
        await ticks(loop, 2)
        veh.flight_mode = "OFFBOARD"
        loop.attach(_mission((20, 0), (500, 0)), "m2")
        await ticks(loop, 30)  # several retry delays of fake time
        holds = veh.holds
        await ticks(loop, 60)
    assert holds > 1  # it was retrying
    assert veh.holds == holds  # and stopped once m2 took over
    assert veh.flight_mode == "OFFBOARD"


async def test_predictive_flies_reactive_and_says_so() -> None:
    ft = FakeTime()
    veh = FakeVehicle(ft)
    reactive = ReactiveCorrector(ForceEstimator(), vehicle_state=veh.snapshot, clock=ft.clock)
    loop = _loop(ft, veh, mode="reactive", reactive=reactive)
    loop.on_tick(_feed(ft, veh, reactive))
    loop.attach(_mission((0, 0), (3000, 0)), "m")
    async with running(loop):
        await ticks(loop, 60)
        loop.set_mode("predictive")
        await ticks(loop, 2)
        st = loop.status()
        assert st.mode_active == "reactive"
        assert "predictive" in (st.fallback_reason or "")
        loop.set_mode("off")
        await ticks(loop, 2)
        assert loop.status().mode_active == "off"
        assert loop.status().fallback_reason is None
    with pytest.raises(ValueError, match="unknown control mode"):
        loop.set_mode("sideways")  # type: ignore[arg-type]


async def test_reactive_anticipates_turns_and_off_does_not() -> None:
    aimed_early: dict[str, int] = {}
    for mode in ("off", "reactive"):
        ft = FakeTime()
        veh = FakeVehicle(ft)
        reactive = ReactiveCorrector(ForceEstimator(), vehicle_state=veh.snapshot, clock=ft.clock)
        loop = _loop(ft, veh, mode=mode, reactive=reactive)
        loop.on_tick(_feed(ft, veh, reactive))
        m = _mission((0, 0), (60, 0), (60, 60))
        early = 0

        def count(m: Mission = m, loop: ControlLoop = loop) -> None:
            nonlocal early
            sp = loop.status().setpoint
            # Still on leg 0, but steering for a point along leg 1 (east of the corner).
            if m.active_leg == 0 and sp is not None and sp.e > 3.0:
                early += 1

        loop.on_tick(count)
        loop.attach(m, mode)
        async with running(loop):
            await asyncio.wait_for(loop.wait_ended(), 60)
        aimed_early[mode] = early
    assert aimed_early["off"] == 0
    assert aimed_early["reactive"] >= 5


def test_set_tuning_hands_the_corners_the_yaw_rate_read_or_none() -> None:
    ft = FakeTime(1000.0)
    loop = _loop(ft, FakeVehicle(ft))
    tuned = {"decel_m_s2": 0.5, "brake_margin_m": 1.5, "turn_radius_m": 10.0, "turn_lag_s": 1.5}
    loop.set_tuning(**tuned, yaw_rate_rad_s=0.3)
    assert loop.steer.yaw_rate_max_rad_s == 0.3
    assert loop.steer.turn_radius_m == 10.0
    for bad in (None, float("nan"), 0.0, -1.0):
        loop.set_tuning(**tuned, yaw_rate_rad_s=bad)
        assert loop.steer.yaw_rate_max_rad_s is None  # the cruise over the radius, then
