"""The demo's report: every boat scored on the sims' ground truth, and an offline index.html.

Every figure is a PNG inlined as base64 and every other file is linked relatively, so the
page opens in any browser with nothing fetched from the network.
"""

from __future__ import annotations

import base64
import html
import io
import itertools
import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from companiond import geo
from companiond.analysis.evaluate import Track, read_truth, sequential_track, swept_coverage
from companiond.samplelog import read_records

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from companiond.analysis.demo import DemoOptions
    from companiond.coverage.plan import CoveragePlan

ACCEPTANCE_RADIUS_M = 3.0  # the PX4 mission's, and the one the legs are scored with
THRESHOLD_M = 1.0
SURVEY_MODES = frozenset({"MISSION", "OFFBOARD"})
COLOURS = ("tab:orange", "tab:blue", "tab:green")
Point = tuple[float, float]


def survey_legs(
    waypoints: Sequence[tuple[float, float]], origin: geo.Origin
) -> list[tuple[Point, Point]]:
    """The plan's legs in the origin's NED."""
    ned = [origin.to_ned(lat, lon) for lat, lon in waypoints]
    return list(itertools.pairwise(ned))


def survey_track(
    legs: Sequence[tuple[Point, Point]],
    start: Point,
    points: Iterable[tuple[float, float, float]],
) -> Track:
    """Points assigned to the survey's legs in order; the approach from `start` is left out."""
    approach = sequential_track(
        [(start, legs[0][0]), *legs], points, acceptance_radius_m=ACCEPTANCE_RADIUS_M
    )
    track = Track(legs=dict(enumerate(legs)))
    for t, n, e, leg in zip(approach.t, approach.n, approach.e, approach.leg, strict=True):
        if leg > 0:
            a, b = legs[leg - 1]
            track.add(t, n, e, leg=leg - 1, a=a, b=b)
    return track


def truth_points(
    rows: Sequence[dict[str, Any]], origin: geo.Origin, since: float | None
) -> list[tuple[float, float, float]]:
    """(t, n, e) of the truth rows in a survey mode from `since` on, in the origin's NED."""
    if since is None:
        return []
    sel = [r for r in rows if float(r["t"]) >= since and r.get("mode") in SURVEY_MODES]
    if not sel:
        return []
    n, e = origin.to_ned_many(
        np.array([float(r["lat"]) for r in sel]), np.array([float(r["lon"]) for r in sel])
    )
    return [(float(r["t"]), float(a), float(b)) for r, a, b in zip(sel, n, e, strict=True)]


def off_plan(legs: Sequence[tuple[Point, Point]], track: Track) -> np.ndarray:
    """Each sample's distance to the planned path (any leg): a boat looping off a missed
    waypoint counts in full, whichever leg the sequential assignment gave it to."""
    from shapely import points
    from shapely.geometry import LineString

    path = LineString([(a[1], a[0]) for a, _ in legs] + [(legs[-1][1][1], legs[-1][1][0])])
    return np.asarray(
        path.distance(points(np.column_stack([track.e, track.n]))), dtype=float
    ).reshape(-1)


def force_samples(logs: Path) -> list[dict[str, Any]]:
    """The daemon's force estimates over time, from its recorder logs."""
    out = []
    for rec in read_records([logs]):
        force = rec.get("force")
        if rec.get("type") == "sample" and isinstance(force, dict):
            out.append({**force, "t": rec["t"]})  # the estimate's own t is monotonic
    return out


@dataclass
class Flight:
    """One boat's survey, scored on its sim's ground truth."""

    name: str
    truth_path: Path
    track: Track
    off_plan_m: np.ndarray  # each sample's distance to the planned path
    swept: float  # share of the water the swath swept
    gap_m2: float  # water area left unswept
    truth: list[dict[str, Any]] = field(default_factory=list)
    logs: Path | None = None
    forces: list[dict[str, Any]] = field(default_factory=list)

    @property
    def time_s(self) -> float:
        """From the first to the last survey sample."""
        return self.track.t[-1] - self.track.t[0] if len(self.track) > 1 else math.nan

    @classmethod
    def from_truth(
        cls,
        name: str,
        truth_path: Path,
        started_t: float | None,
        plan: CoveragePlan,
        water: Any,
        *,
        origin: tuple[float, float],
        waypoints: Sequence[tuple[float, float]],
        logs: Path | None = None,
    ) -> Flight:
        """Score the survey flown from `started_t` (unix s; None: it never started)."""
        o = geo.Origin(*origin)
        rows = read_truth(truth_path) if truth_path.exists() else []
        legs = survey_legs(waypoints, o)
        track = survey_track(legs, (0.0, 0.0), truth_points(rows, o, started_t))
        off = off_plan(legs, track)
        swept = swept_coverage([(track, o)], water, plan.swath_m)[0] if len(track) else 0.0
        area = float(plan.water.area)
        forces = force_samples(logs) if logs is not None and logs.exists() else []
        return cls(name, truth_path, track, off, swept, (1 - swept) * area, rows, logs, forces)

    def figures(self) -> dict[str, float]:
        """The table's figures."""
        d = self.off_plan_m
        if not len(d):
            return {k: math.nan for k, _, _ in TABLE_ROWS}
        steps = np.hypot(np.diff(self.track.n), np.diff(self.track.e))
        over = (d[1:] > THRESHOLD_M) | (d[:-1] > THRESHOLD_M)
        return {
            "max_xte_m": float(d.max()),
            "mean_xte_m": float(d.mean()),
            "p95_xte_m": float(np.percentile(d, 95)),
            "over_1m_pct": 100 * float(steps[over].sum() / steps.sum()) if steps.sum() > 0 else 0.0,
            "swept_pct": 100 * self.swept,
            "gap_m2": self.gap_m2,
            "time_s": self.time_s,
        }

    def line(self) -> str:
        """One printed line of figures."""
        f = self.figures()
        return (
            f"{self.name:>16}: xte max {f['max_xte_m']:.2f} m, mean {f['mean_xte_m']:.2f} m, "
            f"p95 {f['p95_xte_m']:.2f} m, {f['over_1m_pct']:.1f}% over 1 m; swept "
            f"{f['swept_pct']:.1f}% (gaps {f['gap_m2']:.0f} m²); {f['time_s']:.0f} s"
        )


def _png(fig: Figure) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _ring_ned(
    coords: Iterable[tuple[float, float]], o: geo.Origin
) -> tuple[list[float], list[float]]:
    ne = [o.to_ned(lat, lon) for lon, lat in coords]
    return [e for _, e in ne], [n for n, _ in ne]


def map_figure(
    flights: Sequence[Flight],
    water: Any,
    legs: Sequence[tuple[Point, Point]],
    o: geo.Origin,
    swath_m: float,
) -> Figure:
    """Each boat's track and swept swath over the plan and the shore."""
    from matplotlib.figure import Figure
    from shapely.geometry import LineString

    fig = Figure(figsize=(11, 5 if len(flights) < 3 else 4), layout="constrained")
    axes = fig.subplots(1, len(flights), sharex=True, sharey=True)
    for ax, fl, colour in zip(np.atleast_1d(axes), flights, COLOURS, strict=False):
        ax.fill(*_ring_ned(water.exterior.coords, o), color="#cfe3f3", zorder=0)
        ax.plot(*_ring_ned(water.exterior.coords, o), color="#5b7f99", lw=1.2)
        for hole in water.interiors:
            ax.fill(*_ring_ned(hole.coords, o), color="#c9b98f", zorder=1)
        if len(fl.track) > 1:
            swath = LineString(list(zip(fl.track.e, fl.track.n, strict=True))).buffer(swath_m / 2)
            for poly in getattr(swath, "geoms", [swath]):
                ax.fill(*poly.exterior.xy, color=colour, alpha=0.18, lw=0, zorder=2)
        for i, (a, b) in enumerate(legs):
            ax.plot([a[1], b[1]], [a[0], b[0]], "k--", lw=0.8, label="plan" if i == 0 else None)
        ax.plot(fl.track.e, fl.track.n, color=colour, lw=1.4, label="track (truth)")
        f = fl.figures()
        ax.set_title(f"{fl.name}: max xte {f['max_xte_m']:.2f} m, swept {f['swept_pct']:.1f}%")
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("east (m)")
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    np.atleast_1d(axes)[0].set_ylabel("north (m)")
    return fig


def xte_figure(flights: Sequence[Flight]) -> Figure:
    """Distance to the planned path over time, every boat."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 3.6), layout="constrained")
    ax = fig.subplots()
    for fl, colour in zip(flights, COLOURS, strict=False):
        tr = fl.track
        if len(tr):
            ax.plot([t - tr.t[0] for t in tr.t], fl.off_plan_m, color=colour, lw=1, label=fl.name)
    ax.axhline(THRESHOLD_M, color="r", lw=0.8, ls=":")
    ax.set_xlabel("time since the first survey leg (s)")
    ax.set_ylabel("cross-track error (m from the plan)")
    ax.grid(alpha=0.3)
    ax.legend()
    return fig


def force_figure(flight: Flight) -> Figure:
    """The daemon's wind and current estimates against the sim's true ones."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 3.6), layout="constrained")
    axes = fig.subplots(1, 2)
    t0 = flight.truth[0]["t"] if flight.truth else 0.0
    for ax, what in zip(axes, ("wind", "current"), strict=True):
        tt = [r["t"] - t0 for r in flight.truth]
        ax.plot(
            tt,
            [math.hypot(r[f"{what}_n"], r[f"{what}_e"]) for r in flight.truth],
            "k",
            lw=1,
            label="true (sim)",
        )
        est = [
            f
            for f in flight.forces
            if f.get(f"{what}_n") is not None and f.get(f"{what}_e") is not None
        ]
        ax.plot(
            [f["t"] - t0 for f in est],
            [math.hypot(f[f"{what}_n"], f[f"{what}_e"]) for f in est],
            color=COLOURS[1],
            lw=1,
            label="companiond's estimate",
        )
        ax.set_title(f"{what} speed")
        ax.set_xlabel("time (s)")
        ax.set_ylabel("m/s")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return fig


TABLE_ROWS = (
    ("max_xte_m", "max cross-track error", "{:.2f} m"),
    ("mean_xte_m", "mean cross-track error", "{:.2f} m"),
    ("p95_xte_m", "p95 cross-track error", "{:.2f} m"),
    ("over_1m_pct", "share of the path over 1 m", "{:.1f} %"),
    ("swept_pct", "water swept by the swath", "{:.1f} %"),
    ("gap_m2", "water left unswept", "{:.0f} m²"),
    ("time_s", "time taken", "{:.0f} s"),
)


def _table(flights: Sequence[Flight]) -> str:
    head = "".join(f"<th>{html.escape(f.name)}</th>" for f in flights)
    rows = []
    for key, label, fmt in TABLE_ROWS:
        cells = "".join(f"<td>{fmt.format(f.figures()[key])}</td>" for f in flights)
        rows.append(f"<tr><th>{label}</th>{cells}</tr>")
    return f"<table><tr><th></th>{head}</tr>{''.join(rows)}</table>"


def _links(out: Path, files: Iterable[Path]) -> str:
    items = []
    for p in files:
        rel = p.relative_to(out).as_posix()
        items.append(f'<li><a href="{html.escape(rel)}">{html.escape(rel)}</a></li>')
    return "<ul>" + "".join(items) + "</ul>"


STYLE = (
    "body{font-family:sans-serif;max-width:1100px;margin:1em auto;color:#222}"
    "table{border-collapse:collapse}td,th{border:1px solid #bbb;padding:4px 10px;text-align:right}"
    "img{max-width:100%}"
)


def write_report(
    opts: DemoOptions,
    plan: CoveragePlan,
    water: Any,
    flights: Sequence[Flight],
    files: Sequence[Path],
    *,
    origin: tuple[float, float],
    waypoints: Sequence[tuple[float, float]],
) -> Path:
    """Write `index.html` and `summary.json` into opts.out; the path of index.html."""
    o = geo.Origin(*origin)
    legs = survey_legs(waypoints, o)
    figs = [
        ("tracks", map_figure(flights, water, legs, o, plan.swath_m)),
        ("xte", xte_figure(flights)),
    ]
    with_forces = [f for f in flights if f.forces]
    if with_forces:
        figs.append(("forces", force_figure(with_forces[0])))
    images = "".join(
        f'<h2>{title}</h2><img alt="{title}" src="data:image/png;base64,{_png(fig)}">'
        for title, fig in figs
    )
    out = opts.out
    linked = [*files, *(f.truth_path for f in flights if f.truth_path.exists())]
    for f in flights:
        if f.logs is not None and f.logs.exists():
            linked += sorted(f.logs.iterdir())
    linked += sorted(p for p in out.glob("*.log"))
    weather = (
        f"wind {opts.wind:g} m/s from {opts.wind_from:g}° with gusts, current {opts.current:g} m/s "
        f"to {opts.current_to:g}°, seed {opts.seed}; {len(waypoints)} waypoints, "
        f"{plan.total_m:.0f} m at {opts.speed_m_s:g} m/s, {plan.swath_m:g} m swath"
    )
    page = (
        '<!doctype html><html><head><meta charset="utf-8"><title>companiond demo</title>'
        f"<style>{STYLE}</style></head><body>"
        "<h1>One survey, flown by the autopilot alone and by companiond</h1>"
        f"<p>{html.escape(opts.pond.name)}; {html.escape(weather)}. Every boat is scored on "
        "their simulator's ground truth from the first survey leg to the last: the cross-track "
        "error of a sample is its distance to the planned path.</p>"
        f"{_table(flights)}{images}<h2>files</h2>{_links(out, linked)}</body></html>"
    )
    index = out / "index.html"
    index.write_text(page, encoding="utf-8")
    summary = {
        f.name: {k: (v if math.isfinite(v) else None) for k, v in f.figures().items()}
        for f in flights
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1), encoding="utf-8")
    return index.resolve()
