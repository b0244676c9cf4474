"""Unit-level checks of the vehicle link: setpoint validation and the watchdog's logic."""

from __future__ import annotations

import asyncio
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import pytest

from companiond.config import VehicleConfig
from companiond.vehicle import Vehicle, VehicleError, Watchdog, validate_setpoint
from companiond.vehicle.telemetry import INBOX_WAKE_AT, StreamInbox, subscribe_stream


class FakeClock:
    """A clock the test moves by hand."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


@pytest.mark.parametrize(
    ("lat", "lon", "speed"),
    [
        (math.nan, 10.0, None),
        (45.0, math.inf, None),
        (91.0, 10.0, None),
        (45.0, -180.5, None),
        (45.0, 10.0, math.nan),
        (45.0, 10.0, -1.0),
        (45.0, 10.0, 21.0),
    ],
)
def test_bad_setpoints_refused(lat: float, lon: float, speed: float | None) -> None:
    with pytest.raises(ValueError, match="setpoint"):
        validate_setpoint(lat, lon, speed)


def test_good_setpoints_pass() -> None:
    validate_setpoint(45.0, 10.0, None)
    validate_setpoint(-90.0, 180.0, 0.0)
    validate_setpoint(45.0, 10.0, 3.0)


async def test_nan_setpoint_refused_before_connect() -> None:
    # Validation comes before everything else, even the link check.
    v = Vehicle(VehicleConfig())
    with pytest.raises(ValueError, match="setpoint"):
        await v.send_setpoint(math.nan, 0.0)
    with pytest.raises(VehicleError, match="not connected"):
        await v.send_setpoint(45.0, 10.0)
    assert v.last_setpoint is None


async def test_offboard_needs_a_setpoint_first() -> None:
    v = Vehicle(VehicleConfig())
    with pytest.raises(VehicleError, match="setpoint before"):
        await v.start_offboard()


def test_rate_must_be_positive() -> None:
    with pytest.raises(ValueError, match="rate_hz"):
        Vehicle(VehicleConfig(), rate_hz=0.0)


def test_watchdog_timeout_from_rate_and_margin() -> None:
    v = Vehicle(VehicleConfig(watchdog_margin_s=0.4), rate_hz=5.0)
    assert v.watchdog_timeout_s == pytest.approx(0.6)


def test_watchdog_trips_only_when_armed_and_late() -> None:
    clock = FakeClock()
    wd = Watchdog(0.6, lambda late: True, clock=clock)
    clock.now += 10.0
    assert wd.due(clock.now) is None  # not armed: never trips
    wd.arm()
    clock.now += 0.5
    assert wd.due(clock.now) is None
    wd.kick()
    clock.now += 0.59
    assert wd.due(clock.now) is None
    clock.now += 0.02
    late = wd.due(clock.now)
    assert late == pytest.approx(0.61)
    assert wd.tripped
    assert not wd.armed


def test_watchdog_retries_a_failed_stop_until_disarmed() -> None:
    clock = FakeClock()
    wd = Watchdog(0.5, lambda late: False, clock=clock, retry_s=0.5)
    wd.arm()
    clock.now += 1.0
    assert wd.due(clock.now) is not None
    wd._settle(False)
    assert wd.due(clock.now + 0.1) is None  # not before the retry interval
    assert wd.due(clock.now + 0.6) is not None
    wd._settle(True)
    assert wd.due(clock.now + 5.0) is None  # a successful stop ends the retries
    wd.arm()
    assert not wd.tripped
    clock.now += 1.0
    assert wd.due(clock.now) is not None
    wd.disarm()
    assert wd.due(clock.now + 5.0) is None


def test_watchdog_sleeps_until_its_deadline_not_on_a_poll() -> None:
    clock = FakeClock()
    wd = Watchdog(0.6, lambda late: False, clock=clock, retry_s=0.5)
    assert wd.next_check(clock.now) is None  # disarmed: nothing to wake for
    wd.arm()
    assert wd.next_check(clock.now) == pytest.approx(0.6, abs=0.01)
    clock.now += 0.4
    wd.kick()  # the deadline moves on with the kick
    assert wd.next_check(clock.now) == pytest.approx(0.6, abs=0.01)
    clock.now += 0.7
    assert wd.next_check(clock.now) == pytest.approx(0.0, abs=0.01)  # late: check at once
    assert wd.due(clock.now) is not None
    wd._settle(False)
    assert wd.next_check(clock.now) == pytest.approx(0.5)  # the retry of a failed stop
    wd._settle(True)
    assert wd.next_check(clock.now) is None


def test_watchdog_close_ends_a_thread_waiting_disarmed() -> None:
    wd = Watchdog(0.2, lambda late: True)
    wd.start()
    time.sleep(0.05)  # the thread is waiting with no deadline
    t0 = time.monotonic()
    wd.close()
    assert time.monotonic() - t0 < 1.0
    assert not wd._thread.is_alive()


def test_watchdog_thread_fires_while_main_thread_blocks() -> None:
    fired: list[tuple[float, str]] = []
    done = threading.Event()

    def on_trip(late: float) -> bool:
        fired.append((late, threading.current_thread().name))
        done.set()
        return True

    wd = Watchdog(0.2, on_trip)
    wd.start()
    try:
        wd.arm()
        # A stalled control loop: this thread blocks and never kicks.
        time.sleep(1.0)
        assert done.is_set()
        assert len(fired) == 1
        late, thread = fired[0]
        assert late > 0.2
        assert thread == "companiond-watchdog"
        assert wd.tripped
    finally:
        wd.close()


def test_watchdog_kicked_never_fires() -> None:
    fired: list[float] = []

    def on_trip(late: float) -> bool:
        fired.append(late)
        return True

    wd = Watchdog(0.3, on_trip)
    wd.start()
    try:
        wd.arm()
        for _ in range(40):
            time.sleep(0.02)
            wd.kick()
        assert fired == []
        assert not wd.tripped
    finally:
        wd.close()


class _Plugin:
    """A synchronous MAVSDK telemetry plugin's subscribe/unsubscribe, items sent by hand."""

    def __init__(self) -> None:
        self.callbacks: dict[int, Callable[[Any, Any], None]] = {}

    def subscribe_position(self, callback: Callable[[Any, Any], None]) -> int:
        self.callbacks[len(self.callbacks) + 1] = callback
        return len(self.callbacks)

    def unsubscribe_position(self, handle: int) -> None:
        del self.callbacks[handle]


async def test_stream_items_reach_the_handler_on_the_loop_and_failures_are_logged(
    caplog: pytest.LogCaptureFixture,
) -> None:
    plugin = _Plugin()
    got: list[tuple[int, bool, float]] = []
    four = asyncio.Event()
    loop_thread = threading.get_ident()

    def handle(item: int, t: float) -> None:
        if item == 2:
            raise RuntimeError("a bug in the handler")
        got.append((item, threading.get_ident() == loop_thread, t))
        if len(got) == 4:
            four.set()

    inbox = StreamInbox(asyncio.get_running_loop())
    sub = subscribe_stream(inbox, plugin, "position", handle)
    # MAVSDK calls back on its own threads.
    before = time.monotonic()
    sender = threading.Thread(target=lambda: [plugin.callbacks[sub](i, None) for i in range(1, 6)])
    sender.start()
    sender.join()
    after = time.monotonic()
    await asyncio.wait_for(four.wait(), 10.0)
    # The failure spared the rest; each item carries its receipt time on MAVSDK's thread.
    assert [(i, on_loop) for i, on_loop, _ in got] == [(1, True), (3, True), (4, True), (5, True)]
    assert all(before <= t <= after for _, _, t in got)
    assert "telemetry stream position: handling an item failed" in caplog.text
    assert "a bug in the handler" in caplog.text
    plugin.unsubscribe_position(sub)


async def test_lazy_stream_items_wait_for_a_drain_and_urgent_ones_wake_the_loop() -> None:
    plugin = _Plugin()
    got: list[int] = []
    inbox = StreamInbox(asyncio.get_running_loop())
    urgent = [False]
    sub = subscribe_stream(
        inbox, plugin, "position", lambda i, _t: got.append(i), lambda: urgent[0]
    )
    send = plugin.callbacks[sub]
    for i in (1, 2):
        await asyncio.to_thread(send, i, None)
    await asyncio.sleep(0.05)
    assert got == []  # nobody asked: no wakeup
    assert inbox.wakeups == 0
    inbox.drain()  # a reader of the vehicle takes them, in order
    assert got == [1, 2]
    urgent[0] = True
    await asyncio.to_thread(send, 3, None)
    await asyncio.to_thread(send, 4, None)
    for _ in range(100):
        if got[-1:] == [4]:
            break
        await asyncio.sleep(0.01)
    assert got == [1, 2, 3, 4]
    assert 1 <= inbox.wakeups <= 2
    # A loop that reads nothing still gets a pile of lazy items, in bounded batches.
    urgent[0] = False
    for i in range(INBOX_WAKE_AT):
        send(100 + i, None)
    await asyncio.sleep(0.05)
    assert got[-1] == 100 + INBOX_WAKE_AT - 1


async def test_a_stream_item_after_the_loop_closed_is_dropped_quietly() -> None:
    plugin = _Plugin()
    loop = asyncio.new_event_loop()
    sub = subscribe_stream(StreamInbox(loop), plugin, "position", lambda _item, _t: None)
    loop.close()
    plugin.callbacks[sub](1, None)  # MAVSDK's last item during teardown: no error


@pytest.mark.parametrize("mode", ["MANUAL", "POSCTL", "RTL", "HOLD"])
async def test_hold_leaves_pilot_and_failsafe_modes_alone(mode: str) -> None:
    # Nothing is sent (there is no link at all here), and no error: not ours to end.
    v = Vehicle(VehicleConfig())
    v.latest.flight_mode = mode
    await v.hold()


@pytest.mark.parametrize("mode", ["RTL", "LAND", "POSCTL", "MANUAL"])
async def test_no_setpoint_in_a_pilots_or_px4s_failsafe_mode_unless_a_start_enters_offboard(
    mode: str,
) -> None:
    # Fails on 338154b: the setpoint went out (MAVSDK restarts its stream, and PX4 goes back
    # to OFFBOARD by itself once its fallback clears; SITL, docs/failsafe.md).
    v = Vehicle(VehicleConfig())
    v.latest.flight_mode = mode
    with pytest.raises(VehicleError, match=f"PX4 is in {mode}"):
        await v.send_velocity(0.5, 0.0, toward=(45.0, 10.0))
    with pytest.raises(VehicleError, match=f"PX4 is in {mode}"):
        await v.send_setpoint(45.0, 10.0)
    v.set_engaging(True)  # a start or resume entering OFFBOARD ("force": true from a pilot)
    with pytest.raises(VehicleError, match="not connected"):  # past the guard
        await v.send_velocity(0.5, 0.0, toward=(45.0, 10.0))
    v.set_engaging(False)
    v._offboard_wanted = True  # flying OFFBOARD, PX4's mode not yet seen to change
    with pytest.raises(VehicleError, match="not connected"):
        await v.send_velocity(0.5, 0.0, toward=(45.0, 10.0))


@pytest.mark.parametrize("mode", ["HOLD", "OFFBOARD", "UNKNOWN"])
async def test_a_setpoint_from_nobodys_or_our_mode_is_not_refused(mode: str) -> None:
    v = Vehicle(VehicleConfig())
    v.latest.flight_mode = mode
    with pytest.raises(VehicleError, match="not connected"):  # only the link stops it
        await v.send_velocity(0.5, 0.0, toward=(45.0, 10.0))


def test_px4_leaving_offboard_by_itself_ends_the_stream_the_next_start_needs() -> None:
    from mavsdk.plugins.telemetry.telemetry import FlightMode

    v = Vehicle(VehicleConfig())
    v.latest.flight_mode = "OFFBOARD"
    v._offboard_wanted = True
    v._stream_since = 1.0
    v._on_flight_mode(FlightMode.RETURN_TO_LAUNCH, 2.0)
    assert v.flight_mode == "RTL"
    assert not v._offboard_wanted
    assert v._stream_since is None  # a start sends a new setpoint first (and is refused
    # here unless it is entering OFFBOARD)


async def test_hold_of_our_modes_needs_the_link() -> None:
    v = Vehicle(VehicleConfig())
    v.latest.flight_mode = "MISSION"
    v._mission_wanted = True  # a mission the daemon started (shadow)
    with pytest.raises(VehicleError, match="cannot hold"):
        await v.hold()
    v.latest.flight_mode = "OFFBOARD"
    with pytest.raises(VehicleError, match="cannot hold"):
        await v.hold()


async def test_hold_leaves_a_mission_the_daemon_did_not_start() -> None:
    # Fails on e5a0e61: any MISSION was "ours", so a ground station's was held.
    v = Vehicle(VehicleConfig())
    v.latest.flight_mode = "MISSION"
    await v.hold()  # no link needed: nothing is commanded


def test_gnss_quality_from_gps_info_and_raw_gps_reaches_the_snapshot() -> None:
    from types import SimpleNamespace

    from mavsdk.plugins.telemetry.telemetry import RawGps

    from companiond.vehicle.telemetry import TelemetryCache

    cache = TelemetryCache()
    cache.on_position(SimpleNamespace(latitude_deg=34.0, longitude_deg=-81.0), 1.0)
    snap = cache.snapshot(True)
    assert snap is not None
    assert (snap.gnss_fix_type, snap.gnss_satellites, snap.gnss_eph_m) == (None, None, None)
    cache.on_gps_info(SimpleNamespace(fix_type=3, num_satellites=12), 1.1)
    cache.on_raw_gps(RawGps(horizontal_uncertainty_m=0.8), 1.1)
    snap = cache.snapshot(True)
    assert snap is not None
    assert (snap.gnss_fix_type, snap.gnss_satellites, snap.gnss_eph_m) == (3, 12, 0.8)
    # The driver stopped: no fix, no accuracy; the dead-reckoned position still comes.
    cache.on_gps_info(SimpleNamespace(fix_type=0, num_satellites=0), 1.2)
    cache.on_raw_gps(RawGps(horizontal_uncertainty_m=math.nan), 1.2)
    cache.on_position(SimpleNamespace(latitude_deg=34.00001, longitude_deg=-81.0), 1.3)
    snap = cache.snapshot(True)
    assert snap is not None
    assert (snap.gnss_fix_type, snap.gnss_satellites, snap.gnss_eph_m) == (0, 0, None)
    cache.on_raw_gps(RawGps(horizontal_uncertainty_m=0.0), 1.4)
    assert cache.gnss_eph_m is None


def test_the_gnss_course_reaches_the_snapshot_fresh_and_from_a_3d_fix_only() -> None:
    import time
    from types import SimpleNamespace

    from mavsdk.plugins.telemetry.telemetry import RawGps

    from companiond.vehicle.telemetry import GNSS_COURSE_MAX_AGE_S, TelemetryCache

    cache = TelemetryCache()
    now = time.monotonic()
    cache.on_position(SimpleNamespace(latitude_deg=34.0, longitude_deg=-81.0), now)
    cache.on_gps_info(SimpleNamespace(fix_type=3, num_satellites=12), now)
    cache.on_raw_gps(RawGps(velocity_m_s=2.0, cog_deg=91.5, horizontal_uncertainty_m=0.8), now)
    snap = cache.snapshot(True)
    assert snap is not None
    assert snap.gnss_course_rad is not None
    assert math.degrees(snap.gnss_course_rad) == pytest.approx(91.5)
    assert snap.gnss_speed_m_s == pytest.approx(2.0)
    # GPS_RAW_INT's UINT16_MAX (unknown) as MAVSDK hands it on: no course, not the last.
    cache.on_raw_gps(RawGps(velocity_m_s=2.0, cog_deg=655.35, horizontal_uncertainty_m=0.8), now)
    snap = cache.snapshot(True)
    assert snap is not None
    assert (snap.gnss_course_rad, snap.gnss_speed_m_s) == (None, None)
    # A stale course is none; so is one without a 3D fix.
    cache.on_raw_gps(RawGps(velocity_m_s=2.0, cog_deg=10.0), now - GNSS_COURSE_MAX_AGE_S - 0.5)
    snap = cache.snapshot(True)
    assert snap is not None
    assert snap.gnss_course_rad is None
    cache.on_raw_gps(RawGps(velocity_m_s=2.0, cog_deg=10.0), time.monotonic())
    cache.on_gps_info(SimpleNamespace(fix_type=2, num_satellites=5), time.monotonic())
    snap = cache.snapshot(True)
    assert snap is not None
    assert snap.gnss_course_rad is None
