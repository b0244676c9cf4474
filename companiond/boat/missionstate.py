"""The mission in progress, kept on disk so that a restarted daemon can report and resume it.

One small JSON file, replaced atomically (write a temporary file, fsync, rename) on every
change of the mission's state or leg. A daemon that starts and finds a running or paused
mission there reports it as interrupted (the state's `mission.resumable`); `mission.resume`
flies it on from its leg. Nothing resumes by itself: the boat may have been carried
anywhere while the daemon was down, and only a person can judge that.
"""

from __future__ import annotations

import json
import logging
import math
import os
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

from companiond import geo

log = logging.getLogger(__name__)

VERSION = 1


class MissionStore:
    """Reads and writes the mission-state file; never raises on I/O (it logs)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._warned = False

    def save(self, record: dict[str, Any]) -> None:
        """Replace the file with `record` (plus a version)."""
        data = json.dumps({"version": VERSION, **record}, allow_nan=False)
        tmp = self.path.with_name(self.path.name + ".tmp")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with tmp.open("w", encoding="utf-8") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
            tmp.replace(self.path)
        except (OSError, ValueError) as exc:
            if not self._warned:
                self._warned = True
                log.error("cannot keep the mission state in %s: %s", self.path, exc)  # noqa: TRY400
            return
        self._warned = False

    def clear(self) -> None:
        """Forget the mission (it ended)."""
        try:
            self.path.unlink(missing_ok=True)
        except OSError as exc:
            log.warning("cannot remove %s: %s", self.path, exc)

    def load(self) -> dict[str, Any] | None:
        """The interrupted mission, if the file holds a usable one; else None (said why)."""
        try:
            raw = self.path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return None
        except (OSError, UnicodeDecodeError) as exc:
            log.warning("cannot read the mission state %s: %s", self.path, exc)
            return None
        try:
            rec = json.loads(raw)
        except json.JSONDecodeError as exc:
            log.warning("mission state %s is not JSON (%s): ignored", self.path, exc)
            return None
        problem = _problem(rec)
        if problem is not None:
            log.warning("mission state %s ignored: %s", self.path, problem)
            return None
        if rec["state"] not in ("running", "paused"):
            return None
        return dict(rec)


class StoreWriter:
    """The store's writes on a thread of their own, in order: `save` and `clear` return at
    once, so an fsync on a slow SD card (hundreds of milliseconds) never holds the event
    loop, the control loop's tick or the HOLD it sends."""

    def __init__(self, store: MissionStore) -> None:
        self.store = store
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mission-store")
        self._last: Future[None] | None = None

    def save(self, record: dict[str, Any]) -> None:
        """Queue `record` to replace the file."""
        self._last = self._pool.submit(self.store.save, record)

    def clear(self) -> None:
        """Queue the file's removal (the mission ended)."""
        self._last = self._pool.submit(self.store.clear)

    def flush(self, timeout_s: float | None = None) -> None:
        """Wait (on this thread) until every queued write is done."""
        last = self._last
        if last is not None:
            last.result(timeout=timeout_s)

    def close(self) -> None:
        """Finish the queued writes and stop the thread."""
        self._pool.shutdown(wait=True)


def _problem(rec: Any) -> str | None:
    if not isinstance(rec, dict):
        return "not an object"
    if rec.get("version") != VERSION:
        return f"version {rec.get('version')!r}, expected {VERSION}"
    wps = rec.get("waypoints")
    if not isinstance(wps, list) or len(wps) < 2:
        return "no waypoints"
    for w in wps:
        if not (
            isinstance(w, list)
            and len(w) == 2
            and all(isinstance(v, int | float) and not isinstance(v, bool) for v in w)
            and geo.valid_lat_lon(float(w[0]), float(w[1]))
        ):
            return f"bad waypoint {w!r}"
    leg = rec.get("leg")
    if not isinstance(leg, int) or isinstance(leg, bool) or not 0 <= leg < len(wps) - 1:
        return f"bad leg {leg!r}"
    speed = rec.get("speed_m_s")
    if not isinstance(speed, int | float) or not math.isfinite(speed) or speed <= 0:
        return f"bad speed {speed!r}"
    if not isinstance(rec.get("id"), str) or not isinstance(rec.get("state"), str):
        return "no id or state"
    return None
