"""All configured instrument ports behind one object: latest readings, staleness, listeners.

`SensorHub` starts one `SerialLineSource` per `[[sensors]]` entry and keeps the newest reading
of each kind (wind, water speed, depth) across ports. A reading older than its port's
`max_age_s` counts as absent, so a consumer asking for "the wind" gets None rather than a
stale number. Consumers that need every reading (the force estimator) subscribe with
`add_listener`. A port that is missing, unplugged or silent never stops the hub: its source
keeps retrying and `port_status` / `counters` say what is wrong.

Use it either as an async context manager::

    async with SensorHub(settings.sensors) as hub:
        hub.add_listener(estimator.on_reading)
        ...

or run `hub.run()` as one task of the supervisor's TaskGroup.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable, Sequence
from types import TracebackType
from typing import Literal, Self, TypeVar

from companiond.aio import sleep_on_grid, stop_task
from companiond.config import SensorConfig
from companiond.sensors.counting import PortCounters
from companiond.sensors.readings import Depth, Reading, WaterSpeed, Wind, WindReference
from companiond.sensors.source import READ_BATCH_S, SerialLineSource

log = logging.getLogger(__name__)

Listener = Callable[[Reading], None]
"""Called on the event loop with every new reading; must be quick and must not block."""

RawLineListener = Callable[[str, float, bytes], None]
"""Called with (port name, Unix receive time, line) for every framed line (recording)."""

PortStatus = Literal["ok", "silent", "no_readings", "disconnected"]
"""ok: readings arrive; no_readings: lines arrive but none parse; silent: connected, nothing
arrives; disconnected: the port is not open (missing device, reconnecting)."""

DEFAULT_MAX_AGE_S = 3.0
_R = TypeVar("_R", Wind, WaterSpeed, Depth)
# On the readers' grid (a multiple of READ_BATCH_S): the watch wakes with them.
WATCH_INTERVAL_S = 4 * READ_BATCH_S


class SensorHub:
    """The newest reading of each kind across all ports, with staleness and listeners."""

    def __init__(
        self,
        sensors: Sequence[SensorConfig] = (),
        *,
        on_line: RawLineListener | None = None,
        default_max_age_s: float = DEFAULT_MAX_AGE_S,
    ) -> None:
        self._default_max_age = default_max_age_s
        self._max_age: dict[str, float] = {s.name: s.max_age_s for s in sensors}
        self._sources: dict[str, SerialLineSource] = {}
        for cfg in sensors:
            line_cb = None if on_line is None else _bind_port(on_line, cfg.name)
            self._sources[cfg.name] = SerialLineSource(cfg, self.ingest, line_cb)
        self._wind: dict[str, Wind] = {}  # by reference: R, T and N
        self._water: WaterSpeed | None = None
        self._water_by: dict[str, WaterSpeed] = {}  # by sentence, VBW and VHW
        self._depth: Depth | None = None
        self._listeners: list[Listener] = []
        self._failed_listeners: set[int] = set()
        self._status: dict[str, PortStatus] = {}
        self._started = time.monotonic()
        self._task: asyncio.Task[None] | None = None

    # -- readings in -------------------------------------------------------------------------

    def ingest(self, reading: Reading) -> None:
        """Take one reading (from a port, a replay or a test) and tell every listener."""
        if isinstance(reading, Wind):
            self._wind[reading.reference] = reading
        elif isinstance(reading, WaterSpeed):
            self._water = reading
            self._water_by[reading.sentence] = reading
        else:
            self._depth = reading
        for cb in tuple(self._listeners):
            try:
                cb(reading)
            except Exception:
                # One broken consumer must not starve the others; report it once.
                if id(cb) not in self._failed_listeners:
                    self._failed_listeners.add(id(cb))
                    log.exception("sensor listener %r failed (logged once)", cb)

    def add_listener(self, cb: Listener) -> Callable[[], None]:
        """Call `cb` with every new reading from now on; returns a function that unsubscribes."""
        self._listeners.append(cb)

        def remove() -> None:
            with contextlib.suppress(ValueError):
                self._listeners.remove(cb)

        return remove

    def set_max_age(self, port: str, max_age_s: float) -> None:
        """Set the staleness limit of a port not in the config (a replay, a simulator)."""
        self._max_age[port] = max_age_s

    # -- readings out ------------------------------------------------------------------------

    def max_age(self, port: str) -> float:
        """The staleness limit of a port, seconds."""
        return self._max_age.get(port, self._default_max_age)

    def _fresh(self, r: _R | None, now: float | None) -> _R | None:
        if r is None:
            return None
        if now is None:
            now = time.monotonic()
        return r if now - r.t <= self.max_age(r.port) else None

    def latest_wind(
        self, now: float | None = None, reference: WindReference | None = None
    ) -> Wind | None:
        """The newest fresh wind (of `reference` R, T or N, or any); None when stale or absent."""
        if reference is not None:
            return self._fresh(self._wind.get(reference), now)
        fresh = [w for w in (self._fresh(w, now) for w in self._wind.values()) if w is not None]
        return max(fresh, key=lambda w: w.t, default=None)

    def latest_water(
        self, now: float | None = None, sentence: Literal["VBW", "VHW"] | None = None
    ) -> WaterSpeed | None:
        """The newest fresh water speed (of `sentence`, or either); None when stale or absent."""
        if sentence is not None:
            return self._fresh(self._water_by.get(sentence), now)
        return self._fresh(self._water, now)

    def latest_depth(self, now: float | None = None) -> Depth | None:
        """The newest fresh depth (DPT or DBT); None when stale or absent."""
        return self._fresh(self._depth, now)

    # -- ports -------------------------------------------------------------------------------

    @property
    def ports(self) -> list[str]:
        """The configured port names."""
        return list(self._sources)

    def counters(self) -> dict[str, PortCounters]:
        """A snapshot of every configured port's counters, by port name."""
        return {name: src.counters() for name, src in self._sources.items()}

    def port_status(self, now: float | None = None) -> dict[str, PortStatus]:
        """What each configured port is doing, judged against its max_age_s."""
        if now is None:
            now = time.monotonic()
        out: dict[str, PortStatus] = {}
        for name, src in self._sources.items():
            connected, last_seen, last_reading = src.liveness()
            limit = self.max_age(name)
            if not connected:
                out[name] = "disconnected"
            elif last_seen is None or now - last_seen > limit:
                out[name] = "silent"
            elif last_reading is None or now - last_reading > limit:
                out[name] = "no_readings"
            else:
                out[name] = "ok"
        return out

    def silent_ports(self, now: float | None = None) -> list[str]:
        """Names of configured ports without a fresh reading (whatever the reason)."""
        return [n for n, s in self.port_status(now).items() if s != "ok"]

    # -- running -----------------------------------------------------------------------------

    async def run(self) -> None:
        """Read every port until cancelled; missing ports are retried, never fatal."""
        self._started = time.monotonic()
        if not self._sources:
            log.info("no sensor ports configured")
        async with asyncio.TaskGroup() as tg:
            for src in self._sources.values():
                tg.create_task(src.run(), name=f"nmea-{src.name}")
            tg.create_task(self._watch(), name="sensor-watch")

    async def __aenter__(self) -> Self:
        self._task = asyncio.create_task(self.run(), name="sensor-hub")
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        task, self._task = self._task, None
        if task is not None:
            await stop_task(task)

    async def _watch(self) -> None:
        """Log each port's status changes, so a silent instrument is reported, once."""
        while True:
            await sleep_on_grid(WATCH_INTERVAL_S)  # with the readers: no wakeup of its own
            try:
                self._report_changes(time.monotonic())
            except Exception:
                # It shares the TaskGroup with the readers: a bug here must not stop them.
                log.exception("sensor status watch failed; the readers carry on")

    def _report_changes(self, now: float) -> None:
        for name, status in self.port_status(now).items():
            before = self._status.get(name)
            if status == before:
                continue
            # Give every port one max_age after start before calling it absent.
            if before is None and status != "ok" and now - self._started < self.max_age(name):
                continue
            self._status[name] = status
            src = self._sources[name]
            if status == "ok":
                log.info("%s: readings arriving", name)
            else:
                c = src.counters()
                log.warning("%s (%s): %s; %s", name, src.config.port, status, _why(status, c))


def _why(status: PortStatus, c: PortCounters) -> str:
    if status == "disconnected":
        return f"last error: {c.last_error or 'none yet'}; retrying"
    if status == "no_readings":
        return (
            f"lines arrive but none parse (checksum {c.bad_checksum}, unknown "
            f"{c.unknown_sentence}, malformed {c.malformed}, no data {c.no_data})"
        )
    return "no bytes within max_age_s: is the instrument powered and at this baud rate?"


def _bind_port(cb: RawLineListener, port: str) -> Callable[[float, bytes], None]:
    def on_line(t: float, line: bytes) -> None:
        cb(port, t, line)

    return on_line
