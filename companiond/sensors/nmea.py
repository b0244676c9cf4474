"""NMEA 0183 framing and parsing: bytes from a serial port into typed, frozen readings.

Two pure pieces, no I/O:

- `LineFramer` cuts a byte stream into candidate sentences. It copes with partial lines, bytes
  split across reads, any of `\\r\\n` / `\\n` / `\\r` as terminator, leading garbage (noise,
  half a sentence from before an instrument rebooted, an NMEA 4.10 tag block) and caps a line
  at 256 bytes.
- `parse_sentence` verifies the checksum and turns the wind, water-speed and depth sentences
  (any talker id) into `Wind`, `WaterSpeed` and `Depth`. The only exception it raises is
  `NmeaError`, whose `kind` says what was wrong with the line so the source can count it.

Sentences read, with the dialects real instruments and gateways send:

- MWV (wind, R apparent / T true, angle from the bow). The status field is optional: NMEA
  before 2.0 and several gateways (canboat's n2kd, for one) end the sentence after the unit,
  e.g. `$02MWV,327.6,R,1.89,N*62`. A negative angle (`-12.0`, port side) is read as 348.
- VWR (apparent) and VWT (true) wind: angle 0-180 off the bow, L (port) or R (starboard);
  speed in m/s, knots or km/h, whichever is filled (`$IIVWR,063,L,04.6,N,,,,*78`).
- MWD (true wind direction from true north and speed); one with only the magnetic
  direction carries no usable data (the variation is not known here).
- VBW, VHW (water speed); DPT, DBT (below the transducer), DBS (below the surface), DBK
  (below the keel), e.g. `$23DBS,01.9,f,0.58,M,00.3,F*21`.

What counts as what:

- wrong, missing or unreadable checksum -> `NmeaError("checksum")` (interfaces.md: a line with
  a wrong or missing checksum is counted and dropped); spaces or tabs after the checksum are
  not part of it and are ignored;
- a valid sentence of another type (GGA, RMC, proprietary `$P...`, AIS `!AIVDM`) -> "unknown";
  `sentence_type` names it for the per-type counters;
- longer than 256 bytes -> "overlong"; any byte outside 7-bit ASCII -> "non_ascii";
- wrong field count, unreadable or non-finite numbers, out-of-range values, unknown units or
  references -> "malformed"; so is a sentence cut off by the next one's start (the framer).
- A well-formed sentence that carries no data returns **None** rather than raising: the
  instrument's status field says `V` (void: MWV, VBW water status), or the data fields are
  empty (instruments send `$IIMWV,,R,,N,V*..` while they warm up). That is the instrument
  honestly saying "nothing to report", not a damaged line, so it is counted as `no_data`.

Why not pynmeagps: it parses these sentences correctly (the tests use it as an independent
oracle on the corpus), but measured on the target class of machine it manages about
18 000 sentences/s for the bare parse, before any unit conversion, under the 20 000/s goal
(see `bench/nmea.py`). These sentences have few fields, so checking the checksum and
splitting here is short and about 5x faster (100 000/s).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from typing import Final, Literal

from companiond.geo import kmh_to_m_s, knots_to_m_s, wrap_2pi
from companiond.sensors.readings import Depth, DepthDatum, Reading, WaterSpeed, Wind

ErrorKind = Literal["checksum", "unknown", "overlong", "non_ascii", "malformed"]

MAX_LINE_BYTES: Final = 256
"""Longest accepted line, terminator excluded (NMEA itself allows 82; some devices exceed it)."""

# Units that companiond.geo does not carry; both are exact by definition.
STATUTE_MILE_KM: Final = 1.609344
FOOT_M: Final = 0.3048
FATHOM_M: Final = 6 * FOOT_M

# Plausibility limits: a value past these is a corrupted field, not weather.
MAX_SPEED_M_S: Final = 100.0
MAX_DEPTH_M: Final = 12_000.0
MAX_OFFSET_M: Final = 100.0

# Every two-digit checksum field, either case, to its value: one dict lookup per line.
_HEX2: Final[dict[str, int]] = {
    a + b: int(a + b, 16) for a in "0123456789ABCDEFabcdef" for b in "0123456789ABCDEFabcdef"
}


# What may follow the checksum on the wire: the terminator, and (some gateways) a space.
_TRAILING: Final = " \t\r\n"
_TRAILING_B: Final = b" \t\r\n"


class NmeaError(ValueError):
    """A line that is not a usable sentence; `kind` names the reason for the counters."""

    def __init__(self, kind: ErrorKind, message: str) -> None:
        super().__init__(message)
        self.kind: ErrorKind = kind


_STARTS = frozenset(b"$!")


class LineFramer:
    """Cuts a byte stream into lines that start at `$` or `!`, at most `max_len` bytes long."""

    __slots__ = (
        "_buf",
        "_discarding",
        "cut_short",
        "garbage_bytes",
        "max_len",
        "on_cut_short",
        "on_overlong",
        "overlong",
    )

    def __init__(
        self,
        max_len: int = MAX_LINE_BYTES,
        on_overlong: Callable[[int], None] | None = None,
        on_cut_short: Callable[[int], None] | None = None,
    ) -> None:
        self.max_len = max_len
        self.on_overlong = on_overlong
        self.on_cut_short = on_cut_short
        self.overlong = 0  # lines dropped for length
        self.cut_short = 0  # sentences cut off by the next one's start, dropped
        self.garbage_bytes = 0  # bytes dropped before a start delimiter
        self._buf = b""
        # True while skipping the rest of an overlong line whose end has not arrived yet.
        self._discarding = False

    def reset(self) -> None:
        """Forget a partial line, e.g. after the port reconnects (its two halves don't belong)."""
        self._buf = b""
        self._discarding = False

    def feed(self, data: bytes) -> list[bytes]:
        """Add bytes from a read; return the complete lines they finish, without terminators."""
        buf = self._buf + data if self._buf else data
        if b"\r" in buf:
            buf = buf.replace(b"\r", b"\n")
        parts = buf.split(b"\n")
        tail = parts.pop()
        out: list[bytes] = []
        for part in parts:
            if self._discarding:
                # The end of an overlong line already counted.
                self._discarding = False
                continue
            if not part:
                continue
            line = self._from_start(part)
            if line is None:
                continue
            if len(line) > self.max_len:
                self._count_overlong(len(line))
                continue
            out.append(line)
        self._buf = b""
        if tail and not self._discarding:
            start = self._from_start(tail)
            if start is not None:
                if len(start) > self.max_len:
                    self._count_overlong(len(start))
                    self._discarding = True
                else:
                    self._buf = start
        return out

    def _from_start(self, part: bytes) -> bytes | None:
        # From the LAST delimiter: '$' and '!' are reserved and never occur inside a sentence,
        # so anything before the last one is noise or a sentence cut short by a reboot.
        i = max(part.rfind(b"$"), part.rfind(b"!"))
        if i < 0:
            self.garbage_bytes += len(part)
            return None
        if i:
            self.garbage_bytes += i
            # A sentence begun and cut off by another's start (a reboot, a lost line end)
            # is a sentence lost, not noise: it is counted as one.
            starts = [k for k in range(i) if part[k] in _STARTS] + [i]
            for a, z in itertools.pairwise(starts):
                self.cut_short += 1
                if self.on_cut_short is not None:
                    self.on_cut_short(z - a)
            return part[i:]
        return part

    def _count_overlong(self, n: int) -> None:
        self.overlong += 1
        if self.on_overlong is not None:
            self.on_overlong(n)


def checksum(body: str | bytes) -> int:
    """The NMEA checksum: XOR of every byte between the start delimiter and `*`."""
    data = body.encode("ascii") if isinstance(body, str) else body
    c = 0
    for b in data:
        c ^= b
    return c


def with_checksum(body: str, start: str = "$") -> str:
    """A full sentence `$<body>*hh` for a body without delimiters (for simulators and tests)."""
    return f"{start}{body}*{checksum(body):02X}"


def line_address(line: bytes) -> bytes:
    """The address field of a framed line (`IIMWV`, `AIVDM`, `PGRMZ`), cheaply, unchecked."""
    end = line.find(b",", 1, 16)
    return line[1:end] if end > 0 else line[1:6]


def address_type(address: bytes) -> str:
    """The sentence type of an address for the per-type counters: `MWV`, `VDM`, `PGRMZ`."""
    if address[:1] == b"P" or len(address) != 5:
        return address.decode("ascii", "replace")
    return address[2:].decode("ascii", "replace")


def sentence_type(line: bytes) -> str:
    """The type of a framed line for the per-type counters: `MWV`, `VDM`, or `PGRMZ` (whole)."""
    return address_type(line_address(line))


def parse_sentence(line: bytes | str, t: float, port: str) -> Reading | None:
    """Verify and parse one line into a reading; None when it is valid but carries no data."""
    if isinstance(line, str):
        if not line.isascii():
            raise NmeaError("non_ascii", "line contains non-ASCII characters")
        text = line.rstrip(_TRAILING)
        if len(text) > MAX_LINE_BYTES:
            raise NmeaError("overlong", f"line of {len(text)} bytes exceeds {MAX_LINE_BYTES}")
    else:
        if not line.isascii():
            raise NmeaError("non_ascii", "line contains non-ASCII bytes")
        raw = bytes(line).rstrip(_TRAILING_B)
        if len(raw) > MAX_LINE_BYTES:
            raise NmeaError("overlong", f"line of {len(raw)} bytes exceeds {MAX_LINE_BYTES}")
        text = raw.decode("ascii")
    if not text or text[0] not in "$!":
        raise NmeaError("malformed", "not a sentence: it must start with '$' or '!'")
    star = text.rfind("*")
    if star < 0:
        raise NmeaError("checksum", "no checksum ('*hh' missing)")
    given = text[star + 1 :]
    got = _HEX2.get(given)
    if got is None:
        raise NmeaError("checksum", f"checksum field {given!r} is not two hex digits")
    body = text[1:star]
    want = checksum(body)
    if got != want:
        raise NmeaError("checksum", f"checksum {given.upper()} should be {want:02X}")
    fields = body.split(",")
    address = fields[0]
    if text[0] == "!" or len(address) != 5 or address[0] == "P":
        raise NmeaError("unknown", f"sentence {address!r} is not one companiond reads")
    handler = _HANDLERS.get(address[2:])
    if handler is None:
        raise NmeaError("unknown", f"sentence {address!r} is not one companiond reads")
    if not any(fields[1:]):
        # Instruments without a fix send every field empty, e.g. `$IIMWV,,,,*4C`.
        return None
    return handler(fields, t, port)


def _num(fields: list[str], i: int, name: str) -> float | None:
    """Field i as a finite float; None when absent or empty."""
    if i >= len(fields):
        return None
    s = fields[i]
    if not s:
        return None
    # NMEA numbers are plain decimals; float() alone would also take "nan", "1e5" or "1_0".
    # (Cheaper than a regex; the line is known to be ASCII, so isdigit() means 0-9.)
    digits = s[1:] if s[0] in "+-" else s
    if not digits.replace(".", "", 1).isdigit():
        raise NmeaError("malformed", f"{fields[0]}: {name} {s!r} is not a number")
    v = float(s)
    if not math.isfinite(v):
        raise NmeaError("malformed", f"{fields[0]}: {name} {s!r} is not finite")
    return v


def _need(fields: list[str], n: int) -> None:
    if len(fields) - 1 < n:
        raise NmeaError("malformed", f"{fields[0]}: {len(fields) - 1} fields, expected {n}")


def _speed_limit(v: float, what: str, fields: list[str]) -> float:
    if abs(v) > MAX_SPEED_M_S:
        raise NmeaError("malformed", f"{fields[0]}: {what} {v:.1f} m/s is implausible")
    return v


def _wind_speed(fields: list[str], i: int, unit: str) -> float | None:
    """The speed at field i in the unit letter given, as m/s; None when the field is empty."""
    speed = _num(fields, i, "speed")
    if speed is None:
        return None
    if speed < 0.0:
        raise NmeaError("malformed", f"{fields[0]}: negative wind speed {speed}")
    if unit == "N":
        v = knots_to_m_s(speed)
    elif unit == "M":
        v = speed
    elif unit == "K":
        v = kmh_to_m_s(speed)
    elif unit == "S":
        v = kmh_to_m_s(speed * STATUTE_MILE_KM)
    else:
        raise NmeaError("malformed", f"{fields[0]}: speed unit {unit!r}, expected K, M, N or S")
    return _speed_limit(v, "wind speed", fields)


def _mwv(fields: list[str], t: float, port: str) -> Wind | None:
    # $--MWV,angle,R|T,speed,K|M|N|S[,A|V]; the status came with NMEA 2.0, some still omit it
    _need(fields, 4)
    status = fields[5] if len(fields) > 5 else ""
    if status == "V":
        return None
    if status not in ("A", ""):
        raise NmeaError("malformed", f"{fields[0]}: status {status!r}, expected A or V")
    ref: Literal["R", "T"]
    if fields[2] == "R":
        ref = "R"
    elif fields[2] == "T":
        ref = "T"
    else:
        raise NmeaError("malformed", f"{fields[0]}: reference {fields[2]!r}, expected R or T")
    angle = _num(fields, 1, "angle")
    if angle is None:
        return None
    # Some gateways send port-side angles negative (-180..0); the sentence says 0-360.
    if not -360.0 <= angle <= 360.0:
        raise NmeaError("malformed", f"{fields[0]}: angle {angle} outside -360..360")
    v = _wind_speed(fields, 3, fields[4])
    if v is None:
        return None
    return Wind(wrap_2pi(math.radians(angle)), v, ref, t, port, "MWV")


def _vwr_vwt(fields: list[str], t: float, port: str) -> Wind | None:
    # $--VWR|VWT,angle,L|R,speed_kn,N,speed_m_s,M,speed_kmh,K (0-180 off the bow)
    _need(fields, 4)
    angle = _num(fields, 1, "angle")
    if angle is None:
        return None
    side = fields[2]
    if side not in ("L", "R"):
        raise NmeaError("malformed", f"{fields[0]}: side {side!r}, expected L or R")
    if not 0.0 <= angle <= 180.0:
        raise NmeaError("malformed", f"{fields[0]}: angle {angle} outside 0-180")
    v = None
    # m/s first (no conversion), then knots, then km/h: whichever the instrument filled.
    for i, unit in ((5, "M"), (3, "N"), (7, "K")):
        if i < len(fields) and fields[i]:
            v = _wind_speed(fields, i, unit)
            break
    if v is None:
        return None
    bow = math.radians(angle if side == "R" else 360.0 - angle)
    sentence: Literal["VWR", "VWT"] = "VWR" if fields[0][2:] == "VWR" else "VWT"
    return Wind(wrap_2pi(bow), v, "R" if sentence == "VWR" else "T", t, port, sentence)


def _mwd(fields: list[str], t: float, port: str) -> Wind | None:
    # $--MWD,dir_true,T,dir_mag,M,speed_kn,N,speed_m_s,M (where the true wind comes from)
    _need(fields, 6)
    direction = _num(fields, 1, "true direction")
    if direction is None:
        # Only the magnetic direction: without the variation it says nothing usable here.
        return None
    if fields[2] != "T":
        raise NmeaError("malformed", f"{fields[0]}: direction reference {fields[2]!r}, expected T")
    if not 0.0 <= direction <= 360.0:
        raise NmeaError("malformed", f"{fields[0]}: direction {direction} outside 0-360")
    v = None
    for i, unit in ((7, "M"), (5, "N")):
        if i < len(fields) and fields[i]:
            v = _wind_speed(fields, i, unit)
            break
    if v is None:
        return None
    return Wind(wrap_2pi(math.radians(direction)), v, "N", t, port, "MWD")


def _vbw(fields: list[str], t: float, port: str) -> WaterSpeed | None:
    # $--VBW,long_water_kn,trans_water_kn,A|V,long_ground_kn,trans_ground_kn,A|V[,...]
    # Only the water-referenced pair is used; ground speed comes from the autopilot's GNSS.
    _need(fields, 3)
    status = fields[3]
    if status == "V":
        return None
    if status != "A":
        raise NmeaError("malformed", f"{fields[0]}: water status {status!r}, expected A or V")
    lon = _num(fields, 1, "longitudinal water speed")
    if lon is None:
        return None
    tr = _num(fields, 2, "transverse water speed")
    lon_m_s = _speed_limit(knots_to_m_s(lon), "longitudinal speed", fields)
    tr_m_s = None if tr is None else _speed_limit(knots_to_m_s(tr), "transverse speed", fields)
    return WaterSpeed(lon_m_s, tr_m_s, t, port, "VBW")


def _vhw(fields: list[str], t: float, port: str) -> WaterSpeed | None:
    # $--VHW,hdg_true,T,hdg_mag,M,speed_kn,N,speed_kmh,K (older talkers stop after N)
    _need(fields, 5)
    kn = _num(fields, 5, "speed (knots)")
    if kn is not None:
        v = knots_to_m_s(kn)
    else:
        kmh = _num(fields, 7, "speed (km/h)")
        if kmh is None:
            return None
        v = kmh_to_m_s(kmh)
    # VHW has no sign (VBW does, for astern): a negative speed is a broken instrument.
    if v < 0.0:
        raise NmeaError("malformed", f"{fields[0]}: negative water speed {v:.2f} m/s")
    return WaterSpeed(_speed_limit(v, "water speed", fields), None, t, port, "VHW")


def _depth_limit(d: float, fields: list[str]) -> float:
    if not 0.0 <= d <= MAX_DEPTH_M:
        raise NmeaError("malformed", f"{fields[0]}: depth {d} m out of range")
    return d


def _dpt(fields: list[str], t: float, port: str) -> Depth | None:
    # $--DPT,depth_m,offset_m[,max_range_m]; offset + to the waterline, - to the keel
    _need(fields, 1)
    d = _num(fields, 1, "depth")
    if d is None:
        return None
    off = _num(fields, 2, "offset")
    if off is not None and abs(off) > MAX_OFFSET_M:
        raise NmeaError("malformed", f"{fields[0]}: offset {off} m out of range")
    return Depth(_depth_limit(d, fields), t, port, 0.0 if off is None else off, sentence="DPT")


def _feet_metres_fathoms(fields: list[str]) -> float | None:
    """Depth from a DBT/DBS/DBK body (feet,f,metres,M,fathoms,F); metres preferred."""
    _need(fields, 3)
    m = _num(fields, 3, "depth (m)")
    if m is None:
        ft = _num(fields, 1, "depth (ft)")
        if ft is not None:
            m = ft * FOOT_M
        else:
            fa = _num(fields, 5, "depth (fathoms)")
            if fa is None:
                return None
            m = fa * FATHOM_M
    return _depth_limit(m, fields)


def _depth_below(datum: DepthDatum, sentence: Literal["DBT", "DBS", "DBK"]) -> _Handler:
    def parse(fields: list[str], t: float, port: str) -> Depth | None:
        m = _feet_metres_fathoms(fields)
        if m is None:
            return None
        return Depth(m, t, port, datum=datum, sentence=sentence)

    return parse


_Handler = Callable[[list[str], float, str], Reading | None]

_HANDLERS: Final[dict[str, _Handler]] = {
    "MWV": _mwv,
    "VWR": _vwr_vwt,
    "VWT": _vwr_vwt,
    "MWD": _mwd,
    "VBW": _vbw,
    "VHW": _vhw,
    "DPT": _dpt,
    "DBT": _depth_below("transducer", "DBT"),
    "DBS": _depth_below("surface", "DBS"),
    "DBK": _depth_below("keel", "DBK"),
}
