"""Soundings from sample logs: every depth reading once, georeferenced on the flown track.

The recorder keeps each depth reading as a ``sounding`` record at its receipt time (and each
other configured sentence, such as MTW, as a ``sentence`` record); the 10 Hz samples carry
the vehicle's position, velocity, heading, leg and cross-track error. Here every sounding
is given the position interpolated at its time less the sonar's latency, and its quality
flags; its depth is reduced to the water surface (DPT's offset, or the configured draft)
and, optionally, to a water level. The formats are in docs/recorder.md and docs/survey.md.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from companiond.config import SurveyConfig
from companiond.samplelog import RecorderError, read_located

# One bit each; a sounding is accepted when none is set.
FLAGS: dict[str, int] = {
    "no_fix": 1,  # no position within max_fix_gap_s on both sides of the sounding's time
    "turning": 2,  # the yaw rate over max_yaw_rate_deg_s
    "off_lane": 4,  # |xte| over max_xte_m (only where a mission leg is flown)
    "speed": 8,  # speed over ground outside [min_speed_m_s, max_speed_m_s]
    "range": 16,  # depth outside the sonar's [min_range_m, max_range_m]
    "spike": 32,  # off the running median by more than the spike test allows
    "invalid": 64,  # depth missing, NaN, or not positive: never a depth of the map
}
# Of several depth sentences from one port (a sounder sends DPT and DBT for each ping), one
# is kept, in this order: DPT names its own offset, DBS is already below the surface.
SENTENCE_PREFERENCE = ("DPT", "DBS", "DBT", "DBK")


class SurveyError(ValueError):
    """Input the survey cannot be made from: the message says what and where."""


@dataclass(frozen=True, slots=True)
class SoundingParams:
    """How soundings are georeferenced, reduced and judged (config ``[survey]``)."""

    latency_s: float = 0.0  # the sonar's reading is of this long before its receipt
    draft_m: float = 0.0  # transducer below the waterline, where the sentence gives none
    max_fix_gap_s: float = 1.0
    max_yaw_rate_deg_s: float = 30.0  # the sim boat turns at 28.6°/s flat out
    max_xte_m: float = 3.0
    min_speed_m_s: float = 0.3
    max_speed_m_s: float = 5.0
    min_range_m: float = 0.3
    max_range_m: float = 100.0
    spike_window: int = 9  # soundings in the running median (odd)
    spike_k: float = 5.0  # times the window's robust spread (1.4826·MAD)
    spike_min_m: float = 0.5  # and never less than this
    water_level_m: float = 0.0  # the surface above the chart datum, a constant
    water_level_csv: Path | None = None  # or a gauge's series: unix time, level (m)

    def __post_init__(self) -> None:
        for name in (
            "latency_s",
            "draft_m",
            "max_fix_gap_s",
            "max_yaw_rate_deg_s",
            "max_xte_m",
            "min_speed_m_s",
            "max_speed_m_s",
            "min_range_m",
            "max_range_m",
            "spike_k",
            "spike_min_m",
            "water_level_m",
        ):
            v = getattr(self, name)
            if not math.isfinite(v):
                raise SurveyError(f"[survey] {name} must be a finite number, got {v}")
        if self.spike_window < 3 or self.spike_window % 2 == 0:
            raise SurveyError(
                f"[survey] spike_window must be odd and >= 3, got {self.spike_window}"
            )
        if self.min_range_m >= self.max_range_m:
            raise SurveyError("[survey] min_range_m must be below max_range_m")


@dataclass(slots=True)
class Soundings:
    """Soundings as columns (one row each), in time order."""

    t: np.ndarray  # unix s of the reading (receipt less latency)
    lat: np.ndarray  # deg, NaN with no fix
    lon: np.ndarray
    depth_m: np.ndarray  # below the water surface (or the datum, with a water level)
    raw_m: np.ndarray  # as the sentence gave it
    heading_deg: np.ndarray
    sog_m_s: np.ndarray
    yaw_rate_deg_s: np.ndarray
    leg: np.ndarray  # int, -1 where none
    xte_m: np.ndarray  # NaN where none
    flags: np.ndarray  # uint8 bits of FLAGS
    port: list[str] = field(default_factory=list)
    sentence: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.t.size)

    @property
    def accepted(self) -> np.ndarray:
        """Boolean mask of the soundings with no flag."""
        return np.asarray(self.flags == 0)

    def flag_counts(self) -> dict[str, int]:
        """How many soundings carry each flag (one sounding may carry several)."""
        return {name: int(np.count_nonzero(self.flags & bit)) for name, bit in FLAGS.items()}

    def select(self, mask: np.ndarray) -> Soundings:
        """The rows of a mask."""
        idx = np.flatnonzero(mask)
        return Soundings(
            **{k: getattr(self, k)[idx] for k in _COLUMNS},
            port=[self.port[i] for i in idx] if self.port else [],
            sentence=[self.sentence[i] for i in idx] if self.sentence else [],
        )


_COLUMNS = (
    "t",
    "lat",
    "lon",
    "depth_m",
    "raw_m",
    "heading_deg",
    "sog_m_s",
    "yaw_rate_deg_s",
    "leg",
    "xte_m",
    "flags",
)


@dataclass(slots=True)
class Track:
    """The fixes of the samples: time, position, velocity, heading, leg, xte."""

    t: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    vn: np.ndarray
    ve: np.ndarray
    heading: np.ndarray  # rad, unwrapped
    leg: np.ndarray
    xte: np.ndarray

    def __len__(self) -> int:
        return int(self.t.size)


@dataclass(slots=True)
class SurveyLog:
    """What the logs hold for the survey."""

    track: Track
    soundings: list[dict[str, Any]]
    sentences: list[dict[str, Any]]
    samples: int
    files: int


def _num(v: Any) -> float:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else math.nan


def read_log(paths: Iterable[Path | str]) -> SurveyLog:
    """The track, soundings and other sentences of the given log files or directories.

    Within one recorder run (the files of one header name) records are put on one time axis
    by their monotonic time, `mono` plus the run's median `t - mono`: a wall-clock step in
    the middle of a survey (NTP, a GNSS time fix at boot) then moves nothing. Records with
    no `mono` keep their `t`. A sounding's and a sentence's `t` is that key afterwards.
    """
    paths = list(paths)
    samples_raw: list[tuple[str, dict[str, Any]]] = []
    soundings: list[dict[str, Any]] = []
    sentences: list[dict[str, Any]] = []
    others: list[tuple[str, dict[str, Any]]] = []
    files: set[str] = set()
    run_of: dict[Path, str] = {}
    try:
        for path, _, rec in read_located(paths):
            kind = rec.get("type", "sample")
            if kind == "header":
                files.add(f"{rec.get('name')}-{rec.get('part')}")
                run_of[path] = str(rec.get("name"))
                continue
            run = run_of.get(path, str(path))
            if kind == "sample":
                samples_raw.append((run, rec))
            elif kind in ("sounding", "sentence"):
                others.append((run, rec))
    except RecorderError as exc:
        raise SurveyError(str(exc)) from None
    # The run's offset from its monotonic clock to the wall clock.
    diffs: dict[str, list[float]] = {}
    for run, rec in samples_raw:
        t, mono = _num(rec.get("t")), _num(rec.get("mono"))
        if math.isfinite(t) and math.isfinite(mono):
            diffs.setdefault(run, []).append(t - mono)
    offset = {run: float(np.median(v)) for run, v in diffs.items() if v}

    def key(run: str, rec: Mapping[str, Any]) -> float:
        mono = _num(rec.get("mono"))
        if run in offset and math.isfinite(mono):
            return mono + offset[run]
        return _num(rec.get("t"))

    rows: list[tuple[float, ...]] = []
    for run, rec in samples_raw:
        t, lat, lon = key(run, rec), _num(rec.get("lat")), _num(rec.get("lon"))
        if not (math.isfinite(t) and math.isfinite(lat) and math.isfinite(lon)):
            continue
        age = _num(rec.get("position_age_s"))
        leg = rec.get("leg")
        rows.append(
            (
                t - (age if math.isfinite(age) and age >= 0 else 0.0),
                lat,
                lon,
                _num(rec.get("vn")),
                _num(rec.get("ve")),
                _num(rec.get("heading_rad")),
                float(leg) if isinstance(leg, int) else -1.0,
                _num(rec.get("xte_m")),
            )
        )
    for run, rec in others:
        out = {**rec, "t": key(run, rec)}
        (soundings if rec.get("type") == "sounding" else sentences).append(out)
    a = np.asarray(rows, dtype=float).reshape(-1, 8)
    a = a[np.argsort(a[:, 0], kind="stable")]
    if a.size:
        # Ticks that repeat a fix (telemetry slower than the loop) add nothing: keep the first.
        keep = np.concatenate([[True], np.diff(a[:, 0]) > 1e-6])
        a = a[keep]
    heading = a[:, 5].copy()
    good = np.isfinite(heading)
    if good.any():
        heading[good] = np.unwrap(heading[good])
    track = Track(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4], heading, a[:, 6], a[:, 7])
    return SurveyLog(track, soundings, sentences, len(samples_raw), len(files))


def _pick_sentences(recs: Sequence[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    """One depth sentence per port: the most preferred one it sent."""
    seen: dict[str, set[str]] = {}
    for r in recs:
        seen.setdefault(str(r.get("port")), set()).add(str(r.get("sentence", "DBT")))
    keep: dict[str, str] = {}
    for port, names in seen.items():
        keep[port] = next((s for s in SENTENCE_PREFERENCE if s in names), sorted(names)[0])
    return [r for r in recs if keep[str(r.get("port"))] == str(r.get("sentence", "DBT"))]


def water_level(params: SoundingParams, t: np.ndarray) -> np.ndarray:
    """The water level at each time: the gauge's series interpolated, or the constant."""
    if params.water_level_csv is None:
        return np.full(t.shape, params.water_level_m)
    path = params.water_level_csv
    pts: list[tuple[float, float]] = []
    try:
        with path.open(newline="", encoding="utf-8") as f:
            for i, row in enumerate(csv.reader(f)):
                if not row or row[0].strip().startswith("#"):
                    continue
                try:
                    pts.append((float(row[0]), float(row[1])))
                except (ValueError, IndexError):
                    if i == 0:
                        continue  # a header line
                    raise SurveyError(
                        f"{path}:{i + 1}: expected 'unix time, level m', got {row!r}"
                    ) from None
    except OSError as exc:
        raise SurveyError(f"{path}: cannot read the water level: {exc.strerror or exc}") from None
    if not pts:
        raise SurveyError(f"{path}: no water level in the file")
    g = np.asarray(sorted(pts))
    if t.size and (t.min() < g[0, 0] - 3600 or t.max() > g[-1, 0] + 3600):
        raise SurveyError(
            f"{path}: the gauge's series ({g[0, 0]:.0f}-{g[-1, 0]:.0f}) does not span the "
            f"survey ({t.min():.0f}-{t.max():.0f}) within an hour"
        )
    return np.asarray(np.interp(t, g[:, 0], g[:, 1]), dtype=float)


def _running_median_test(d: np.ndarray, params: SoundingParams) -> np.ndarray:
    """True where a depth is off the running median of its neighbours (NaN: never)."""
    n = d.size
    out = np.zeros(n, dtype=bool)
    ok = np.flatnonzero(np.isfinite(d))
    if ok.size < 3:
        return out
    v = d[ok]
    h = params.spike_window // 2
    padded = np.pad(v, h, mode="reflect") if v.size > h else np.pad(v, h, mode="edge")
    win = np.lib.stride_tricks.sliding_window_view(padded, params.spike_window)
    med = np.median(win, axis=1)
    mad = np.median(np.abs(win - med[:, None]), axis=1)
    tol = np.maximum(params.spike_min_m, params.spike_k * 1.4826 * mad)
    out[ok] = np.abs(v - med) > tol
    return out


def georeference(log: SurveyLog, params: SoundingParams | None = None) -> Soundings:
    """Every sounding of the log with its position, motion, reduced depth and flags."""
    p = params or SoundingParams()
    recs = sorted(_pick_sentences(log.soundings), key=lambda r: _num(r.get("t")))
    n = len(recs)
    t = np.array([_num(r.get("t")) for r in recs]) - p.latency_s
    raw = np.array([_num(r.get("depth_m")) for r in recs])
    offset = np.array([_num(r.get("offset_m")) for r in recs])
    datum = [str(r.get("datum", "transducer")) for r in recs]
    # Below the surface: DPT's positive offset is the transducer's depth below the waterline
    # (a negative one is to the keel: the configured draft then), DBS is already there.
    add = np.where(np.isfinite(offset) & (offset > 0), offset, p.draft_m)
    surface = np.array([dt == "surface" for dt in datum], dtype=bool)
    depth = raw + np.where(surface, 0.0, add)
    flags = np.zeros(n, dtype=np.uint8)
    invalid = ~np.isfinite(raw) | (raw <= 0.0)
    flags[invalid] |= FLAGS["invalid"]
    flags[~invalid & ((raw < p.min_range_m) | (raw > p.max_range_m))] |= FLAGS["range"]
    good_t = np.isfinite(t)
    flags[~good_t] |= FLAGS["no_fix"]
    tr = log.track
    lat = np.full(n, math.nan)
    lon = np.full(n, math.nan)
    sog = np.full(n, math.nan)
    hdg = np.full(n, math.nan)
    yaw = np.full(n, math.nan)
    leg = np.full(n, -1, dtype=np.int64)
    xte = np.full(n, math.nan)
    if len(tr) >= 2 and n:
        i1 = np.clip(np.searchsorted(tr.t, np.where(good_t, t, 0.0)), 1, len(tr) - 1)
        i0 = i1 - 1
        t0, t1 = tr.t[i0], tr.t[i1]
        fix = good_t & (t >= t0) & (t <= t1) & (t - t0 <= p.max_fix_gap_s)
        fix &= t1 - t <= p.max_fix_gap_s
        w = np.where(fix, (t - t0) / np.maximum(t1 - t0, 1e-9), 0.0)

        def lerp(a: np.ndarray) -> np.ndarray:
            return np.asarray(a[i0] + w * (a[i1] - a[i0]))

        lat = np.where(fix, lerp(tr.lat), math.nan)
        lon = np.where(fix, lerp(tr.lon), math.nan)
        sog = np.where(fix, np.hypot(lerp(tr.vn), lerp(tr.ve)), math.nan)
        hdg = np.where(fix, np.degrees(lerp(tr.heading)) % 360.0, math.nan)
        # The yaw rate over a second around the sounding, from the fixes that span it.
        j0 = np.clip(np.searchsorted(tr.t, t - 0.5), 0, len(tr) - 1)
        j1 = np.clip(np.searchsorted(tr.t, t + 0.5), 0, len(tr) - 1)
        j1 = np.where(j1 <= j0, np.minimum(j0 + 1, len(tr) - 1), j1)
        dt = tr.t[j1] - tr.t[j0]
        rate = np.degrees(tr.heading[j1] - tr.heading[j0]) / np.where(dt > 0, dt, math.nan)
        yaw = np.where(fix, rate, math.nan)
        near = np.where(w < 0.5, i0, i1)
        leg = np.where(fix, tr.leg[near], -1).astype(np.int64)
        xte = np.where(fix, lerp(tr.xte), math.nan)
    else:
        fix = np.zeros(n, dtype=bool)
    flags[~fix] |= FLAGS["no_fix"]
    flags[fix & (np.abs(np.nan_to_num(yaw)) > p.max_yaw_rate_deg_s)] |= FLAGS["turning"]
    flags[fix & (np.abs(np.nan_to_num(xte)) > p.max_xte_m)] |= FLAGS["off_lane"]
    s = np.nan_to_num(sog, nan=0.0)
    flags[fix & np.isfinite(sog) & ((s < p.min_speed_m_s) | (s > p.max_speed_m_s))] |= FLAGS[
        "speed"
    ]
    ports = [str(r.get("port")) for r in recs]
    for port in set(ports):
        idx = np.flatnonzero(np.array([q == port for q in ports], dtype=bool))
        # Out-of-range and invalid readings are already flagged: they must not skew the median.
        d = np.where(invalid[idx] | (flags[idx] & FLAGS["range"] > 0), math.nan, depth[idx])
        flags[idx[_running_median_test(d, p)]] |= FLAGS["spike"]
    level = water_level(p, np.where(good_t, t, 0.0)) if n else np.zeros(0)
    return Soundings(
        t=t,
        lat=lat,
        lon=lon,
        depth_m=np.where(invalid, math.nan, depth - level),
        raw_m=raw,
        heading_deg=hdg,
        sog_m_s=sog,
        yaw_rate_deg_s=yaw,
        leg=leg,
        xte_m=xte,
        flags=flags,
        port=ports,
        sentence=[str(r.get("sentence", "DBT")) for r in recs],
    )


def load(paths: Sequence[Path | str], params: SoundingParams | None = None) -> Soundings:
    """Read logs and georeference their soundings; refuse logs the survey cannot use."""
    if not paths:
        raise SurveyError("no log given")
    log = read_log(paths)
    if not log.soundings:
        raise SurveyError(
            f"{', '.join(map(str, paths))}: no sounding records in {log.samples} samples "
            "(was [survey] on, and a depth sounder configured, when these were recorded?)"
        )
    s = georeference(log, params)
    if not np.any(s.flags & FLAGS["no_fix"] == 0):
        raise SurveyError(
            f"{', '.join(map(str, paths))}: none of the {len(s)} soundings has a position fix "
            f"within the fix gap ({len(log.track)} fixes in the log)"
        )
    return s


def write_sentences(
    paths: Sequence[Path | str], out: Path, params: SoundingParams | None = None
) -> int:
    """The other recorded sentences, georeferenced, as CSV (t, lat, lon, port, sentence,
    line; empty lat/lon with no fix); the rows written."""
    rows = georeference_sentences(read_log(paths), params)
    try:
        with out.open("w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(["t", "lat", "lon", "port", "sentence", "line"])
            for r in rows:
                w.writerow(
                    [
                        f"{r['t']:.3f}",
                        "" if r["lat"] is None else f"{r['lat']:.8f}",
                        "" if r["lon"] is None else f"{r['lon']:.8f}",
                        r.get("port", ""),
                        r.get("sentence", ""),
                        r.get("line", ""),
                    ]
                )
    except OSError as exc:
        raise SurveyError(f"{out}: cannot write: {exc.strerror or exc}") from None
    return len(rows)


def georeference_sentences(
    log: SurveyLog, params: SoundingParams | None = None
) -> list[dict[str, Any]]:
    """The other recorded sentences (MTW …) with the position at their time (None: no fix)."""
    p = params or SoundingParams()
    tr = log.track
    out: list[dict[str, Any]] = []
    for rec in log.sentences:
        t = _num(rec.get("t")) - p.latency_s
        lat = lon = None
        if len(tr) >= 2 and math.isfinite(t):
            i1 = int(np.clip(np.searchsorted(tr.t, t), 1, len(tr) - 1))
            t0, t1 = tr.t[i1 - 1], tr.t[i1]
            if t0 <= t <= t1 and t - t0 <= p.max_fix_gap_s and t1 - t <= p.max_fix_gap_s:
                w = (t - t0) / max(t1 - t0, 1e-9)
                lat = float(tr.lat[i1 - 1] + w * (tr.lat[i1] - tr.lat[i1 - 1]))
                lon = float(tr.lon[i1 - 1] + w * (tr.lon[i1] - tr.lon[i1 - 1]))
        out.append({**rec, "t": t, "lat": lat, "lon": lon})
    return out


def params_from_config(cfg: SurveyConfig) -> SoundingParams:
    """The sounding parameters of a config's ``[survey]``."""
    return SoundingParams(
        latency_s=cfg.latency_s,
        draft_m=cfg.draft_m,
        max_fix_gap_s=cfg.max_fix_gap_s,
        max_yaw_rate_deg_s=cfg.max_yaw_rate_deg_s,
        max_xte_m=cfg.max_xte_m,
        min_speed_m_s=cfg.min_speed_m_s,
        max_speed_m_s=cfg.max_speed_m_s,
        min_range_m=cfg.min_range_m,
        max_range_m=cfg.max_range_m,
        water_level_m=cfg.water_level_m,
        water_level_csv=cfg.water_level_csv,
    )
