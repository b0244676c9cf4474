"""The sample log's format and its readers: what the recorder writes, training and analysis read.


Format (version 1)
==================
A log is a directory of files named ``<name>-<part>.jsonl`` (``part`` counts from 000 and
grows when a file reaches the rotation size). Each line is one UTF-8 JSON object. Each file
starts with a header record; the other lines are samples or mission records.

Header (first line of every file)::

    {"type": "header", "version": 1, "created": <unix s>, "name": <str>, "part": <int>,
     "companiond": <version>, "rate_hz": <float|null>, ...extra metadata}

Mission record (written when a mission starts)::

    {"type": "mission", "mission": <id str>, "t": <unix s>, "mono": <s>,
     "origin": [lat, lon], "legs": [[a_n, a_e, b_n, b_e], ...],
     "waypoints": [[lat, lon], ...], "speed_m_s": <float>, "control_mode": <str>}

Sample (one per control-loop tick)::

    {"type": "sample",
     "t": <unix s>, "mono": <time.monotonic() s>,
     "lat": <deg>, "lon": <deg>,              # the vehicle's reported position
     "n": <m>, "e": <m>,                      # the same, in mission NED (null with no mission)
     "origin": [lat, lon] | null,             # the mission origin of n/e
     "vn": <m/s>, "ve": <m/s>,                # velocity over ground, NED
     "heading_rad": <rad, clockwise from north>,
     "flight_mode": <PX4 mode name>, "armed": <bool>,
     "connected": <bool>, "position_age_s": <s since the position sample> | null,
     "control_mode": "off" | "reactive" | ...,  # the mode actually flying this tick
     "wind_app": {"angle_rad", "speed_m_s", "reference", "port", "age_s"} | null,  # latest MWV
     "water": {"longitudinal_m_s", "transverse_m_s", "sentence", "port", "age_s"} | null,
     "water_vbw": {same keys} | null,          # latest VBW (two axes), when VHW follows it
     "force": <ForceEstimate.as_dict()> | null,
     "setpoint": {"n", "e", "lat", "lon", "speed_m_s"} | null,
     "leg": <int> | null, "leg_a": [n, e] | null, "leg_b": [n, e] | null,
     "xte_m": <signed m, + right of A→B> | null,
     "mission": <id str> | null, "mission_state": <str> | null}

Sounding and sentence records (the survey's: every depth reading, and each configured other
sentence, at its receipt; docs/recorder.md)::

    {"type": "sounding", "t": <unix s>, "mono": <s>, "depth_m": <m>, "offset_m": <m>,
     "datum": <str>, "sentence": <str>, "port": <str>}
    {"type": "sentence", "t": <unix s>, "mono": <s>, "port": <str>, "sentence": <str>,
     "line": <str>}

Non-finite numbers are written as null (JSON has no NaN). Readers must ignore unknown keys:
new keys may be added without a version change; a change of meaning bumps ``version``.

The writer is `companiond.boat.recorder.Recorder`; its durability rules are documented there.
``read_samples`` tolerates a torn last line, which is what a crash mid-write leaves behind.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

FORMAT_VERSION = 1


class RecorderError(RuntimeError):
    """A log that cannot be read: the message says which file and why."""


def _clean(value: Any) -> Any:
    """Make a value JSON-safe: non-finite floats become None, tuples become lists."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


def encode_record(record: Mapping[str, Any]) -> bytes:
    """One record as a JSON line (bytes, newline-terminated), non-finite numbers as null."""
    return (json.dumps(_clean(dict(record)), separators=(",", ":"), allow_nan=False) + "\n").encode(
        "utf-8"
    )


def log_files(paths: Iterable[Path | str]) -> list[Path]:
    """Expand directories into their ``*.jsonl`` files (sorted); keep files as given."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            out.extend(sorted(p.glob("*.jsonl")))
        else:
            out.append(p)
    return out


def recording_name(path: Path) -> str:
    """The run a log file belongs to: its recording's name without the part number."""
    # The recorder names its files <name>-<part>.jsonl; the parts of one name are one run.
    head, sep, part = path.stem.rpartition("-")
    return head if sep and part.isdigit() else path.stem


def read_located(
    paths: Iterable[Path | str], *, strict: bool = False
) -> Iterator[tuple[Path, int, dict[str, Any]]]:
    """Every record of the given files or directories with its file and line number, in order.

    A torn last line (a crash mid-write) is skipped quietly at debug level; a bad line
    elsewhere is skipped with a warning naming the file and line, or with `strict` raises
    RecorderError naming them. A missing file raises RecorderError.
    """
    for path in log_files(paths):
        try:
            f = path.open("rb")
        except OSError as exc:
            raise RecorderError(f"{path}: cannot open the log: {exc.strerror or exc}") from exc
        with f:
            lines = f.read().split(b"\n")
        # A file ends with a newline, so the last piece is empty unless the write was torn.
        last = len(lines) - 1
        for i, raw in enumerate(lines):
            if not raw.strip():
                continue
            try:
                rec = json.loads(raw)
            except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                if i == last:
                    log.debug("%s: torn last line skipped", path)
                    continue
                if strict:
                    raise RecorderError(f"{path}:{i + 1}: not a JSON record ({exc})") from exc
                log.warning("%s:%d: not a JSON record; skipped", path, i + 1)
                continue
            if not isinstance(rec, dict):
                if strict:
                    raise RecorderError(f"{path}:{i + 1}: not a JSON object")
                log.warning("%s:%d: not a JSON object; skipped", path, i + 1)
                continue
            if rec.get("type") == "header" and rec.get("version", 0) > FORMAT_VERSION:
                raise RecorderError(
                    f"{path}: log format version {rec.get('version')} is newer than this "
                    f"companiond understands ({FORMAT_VERSION})"
                )
            yield path, i + 1, rec


def read_records(paths: Iterable[Path | str]) -> Iterator[dict[str, Any]]:
    """Every record (headers, missions, samples) of the given files or directories, in order.

    A torn last line (a crash mid-write) is skipped quietly at debug level; a bad line
    elsewhere is skipped with a warning naming the file and line. A missing file raises
    RecorderError.
    """
    for _, _, rec in read_located(paths):
        yield rec


def read_samples(paths: Iterable[Path | str]) -> Iterator[dict[str, Any]]:
    """The sample records (type "sample", or untyped) of the given files or directories."""
    for rec in read_records(paths):
        if rec.get("type", "sample") == "sample":
            yield rec
