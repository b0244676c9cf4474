"""The executor carries out every stop: it acts first, owns the one HOLD/RTL job, and asks
one function whose PX4 mode it is (issue 28; a fake clock and a fake vehicle)."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import pytest

from companiond.boat.missionstate import MissionStore, StoreWriter
from companiond.boat.persistence import persist
from companiond.config import FailsafeConfig
from companiond.control.loop import ControlLoop
from companiond.control.mission import Mission, MissionState
from companiond.modes import PX4_MODES, Owner, whose_mode
from companiond.sensors.readings import Depth
from tests.flight.fakes import MODE_TICKS, ORIGIN, FakeTime, FakeVehicle, running, ticks

FSYNC_S = 0.3  # an fsync on a Pi's SD card


def _mission() -> Mission:
    wps = [ORIGIN.to_geodetic(n, e) for n, e in ((0, 0), (500, 0))]
    m = Mission.from_waypoints(wps, speed_m_s=3.0, max_waypoints=100, origin=ORIGIN)
    m.start()
    return m


def _loop(ft: FakeTime, veh: FakeVehicle, **failsafe: Any) -> ControlLoop:
    return ControlLoop(
        veh,
        rate_hz=10.0,
        mode="off",
        failsafe=FailsafeConfig(**failsafe),
        clock=ft.clock,
        sleep=ft.sleep,
    )


class SlowStore(MissionStore):
    """A mission store whose every write takes FSYNC_S; on the event loop's thread it also
    stalls the fake world by as much (nothing else runs meanwhile)."""

    def __init__(self, path: Path, ft: FakeTime) -> None:
        super().__init__(path)
        self.ft = ft
        self.threads: list[str] = []

    def save(self, record: dict[str, Any]) -> None:
        self.threads.append(threading.current_thread().name)
        if threading.current_thread() is threading.main_thread():
            self.ft.now += FSYNC_S
        time.sleep(FSYNC_S)
        super().save(record)


async def test_the_hold_leaves_before_the_event_that_reports_it() -> None:
    # Fails on e5a0e61: the failsafe event (and what its listeners do) came first.
    ft = FakeTime()
    veh = FakeVehicle(ft)
    loop = _loop(ft, veh, max_position_age_s=1.0)
    holds_at_event: list[int] = []
    loop.on_event(lambda kind, text: holds_at_event.append(veh.holds) if "hold" in text else None)
    async with running(loop):
        loop.attach(_mission(), "m")
        await ticks(loop, 5)
        veh.frozen_at = ft.clock()
        await ticks(loop, 15)
    assert holds_at_event
    assert holds_at_event[0] == 1


async def test_a_300ms_fsync_does_not_delay_the_hold_after_a_stale_fix(tmp_path: Path) -> None:
    ft = FakeTime()
    veh = FakeVehicle(ft)
    loop = _loop(ft, veh, max_position_age_s=1.0)
    m = _mission()
    store = SlowStore(tmp_path / "mission-state.json", ft)
    writer = StoreWriter(store)

    def on_event(kind: str, _text: str) -> None:
        # What Flight does on these events (boat/commands.py: Commands.persist_on).
        if kind in ("mission", "interrupted", "failsafe"):
            persist(writer, m, "m", control=loop.mode, interrupted=loop.status().interrupted)

    loop.on_event(on_event)
    async with running(loop):
        loop.attach(m, "m")
        await ticks(loop, 5)
        veh.frozen_at = ft.clock()
        await ticks(loop, 15)
        decided = loop.status().failsafe.primary
    writer.close()
    assert decided is not None
    assert decided.name == "position_stale"
    assert veh.hold_times
    # Within one tick of the decision, whatever the disk costs.
    assert veh.hold_times[0] - decided.since <= loop.period_s
    assert store.threads
    assert all(name != threading.main_thread().name for name in store.threads)
    assert store.load() is not None


def test_the_store_writer_returns_while_the_disk_is_busy(tmp_path: Path) -> None:
    release = threading.Event()
    started = threading.Event()

    class Blocked(MissionStore):
        def save(self, record: dict[str, Any]) -> None:
            started.set()
            release.wait(10.0)
            super().save(record)

    store = Blocked(tmp_path / "s.json")
    writer = StoreWriter(store)
    rec = {"id": "m", "state": "paused", "leg": 0, "waypoints": [[0.0, 0.0], [0.0, 0.001]]}
    writer.save({**rec, "speed_m_s": 1.0})
    assert started.wait(10.0)
    assert not store.path.exists()  # still writing: the caller did not wait for it
    writer.clear()  # queued behind it, in order
    release.set()
    writer.flush(10.0)
    writer.close()
    assert not store.path.exists()


# -- whose mode is it (companiond.modes) ---------------------------------------------------


@pytest.mark.parametrize("mode", sorted(PX4_MODES))
@pytest.mark.parametrize("mission_ours", [False, True])
def test_every_px4_mode_has_one_owner(mode: str, mission_ours: bool) -> None:
    owner = whose_mode(mode, mission_ours=mission_ours)
    if mode == "OFFBOARD" or (mode == "MISSION" and mission_ours):
        assert owner is Owner.OURS
    elif mode in ("HOLD", "READY", "UNKNOWN"):
        assert owner is Owner.NOBODY
    else:
        assert owner is Owner.PILOT


def test_a_mode_px4_may_add_is_the_pilots() -> None:
    assert whose_mode("AUTO_FUTURE", mission_ours=True) is Owner.PILOT
    assert whose_mode(None, mission_ours=True) is Owner.NOBODY


async def test_stopping_leaves_a_pilots_mission_alone_with_a_paused_mission_of_ours() -> None:
    # Fails on e5a0e61: with a shadow mission of ours paused, a pilot's MISSION was "ours".
    ft = FakeTime()
    veh = FakeVehicle(ft)
    loop = _loop(ft, veh)
    m = _mission()
    loop.attach(m, "m", px4_flies=True)
    veh.flight_mode = "MISSION"
    async with running(loop):
        await ticks(loop, 3)
        await loop.hold_now("paused by the operator")  # what Flight.pause asks in shadow
        await ticks(loop, MODE_TICKS)
        assert veh.flight_mode == "HOLD"
        holds = veh.holds
        veh.flight_mode = "MISSION"  # a pilot (a ground station) flies PX4's mission
        await ticks(loop, 3)
        loop.set_stopping()  # SIGTERM
        await ticks(loop, 5)
        await loop.hold_now("mission aborted")  # what Flight.abort asks
        await ticks(loop, 3)
    assert m.state is MissionState.PAUSED
    assert veh.holds == holds
    assert veh.flight_mode == "MISSION"


async def test_abort_and_stop_leave_a_pilots_mission_alone_without_a_mission_of_ours() -> None:
    ft = FakeTime()
    veh = FakeVehicle(ft)
    veh.flight_mode = "MISSION"
    loop = _loop(ft, veh)
    async with running(loop):
        await ticks(loop, 3)
        loop.set_stopping()
        await ticks(loop, 5)
        await loop.hold_now("stopping")
        await ticks(loop, 3)
    assert veh.holds == 0
    assert veh.flight_mode == "MISSION"


async def test_an_abort_holds_once_and_raises_no_offboard_not_ours() -> None:
    # Fails on e5a0e61: the abort's HOLD ran beside the loop's own (offboard_not_ours),
    # because PX4 still reported OFFBOARD until its next heartbeat.
    ft = FakeTime()
    veh = FakeVehicle(ft)
    loop = _loop(ft, veh)
    events: list[tuple[str, str]] = []
    loop.on_event(lambda k, t: events.append((k, t)))
    m = _mission()
    async with running(loop):
        loop.attach(m, "m")
        await ticks(loop, 5)
        hold = loop.hold_now("mission aborted")
        m.abort()
        await hold
        await ticks(loop, 2 * MODE_TICKS)
    assert veh.flight_mode == "HOLD"
    assert veh.holds == 1
    assert not any("offboard_not_ours" in t for _, t in events)


@pytest.mark.parametrize("on_end", ["hold", "station_keep"])
async def test_the_end_of_a_mission_and_of_station_keeping_raise_no_false_alarm(
    on_end: str,
) -> None:
    ft = FakeTime()
    veh = FakeVehicle(ft)
    loop = _loop(ft, veh, on_mission_end=on_end, station_keep_s=1.0)
    events: list[tuple[str, str]] = []
    loop.on_event(lambda k, t: events.append((k, t)))
    wps = [ORIGIN.to_geodetic(n, e) for n, e in ((0, 0), (12, 0))]
    m = Mission.from_waypoints(wps, speed_m_s=3.0, max_waypoints=100, origin=ORIGIN)
    m.start()
    async with running(loop):
        loop.attach(m, "m")
        await loop.wait_ended()
        await ticks(loop, 20 + 2 * MODE_TICKS)
    assert m.state is MissionState.DONE
    assert veh.flight_mode == "HOLD"
    assert veh.holds == 1
    assert not any("offboard_not_ours" in t for _, t in events)


async def test_a_stale_fix_is_not_reported_clear_while_it_is_stale_and_latches() -> None:
    # Fails on e5a0e61: 2 s after the HOLD, with the fix still stale, the state said
    # `continue` and a "failsafe clear" event went out.
    ft = FakeTime()
    veh = FakeVehicle(ft)
    loop = _loop(ft, veh, max_position_age_s=1.0, clear_s=2.0)
    events: list[tuple[str, str]] = []
    loop.on_event(lambda k, t: events.append((k, t)))
    m = _mission()
    async with running(loop):
        loop.attach(m, "m")
        await ticks(loop, 5)
        veh.frozen_at = ft.clock()
        await ticks(loop, 15 + 40)  # stale, held, and 4 s later still stale
        d = loop.status().failsafe
        assert (d.action.slug, d.primary.name if d.primary else None) == (
            "hold",
            "position_stale",
        )
        assert ("failsafe", "clear") not in events
        veh.frozen_at = None  # the fix is back
        await ticks(loop, 25)  # good for clear_s
        d = loop.status().failsafe
        assert d.action.slug == "continue"
        assert [c.name for c in d.latched] == ["position_stale"]
        assert d.as_dict()["conditions"][0]["latched"] is True
        assert ("failsafe", "clear (latched until resumed: position_stale)") in events
        assert m.state is MissionState.PAUSED  # never resumed by itself
        loop.notify_resumed()  # what Flight.resume does, after re-entering OFFBOARD
        await ticks(loop, 1)
        assert loop.status().failsafe.conditions == ()


async def test_a_pilot_is_still_shown_once_the_loop_stopped_commanding() -> None:
    # Fails on e5a0e61: 100 ms after a pilot took over, the state said `continue`.
    ft = FakeTime()
    veh = FakeVehicle(ft)
    loop = _loop(ft, veh)
    async with running(loop):
        loop.attach(_mission(), "m")
        await ticks(loop, 5)
        veh.flight_mode = "MANUAL"
        await ticks(loop, 20)
        d = loop.status().failsafe
        assert d.action.slug == "hands_off"
        veh.flight_mode = "HOLD"  # the pilot hands back
        await ticks(loop, 2)
        d = loop.status().failsafe
    assert d.action.slug == "continue"
    assert [c.name for c in d.latched] == ["pilot"]
    assert veh.holds == 0


# -- sensors that stop -------------------------------------------------------------------


class _Sounder:
    """Instruments with only a sonar, which the test can silence."""

    def __init__(self, ft: FakeTime) -> None:
        self.ft = ft
        self.depth: float | None = 10.0

    def latest_wind(self, now: float | None = None) -> None:
        return None

    def latest_water(self, now: float | None = None, sentence: Any = None) -> None:
        return None

    def latest_depth(self, now: float | None = None) -> Depth | None:
        return None if self.depth is None else Depth(self.depth, self.ft.clock(), "fake")


async def test_a_sounder_that_stops_while_min_depth_is_set_holds() -> None:
    # Fails on e5a0e61: a dead sounder never fired.
    ft = FakeTime()
    veh = FakeVehicle(ft)
    sounder = _Sounder(ft)
    loop = ControlLoop(
        veh,
        rate_hz=10.0,
        mode="off",
        readings=sounder,
        failsafe=FailsafeConfig(min_depth_m=1.5, depth_delay_s=1.0),
        clock=ft.clock,
        sleep=ft.sleep,
    )
    m = _mission()
    async with running(loop):
        loop.attach(m, "m")
        await ticks(loop, 5)
        sounder.depth = None  # the sounder dies (the hub's max_age_s has passed)
        await ticks(loop, 15)
        d = loop.status().failsafe
    assert m.state is MissionState.PAUSED
    assert d.primary is not None
    assert (d.action.slug, d.primary.name) == ("hold", "sounder_silent")
    assert veh.holds >= 1


async def test_a_battery_report_that_stops_while_the_reserve_is_set_returns() -> None:
    # Fails on e5a0e61: a missing battery report never fired (the last value stayed).
    ft = FakeTime()
    veh = FakeVehicle(ft)
    veh.battery, veh.battery_t = 0.8, ft.clock()
    loop = _loop(ft, veh, battery_reserve=0.15, battery_delay_s=1.0)
    m = _mission()
    async with running(loop):
        loop.attach(m, "m")
        await ticks(loop, 50)
        assert m.state is MissionState.RUNNING  # 5 s without a report: not yet
        await ticks(loop, 70)  # 10 s, then the delay
        d = loop.status().failsafe
    assert d.primary is not None
    assert d.primary.name == "battery_silent"
    assert veh.rtls >= 1


async def test_a_frozen_fix_is_seen_at_a_station_keeping_creep() -> None:
    # Fails on e5a0e61: below 0.3 m/s a fix that stopped changing was not stale.
    ft = FakeTime()
    veh = FakeVehicle(ft)
    loop = _loop(ft, veh, max_position_age_s=1.5)
    m = _mission()
    async with running(loop):
        loop.attach(m, "m")
        await ticks(loop, 5)
        veh.frozen_at, veh.freeze_value = ft.clock(), True  # samples keep coming, unchanged
        veh.vn, veh.ve = 0.1, 0.0  # the boat says it creeps at 0.1 m/s
        loop.pause_mission("paused by the operator", keep=False)
        loop.keep_station("test")
        for _ in range(100):
            await ticks(loop, 1)
            veh.vn, veh.ve = 0.1, 0.0  # keep reporting the creep
            if loop.status().failsafe.action.slug == "hold":
                break
        d = loop.status().failsafe
    assert d.primary is not None
    assert d.primary.name == "position_stale"


async def test_the_vehicle_lets_setpoints_out_in_a_pilots_mode_only_while_a_start_engages() -> None:
    # The vehicle refuses a setpoint in a pilot's mode (RTL, POSCTL, ...) unless a start,
    # resume or station keeping is entering OFFBOARD: the loop tells it, nested or not.
    ft = FakeTime()
    veh = FakeVehicle(ft)
    loop = _loop(ft, veh)
    assert not veh.engaging
    async with loop.engaging():
        assert veh.engaging
        async with loop.engaging():
            assert veh.engaging
        assert veh.engaging  # the outer one still enters OFFBOARD
    assert not veh.engaging
    with pytest.raises(RuntimeError):
        async with loop.engaging():
            raise RuntimeError("refused")
    assert not veh.engaging  # a failed start leaves it closed
