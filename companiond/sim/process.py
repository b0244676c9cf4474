"""The simulated boat as a subprocess (`python -m companiond sim`): tests, benches, the demo.

    async with sim_process(wind=7.0, wind_from=45.0) as sim:
        await mavsdk.add_any_connection(sim.mavsdk_url)
        await sim.freeze_gps(True)
        ...

Options (keyword → command-line flag; see `companiond sim --help`):
    wind, wind_from          mean wind, m/s and where it blows from (degrees)
    current, current_to      mean current, m/s and where it flows to (degrees)
    no_gusts=True            a steady wind
    gust                     the gusts' std of the wind speed, share of the mean (0.15)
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
    battery_drain_pct_per_min  the battery drains at this rate (default 0: it stays full)
    wheel_long_scale, wheel_long_offset, wheel_trans_scale, wheel_trans_offset
                             the paddle wheels read scale × true water speed + offset (m/s),
                             per axis (default 1 and 0: exact)
    wind_angle_offset, wind_speed_factor
                             the anemometer's angle reads this many degrees clockwise of the
                             truth, its speed this factor of it (default 0 and 1)
    wheel_fouling_per_hour   both wheel scales drop by this share per hour (default 0)
    shallow=(lat, lon, radius_m, depth_m)  a shallow patch in the lake bed (or a list of them)
    fence_action="hold"      leaving the fence switches to HOLD (default "warn", GF_ACTION 1)
    serial_link              also symlink the NMEA pty at this path
    truth                    where the truth log goes (default: a temp file, see .truth_path)
    mavlink                  any pymavlink address instead of the default below (a serial
                             device, or `udpout:127.0.0.1:PORT` to reuse a port; `.port` is
                             then that port, or 0 when the address is not UDP)
By default the MAVLink port is a fresh free UDP port on 127.0.0.1; the sim sends to it
(`udpout:`), so MAVSDK listens with `.mavsdk_url` = `udpin://127.0.0.1:PORT`.

Faults, switched live. Each call is a request on the sim's control socket (a Unix socket in
the sim's temp dir, JSON lines, see `companiond.sim.control`) and returns once the sim has
applied it; each is idempotent. A refused request (a bad value) raises `SimControlError` and
leaves the sim running. The same methods, synchronous, are on the in-process `SimBoat`.
    await sim.set_link(up)                  the radio, both directions
    await sim.set_link_directions(downlink, uplink)
        downlink False: everything the vehicle sends (heartbeats, telemetry, acks) is lost;
        uplink False: everything the GCS sends (setpoints, commands) is lost.
        set_link(x) is set_link_directions(x, x).
    await sim.freeze_gps(frozen, healthy=True)
        GLOBAL_POSITION_INT, LOCAL_POSITION_NED, GPS_RAW_INT (and VFR_HUD's ground speed)
        go on at their rates, time stamps advancing, with position and velocity held where
        they were at the freeze; the heading (the compass) stays live. healthy=False also
        clears SYS_STATUS's GPS health bit (MAVSDK: is_global_position_ok False) and
        GPS_RAW_INT reports no fix. The autopilot flies on its live estimate: the boat moves.
    await sim.pilot_mode(mode) -> bool      an RC pilot flips the mode switch
        MANUAL, POSCTL, HOLD, OFFBOARD, MISSION. In MANUAL and POSCTL nobody is on the
        sticks: no thrust, the boat drifts. OFFBOARD is taken only while offboard setpoints
        stream (else False, mode unchanged), MISSION only with a mission (else False).
    await sim.gcs_mission([(lat, lon), ...], arm=True) -> int
                                            a ground station on another link uploads a
                                            mission of its own (and arms): a pilot's MISSION
    await sim.refuse_modes({"HOLD", ...}, result="TEMPORARILY_REJECTED")
        DO_SET_MODE (MAVSDK's offboard.stop, action.hold, set mode; MISSION_START for
        MISSION) to those modes is answered with result: TEMPORARILY_REJECTED, DENIED,
        UNSUPPORTED, FAILED, or NONE (no COMMAND_ACK, MAVSDK times out). set() clears.
    await sim.refuse_arm(refuse)            arming answered TEMPORARILY_REJECTED
    await sim.slow_arm(seconds)             arming (and its ACK) completes `seconds` after
                                            the request; a disarm meanwhile cancels it
    await sim.reset_origin(lat, lon)
        PX4's EKF origin reset: GPS_GLOBAL_ORIGIN and HOME_POSITION move there (and are sent
        at once), LOCAL_POSITION_NED is relative to it, local (frame 1) offboard setpoints
        are read in it. The boat does not move; the truth log keeps the start origin.
    await sim.set_battery(percent)          SYS_STATUS and BATTERY_STATUS report it (it
                                            drains on at battery_drain_pct_per_min)
    await sim.set_depth(depth_m)            the sounder (DPT/DBT) and the truth's `depth`
                                            read this everywhere; None: the lake bed again
    await sim.silence(sounder=True, battery=True)
                                            a sensor that stops: no DPT/DBT (the other
                                            instruments talk on), no BATTERY_STATUS and
                                            SYS_STATUS's remaining -1; False: back again
    await sim.set_wind(speed, from_deg), await sim.set_current(speed, to_deg)
    await sim.set_instrument_faults(wheel_long_scale=1.15, wind_angle_offset_deg=8.0, ...)
                                            change some instrument errors (the fields of
                                            `companiond.sim.instrument_faults.InstrumentFaults`)
    await sim.status() -> dict              mode, armed, link, gps, refusals, origin,
                                            battery, depth, fence, setpoint age, position
Geofence: the sim takes a fence upload (MAVSDK's Geofence plugin: MISSION_COUNT with
mission_type 1, polygon vertices 5001/5002, circles 5003/5004), gives it back
(MISSION_REQUEST_LIST type 1) and clears it (MISSION_CLEAR_ALL type 1). Leaving it (outside
every inclusion, or inside an exclusion; on the autopilot's estimate) sends the STATUSTEXT
"Geofence violated" (PX4's GF_ACTION 1, a warning); with fence_action="hold" the boat goes
to HOLD ("Geofence violated: Hold"). Coming back sends "Geofence: back inside".
HOLD stops the jet: the boat drifts with the current and the wind.

SIGUSR1 still toggles the link both ways (for humans at a shell). The process gets SIGTERM
on exit (then SIGKILL after 5 s), also when the test fails.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import socket
import sys
import tempfile
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from companiond.aio import dies_with_parent, stop_process

STARTUP_TIMEOUT_S = 20.0
CONTROL_TIMEOUT_S = 5.0


class SimControlError(RuntimeError):
    """The sim refused a control request (its reason), or the channel failed."""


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
    control_path: Path | None = None
    link_up: bool = True
    _lock: asyncio.Lock = field(default_factory=asyncio.Lock)
    _stream: tuple[asyncio.StreamReader, asyncio.StreamWriter] | None = None

    @property
    def mavsdk_url(self) -> str:
        """The MAVSDK connection URL that pairs with the sim."""
        return f"udpin://127.0.0.1:{self.port}"

    @property
    def pid(self) -> int:
        """The process id."""
        return self.process.pid

    async def request(self, op: str, **args: Any) -> Any:
        """Send one control request and wait for the sim's reply; its result."""
        async with self._lock:
            try:
                if self._stream is None:
                    if self.control_path is None:
                        raise SimControlError("this sim has no control socket")
                    self._stream = await asyncio.open_unix_connection(str(self.control_path))
                reader, writer = self._stream
                writer.write(json.dumps({"op": op, **args}).encode() + b"\n")
                await writer.drain()
                line = await asyncio.wait_for(reader.readline(), CONTROL_TIMEOUT_S)
            except (OSError, TimeoutError) as exc:
                self._drop_stream()
                raise SimControlError(f"{op}: control channel failed: {exc!r}") from exc
            if not line:
                self._drop_stream()
                raise SimControlError(f"{op}: the sim closed its control channel")
        reply = json.loads(line)
        if not reply.get("ok"):
            raise SimControlError(str(reply.get("error")))
        return reply.get("result")

    def _drop_stream(self) -> None:
        if self._stream is not None:
            self._stream[1].close()
            self._stream = None

    async def set_link(self, up: bool) -> None:
        """Bring the simulated MAVLink radio down (False) or back up (True), both ways."""
        await self.set_link_directions(up, up)

    async def set_link_directions(self, downlink: bool, uplink: bool) -> None:
        """Cut (False) or restore each direction: downlink vehicle → GCS, uplink GCS → vehicle."""
        await self.request("set_link_directions", downlink=downlink, uplink=uplink)
        self.link_up = downlink and uplink

    async def freeze_gps(self, frozen: bool, healthy: bool = True) -> None:
        """Hold the reported position where it is now (frozen), and maybe its health bit."""
        await self.request("freeze_gps", frozen=frozen, healthy=healthy)

    async def set_gnss(
        self, fix_type: int, satellites: int | None = None, eph_m: float | None = None
    ) -> None:
        """What the GNSS reports from now on (fix 0: PX4's `sensor_gps_sim stop`)."""
        await self.request("set_gnss", fix_type=fix_type, satellites=satellites, eph_m=eph_m)

    async def pilot_mode(self, mode: str) -> bool:
        """An RC pilot switches to `mode`; False if PX4 would not take it."""
        return bool(await self.request("pilot_mode", mode=mode))

    async def gcs_mission(self, waypoints: list[tuple[float, float]], *, arm: bool = False) -> int:
        """A ground station on another link uploads a mission (and arms, with `arm`)."""
        result = await self.request("gcs_mission", waypoints=[list(p) for p in waypoints], arm=arm)
        return int(result)

    async def refuse_modes(
        self, modes: set[str] | frozenset[str], result: str = "TEMPORARILY_REJECTED"
    ) -> None:
        """Refuse DO_SET_MODE to `modes` with `result` (NONE: no ack); an empty set clears."""
        await self.request("refuse_modes", modes=sorted(modes), result=result)

    async def refuse_arm(self, refuse: bool) -> None:
        """Refuse arming (TEMPORARILY_REJECTED) or accept it again."""
        await self.request("refuse_arm", refuse=refuse)

    async def slow_arm(self, seconds: float) -> None:
        """Arming completes `seconds` after it is asked for (0: at once)."""
        await self.request("slow_arm", seconds=seconds)

    async def reset_origin(self, lat: float, lon: float) -> None:
        """Reset PX4's EKF origin (and home) to (lat, lon); the boat does not move."""
        await self.request("reset_origin", lat=lat, lon=lon)

    async def set_battery(self, percent: float) -> None:
        """The battery reports `percent` from now on (then drains at the configured rate)."""
        await self.request("set_battery", percent=percent)

    async def set_depth(self, depth_m: float | None) -> None:
        """The sounder reads `depth_m` everywhere; None: the bathymetry again."""
        await self.request("set_depth", depth_m=depth_m)

    async def silence(self, *, sounder: bool | None = None, battery: bool | None = None) -> None:
        """Stop (True) or restart (False) the sounder's DPT/DBT or the battery report."""
        await self.request("silence", sounder=sounder, battery=battery)

    async def set_wind(self, speed_m_s: float, from_deg: float) -> None:
        """Change the mean wind."""
        await self.request("set_wind", speed_m_s=speed_m_s, from_deg=from_deg)

    async def set_current(self, speed_m_s: float, to_deg: float) -> None:
        """Change the mean current."""
        await self.request("set_current", speed_m_s=speed_m_s, to_deg=to_deg)

    async def set_instrument_faults(self, **changes: float) -> dict[str, float]:
        """Change some of the instruments' errors (`InstrumentFaults` fields); the new set."""
        result = await self.request("set_instrument_faults", **changes)
        assert isinstance(result, dict)
        return result

    async def status(self) -> dict[str, Any]:
        """The sim's own view: mode, armed, link, gps, refusals, origin, battery, fence..."""
        result = await self.request("status")
        assert isinstance(result, dict)
        return result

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
        elif key == "shallow":
            patches = [value] if value and not isinstance(value[0], tuple | list) else value
            for patch in patches:
                argv += [flag, ",".join(str(x) for x in patch)]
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
        control_path = tmpdir / "control.sock"
        argv = [
            sys.executable,
            "-m",
            "companiond",
            "sim",
            "--mavlink",
            str(mavlink),
            "--truth",
            str(truth),
            "--control",
            str(control_path),
            *_argv(options),
        ]
        with stderr_path.open("wb") as err:
            env = dict(os.environ, PYTHONUNBUFFERED="1")
            proc = await asyncio.create_subprocess_exec(
                *argv,
                stdout=asyncio.subprocess.PIPE,
                stderr=err,
                env=env,
                preexec_fn=dies_with_parent(),
            )
        try:
            pty_path = await asyncio.wait_for(_read_banner(proc), STARTUP_TIMEOUT_S)
        except BaseException as exc:
            await _stop(proc)
            raise RuntimeError(
                f"companiond sim did not start: {exc!r}\n{stderr_path.read_text(errors='replace')}"
            ) from exc
        sim = SimProcess(proc, port, pty_path, truth, stderr_path, control_path)
        try:
            yield sim
        finally:
            sim._drop_stream()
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
    await stop_process(proc)
    if proc.stdout is not None:
        with contextlib.suppress(Exception):
            await proc.stdout.read()
