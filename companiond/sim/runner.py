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
`n`, `e` stay around the start origin even after an EKF origin reset (`reset_origin`).

Faults, switched live by the `SimBoat` methods below or, in `companiond sim --control PATH`,
by JSON requests on a Unix socket (see `companiond.sim.control`): the radio, each direction;
a frozen or unhealthy GPS; an RC pilot's mode switch; refused mode changes and arming; an EKF
origin reset; the battery; the sounder's depth; a sounder or a battery report that stops
(`silence`); the instruments' scale, offset and mounting errors. Options add a battery
drain, shallow patches, the fence action and those instrument errors from the start.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Self

from companiond import geo
from companiond.aio import stop_task
from companiond.sim import control
from companiond.sim.autopilot import (
    DRIVES,
    MAV_CMD_NAV_WAYPOINT,
    OFFBOARD_CONTRACTS,
    Autopilot,
    AutopilotParams,
    MissionItem,
    Mode,
)
from companiond.sim.environment import Bathymetry, CurrentField, Shoal, Wind
from companiond.sim.faults import Battery
from companiond.sim.instrument_faults import InstrumentFaults
from companiond.sim.mavlink import FENCE_ACTIONS, MavlinkEndpoint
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
    gust_rel: float = 0.15  # the gusts' standard deviation of the speed, share of the mean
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
    control: Path | None = None  # a Unix socket for live fault requests (companiond sim)
    battery_drain_pct_per_min: float = 0.0
    shallow: tuple[tuple[float, float, float, float], ...] = ()  # (lat, lon, radius m, depth m)
    fence_action: str = "warn"  # on leaving the fence: "warn" (PX4 GF_ACTION 1) or "hold"
    # How OFFBOARD reads setpoints (sim/autopilot.py): PX4 main's rover, or the old reading.
    offboard_contract: str = "px4"
    drive: str = "ackermann"
    # The wheels' and the anemometer's scale, offset and mounting errors (default: exact).
    instrument_faults: InstrumentFaults = field(default_factory=InstrumentFaults)

    def __post_init__(self) -> None:
        lat, lon = self.origin
        if not geo.valid_lat_lon(lat, lon):
            raise ValueError(f"origin ({lat}, {lon}) is not a valid lat/lon")
        checks = {
            "wind_m_s": (self.wind_m_s, 0.0, 60.0),
            "current_m_s": (self.current_m_s, 0.0, 5.0),
            "gust_rel": (self.gust_rel, 0.0, 1.0),
            "current_variation": (self.current_variation, 0.0, 0.95),
            "current_turn_deg": (self.current_turn_deg, 0.0, 180.0),
            "current_scale": (self.current_scale, 0.1, 10.0),
            "rate_hz": (self.rate_hz, 50.0, 1000.0),
            "truth_rate_hz": (self.truth_rate_hz, 0.1, 1000.0),
            "corrupt_rate": (self.corrupt_rate, 0.0, 1.0),
            "dropout_every_s": (self.dropout_every_s, 0.0, 1e6),
            "dropout_s": (self.dropout_s, 0.0, 1e6),
            "gps_sigma_m": (self.gps_sigma_m, 0.0, 100.0),
            "battery_drain_pct_per_min": (self.battery_drain_pct_per_min, 0.0, 100.0),
        }
        for name, (value, lo, hi) in checks.items():
            if not (math.isfinite(value) and lo <= value <= hi):
                raise ValueError(f"{name} = {value!r}: expected a number in [{lo}, {hi}]")
        if self.mwv_unit not in ("N", "M"):
            raise ValueError(f"mwv_unit = {self.mwv_unit!r}: expected N (knots) or M (m/s)")
        if self.fence_action not in FENCE_ACTIONS:
            raise ValueError(
                f"fence_action = {self.fence_action!r}: expected one of {FENCE_ACTIONS}"
            )
        if self.offboard_contract not in OFFBOARD_CONTRACTS:
            raise ValueError(
                f"offboard_contract = {self.offboard_contract!r}: expected one of "
                f"{OFFBOARD_CONTRACTS}"
            )
        if self.drive not in DRIVES:
            raise ValueError(f"drive = {self.drive!r}: expected one of {DRIVES}")
        for lat, lon, radius, depth in self.shallow:
            if not geo.valid_lat_lon(lat, lon):
                raise ValueError(f"shallow patch at ({lat}, {lon}): not a valid lat/lon")
            Shoal(0.0, 0.0, radius, depth)  # checks the radius and the depth
        for name in ("heading_deg", "wind_from_deg", "current_to_deg"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be a finite angle in degrees")


def build_world(o: SimOptions) -> World:
    """A fresh World for the options."""
    origin = geo.Origin(*o.origin)
    shoals = [Shoal(*origin.to_ned(lat, lon), r, d) for lat, lon, r, d in o.shallow]
    return World(
        origin=origin,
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
        wind=Wind(o.wind_m_s, o.wind_from_deg, gusts=o.gusts, gust_rel=o.gust_rel, seed=o.seed),
        bathymetry=Bathymetry(seed=o.seed, shoals=shoals),
        gps=GpsNoise(sigma_m=o.gps_sigma_m, seed=o.seed),
        state=HullState(psi=math.radians(o.heading_deg) % (2.0 * math.pi)),
        autopilot=Autopilot(
            params=AutopilotParams(offboard_contract=o.offboard_contract, drive=o.drive)
        ),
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
            errors=self.options.instrument_faults,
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

    def _mav(self) -> MavlinkEndpoint:
        if self.mavlink is None:
            raise RuntimeError("the sim is not running (use `async with SimBoat(...)`)")
        return self.mavlink

    def set_link(self, up: bool) -> None:
        """Simulate losing (False) or regaining (True) the MAVLink radio, both directions."""
        self.set_link_directions(up, up)

    def set_link_directions(self, downlink: bool, uplink: bool) -> None:
        """Cut or restore each direction: downlink = vehicle → GCS, uplink = GCS → vehicle."""
        radio = self._mav().radio
        if (radio.downlink, radio.uplink) == (downlink, uplink):
            return
        if downlink and uplink:
            log.warning("MAVLink link restored")
        elif not downlink and not uplink:
            log.warning("MAVLink link LOST (simulated)")
        else:
            cut = "downlink (vehicle -> GCS)" if not downlink else "uplink (GCS -> vehicle)"
            log.warning("MAVLink %s LOST (simulated), the other direction up", cut)
        radio.downlink, radio.uplink = downlink, uplink

    @property
    def link_up(self) -> bool:
        """Whether the simulated radio is up (both directions)."""
        return self.mavlink is not None and self.mavlink.link_up

    def freeze_gps(self, frozen: bool, healthy: bool = True) -> None:
        """Hold the reported position/velocity (the boat moves on); healthy=False also clears
        SYS_STATUS's GPS health bit and reports no fix."""
        mav = self._mav()
        if mav.gps_frozen is None and frozen:
            log.warning("GPS position FROZEN (simulated)%s", "" if healthy else ", unhealthy")
        elif mav.gps_frozen is not None and not frozen:
            log.warning("GPS position live again")
        mav.freeze_gps(frozen, healthy)

    def set_gnss(
        self, fix_type: int, satellites: int | None = None, eph_m: float | None = None
    ) -> None:
        """What the GNSS reports from now on (fix 0: PX4's `sensor_gps_sim stop`)."""
        self._mav().set_gnss(fix_type, satellites, eph_m)

    def pilot_mode(self, mode: str) -> bool:
        """An RC pilot flips the mode switch to `mode` (a PX4 mode name); False if refused."""
        if mode not in Mode.__members__:
            raise ValueError(f"mode {mode!r}: expected one of {list(Mode.__members__)}")
        return self.world.autopilot.pilot_switch(Mode[mode])

    def gcs_mission(self, waypoints: list[tuple[float, float]], *, arm: bool = False) -> int:
        """A ground station on another link uploads a mission of these waypoints (NAV_WAYPOINT,
        2 m acceptance) and, with `arm`, arms the boat; a pilot then flips to MISSION. The
        number of items."""
        if not waypoints:
            raise ValueError("a ground station's mission needs at least one waypoint")
        items = []
        for i, (lat, lon) in enumerate(waypoints):
            if not geo.valid_lat_lon(lat, lon):
                raise ValueError(f"waypoint {i} ({lat!r}, {lon!r}) is not a valid lat/lon")
            n, e = self.world.origin.to_ned(lat, lon)
            items.append(
                MissionItem(
                    seq=i, frame=6, command=MAV_CMD_NAV_WAYPOINT, param1=0.0, param2=2.0,
                    param3=0.0, param4=math.nan, x=round(lat * 1e7), y=round(lon * 1e7), z=0.0,
                    n=n, e=e,
                )
            )  # fmt: skip
        ap = self.world.autopilot
        ap.set_mission(items)
        if arm and not ap.armed:
            ap.arm(True)
        log.warning("a ground station uploaded a mission of %d waypoints", len(items))
        return len(items)

    def refuse_modes(self, modes: set[str], result: str = "TEMPORARILY_REJECTED") -> None:
        """Answer DO_SET_MODE to these modes with `result` (NONE: no ack); empty set: clear."""
        self._mav().refusals.set_modes(modes, result)
        log.warning("refusing mode changes to %s with %s", sorted(modes) or "nothing", result)

    def refuse_arm(self, refuse: bool) -> None:
        """Refuse (True) arming requests with TEMPORARILY_REJECTED, or accept them again."""
        self._mav().refusals.arm = refuse

    def slow_arm(self, seconds: float) -> None:
        """Arming completes `seconds` after the request (ACK then), as slow preflight checks."""
        self._mav().refusals.set_arm_delay(seconds)

    def reset_origin(self, lat: float, lon: float) -> None:
        """Reset the EKF origin (GPS_GLOBAL_ORIGIN, home, the local frame); the boat stays."""
        if not geo.valid_lat_lon(lat, lon):
            raise ValueError(f"origin ({lat!r}, {lon!r}) is not a valid lat/lon")
        self._mav().reset_origin(lat, lon)

    def set_battery(self, percent: float) -> None:
        """The battery is at `percent` now (it drains on at battery_drain_pct_per_min)."""
        self._mav().battery.set(percent, self.world.t)

    def silence(self, *, sounder: bool | None = None, battery: bool | None = None) -> None:
        """A sensor that stops: the sounder (no DPT/DBT), the battery report (no
        BATTERY_STATUS); True silences it, False brings it back, None leaves it."""
        if sounder is not None:
            self.instruments.sounder_silent = sounder
        if battery is not None:
            self._mav().battery_silent = battery

    def set_depth(self, depth_m: float | None) -> None:
        """The sounder reads `depth_m` everywhere (the truth too); None: the lake bed again."""
        if depth_m is not None and not (math.isfinite(depth_m) and 0.0 <= depth_m <= 1000.0):
            raise ValueError(f"depth {depth_m!r}: expected a number in [0, 1000] m or None")
        self.world.bathymetry.override_m = depth_m

    def set_instrument_faults(self, **changes: float) -> dict[str, float]:
        """Change some instrument errors live (`InstrumentFaults` fields); the new set."""
        current = self.instruments.errors.as_dict()
        unknown = sorted(set(changes) - set(current))
        if unknown:
            raise ValueError(
                f"unknown instrument fault(s) {unknown}: expected some of {list(current)}"
            )
        self.instruments.errors = InstrumentFaults(**{**current, **changes})
        return self.instruments.errors.as_dict()

    def status(self) -> dict[str, Any]:
        """The sim's own view of its state and of every fault, JSON-ready."""
        mav = self._mav()
        ap = self.world.autopilot
        frozen = mav.gps_frozen
        fence = mav.fence
        tr = self.world.truth()
        return {
            "sim_t": round(self.world.t, 3),
            "mode": ap.mode.name,
            "armed": ap.armed,
            "link": {"downlink": mav.radio.downlink, "uplink": mav.radio.uplink},
            "gps": {
                "frozen": frozen is not None,
                "healthy": mav.gps_healthy,
                "frozen_at": None if frozen is None else [round(frozen.n, 3), round(frozen.e, 3)],
            },
            "refused_modes": sorted(m.name for m in mav.refusals.modes),
            "refusal_result": mav.refusals.result_name,
            "refuse_arm": mav.refusals.arm,
            "arm_delay_s": mav.refusals.arm_delay_s,
            "arming": mav.refusals.arm_due is not None,  # a slow arm under way
            "refused": dict(mav.refusals.refused),
            "origin": [mav.ekf_origin.lat, mav.ekf_origin.lon],
            "battery_pct": round(mav.battery.percent(self.world.t), 3),
            "depth_m": round(tr.depth, 3),
            "depth_override_m": self.world.bathymetry.override_m,
            "silenced": {"sounder": self.instruments.sounder_silent, "battery": mav.battery_silent},
            "fence": {
                "items": 0 if fence is None else len(fence),
                "action": mav.fence_action,
                "breached": mav.fence_breached,
                "breaches": mav.fence_breaches,
            },
            "setpoint_age_s": (
                round(ap.setpoint_age, 3) if math.isfinite(ap.setpoint_age) else None
            ),
            "position": [round(tr.n, 3), round(tr.e, 3)],
            "instrument_faults": self.instruments.errors.as_dict(),
        }

    async def __aenter__(self) -> Self:
        self.instruments.open()
        try:
            self.mavlink = MavlinkEndpoint(
                self.options.mavlink,
                self.world,
                battery=Battery(self.options.battery_drain_pct_per_min),
                fence_action=self.options.fence_action,
            )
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
        server = None if options.control is None else await control.serve(options.control, boat)
        print(f"MAVLink: {boat.mavlink_address}", flush=True)
        print(f"NMEA serial: {boat.serial_path}", flush=True)
        if options.control is not None:
            print(f"control: {options.control}", flush=True)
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
        if server is not None:
            server.close()
            assert options.control is not None
            options.control.unlink(missing_ok=True)
    log.info("sim stopped")
    return 0


def run_cli(options: SimOptions) -> int:
    """Run the sim until SIGINT/SIGTERM; SIGUSR1 toggles the MAVLink link (simulated loss)."""
    try:
        return asyncio.run(_serve(options))
    except (OSError, ValueError) as exc:
        print(f"companiond sim: {exc}", file=sys.stderr)
        return 2
