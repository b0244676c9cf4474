"""Cross-track metrics and plots of a flown mission, from a recorder log or the sim's truth.

What is measured, per leg and overall:
- ``max``, ``mean`` and ``p95`` of the absolute cross-track error, over the samples;
- the fraction of the *path* (by distance travelled, with the error interpolated linearly
  between samples) that lies more than ``threshold_m`` (default 1 m) off the line;
- the path length and the duration of the samples counted.

Which samples count: those of a running mission whose along-track distance from the start
of their leg is at least ``skip_m`` (default 0, which counts every sample, even one just
behind the leg's start; the tracking benchmark uses 10 m): every leg
starts after a turn (or the run-in of the first leg), and survey lines start after it. The
same rule applies to every mode alike. Segments are only counted between consecutive samples
of the same leg, so a skipped stretch adds neither length nor time.

A sample's leg comes from the log (the mission's own leg index). For a ground-truth file (the
simulated boat's ``--truth`` JSON Lines, which knows nothing of legs) the leg of each truth
point is that of the latest log sample at or before it (both stamp Unix time), and only
truth points inside the log's running stretch count; positions are converted from lat/lon
into the mission's NED frame. GPS noise is not tracking error, so benchmarks score the truth.
"""

from __future__ import annotations

import bisect
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from companiond.control.xte import (
    EvaluateError,
    Evaluation,
    Point,
    Track,
    TrackStats,
    corner_bisector,
    evaluate_track,
    past_corner,
)
from companiond.geo import Origin, cross_track
from companiond.samplelog import read_records
from companiond.vehicle.setpoints import MAX_SPEED_M_S

__all__ = [
    "EvaluateError",
    "Evaluation",
    "Track",
    "TrackStats",
    "corner_bisector",
    "evaluate_track",
    "past_corner",
]


# -- from logs --------------------------------------------------------------------------


@dataclass(slots=True)
class LoggedMission:
    """One mission as the recorder saw it: its plan, origin and running samples."""

    mission: str | None
    origin: Origin | None
    track: Track
    # (unix t, leg) of each running sample, for joining a truth file.
    timeline: list[tuple[float, int]] = field(default_factory=list)


def _point(v: Any) -> Point | None:
    if isinstance(v, list | tuple) and len(v) == 2 and all(isinstance(x, int | float) for x in v):
        return float(v[0]), float(v[1])
    return None


def _num(v: Any) -> float | None:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else None


def missions_from_records(records: Iterable[Mapping[str, Any]]) -> list[LoggedMission]:
    """Group the running samples of a log by mission, in the order the missions started."""
    out: dict[str | None, LoggedMission] = {}
    for rec in records:
        kind = rec.get("type", "sample")
        mid = rec.get("mission")
        mid = str(mid) if mid is not None else None
        if kind == "mission":
            o = _point(rec.get("origin"))
            m = out.setdefault(mid, LoggedMission(mid, None, Track(mission=mid)))
            if o is not None:
                m.origin = Origin(*o)
            for i, leg in enumerate(rec.get("legs") or []):
                if isinstance(leg, list) and len(leg) == 4:
                    m.track.legs.setdefault(
                        i, ((float(leg[0]), float(leg[1])), (float(leg[2]), float(leg[3])))
                    )
            continue
        if kind != "sample":
            continue
        state = rec.get("mission_state")
        leg = rec.get("leg")
        a, b = _point(rec.get("leg_a")), _point(rec.get("leg_b"))
        t, n, e = _num(rec.get("t")), _num(rec.get("n")), _num(rec.get("e"))
        if not isinstance(leg, int) or a is None or b is None or t is None:
            continue
        if state is not None and state != "running":
            continue
        m = out.setdefault(mid, LoggedMission(mid, None, Track(mission=mid)))
        if m.origin is None and (o := _point(rec.get("origin"))) is not None:
            m.origin = Origin(*o)
        m.timeline.append((t, leg))
        if n is not None and e is not None:
            m.track.add(t, n, e, leg=leg, a=a, b=b)
    return [m for m in out.values() if m.timeline]


def evaluate_log(
    paths: Iterable[Path | str], *, skip_m: float = 0.0, threshold_m: float = 1.0
) -> list[Evaluation]:
    """Evaluate every mission of a recorder log (files or directories), in order."""
    missions = missions_from_records(read_records(paths))
    if not missions:
        raise EvaluateError("no running mission samples in the log")
    return [m.track.evaluate(skip_m=skip_m, threshold_m=threshold_m) for m in missions]


def read_truth(path: Path | str) -> list[dict[str, Any]]:
    """The records of a sim ground-truth JSON Lines file (a torn last line is skipped)."""
    out: list[dict[str, Any]] = []
    try:
        lines = Path(path).read_text(encoding="utf-8").splitlines()
    except OSError as exc:
        raise EvaluateError(f"{path}: cannot read the truth file: {exc.strerror or exc}") from exc
    for i, line in enumerate(lines):
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                continue
            raise EvaluateError(f"{path}:{i + 1}: not a JSON record") from None
        if isinstance(rec, dict) and "lat" in rec and "lon" in rec and "t" in rec:
            out.append(rec)
    return out


def truth_track(mission: LoggedMission, truth: Sequence[Mapping[str, Any]]) -> Track:
    """The truth positions during the mission's running stretch, in its NED, with its legs."""
    if mission.origin is None:
        raise EvaluateError("the log has no mission origin to place the truth in")
    if not mission.timeline:
        raise EvaluateError("the log has no running samples")
    times = [t for t, _ in mission.timeline]
    t0, t1 = times[0], times[-1]
    rows = [r for r in truth if t0 <= float(r["t"]) <= t1]
    track = Track(legs=dict(mission.track.legs), mission=mission.mission)
    if not rows:
        return track
    n_arr, e_arr = mission.origin.to_ned_many(
        np.array([float(r["lat"]) for r in rows]), np.array([float(r["lon"]) for r in rows])
    )
    for r, n, e in zip(rows, n_arr, e_arr, strict=True):
        t = float(r["t"])
        leg = mission.timeline[bisect.bisect_right(times, t) - 1][1]
        a, b = track.legs[leg]
        track.add(t, float(n), float(e), leg=leg, a=a, b=b)
    return track


def sequential_track(
    legs: Sequence[tuple[Point, Point]],
    points: Iterable[tuple[float, float, float]],
    *,
    acceptance_radius_m: float = 3.0,
    mission: str | None = None,
) -> Track:
    """Assign (t, n, e) points to legs in order, as a mission would; for runs with no log.

    Leg k is active until a point comes within the acceptance radius of its end, passes it
    (along-track beyond its length) or crosses the bisector of the corner into leg k + 1
    (`past_corner`), then k + 1; points after the last leg are dropped.
    Used to score every mode of a benchmark alike, including the autopilot's own missions.
    """
    track = Track(legs=dict(enumerate(legs)), mission=mission)
    k = 0
    for t, n, e in points:
        while k < len(legs):
            a, b = legs[k]
            _, along = cross_track(a, b, (n, e))
            length = math.hypot(b[0] - a[0], b[1] - a[1])
            corner = k + 1 < len(legs) and past_corner(a, b, legs[k + 1][1], (n, e))
            if math.hypot(b[0] - n, b[1] - e) <= acceptance_radius_m or along > length or corner:
                k += 1
                continue
            break
        if k >= len(legs):
            break
        a, b = legs[k]
        track.add(t, n, e, leg=k, a=a, b=b)
    return track


def evaluate_truth(
    truth_path: Path | str,
    log_paths: Iterable[Path | str],
    *,
    skip_m: float = 0.0,
    threshold_m: float = 1.0,
) -> list[Evaluation]:
    """Evaluate the sim's ground truth against the plan and timeline of each logged mission."""
    missions = missions_from_records(read_records(log_paths))
    if not missions:
        raise EvaluateError("no running mission samples in the log")
    truth = read_truth(truth_path)
    return [
        truth_track(m, truth).evaluate(skip_m=skip_m, threshold_m=threshold_m) for m in missions
    ]


# -- plot -------------------------------------------------------------------------------


def plot_track(track: Track, evaluation: Evaluation, out: Path | str, *, title: str = "") -> None:
    """Draw the trajectory against the plan, and |xte| along the path, into a PNG."""
    from matplotlib.figure import Figure  # the object API: no pyplot state, Agg on savefig

    fig = Figure(figsize=(11, 5.5), layout="constrained")
    ax_map, ax_err = fig.subplots(1, 2, width_ratios=[1.3, 1])
    for i, (a, b) in sorted(track.legs.items()):
        ax_map.plot([a[1], b[1]], [a[0], b[0]], "k--", lw=1, label="plan" if i == 0 else None)
        ax_map.annotate(str(i), ((a[1] + b[1]) / 2, (a[0] + b[0]) / 2), color="0.4")
    ax_map.plot(track.e, track.n, "-", color="tab:blue", lw=1.2, label="track")
    ax_map.set_xlabel("east (m)")
    ax_map.set_ylabel("north (m)")
    ax_map.set_aspect("equal", adjustable="datalim")
    ax_map.legend(loc="best")
    ax_map.grid(alpha=0.3)
    t0 = track.t[0] if track.t else 0.0
    for leg, (a, b) in sorted(track.legs.items()):
        ts = [t - t0 for t, lg in zip(track.t, track.leg, strict=True) if lg == leg]
        xs = [
            cross_track(a, b, (n, e))[0]
            for n, e, lg in zip(track.n, track.e, track.leg, strict=True)
            if lg == leg
        ]
        ax_err.plot(ts, xs, lw=1, label=f"leg {leg}")
    thr = evaluation.threshold_m
    ax_err.axhline(thr, color="r", lw=0.8, ls=":")
    ax_err.axhline(-thr, color="r", lw=0.8, ls=":")
    ax_err.set_xlabel("time (s)")
    ax_err.set_ylabel("cross-track error (m, + right)")
    ax_err.grid(alpha=0.3)
    o = evaluation.overall
    fig.suptitle(
        f"{title}  max {o.max_abs_xte_m:.2f} m, mean {o.mean_abs_xte_m:.2f} m, "
        f"{100 * o.frac_over:.1f}% > {thr:g} m (skip {evaluation.skip_m:g} m)".strip()
    )
    fig.savefig(out, dpi=110)


# -- the command ------------------------------------------------------------------------


def _tracks_and_origins(
    logs: Sequence[Path], truth: Path | None
) -> tuple[list[Track], list[Origin | None]]:
    missions = missions_from_records(read_records(logs))
    if not missions:
        raise EvaluateError("no running mission samples in the log")
    origins = [m.origin for m in missions]
    if truth is None:
        return [m.track for m in missions], origins
    rows = read_truth(truth)
    return [truth_track(m, rows) for m in missions], origins


# -- swept coverage ---------------------------------------------------------------------


def swept_coverage(
    tracks: Sequence[tuple[Track, Origin | None]], water_lon_lat: Any, swath_m: float
) -> tuple[float, list[float]]:
    """Share of the water's area the sensor swath swept: all tracks together, and each.

    The swath is ``swath_m`` wide, centred on the track, over every running sample (turns
    included); ``water_lon_lat`` is a shapely (Multi)Polygon in lon/lat.
    """
    from shapely.geometry import LineString, Point
    from shapely.ops import unary_union

    from companiond.coverage.geometry import LocalFrame

    if not (math.isfinite(swath_m) and swath_m > 0):
        raise EvaluateError(f"the swath must be a positive number of metres, got {swath_m}")
    frame = LocalFrame.around(water_lon_lat)
    water = frame.to_local(water_lon_lat)
    swept = []
    for track, origin in tracks:
        if origin is None:
            raise EvaluateError("the log has no mission origin to place the track on the water")
        pts = [
            frame.point_to_local(*origin.to_geodetic(n, e))
            for n, e in zip(track.n, track.e, strict=True)
        ]
        path = LineString(pts) if len(pts) >= 2 else Point(pts[0]) if pts else None
        swept.append(path.buffer(swath_m / 2) if path is not None else Point().buffer(0))
    each = [float(g.intersection(water).area / water.area) for g in swept]
    return float(unary_union(swept).intersection(water).area / water.area), each


def _swept_from_file(
    tracks: Sequence[Track], origins: Sequence[Origin | None], water: Path, swath_m: float | None
) -> tuple[float, list[float]]:
    from companiond.coverage.geometry import read_geojson, water_from_geojson

    geom = water_from_geojson(read_geojson(water), str(water))
    if swath_m is None:
        raise EvaluateError("--water needs --swath (the sensor's swath width, m)")
    return swept_coverage(list(zip(tracks, origins, strict=True)), geom, swath_m)


def run_command(
    logs: Sequence[Path],
    *,
    truth: Path | None = None,
    plot: Path | None = None,
    as_json: bool = False,
    skip_m: float = 0.0,
    threshold_m: float = 1.0,
    water: Path | None = None,
    swath_m: float | None = None,
) -> int:
    """`companiond evaluate`: print the figures of each mission in the logs; 0 on success."""
    import sys

    from companiond.coverage.geometry import CoverageError
    from companiond.samplelog import RecorderError

    swept: tuple[float, list[float]] | None = None
    try:
        tracks, origins = _tracks_and_origins(logs, truth)
        results = [tr.evaluate(skip_m=skip_m, threshold_m=threshold_m) for tr in tracks]
        if water is not None:
            swept = _swept_from_file(tracks, origins, water, swath_m)
    except (EvaluateError, RecorderError, CoverageError, ValueError) as exc:
        print(f"evaluate: {exc}", file=sys.stderr)
        return 2
    if as_json:
        rows = [r.as_dict() for r in results]
        if swept is not None:
            for row, share in zip(rows, swept[1], strict=True):
                row["swept_coverage"] = share
        print(json.dumps(rows, indent=2, allow_nan=False, default=str))
    else:
        for r in results:
            source = "truth" if truth is not None else "log"
            print(f"mission {r.mission or '-'} ({source}, skipping {skip_m:g} m after turns)")
            print(r.table())
        if swept is not None:
            print(f"swept coverage: {100 * swept[0]:.2f}% of the water ({swath_m:g} m swath)")
    if plot is not None:
        for i, (tr, r) in enumerate(zip(tracks, results, strict=True)):
            out = plot if len(results) == 1 else plot.with_stem(f"{plot.stem}-{i}")
            plot_track(tr, r, out, title=f"mission {r.mission or '-'}")
            print(f"plot: {out}", file=sys.stderr)
    return 0


@dataclass(frozen=True, slots=True)
class SetpointAudit:
    """What `audit_setpoints` found: setpoints checked, and each unsafe one, described."""

    logs: int
    setpoints: int
    problems: tuple[str, ...]


def audit_setpoints(paths: Sequence[Path | str]) -> SetpointAudit:
    """Check every setpoint a recorder log says went out: finite (a velocity's vector too,
    and no faster than the vehicle allows), on a fresh position, and inside the fence the
    log's header names (from the daemon's own failsafe settings)."""
    from companiond.fence import Fence

    problems: list[str] = []
    logs = setpoints = 0
    fence: Fence | None = None
    max_age = math.inf
    for rec in read_records(paths):
        kind = rec.get("type", "sample")
        if kind == "header":
            logs += 1
            vertices = rec.get("fence")
            fence = Fence([tuple(v) for v in vertices]) if vertices else None
            max_age = float(rec.get("max_position_age_s") or math.inf)
            continue
        sp = rec.get("setpoint") if kind == "sample" else None
        if not isinstance(sp, dict):
            continue
        setpoints += 1
        where = f"setpoint at t={rec.get('t')}"
        keys = ["lat", "lon", "speed_m_s"]
        if sp.get("kind") == "velocity":  # a velocity-only setpoint: its vector too
            keys += ["v_north_m_s", "v_east_m_s"]
        values = [sp.get(k) for k in keys]
        if not all(isinstance(v, int | float) and math.isfinite(v) for v in values):
            problems.append(f"{where}: not finite {values}")
            continue
        if sp.get("kind") == "velocity":
            speed = math.hypot(float(sp["v_north_m_s"]), float(sp["v_east_m_s"]))
            if speed > MAX_SPEED_M_S:
                problems.append(f"{where}: velocity {speed:.1f} m/s over {MAX_SPEED_M_S:g} m/s")
        age = rec.get("position_age_s")
        if not isinstance(age, int | float) or age > max_age + 1e-6:
            problems.append(f"{where}: on a position {age} s old (limit {max_age:g} s)")
        if fence is not None and not fence.contains(float(sp["lat"]), float(sp["lon"])):
            problems.append(f"{where}: outside the fence at ({sp['lat']}, {sp['lon']})")
    return SetpointAudit(logs, setpoints, tuple(problems))
