"""Run the simulated boat: `SimBoat(options)` in-process, or `run_cli` for `companiond sim`.

One loop at the integration rate (50 Hz by default) against wall-clock time with absolute
deadlines: each step polls the MAVLink link, advances the world, sends what telemetry is due,
feeds the instruments and logs the truth. If the loop falls behind (a stalled machine), it
integrates the missed steps to catch up, at most one second's worth, then re-anchors.

Truth log (`--truth FILE`): one JSON object per line at 10 Hz with
`t` (Unix seconds), `sim_t` (s since start), `n`, `e` (m, local NED around the origin),
`lat`, `lon` (degrees), `heading` (degrees 0-360), `u`, `v` (m/s through the water, forward
and starboard), `r` (deg/s), `vn`, `ve` (m/s over ground), `current_n`, `current_e` (m/s,
water motion at the boat), `wind_n`, `wind_e` (m/s, air motion), `depth` (m), `mode`, `armed`.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, Self

from companiond import geo
from companiond.aio import stop_task
from companiond.sim.autopilot import Autopilot
from companiond.sim.environment import Bathymetry, CurrentField, Wind
from companiond.sim.mavlink import MavlinkEndpoint
from companiond.sim.nmea import Faults, Instruments
from companiond.sim.physics import HullState
from companiond.sim.world import GpsNoise, Truth, World

log = logging.getLogger(__name__)

DEFAULT_ORIGIN = (34.0500, -81.2100)  # Lake Murray, SC


@dataclass(frozen=True, slots=True)
class SimOptions:
    """Everything `companiond sim` can be told; the defaults are a calm day on Lake Murray."""

    mavlink: str = "udpout:127.0.0.1:14540"
    origin: tuple[float, float] = DEFAULT_ORIGIN
    heading_deg: float = 0.0  # initial heading
    wind_m_s: float = 0.0
    wind_from_deg: float = 0.0
    current_m_s: float = 0.0
    current_to_deg: float = 0.0
    gusts: bool = True
    uniform_current: bool = False
    # The current's spatial variation: relative speed (±) and set (± degrees); frozen in
    # time when steady (a river whose bends a force map can learn).
    current_variation: float = 0.15
    current_turn_deg: float = 10.0
    steady_current: bool = False
    current_scale: float = 1.0  # of its wavelengths (80-300 m at 1)
    seed: int = 0
    rate_hz: float = 50.0
    serial_link: Path | None = None
    truth: Path | None = None
    truth_rate_hz: float = 10.0
    corrupt_rate: float = 0.0
    dropout_every_s: float = 0.0
    dropout_s: float = 0.0
    gps_sigma_m: float = 0.3
    mwv_unit: str = "N"  # the anemometer's speed unit: N knots, M m/s

    def __post_init__(self) -> None:
        lat, lon = self.origin
        if not geo.valid_lat_lon(lat, lon):
            raise ValueError(f"origin ({lat}, {lon}) is not a valid lat/lon")
        checks = {
            "wind_m_s": (self.wind_m_s, 0.0, 60.0),
            "current_m_s": (self.current_m_s, 0.0, 5.0),
            "current_variation": (self.current_variation, 0.0, 0.95),
            "current_turn_deg": (self.current_turn_deg, 0.0, 180.0),
            "current_scale": (self.current_scale, 0.1, 10.0),
            "rate_hz": (self.rate_hz, 50.0, 1000.0),
            "truth_rate_hz": (self.truth_rate_hz, 0.1, 1000.0),
            "corrupt_rate": (self.corrupt_rate, 0.0, 1.0),
            "dropout_every_s": (self.dropout_every_s, 0.0, 1e6),
            "dropout_s": (self.dropout_s, 0.0, 1e6),
            "gps_sigma_m": (self.gps_sigma_m, 0.0, 100.0),
        }
        for name, (value, lo, hi) in checks.items():
            if not (math.isfinite(value) and lo <= value <= hi):
                raise ValueError(f"{name} = {value!r}: expected a number in [{lo}, {hi}]")
        if self.mwv_unit not in ("N", "M"):
            raise ValueError(f"mwv_unit = {self.mwv_unit!r}: expected N (knots) or M (m/s)")
        for name in ("heading_deg", "wind_from_deg", "current_to_deg"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be a finite angle in degrees")


def build_world(o: SimOptions) -> World:
    """A fresh World for the options."""
    return World(
        origin=geo.Origin(*o.origin),
        current=CurrentField(
            o.current_m_s,
            o.current_to_deg,
            amplitude=o.current_variation,
            turn_deg=o.current_turn_deg,
            uniform=o.uniform_current,
            seed=o.seed,
            steady=o.steady_current,
            scale=o.current_scale,
        ),
        wind=Wind(o.wind_m_s, o.wind_from_deg, gusts=o.gusts, seed=o.seed),
        bathymetry=Bathymetry(seed=o.seed),
        gps=GpsNoise(sigma_m=o.gps_sigma_m, seed=o.seed),
        state=HullState(psi=math.radians(o.heading_deg) % (2.0 * math.pi)),
        autopilot=Autopilot(),
    )


def truth_record(tr: Truth) -> dict[str, object]:
    """One truth-log line as a JSON-ready dict (see the module docstring for the fields)."""
    return {
        "t": round(time.time(), 3),
        "sim_t": round(tr.t, 3),
        "n": round(tr.n, 3),
        "e": round(tr.e, 3),
        "lat": round(tr.lat, 8),
        "lon": round(tr.lon, 8),
        "heading": round(geo.heading_deg(tr.heading), 2),
        "u": round(tr.u, 3),
        "v": round(tr.v, 3),
        "r": round(math.degrees(tr.r), 2),
        "vn": round(tr.vn, 3),
        "ve": round(tr.ve, 3),
        "current_n": round(tr.current_n, 3),
        "current_e": round(tr.current_e, 3),
        "wind_n": round(tr.wind_n, 3),
        "wind_e": round(tr.wind_e, 3),
        "depth": round(tr.depth, 2),
        "mode": tr.mode,
        "armed": tr.armed,
    }


class SimBoat:
    """The whole simulated boat in this process, as an async context manager."""

    def __init__(self, options: SimOptions | None = None) -> None:
        self.options = options or SimOptions()
        self.world = build_world(self.options)
        self.mavlink: MavlinkEndpoint | None = None
        self.instruments = Instruments(
            self.world,
            Faults(self.options.corrupt_rate, self.options.dropout_every_s, self.options.dropout_s),
            link_path=self.options.serial_link,
            seed=self.options.seed,
            mwv_unit=self.options.mwv_unit,
        )
        self._truth_file: IO[str] | None = None
        self._task: asyncio.Task[None] | None = None
        self.steps = 0
        self.overruns = 0

    @property
    def pty_path(self) -> str:
        """The instruments' serial device (the pty's slave side)."""
        return self.instruments.path

    @property
    def serial_path(self) -> str:
        """The path to give a reader: the symlink if one was asked for, else the pty."""
        link = self.options.serial_link
        return str(link) if link is not None else self.instruments.path

    @property
    def mavlink_address(self) -> str:
        """The pymavlink address the sim talks on."""
        return self.options.mavlink

    def truth(self) -> Truth:
        """A snapshot of the ground truth."""
        return self.world.truth()

    def set_wind(self, speed_m_s: float, from_deg: float) -> None:
        """Change the mean wind live."""
        if not (math.isfinite(speed_m_s) and speed_m_s >= 0.0 and math.isfinite(from_deg)):
            raise ValueError("wind needs a finite speed >= 0 and a finite direction")
        self.world.wind.speed = speed_m_s
        self.world.wind.from_deg = from_deg

    def set_current(self, speed_m_s: float, to_deg: float) -> None:
        """Change the mean current live."""
        if not (math.isfinite(speed_m_s) and speed_m_s >= 0.0 and math.isfinite(to_deg)):
            raise ValueError("current needs a finite speed >= 0 and a finite direction")
        self.world.current.speed = speed_m_s
        self.world.current.to_deg = to_deg

    def set_link(self, up: bool) -> None:
        """Simulate losing (False) or regaining (True) the MAVLink radio, both directions."""
        if self.mavlink is not None and self.mavlink.link_up != up:
            log.warning("MAVLink link %s", "restored" if up else "LOST (simulated)")
            self.mavlink.link_up = up

    @property
    def link_up(self) -> bool:
        """Whether the simulated radio is up."""
        return self.mavlink is not None and self.mavlink.link_up

    async def __aenter__(self) -> Self:
        self.instruments.open()
        try:
            self.mavlink = MavlinkEndpoint(self.options.mavlink, self.world)
            if self.options.truth is not None:
                self._truth_file = self.options.truth.open("a", encoding="utf-8")
        except BaseException:
            self._close()
            raise
        self._task = asyncio.create_task(self._run(), name="companiond-sim")
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        try:
            if self._task is not None:
                await stop_task(self._task)
        finally:
            self._close()

    async def wait(self) -> None:
        """Wait until the sim loop ends (it only ends by cancellation or an error)."""
        if self._task is not None:
            await self._task

    def _close(self) -> None:
        if self.mavlink is not None:
            self.mavlink.close()
        self.instruments.close()
        if self._truth_file is not None:
            self._truth_file.close()
            self._truth_file = None

    async def _run(self) -> None:
        dt = 1.0 / self.options.rate_hz
        loop = asyncio.get_running_loop()
        start = loop.time()
        k = 0
        truth_every = max(1, round(self.options.rate_hz / self.options.truth_rate_hz))
        last_flush = start
        while True:
            k += 1
            deadline = start + k * dt
            delay = deadline - loop.time()
            if delay > 0.0:
                await asyncio.sleep(delay)
            elif delay < -1.0:
                # Too far behind to catch up honestly: re-anchor the clock.
                self.overruns += 1
                log.warning("sim loop %.2f s late: re-anchoring the clock", -delay)
                start, k = loop.time(), 0
                continue
            self._step(dt)
            if self.steps % truth_every == 0 and self._truth_file is not None:
                self._truth_file.write(json.dumps(truth_record(self.world.truth())) + "\n")
                if deadline - last_flush >= 1.0:
                    self._truth_file.flush()
                    last_flush = deadline

    def _step(self, dt: float) -> None:
        mav = self.mavlink
        assert mav is not None
        now = self.world.t
        mav.poll(now)
        self.world.advance(dt)
        mav.send_due(self.world.t)
        self.instruments.tick()
        self.steps += 1


async def _serve(options: SimOptions) -> int:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    async with SimBoat(options) as boat:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        loop.add_signal_handler(signal.SIGUSR1, lambda: boat.set_link(not boat.link_up))
        print(f"MAVLink: {boat.mavlink_address}", flush=True)
        print(f"NMEA serial: {boat.serial_path}", flush=True)
        print("ready", flush=True)
        stop_wait = asyncio.create_task(stop.wait())
        sim_task = asyncio.create_task(boat.wait())
        done, _ = await asyncio.wait({stop_wait, sim_task}, return_when=asyncio.FIRST_COMPLETED)
        await stop_task(stop_wait)
        if sim_task in done:
            sim_task.result()  # re-raise the loop's error
        else:
            await stop_task(sim_task)
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR1):
            loop.remove_signal_handler(sig)
    log.info("sim stopped")
    return 0


def run_cli(options: SimOptions) -> int:
    """Run the sim until SIGINT/SIGTERM; SIGUSR1 toggles the MAVLink link (simulated loss)."""
    try:
        return asyncio.run(_serve(options))
    except (OSError, ValueError) as exc:
        print(f"companiond sim: {exc}", file=sys.stderr)
        return 2
