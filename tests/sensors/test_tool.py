"""`companiond nmea record|replay` end to end, through the real argument parser."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from companiond.cli import main
from companiond.sensors.nmea import with_checksum
from tests.sensors.conftest import Pty


def test_replay_prints_readings_as_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "s.nmea"
    log.write_text("1.0 $WIMWV,214.8,R,0.1,K,A*28\n2.0 sonar $IIDPT,4.1,0.0*45\n3.0 $XY*00\n")
    assert main(["nmea", "replay", str(log), "--fast"]) == 0
    out, err = capsys.readouterr()
    rows = [json.loads(line) for line in out.splitlines()]
    assert [r["type"] for r in rows] == ["Wind", "Depth"]
    assert rows[1]["depth_m"] == 4.1
    assert rows[1]["port"] == "sonar"
    assert '"bad_checksum": 1' in err


def test_replay_of_a_missing_file_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["nmea", "replay", str(tmp_path / "nope.nmea"), "--fast"]) == 1
    assert "nope.nmea" in capsys.readouterr().err


def test_record_a_port_for_a_while(
    ptys: Callable[[], Pty], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pty = ptys()
    out = tmp_path / "field.nmea"
    stop = threading.Event()

    def instrument() -> None:
        line = with_checksum("WIMWV,90.0,R,4.0,M,A") + "\r\n"
        while not stop.is_set():
            pty.write(line)
            time.sleep(0.1)

    writer = threading.Thread(target=instrument)
    writer.start()
    try:
        code = main(
            [
                "nmea",
                "record",
                "--port",
                pty.path,
                "--name",
                "ws",
                "--out",
                str(out),
                "--seconds",
                "2.0",
                "--print",
            ]
        )
    finally:
        stop.set()
        writer.join()
    assert code == 0
    lines = out.read_text().splitlines()
    assert len(lines) >= 3
    assert all(ln.split(" ")[1] == "ws" for ln in lines)
    printed = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert printed
    assert printed[0]["speed_m_s"] == 4.0


def test_record_needs_a_port(tmp_path: Path) -> None:
    assert main(["nmea", "record", "--out", str(tmp_path / "x.nmea"), "--seconds", "0"]) == 2


def test_replay_reads_a_serial_terminal_capture_and_says_why_lines_were_dropped(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Fails on e5a0e61: "HH:MM:SS.mmm: <- $..." was not a time, every line was malformed.
    log = tmp_path / "cutecom.log"
    log.write_text(
        "23:59:59.500: <- $WIMWV,214.8,R,0.1,K,A*28\n"
        "23:59:59.750: -> AT+RESET\n"
        "23:59:59.900: -> $PSTOP*00\n"
        "00:00:00.125: <- $SDDPT,4.5,0.3*55\n"
        "00:00:00.250: <- $SDDPT,4.5,0.3*00\n",
        encoding="ascii",
    )
    assert main(["nmea", "replay", str(log), "--fast"]) == 0
    out, err = capsys.readouterr()
    readings = [json.loads(line) for line in out.splitlines()]
    assert [r["type"] for r in readings] == ["Wind", "Depth"]
    # Past midnight: the second reading is 0.625 s after the first, not a day before.
    assert readings[1]["t"] - readings[0]["t"] == pytest.approx(0.625, abs=1e-3)
    assert "serial-terminal captures" in err
    assert (
        "dropped 3 lines: 2 sent by the terminal (->), not received; "
        "1 a wrong, missing or unreadable checksum"
    ) in err
