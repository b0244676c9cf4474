"""Cross-track figures of a flown track (per leg and overall) and the corner rule: pure.

The live loop scores its own track with these, and `analysis.evaluate` scores logs and the
sim's truth with the same code, so the two can never disagree.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from companiond.geo import cross_track

Point = tuple[float, float]


class EvaluateError(ValueError):
    """A log or truth file that cannot be evaluated; the message says why."""


@dataclass(frozen=True, slots=True)
class TrackStats:
    """Cross-track figures of one leg (``leg`` set) or of the whole mission (``leg`` None)."""

    leg: int | None
    samples: int
    max_abs_xte_m: float
    mean_abs_xte_m: float
    p95_abs_xte_m: float
    frac_over: float  # fraction of the path more than threshold_m off the line
    path_m: float
    duration_s: float

    def as_dict(self) -> dict[str, Any]:
        """A JSON-ready dict; a leg with no samples has null figures (JSON has no NaN)."""

        def num(v: float) -> float | None:
            return v if math.isfinite(v) else None

        return {
            "leg": self.leg,
            "samples": self.samples,
            "max_abs_xte_m": num(self.max_abs_xte_m),
            "mean_abs_xte_m": num(self.mean_abs_xte_m),
            "p95_abs_xte_m": num(self.p95_abs_xte_m),
            "frac_over": num(self.frac_over),
            "path_m": self.path_m,
            "duration_s": self.duration_s,
        }


@dataclass(frozen=True, slots=True)
class Evaluation:
    """Per-leg and overall figures of one mission."""

    legs: tuple[TrackStats, ...]
    overall: TrackStats
    skip_m: float
    threshold_m: float
    mission: str | None = None

    def as_dict(self) -> dict[str, Any]:
        """A JSON-ready dict."""
        return {
            "mission": self.mission,
            "skip_m": self.skip_m,
            "threshold_m": self.threshold_m,
            "overall": self.overall.as_dict(),
            "legs": [leg.as_dict() for leg in self.legs],
        }

    def table(self) -> str:
        """A fixed-width table for people."""
        thr = f">{self.threshold_m:g} m"
        head = (
            f"{'leg':>7} {'n':>6} {'max m':>7} {'mean m':>7} {'p95 m':>7} "
            f"{thr:>7} {'path m':>8} {'time s':>7}"
        )
        rows = [head]
        for s in (*self.legs, self.overall):
            name = "all" if s.leg is None else str(s.leg)
            rows.append(
                f"{name:>7} {s.samples:>6d} {s.max_abs_xte_m:>7.2f} {s.mean_abs_xte_m:>7.2f} "
                f"{s.p95_abs_xte_m:>7.2f} {100 * s.frac_over:>6.1f}% {s.path_m:>8.1f} "
                f"{s.duration_s:>7.1f}"
            )
        return "\n".join(rows)


@dataclass(slots=True)
class Track:
    """A flown track in mission NED with the leg of each point; the input of ``evaluate``."""

    legs: dict[int, tuple[Point, Point]] = field(default_factory=dict)
    t: list[float] = field(default_factory=list)
    n: list[float] = field(default_factory=list)
    e: list[float] = field(default_factory=list)
    leg: list[int] = field(default_factory=list)
    mission: str | None = None

    def add(self, t: float, n: float, e: float, *, leg: int, a: Point, b: Point) -> None:
        """Append one point of leg ``leg`` (A→B in mission NED); non-finite points are ignored."""
        if not all(math.isfinite(v) for v in (t, n, e, *a, *b)):
            return
        self.legs.setdefault(leg, (a, b))
        self.t.append(t)
        self.n.append(n)
        self.e.append(e)
        self.leg.append(leg)

    def __len__(self) -> int:
        return len(self.t)

    def evaluate(self, *, skip_m: float = 0.0, threshold_m: float = 1.0) -> Evaluation:
        """Per-leg and overall cross-track figures; see the module docstring for the rules."""
        return evaluate_track(self, skip_m=skip_m, threshold_m=threshold_m)


def _frac_over(x0: float, x1: float, thr: float) -> float:
    """Fraction of a segment over which a linearly varying signed error has |x| > thr."""
    if x0 == x1:
        return 1.0 if abs(x0) > thr else 0.0
    # x(s) = x0 + s (x1 - x0) on s in [0, 1]; measure where x > thr and where x < -thr.
    lo, hi = min(x0, x1), max(x0, x1)
    span = hi - lo
    over = max(0.0, hi - max(lo, thr)) + max(0.0, min(hi, -thr) - lo)
    return min(1.0, over / span)


def _stats(
    leg: int | None,
    xte: np.ndarray,
    seg_len: np.ndarray,
    seg_over: np.ndarray,
    seg_dt: np.ndarray,
) -> TrackStats:
    if xte.size == 0:
        nan = math.nan
        return TrackStats(leg, 0, nan, nan, nan, nan, 0.0, 0.0)
    ax = np.abs(xte)
    path = float(seg_len.sum())
    return TrackStats(
        leg=leg,
        samples=int(xte.size),
        max_abs_xte_m=float(ax.max()),
        mean_abs_xte_m=float(ax.mean()),
        p95_abs_xte_m=float(np.percentile(ax, 95)),
        frac_over=float(seg_over.sum() / path) if path > 0 else 0.0,
        path_m=path,
        duration_s=float(seg_dt.sum()),
    )


def evaluate_track(track: Track, *, skip_m: float = 0.0, threshold_m: float = 1.0) -> Evaluation:
    """Per-leg and overall cross-track figures of a track."""
    if not (math.isfinite(skip_m) and skip_m >= 0):
        raise ValueError("skip_m must be finite and >= 0")
    if not (math.isfinite(threshold_m) and threshold_m > 0):
        raise ValueError("threshold_m must be finite and > 0")
    per_leg: dict[int, list[tuple[float, float, float, float]]] = {}  # (t, n, e, xte)
    for t, n, e, leg in zip(track.t, track.n, track.e, track.leg, strict=True):
        a, b = track.legs[leg]
        x, along = cross_track(a, b, (n, e))
        if skip_m > 0 and along < skip_m:
            continue
        per_leg.setdefault(leg, []).append((t, n, e, x))
    all_x: list[np.ndarray] = []
    all_len: list[np.ndarray] = []
    all_over: list[np.ndarray] = []
    all_dt: list[np.ndarray] = []
    legs_out: list[TrackStats] = []
    for leg in sorted(track.legs):
        pts = per_leg.get(leg, [])
        arr = np.asarray(pts, dtype=float).reshape(-1, 4)
        xte = arr[:, 3]
        if len(arr) >= 2:
            dn, de = np.diff(arr[:, 1]), np.diff(arr[:, 2])
            seg_len = np.hypot(dn, de)
            seg_dt = np.diff(arr[:, 0])
            frac = np.array([_frac_over(x0, x1, threshold_m) for x0, x1 in itertools.pairwise(xte)])
            seg_over = seg_len * frac
        else:
            seg_len = seg_dt = seg_over = np.zeros(0)
        legs_out.append(_stats(leg, xte, seg_len, seg_over, seg_dt))
        all_x.append(xte)
        all_len.append(seg_len)
        all_over.append(seg_over)
        all_dt.append(seg_dt)

    def cat(parts: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(parts) if parts else np.zeros(0)

    overall = _stats(None, cat(all_x), cat(all_len), cat(all_over), cat(all_dt))
    return Evaluation(tuple(legs_out), overall, skip_m, threshold_m, track.mission)


# |u0 + u1| below this is a hairpin, whose bisector says nothing (2·cos(84°)).
HAIRPIN_BISECTOR = 0.2


def corner_bisector(a: Point, b: Point, c: Point) -> Point | None:
    """The normal u0 + u1 of the bisector of the corner at B; None for a hairpin or a point."""
    l0 = math.hypot(b[0] - a[0], b[1] - a[1])
    l1 = math.hypot(c[0] - b[0], c[1] - b[1])
    if l0 == 0.0 or l1 == 0.0:
        return None
    wn = (b[0] - a[0]) / l0 + (c[0] - b[0]) / l1
    we = (b[1] - a[1]) / l0 + (c[1] - b[1]) / l1
    if math.hypot(wn, we) < HAIRPIN_BISECTOR:
        return None
    return wn, we


def past_corner(a: Point, b: Point, c: Point, p: Point) -> bool:
    """True once P has crossed the bisector of the corner at B between legs A→B and B→C.

    The bisector splits the plane between the two legs: a boat that cuts the corner (turn
    anticipation) crosses it without ever coming within an acceptance radius of B. For a
    hairpin (a turn of more than about 168°) the bisector degenerates and this is False:
    only the acceptance radius, or passing B, ends such a leg.
    """
    w = corner_bisector(a, b, c)
    return w is not None and (p[0] - b[0]) * w[0] + (p[1] - b[1]) * w[1] > 0.0
