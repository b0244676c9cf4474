"""One port's lines parsed, delivered and counted: the counters people read, the drops
summarised; shared by the live serial source and the replay of recorded lines."""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, get_args

from companiond.sensors.nmea import (
    ErrorKind,
    NmeaError,
    address_type,
    line_address,
    parse_sentence,
)
from companiond.sensors.readings import Reading

log = logging.getLogger(__name__)

ReadingSink = Callable[[Reading], None]
"""Receives each parsed reading, on the event loop, synchronously: it must not block."""


@dataclass(frozen=True, slots=True)
class PortCounters:
    """A snapshot of one port's counters (times are time.monotonic())."""

    lines: int = 0  # framed lines, good or bad (overlong ones are not framed)
    parsed: int = 0  # readings delivered
    bad_checksum: int = 0  # wrong, missing or unreadable checksum
    unknown_sentence: int = 0  # valid sentences companiond does not read
    overlong: int = 0
    non_ascii: int = 0
    malformed: int = 0
    reconnects: int = 0  # successful re-opens after the first open
    last_seen: float | None = None  # last framed line
    connected: bool = False
    no_data: int = 0  # valid sentences the instrument marked void or left empty
    open_failures: int = 0
    last_error: str | None = None  # the latest open or read failure, for people
    last_reading: float | None = None  # last delivered reading
    # Lines with a valid checksum by sentence type (`MWV`, `GGA`, `VDM`, `PGRMZ`), read or not.
    sentences: dict[str, int] = dataclasses.field(default_factory=dict)
    unknown_types: tuple[str, ...] = ()  # the types among them companiond does not read

    def as_dict(self) -> dict[str, Any]:
        """The counters as a JSON-ready dict."""
        return dataclasses.asdict(self)


# At most one summary line a minute about dropped lines, per port.
DROP_SUMMARY_S = 60.0


class LineCounter:
    """Parses framed lines for one port and keeps its counters; shared by live and replay."""

    def __init__(self, port: str, sink: ReadingSink | None) -> None:
        self.port = port
        self.sink = sink
        self.lines = 0
        self.parsed = 0
        self.no_data = 0
        self.errors: dict[ErrorKind, int] = dict.fromkeys(get_args(ErrorKind), 0)
        self.last_seen: float | None = None
        self.last_reading: float | None = None
        # By raw address (talker included): cheap per line, turned into types on snapshot.
        self._addresses: dict[bytes, int] = {}
        self._unknown: set[bytes] = set()
        self._warned: set[ErrorKind] = set()
        self._sink_failed = False
        # Lines dropped (other than unknown sentences) since the last summary line.
        self._dropped_since = 0
        self._summary_at: float | None = None
        self.clock: Callable[[], float] = time.monotonic

    def handle(self, lines: list[bytes], t: float) -> None:
        """Parse lines received at monotonic time t; deliver readings, count the rest."""
        if not lines:
            return
        self.lines += len(lines)
        self.last_seen = t
        for line in lines:
            try:
                reading = parse_sentence(line, t, self.port)
            except NmeaError as exc:
                self.count_error(exc.kind, str(exc), line)
                if exc.kind in ("unknown", "malformed"):
                    address = self._count_address(line)
                    if exc.kind == "unknown":
                        self._unknown.add(address)
                continue
            self._count_address(line)
            if reading is None:
                self.no_data += 1
                continue
            self.parsed += 1
            self.last_reading = t
            self._deliver(reading)

    def _count_address(self, line: bytes) -> bytes:
        address = line_address(line)
        self._addresses[address] = self._addresses.get(address, 0) + 1
        return address

    def sentences(self) -> dict[str, int]:
        """Lines with a valid checksum by sentence type (any talker), read or not."""
        out: dict[str, int] = {}
        for address, n in self._addresses.items():
            kind = address_type(address)
            out[kind] = out.get(kind, 0) + n
        return out

    def count_error(self, kind: ErrorKind, message: str, line: bytes = b"") -> None:
        """Count one bad line; the first of each kind per port is logged as a warning."""
        self.errors[kind] += 1
        if kind not in self._warned:
            self._warned.add(kind)
            # Other talkers on the same bus (a GPS, an AIS) are normal, not a fault.
            level = logging.INFO if kind == "unknown" else logging.WARNING
            log.log(
                level,
                "%s: dropped a line (%s): %s: %r (further ones are only counted)",
                self.port,
                kind,
                message,
                line[:80],
            )
        else:
            log.debug("%s: dropped a line (%s): %s", self.port, kind, message)
        if kind != "unknown":
            self._summarise_drops()

    def _summarise_drops(self) -> None:
        """A WARNING once a minute at most while lines keep being dropped, with the totals."""
        self._dropped_since += 1
        now = self.clock()
        if self._summary_at is None:
            self._summary_at = now  # the first drop was just logged on its own
            self._dropped_since = 0
            return
        if now - self._summary_at < DROP_SUMMARY_S:
            return
        e = self.errors
        log.warning(
            "%s: %d more lines dropped in the last %.0f s (in all: %d bad checksum, "
            "%d malformed, %d overlong, %d non-ASCII)",
            self.port,
            self._dropped_since,
            now - self._summary_at,
            e["checksum"],
            e["malformed"],
            e["overlong"],
            e["non_ascii"],
        )
        self._summary_at = now
        self._dropped_since = 0

    def snapshot(
        self,
        *,
        connected: bool,
        reconnects: int = 0,
        open_failures: int = 0,
        last_error: str | None = None,
    ) -> PortCounters:
        """These counters, plus the connection's, as a frozen PortCounters."""
        e = self.errors
        return PortCounters(
            lines=self.lines,
            parsed=self.parsed,
            bad_checksum=e["checksum"],
            unknown_sentence=e["unknown"],
            overlong=e["overlong"],
            non_ascii=e["non_ascii"],
            malformed=e["malformed"],
            reconnects=reconnects,
            last_seen=self.last_seen,
            connected=connected,
            no_data=self.no_data,
            open_failures=open_failures,
            last_error=last_error,
            last_reading=self.last_reading,
            sentences=self.sentences(),
            unknown_types=tuple(sorted({address_type(a) for a in self._unknown})),
        )

    def _deliver(self, reading: Reading) -> None:
        if self.sink is None:
            return
        try:
            self.sink(reading)
        except Exception:
            # A consumer's bug must not stop the instrument; say so once, loudly.
            if not self._sink_failed:
                self._sink_failed = True
                log.exception("%s: the reading consumer failed (logged once)", self.port)
