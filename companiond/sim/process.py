"""The simulated boat as a subprocess (`python -m companiond sim`): tests, benches, the demo.

    async with sim_process(wind=7.0, wind_from=45.0) as sim:
        await mavsdk.add_any_connection(sim.mavsdk_url)
        ...

Options (keyword → command-line flag; see `companiond sim --help`):
    wind, wind_from          mean wind, m/s and where it blows from (degrees)
    current, current_to      mean current, m/s and where it flows to (degrees)
    no_gusts=True            a steady wind
    uniform_current=True     no spatial or temporal variation of the current
    current_variation, current_turn
                             the current's spatial variation: ± share of speed, ± degrees
    steady_current=True      that variation frozen in time (a river)
    current_scale            × the variation's wavelengths (80-300 m at 1)
    seed                     seed of every random process (default 0)
    origin=(lat, lon)        start position / local NED origin (default Lake Murray, SC)
    heading                  initial heading, degrees
    corrupt_rate             fraction of NMEA lines damaged (bad checksum, garbage, cut)
    dropout_every, dropout_s instrument silences: every S seconds, for D seconds
    gps_sigma                GPS random-walk error, m (default 0.3)
    mwv_unit="M"             the anemometer's MWV speed in m/s instead of knots (N)
    serial_link              also symlink the NMEA pty at this path
    truth                    where the truth log goes (default: a temp file, see .truth_path)
    mavlink                  any pymavlink address instead of the default below (a serial
                             device, or `udpout:127.0.0.1:PORT` to reuse a port; `.port` is
                             then that port, or 0 when the address is not UDP)
By default the MAVLink port is a fresh free UDP port on 127.0.0.1; the sim sends to it
(`udpout:`), so MAVSDK listens with `.mavsdk_url` = `udpin://127.0.0.1:PORT`.

Simulated link loss: `await sim.set_link(False)` (SIGUSR1 to the process, which toggles the
MAVLink link both ways; `set_link` tracks the state so it is idempotent).
The process gets SIGTERM on exit (then SIGKILL after 5 s), also when the test fails.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import socket
import sys
import tempfile
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

STARTUP_TIMEOUT_S = 20.0


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class SimProcess:
    """A running `companiond sim` subprocess and where to reach it."""

    process: asyncio.subprocess.Process
    port: int
    pty_path: str
    truth_path: Path
    stderr_path: Path
    link_up: bool = True
    _lock: asyncio.Lock = field(default_factory=asyncio.Lock)

    @property
    def mavsdk_url(self) -> str:
        """The MAVSDK connection URL that pairs with the sim."""
        return f"udpin://127.0.0.1:{self.port}"

    @property
    def pid(self) -> int:
        """The process id."""
        return self.process.pid

    async def set_link(self, up: bool) -> None:
        """Bring the simulated MAVLink radio down (False) or back up (True)."""
        async with self._lock:
            if up != self.link_up:
                self.process.send_signal(signal.SIGUSR1)
                self.link_up = up
                # Let the sim's loop (50 Hz) see the signal before the caller goes on.
                await asyncio.sleep(0.05)

    def truth(self) -> list[dict[str, Any]]:
        """Every complete truth record written so far (flushed about once a second)."""
        records: list[dict[str, Any]] = []
        if not self.truth_path.exists():
            return records
        for line in self.truth_path.read_text(encoding="utf-8").splitlines():
            with contextlib.suppress(json.JSONDecodeError):
                records.append(json.loads(line))
        return records

    def last_truth(self) -> dict[str, Any] | None:
        """The latest truth record, or None."""
        records = self.truth()
        return records[-1] if records else None

    def stderr_text(self) -> str:
        """What the sim has logged so far (for assertion messages)."""
        try:
            return self.stderr_path.read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""


def _udp_port(address: str) -> int:
    """The port of a `udpout:HOST:PORT` / `udpin:HOST:PORT` address, else 0 (not UDP)."""
    scheme, _, rest = address.partition(":")
    if scheme in ("udpout", "udpin", "udp") and rest.rpartition(":")[2].isdigit():
        return int(rest.rpartition(":")[2])
    return 0


def _argv(options: dict[str, Any]) -> list[str]:
    argv: list[str] = []
    for key, value in options.items():
        flag = "--" + key.replace("_", "-")
        if value is True:
            argv.append(flag)
        elif value is False or value is None:
            continue
        elif key == "origin":
            lat, lon = value
            argv += [flag, f"{lat},{lon}"]
        else:
            argv += [flag, str(value)]
    return argv


@contextlib.asynccontextmanager
async def sim_process(**options: Any) -> AsyncIterator[SimProcess]:
    """Start `python -m companiond sim` on a free UDP port; stop and reap it on exit."""
    with tempfile.TemporaryDirectory(prefix="companiond-sim-") as tmp:
        tmpdir = Path(tmp)
        mavlink = options.pop("mavlink", None)
        port = free_udp_port() if mavlink is None else _udp_port(str(mavlink))
        if mavlink is None:
            mavlink = f"udpout:127.0.0.1:{port}"
        truth = Path(options.pop("truth", tmpdir / "truth.jsonl"))
        stderr_path = tmpdir / "sim.stderr"
        argv = [
            sys.executable,
            "-m",
            "companiond",
            "sim",
            "--mavlink",
            str(mavlink),
            "--truth",
            str(truth),
            *_argv(options),
        ]
        with stderr_path.open("wb") as err:
            env = dict(os.environ, PYTHONUNBUFFERED="1")
            proc = await asyncio.create_subprocess_exec(
                *argv, stdout=asyncio.subprocess.PIPE, stderr=err, env=env
            )
        try:
            pty_path = await asyncio.wait_for(_read_banner(proc), STARTUP_TIMEOUT_S)
        except BaseException as exc:
            await _stop(proc)
            raise RuntimeError(
                f"companiond sim did not start: {exc!r}\n{stderr_path.read_text(errors='replace')}"
            ) from exc
        sim = SimProcess(proc, port, pty_path, truth, stderr_path)
        try:
            yield sim
        finally:
            await _stop(proc)


async def _read_banner(proc: asyncio.subprocess.Process) -> str:
    assert proc.stdout is not None
    pty_path = ""
    while True:
        raw = await proc.stdout.readline()
        if not raw:
            raise RuntimeError(f"sim exited early (code {await proc.wait()})")
        line = raw.decode().strip()
        if line.startswith("NMEA serial:"):
            pty_path = line.split(":", 1)[1].strip()
        elif line == "ready":
            return pty_path


async def _stop(proc: asyncio.subprocess.Process) -> None:
    if proc.returncode is None:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signal.SIGTERM)
        try:
            await asyncio.wait_for(proc.wait(), 5.0)
        except TimeoutError:
            with contextlib.suppress(ProcessLookupError):
                proc.kill()
            await proc.wait()
    if proc.stdout is not None:
        with contextlib.suppress(Exception):
            await proc.stdout.read()
