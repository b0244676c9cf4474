"""Replay recorded NMEA logs through the live parsing path, and record them from live ports.

Log format (text, ASCII, one sentence per line)::

    # comments and blank lines are ignored
    1734200000.125 $WIMWV,214.8,R,0.1,K,A*28
    1734200000.375 weathershield $VWVBW,1.20,0.10,A,,,V*57
    $SDDPT,4.5,0.3*55

- `<time> <sentence>`: the receive time and the line as it came off the wire, without its
  terminator;
- `<time> <port> <sentence>`: the same with the port name it came from (what
  `NmeaLogWriter` writes), so one file can hold several instruments;
- a bare `<sentence>`: no time; such lines are spaced at `nominal_rate_hz` after the previous
  line (handy for sentences pasted from a manual, or a gateway's raw dump).

The capture formats of the common loggers are read too, line by line, and `detected` says
which were seen (`companiond nmea replay` prints it):

- the time as Unix seconds (`1734200000.125`) or milliseconds (`1734200000125`: a value
  past 1e11 cannot be seconds, that is the year 5138), or ISO-8601
  (`2024-07-15T13:09:48.746+0000`, `...+00:00`, `...Z`, or no zone for UTC; a space between
  date and time works too);
- a serial terminal's capture (CuteCom, CoolTerm, minicom's timestamps): a time of day
  `HH:MM:SS.mmm:` and the direction, `<-` (received: read) or `->` (what the terminal sent:
  dropped and counted); a time of day earlier than the line before is the next day;
- a TAB or spaces between time, port and sentence;
- an NMEA 4.10 tag block before the sentence (`\\s:GPS1,c:1734200000*hh\\$GPGGA,...`): its
  checksum is verified (a bad one drops the line, counted as `checksum`), and its `c:` time
  is used when the line has no time of its own.

`ReplaySource` plays such a file at real speed (`speed=1`), faster (`speed=10`) or as fast as
possible (`speed=None`), through the same `parse_sentence` and counters as a live port, into
the same sink (usually `SensorHub.ingest`). Reading times: when paced, `t` is the monotonic
time the line is due, as for a live port, so the hub's staleness works unchanged; when
unpaced, `t` is the log's own time rebased to the monotonic clock at start (intervals stay
those of the log; ask the hub with `now=reading.t`).

To capture field data, pass an `NmeaLogWriter` as the hub's `on_line` hook::

    with NmeaLogWriter(Path("field.nmea")) as rec:
        async with SensorHub(settings.sensors, on_line=rec):
            ...

or run `companiond nmea record`.
"""

from __future__ import annotations

import asyncio
import logging
import math
import re
import time
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import IO, Self

from companiond.sensors.counting import LineCounter, PortCounters, ReadingSink
from companiond.sensors.nmea import checksum

log = logging.getLogger(__name__)

# How many lines an unpaced replay handles before letting other tasks run.
_BATCH = 256

# A Unix time this large is in milliseconds: as seconds it would be past the year 5000.
_MS_THRESHOLD = 1e11

# A serial terminal's capture: "12:34:56.789: <- $GPGGA,..." (the colon after the time and
# the direction are optional).
_TERMINAL = re.compile(rb"\s*(\d{1,2}):(\d{2}):(\d{2})(?:[.,](\d{1,6}))?:?\s*(<-|->)?\s*$")
_TERMINAL_SENT = re.compile(rb"\s*\d{1,2}:\d{2}:\d{2}(?:[.,]\d+)?:?\s*->")
DAY_S = 86400.0

_ISO = re.compile(
    rb"\d{4}-\d{2}-\d{2}[T ]\d{2}:\d{2}:\d{2}(?:[.,]\d+)?(?:Z|[+-]\d{2}(?::?\d{2})?)?"
)

# What `detected` counts, and how `describe_formats` names it.
FORMAT_NAMES = {
    "bare": "sentences without a time",
    "unix_s": "Unix times in seconds",
    "unix_ms": "Unix times in milliseconds",
    "iso8601": "ISO-8601 times",
    "tag_block": "NMEA 4.10 tag blocks",
    "tag_block_time": "times from tag blocks (c:)",
    "terminal": "serial-terminal captures (HH:MM:SS.mmm: <-)",
    "tab": "TAB-separated",
    "space": "space-separated",
    "port": "port names",
}


# PortCounters' drop counters and what they mean, for `describe_drops`.
DROP_NAMES = {
    "bad_checksum": "a wrong, missing or unreadable checksum",
    "unknown_sentence": "sentences companiond does not read",
    "overlong": "overlong lines",
    "non_ascii": "non-ASCII bytes",
    "malformed": "malformed lines",
    "no_data": "sentences the instrument marked void or left empty",
}


def describe_drops(counters: dict[str, PortCounters], skipped: dict[str, int]) -> str | None:
    """Why lines were dropped, the commonest reason first, counted; None when none was."""
    reasons: dict[str, int] = dict(skipped)
    for c in counters.values():
        for key, name in DROP_NAMES.items():
            n = int(getattr(c, key))
            if n:
                reasons[name] = reasons.get(name, 0) + n
    if not reasons:
        return None
    total = sum(reasons.values())
    ranked = sorted(reasons.items(), key=lambda kv: -kv[1])
    parts = [f"{n} {why}" for why, n in ranked]
    return f"dropped {total} line{'s' if total > 1 else ''}: " + "; ".join(parts)


def describe_formats(detected: dict[str, int]) -> str:
    """A one-line, human account of the capture formats seen (`detected` of a replay)."""
    parts = [
        f"{FORMAT_NAMES[k]} ({n} line{'s' if n > 1 else ''})" for k, n in detected.items() if n
    ]
    return "; ".join(parts) if parts else "nothing recognisable"


def _unix_time(token: bytes) -> tuple[float, str] | None:
    """A Unix time in seconds or milliseconds, and which; None when it is not one."""
    try:
        v = float(token)
    except ValueError:
        return None
    if not math.isfinite(v) or v < 0:
        return None
    if v >= _MS_THRESHOLD:
        return v / 1000.0, "unix_ms"
    return v, "unix_s"


def _iso_time(text: bytes) -> float | None:
    try:
        dt = datetime.fromisoformat(text.decode("ascii"))
    except ValueError:
        return None
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=UTC)  # loggers that write no zone write UTC
    return dt.timestamp()


class ReplaySource:
    """Plays a recorded NMEA log into a reading sink at `speed` × real time (None: flat out)."""

    def __init__(
        self,
        path: Path | str,
        sink: ReadingSink | None,
        *,
        port: str = "replay",
        speed: float | None = 1.0,
        nominal_rate_hz: float = 10.0,
        max_gap_s: float = 5.0,
        repeat: bool = False,
    ) -> None:
        if speed is not None and not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"replay speed must be a positive number or None, not {speed}")
        if not (math.isfinite(nominal_rate_hz) and nominal_rate_hz > 0):
            raise ValueError(f"nominal_rate_hz must be positive, not {nominal_rate_hz}")
        self.path = Path(path)
        self.sink = sink
        self.port = port
        self.speed = speed
        self.nominal_period_s = 1.0 / nominal_rate_hz
        # A log that spans a pause (instrument off, lunch) is not replayed in real time.
        self.max_gap_s = max_gap_s
        self.repeat = repeat
        self._counters: dict[str, LineCounter] = {}
        self.replayed = 0  # lines handed to the parser
        # Capture formats seen in the last pass, in lines (see FORMAT_NAMES).
        self.detected: dict[str, int] = {}
        # Lines dropped before parsing, by reason (what a terminal sent, say).
        self.skipped: dict[str, int] = {}
        self._day = 0.0  # days a terminal capture's time of day has wrapped past midnight
        self._last_tod: float | None = None

    def counters(self) -> dict[str, PortCounters]:
        """Counters per port name seen in the log (same meaning as a live port's)."""
        return {name: c.snapshot(connected=True) for name, c in self._counters.items()}

    def _counter(self, port: str) -> LineCounter:
        c = self._counters.get(port)
        if c is None:
            c = self._counters[port] = LineCounter(port, self.sink)
        return c

    async def run(self) -> None:
        """Play the file (forever when `repeat`), then return; OSError if it is unreadable."""
        data = await asyncio.to_thread(self.path.read_bytes)
        lines = data.splitlines()
        log.info("replaying %s: %d lines at speed %s", self.path, len(lines), self.speed or "max")
        while True:
            await self._play(lines)
            if not self.repeat:
                return

    async def _play(self, lines: list[bytes]) -> None:
        self.detected = {}
        self.skipped = {}
        self._day, self._last_tod = 0.0, None
        start = time.monotonic()
        log_t0: float | None = None
        prev_ts: float | None = None
        offset = 0.0  # log seconds since the first line, gaps capped
        n = 0
        for lineno, raw in enumerate(lines, 1):
            parsed = self._split(raw, lineno)
            if parsed is None:
                continue
            ts, port, sentence = parsed
            if ts is None:
                ts = (prev_ts + self.nominal_period_s) if prev_ts is not None else 0.0
            if log_t0 is None:
                log_t0 = ts
            elif prev_ts is not None:
                # Clocks step backwards (NTP, a new session): play such a line at once.
                offset += min(max(ts - prev_ts, 0.0), self.max_gap_s)
            prev_ts = ts
            if self.speed is None:
                t = start + offset
                n += 1
                if n % _BATCH == 0:
                    await asyncio.sleep(0)
            else:
                t = start + offset / self.speed
                delay = t - time.monotonic()
                if delay > 0:
                    await asyncio.sleep(delay)
            self.replayed += 1
            self._counter(port).handle([sentence], t)

    def _split(self, raw: bytes, lineno: int) -> tuple[float | None, str, bytes] | None:
        """(log time or None, port, sentence) of one log line; None for comments and junk."""
        line = raw.strip()
        if not line or line.startswith(b"#"):
            return None
        where = f"{self.path}:{lineno}"
        if _TERMINAL_SENT.match(line):
            self._seen("terminal")
            why = "sent by the terminal (->), not received"
            self.skipped[why] = self.skipped.get(why, 0) + 1
            return None
        start = _sentence_start(line)
        if start < 0:
            self._counter(self.port).count_error(
                "malformed", f"{where}: no sentence (nothing starts with '$', '!' or '\\')", raw
            )
            return None
        head, body = line[:start], line[start:]
        ts: float | None = None
        port = self.port
        if head.strip():
            parsed = self._head(head, where, raw)
            if parsed is None:
                return None
            ts, port = parsed
        if body[:1] == b"\\":
            tagged = self._tag_block(body, where, raw, port)
            if tagged is None:
                return None
            tag_ts, body = tagged
            if ts is None and tag_ts is not None:
                ts = tag_ts
                self._seen("tag_block_time")
        if ts is None:
            self._seen("bare")
        return ts, port, body

    def _seen(self, kind: str) -> None:
        self.detected[kind] = self.detected.get(kind, 0) + 1

    def _terminal(self, m: re.Match[bytes]) -> float | None:
        """The seconds of a terminal capture's time of day (days counted); None for a line
        the terminal sent (counted as skipped)."""
        self._seen("terminal")
        if m.group(5) == b"->":
            why = "sent by the terminal (->), not received"
            self.skipped[why] = self.skipped.get(why, 0) + 1
            return None
        frac: bytes = m.group(4) or b"0"
        tod = float(int(m.group(1)) * 3600 + int(m.group(2)) * 60 + int(m.group(3)))
        tod += int(frac) / 10.0 ** len(frac)
        if self._last_tod is not None and tod < self._last_tod - 1.0:
            self._day += DAY_S  # past midnight
        self._last_tod = tod
        return self._day + tod

    def _head(self, head: bytes, where: str, raw: bytes) -> tuple[float, str] | None:
        """(Unix time, port) from what precedes the sentence; None (counted) when unreadable."""
        term = _TERMINAL.match(head)
        if term is not None:
            tod = self._terminal(term)
            return None if tod is None else (tod, self.port)
        iso = _ISO.match(head)
        ts: float | None = None
        if iso is not None:
            ts = _iso_time(iso.group())
            rest = head[iso.end() :]
            kind = "iso8601"
        else:
            head = head.lstrip()
            token = head.split(None, 1)[0]
            rest = head[len(token) :]
            unix = _unix_time(token)
            if unix is not None:
                ts, kind = unix
        if ts is None:
            self._counter(self.port).count_error(
                "malformed", f"{where}: {head.strip()[:30]!r} is not a Unix or ISO-8601 time", raw
            )
            return None
        self._seen(kind)
        self._seen("tab" if rest[:1] == b"\t" else "space")
        name = rest.strip()
        if name:
            self._seen("port")
        return ts, name.decode("ascii", "replace") or self.port

    def _tag_block(
        self, body: bytes, where: str, raw: bytes, port: str
    ) -> tuple[float | None, bytes] | None:
        """(its c: time or None, the sentence after it); None (counted) when it is damaged."""
        self._seen("tag_block")
        end = body.find(b"\\", 1)
        star = body.rfind(b"*", 1, end)
        if end < 0 or star < 0:
            self._counter(port).count_error("malformed", f"{where}: unterminated tag block", raw)
            return None
        content, given = body[1:star], body[star + 1 : end].decode("ascii", "replace")
        want = checksum(content)
        if given.upper() != f"{want:02X}":
            self._counter(port).count_error(
                "checksum", f"{where}: tag block checksum {given!r} should be {want:02X}", raw
            )
            return None
        ts: float | None = None
        for field in content.split(b","):
            if field.startswith(b"c:"):
                unix = _unix_time(field[2:])
                if unix is not None:
                    ts = unix[0]
        return ts, body[end + 1 :]


def _sentence_start(line: bytes) -> int:
    """Index of the first `$`, `!` or tag-block `\\` of a log line, -1 when there is none."""
    found = [i for i in (line.find(b"$"), line.find(b"!"), line.find(b"\\")) if i >= 0]
    return min(found) if found else -1


class NmeaLogWriter:
    """Appends framed lines to a replayable log: `<unix_time_s> <port> <sentence>`."""

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        self._f: IO[str] | None = None
        self.written = 0

    def __enter__(self) -> Self:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = self.path.open("a", encoding="ascii", newline="\n")
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    def __call__(self, port: str, t: float, line: bytes) -> None:
        """Record one line (the hub's `on_line` hook); non-ASCII bytes are kept as \\xNN."""
        if self._f is None:
            raise RuntimeError("NmeaLogWriter used outside its `with` block")
        text = line.decode("ascii", "backslashreplace")
        self._f.write(f"{t:.3f} {port} {text}\n")
        # Instruments send a few lines a second: flushing each keeps a crash from losing them.
        self._f.flush()
        self.written += 1
