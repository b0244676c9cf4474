"""Unit-level checks of the vehicle link: setpoint validation and the watchdog's logic."""

from __future__ import annotations

import asyncio
import contextlib
import math
import threading
import time
from collections.abc import AsyncIterator

import pytest

from companiond.config import VehicleConfig
from companiond.vehicle import Vehicle, VehicleError, Watchdog, validate_setpoint
from companiond.vehicle.telemetry import run_stream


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


def test_watchdog_thread_fires_while_main_thread_blocks() -> None:
    fired: list[tuple[float, str]] = []
    done = threading.Event()

    def on_trip(late: float) -> bool:
        fired.append((late, threading.current_thread().name))
        done.set()
        return True

    wd = Watchdog(0.2, on_trip, poll_s=0.01)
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

    wd = Watchdog(0.3, on_trip, poll_s=0.01)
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


async def test_a_failing_stream_is_logged_and_restarted(caplog: pytest.LogCaptureFixture) -> None:
    calls = 0
    got: list[int] = []

    async def subscribe() -> AsyncIterator[int]:
        nonlocal calls
        calls += 1
        if calls == 1:
            raise RuntimeError("stream broke")
        yield calls
        # ...and then the stream simply ends, which is just as bad.

    two = asyncio.Event()

    def handle(item: int) -> None:
        got.append(item)
        if len(got) >= 2:
            two.set()

    task = asyncio.create_task(run_stream("test", subscribe, handle))
    try:
        await asyncio.wait_for(two.wait(), 10.0)
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
    assert got[:2] == [2, 3]
    assert "telemetry stream test failed" in caplog.text
    assert "telemetry stream test ended" in caplog.text


@pytest.mark.parametrize("mode", ["MANUAL", "POSCTL", "RTL", "HOLD"])
async def test_hold_leaves_pilot_and_failsafe_modes_alone(mode: str) -> None:
    # Nothing is sent (there is no link at all here), and no error: not ours to end.
    v = Vehicle(VehicleConfig())
    v.latest.flight_mode = mode
    await v.hold()


async def test_hold_of_our_modes_needs_the_link() -> None:
    v = Vehicle(VehicleConfig())
    v.latest.flight_mode = "MISSION"
    with pytest.raises(VehicleError, match="cannot hold"):
        await v.hold()
