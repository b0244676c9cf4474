"""PX4's status texts for people: de-duplicated, rate-limited, the serious ones kept."""

from __future__ import annotations

import logging

from mavsdk.plugins.telemetry.telemetry import StatusText, StatusTextType

from companiond.vehicle.statustext import AutopilotMessages, severity_of


def test_a_repeat_is_counted_not_said_again_until_its_window_ends() -> None:
    m = AutopilotMessages(repeat_s=30.0)
    first = m.take(StatusTextType.CRITICAL, "Geofence violation", now=0.0, unix=100.0)
    assert first is not None
    assert first.line() == "PX4 critical: Geofence violation"
    assert first.level == logging.CRITICAL
    # PX4 says it each second while it lasts: held back, counted.
    for i in range(1, 10):
        assert m.take(StatusTextType.CRITICAL, "Geofence violation", now=float(i)) is None
    again = m.take(StatusTextType.CRITICAL, "Geofence violation", now=31.0, unix=131.0)
    assert again is not None
    assert again.repeats == 9
    assert again.line() == "PX4 critical: Geofence violation (9 repeats)"
    assert m.as_list() == [
        {"t": 100.0, "severity": "critical", "text": "Geofence violation", "repeats": 0},
        {"t": 131.0, "severity": "critical", "text": "Geofence violation", "repeats": 9},
    ]


def test_a_burst_is_rate_limited_but_an_error_still_goes_out() -> None:
    m = AutopilotMessages(window_s=10.0, burst=3, keep=10)
    said = [m.take(StatusTextType.WARNING, f"warning {i}", now=0.1 * i) for i in range(6)]
    assert [s is not None for s in said] == [True, True, True, False, False, False]
    # A failsafe's text (error and worse) is not held back by the rate limit.
    # The next one out says how many were held back.
    failsafe = m.take(StatusTextType.CRITICAL, "Failsafe: no global position", now=0.7)
    assert failsafe is not None
    assert failsafe.suppressed == 3
    assert failsafe.line().endswith("(3 other texts held back)")
    assert m.take(StatusTextType.WARNING, "warning 7", now=5.0) is None  # 4 in the window
    later = m.take(StatusTextType.WARNING, "warning 9", now=11.0)
    assert later is not None
    assert later.suppressed == 1
    assert m.dropped == 4


def test_info_is_logged_but_not_kept_and_bad_input_is_harmless() -> None:
    m = AutopilotMessages(min_severity="warning")
    info = m.take(StatusTextType.INFO, "Armed by external command", now=0.0)
    assert info is not None
    assert info.level == logging.INFO
    assert m.as_list() == []
    # One line, bounded; an empty text is nothing; an unknown severity is a warning.
    long = m.take(7, "x" * 500 + "\nsecond line", now=1.0)
    assert long is not None
    assert "\n" not in long.text
    assert len(long.text) == 200
    assert m.take(StatusTextType.WARNING, "   ", now=2.0) is None
    assert severity_of(42) == "warning"
    assert severity_of("nonsense") == "warning"
    assert severity_of(StatusTextType.EMERGENCY) == "emergency"


def test_mavsdks_status_text_reaches_the_vehicles_log_and_events(caplog) -> None:  # type: ignore[no-untyped-def]
    from companiond.config import VehicleConfig
    from companiond.vehicle.session import Vehicle

    v = Vehicle(VehicleConfig())
    events: list[tuple[str, str]] = []
    v.on_event(lambda kind, text: events.append((kind, text)))
    with caplog.at_level(logging.INFO, logger="companiond.vehicle.session"):
        v._on_status_text(StatusText(StatusTextType.CRITICAL, "Geofence violation"), 1.0)
        v._on_status_text(StatusText(StatusTextType.CRITICAL, "Geofence violation"), 2.0)
        v._on_status_text(object(), 3.0)  # malformed: ignored
    assert events == [("autopilot_text", "PX4 critical: Geofence violation")]
    assert [r.getMessage() for r in caplog.records if "PX4" in r.getMessage()] == [
        "PX4 critical: Geofence violation"
    ]
    assert v.messages.as_list()[0]["text"] == "Geofence violation"
