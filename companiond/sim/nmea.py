"""The sim's instruments: NMEA 0183 sentences on a pseudo-terminal (raw mode, non-blocking).

Talkers: WI (anemometer, MWV 4 Hz), VW (paddle wheels, VBW and VHW 2 Hz), SD (sounder, DPT
and DBT 1 Hz; `sounder_silent` stops it alone). Noise is white on top of the truth: ±0.3 m/s
and a few degrees on the anemometer, ±0.05 m/s on the paddle wheels; by default the
instruments are otherwise exact.
`Instruments.errors` (`InstrumentFaults`) gives them a real instrument's scale, offset,
mounting and fouling errors, under the noise. A reader that never reads, or goes away, costs
nothing: writes never block, and unread data older than a UART's worth is discarded.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import logging
import math
import os
import termios
import tty
from dataclasses import dataclass, field
from functools import reduce
from pathlib import Path

import numpy as np

from companiond import geo
from companiond.sim.instrument_faults import InstrumentFaults
from companiond.sim.physics import ground_velocity
from companiond.sim.throttle import ThrottledLog
from companiond.sim.world import World

log = logging.getLogger(__name__)
warn = ThrottledLog(log)

# Unread bytes beyond this are dropped, as a real serial line loses what nobody reads.
MAX_PENDING = 512
TRANSDUCER_DEPTH_M = 0.3


def checksum(body: str) -> str:
    """The NMEA XOR checksum of the characters between '$' and '*', as two hex digits."""
    return f"{reduce(lambda a, c: a ^ ord(c), body, 0):02X}"


def sentence(body: str) -> bytes:
    """A complete NMEA line `$body*hh\\r\\n`."""
    return f"${body}*{checksum(body)}\r\n".encode("ascii")


def mwv(angle_deg: float, speed_m_s: float, unit: str = "N") -> str:
    """MWV body: relative (R) wind angle from the bow (where it comes from) and speed."""
    speed = geo.m_s_to_knots(speed_m_s) if unit == "N" else speed_m_s
    return f"WIMWV,{geo.wrap_360(angle_deg):.1f},R,{speed:.1f},{unit},A"


def vbw(long_w: float, trans_w: float, long_g: float, trans_g: float) -> str:
    """VBW body: water and ground speed along and across the hull (knots, + starboard)."""
    k = geo.m_s_to_knots
    return f"VWVBW,{k(long_w):.2f},{k(trans_w):.2f},A,{k(long_g):.2f},{k(trans_g):.2f},A"


def vhw(heading_deg: float, speed_m_s: float) -> str:
    """VHW body: heading (true) and speed through the water in knots and km/h."""
    kn = geo.m_s_to_knots(speed_m_s)
    return f"VWVHW,{geo.wrap_360(heading_deg):.1f},T,,M,{kn:.2f},N,{speed_m_s * 3.6:.2f},K"


def dpt(depth_m: float, offset_m: float = 0.0) -> str:
    """DPT body: depth below the transducer and the transducer offset (metres)."""
    return f"SDDPT,{depth_m:.2f},{offset_m:.1f},100.0"


def dbt(depth_m: float) -> str:
    """DBT body: depth below the transducer in feet, metres and fathoms."""
    return f"SDDBT,{depth_m / 0.3048:.1f},f,{depth_m:.2f},M,{depth_m / 1.8288:.1f},F"


@dataclass(slots=True)
class Faults:
    """Injected instrument faults: corrupt lines at a rate, and periodic silences."""

    corrupt_rate: float = 0.0  # fraction of lines damaged
    dropout_every_s: float = 0.0  # 0: never
    dropout_s: float = 0.0

    def silent(self, t: float) -> bool:
        """True while the instruments are in a dropout."""
        if self.dropout_every_s <= 0.0 or self.dropout_s <= 0.0:
            return False
        return (t % self.dropout_every_s) >= self.dropout_every_s - self.dropout_s


def corrupt(line: bytes, rng: np.random.Generator) -> bytes:
    """Damage a line one of three ways: a bad checksum, garbage bytes, or a truncation."""
    kind = int(rng.integers(3))
    if kind == 0:
        star = line.rindex(b"*")
        good = line[star + 1 : star + 3]
        bad = f"{(int(good, 16) ^ 0x5A):02X}".encode()
        return line[: star + 1] + bad + b"\r\n"
    if kind == 1:
        junk = bytes(int(b) for b in rng.integers(0, 256, int(rng.integers(3, 12))))
        pos = int(rng.integers(1, len(line) - 2))
        return line[:pos] + junk + line[pos:]
    cut = int(rng.integers(3, max(4, len(line) - 4)))
    return line[:cut] + b"\r\n"


@dataclass(slots=True)
class Instruments:
    """The NMEA pty: open it, then call `tick(world)` every step; `close()` at the end."""

    world: World
    faults: Faults = field(default_factory=Faults)
    # Scale, offset and mounting errors of the wheels and the anemometer (default: none).
    errors: InstrumentFaults = field(default_factory=InstrumentFaults)
    link_path: Path | None = None
    seed: int = 0
    mwv_unit: str = "N"  # N knots, M m/s
    sonar_hz: float = 1.0  # the sounder's ping rate (a survey sonar pings at 10 Hz)
    sounder_silent: bool = False  # a dead sounder: no DPT/DBT, the others talk on
    master: int = -1
    slave: int = -1
    path: str = ""
    lines_written: int = 0
    lines_dropped: int = 0
    _rng: np.random.Generator = field(init=False)
    _next: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.mwv_unit not in ("N", "M"):
            raise ValueError(f"MWV unit {self.mwv_unit!r}: expected N (knots) or M (m/s)")
        self._rng = np.random.default_rng([self.seed, 5])

    def open(self) -> str:
        """Create the pseudo-terminal (and the symlink); returns the slave path."""
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave, termios.TCSANOW)
        attrs = termios.tcgetattr(self.slave)
        attrs[3] &= ~termios.ECHO
        termios.tcsetattr(self.slave, termios.TCSANOW, attrs)
        fl = fcntl.fcntl(self.master, fcntl.F_GETFL)
        fcntl.fcntl(self.master, fcntl.F_SETFL, fl | os.O_NONBLOCK)
        self.path = os.ttyname(self.slave)
        if self.link_path is not None:
            if self.link_path.is_symlink():
                self.link_path.unlink()
            elif self.link_path.exists():
                raise FileExistsError(f"{self.link_path} exists and is not a symlink; not replaced")
            self.link_path.symlink_to(self.path)
        return self.path

    def close(self) -> None:
        """Close the pty and remove the symlink."""
        if self.link_path is not None and self.link_path.is_symlink():
            with contextlib.suppress(OSError):
                self.link_path.unlink()
        for fd in (self.master, self.slave):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self.master = self.slave = -1

    def _due(self, name: str, period: float, t: float) -> bool:
        nxt = self._next.get(name, 0.0)
        if t < nxt:
            return False
        self._next[name] = max(nxt + period, t)
        return True

    def tick(self, world: World | None = None) -> None:
        """Emit whatever sentences are due at the world's time."""
        w = world or self.world
        t = w.t
        bodies: list[str] = []
        if self._due("mwv", 0.25, t):
            af, as_ = w.apparent_wind_body()
            # The wind comes FROM the opposite of where the air moves.
            angle, speed = self.errors.anemometer(
                math.degrees(math.atan2(-as_, -af)), math.hypot(af, as_)
            )
            speed = max(0.0, speed + 0.3 * float(self._rng.standard_normal()))
            angle += 3.0 * float(self._rng.standard_normal())
            bodies.append(mwv(angle, speed, self.mwv_unit))
        if self._due("vbw", 0.5, t):
            s = w.state
            gf, gs = geo.ned_to_body(*ground_velocity(s, w.current_here()), s.psi)
            z = self._rng.standard_normal(4)
            long_w, trans_w = self.errors.wheels(s.u, s.v, t)
            long_w += 0.05 * float(z[0])
            bodies.append(
                vbw(
                    long_w,
                    trans_w + 0.05 * float(z[1]),
                    gf + 0.05 * float(z[2]),
                    gs + 0.05 * float(z[3]),
                )
            )
            bodies.append(vhw(geo.heading_deg(s.psi), long_w))
        if self._due("dpt", 1.0 / self.sonar_hz, t) and not self.sounder_silent:
            water = w.bathymetry.depth(w.state.n, w.state.e)
            # The sounder sits TRANSDUCER_DEPTH_M below the waterline: it reports the depth
            # below itself, and DPT's positive offset adds the draft back.
            d = water - TRANSDUCER_DEPTH_M + 0.05 * float(self._rng.standard_normal())
            bodies.append(dpt(d, TRANSDUCER_DEPTH_M))
            bodies.append(dbt(d))
        if not bodies or self.faults.silent(t):
            return
        for body in bodies:
            line = sentence(body)
            if self.faults.corrupt_rate > 0.0 and self._rng.random() < self.faults.corrupt_rate:
                line = corrupt(line, self._rng)
            self._write(line)

    def _write(self, data: bytes) -> None:
        if self.master < 0:
            return
        try:
            pending = int.from_bytes(
                fcntl.ioctl(self.slave, termios.FIONREAD, b"\0\0\0\0"), "little"
            )
            if pending > MAX_PENDING:
                termios.tcflush(self.slave, termios.TCIFLUSH)
            os.write(self.master, data)
            self.lines_written += 1
        except OSError as exc:
            if exc.errno not in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EIO):
                warn.warning("write", "NMEA pty write failed: %s", exc)
            self.lines_dropped += 1
