"""Dropped NMEA lines reach the log above DEBUG (once a minute) and the telemetry."""

from __future__ import annotations

import logging

import pytest

from companiond.published import SensorCountsOut
from companiond.sensors.counting import DROP_SUMMARY_S, LineCounter
from companiond.sensors.nmea import with_checksum


def test_dropped_lines_are_summarised_once_a_minute(caplog: pytest.LogCaptureFixture) -> None:
    now = [100.0]
    counter = LineCounter("wind", None)
    counter.clock = lambda: now[0]
    caplog.set_level(logging.INFO, "companiond.sensors.counting")
    bad = b"$WIMWV,214.8,R,0.1,K,A*00"
    for _ in range(50):  # 50 bad checksums within the minute: one line, the first
        counter.handle([bad], now[0])
        now[0] += 0.5
    assert sum("dropped" in r.getMessage() for r in caplog.records) == 1
    now[0] = 100.0 + DROP_SUMMARY_S + 1
    counter.handle([bad, with_checksum("WIMWV,10,R,900,M,A").encode()], now[0])
    summaries = [r for r in caplog.records if "more lines dropped" in r.getMessage()]
    assert len(summaries) == 1
    assert summaries[0].levelno == logging.WARNING
    assert "50 more lines dropped" in summaries[0].getMessage()
    assert "51 bad checksum" in summaries[0].getMessage()
    # Unknown sentences (another talker on the bus) are no fault: never summarised.
    for _ in range(5):
        now[0] += DROP_SUMMARY_S
        counter.handle([with_checksum("GPZDA,1,2,3").encode()], now[0])
    assert len([r for r in caplog.records if "more lines dropped" in r.getMessage()]) == 1


def test_telemetry_counts_overlong_and_non_ascii_lines() -> None:
    counter = LineCounter("wind", None)
    counter.count_error("overlong", "too long")
    counter.count_error("non_ascii", "bytes")
    counter.count_error("non_ascii", "bytes")
    out = SensorCountsOut.of(counter.snapshot(connected=True))
    assert (out.overlong, out.non_ascii) == (1, 2)
