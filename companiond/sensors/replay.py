"""Replay recorded NMEA logs through the live parsing path, and record them from live ports.

Log format (text, ASCII, one sentence per line)::

    # comments and blank lines are ignored
    1734200000.125 $WIMWV,214.8,R,0.1,K,A*28
    1734200000.375 weathershield $VWVBW,1.20,0.10,A,,,V*57
    $SDDPT,4.5,0.3*55

- `<unix_time_s> <sentence>`: the receive time (seconds, any decimals) and the line as it came
  off the wire, without its terminator;
- `<unix_time_s> <port> <sentence>`: the same with the port name it came from (what
  `NmeaLogWriter` writes), so one file can hold several instruments;
- a bare `<sentence>`: no time; such lines are spaced at `nominal_rate_hz` after the previous
  line (handy for sentences pasted from a manual).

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
import time
from pathlib import Path
from types import TracebackType
from typing import IO, Self

from companiond.sensors.source import LineCounter, PortCounters, ReadingSink

log = logging.getLogger(__name__)

# How many lines an unpaced replay handles before letting other tasks run.
_BATCH = 256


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
        if line[:1] in (b"$", b"!"):
            return None, self.port, line
        head, _, rest = line.partition(b" ")
        try:
            ts = float(head)
        except ValueError:
            ts = math.nan
        if not math.isfinite(ts):
            self._counter(self.port).count_error(
                "malformed", f"{self.path}:{lineno}: {head[:30]!r} is not a Unix time", raw
            )
            return None
        rest = rest.lstrip()
        port = self.port
        if rest[:1] not in (b"$", b"!"):
            name, _, rest = rest.partition(b" ")
            port = name.decode("ascii", "replace") or self.port
            rest = rest.lstrip()
        return ts, port, rest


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
