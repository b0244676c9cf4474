"""The single beam's footprint and the raster it sweeps: pure numpy, shared by the boat and shore.

A beam of full width θ at depth d insonifies a disc of radius d·tan(θ/2) on the bed (1.1 m
at 5 m for the Ping sonar's 25°). `stamp` marks the cells of a raster whose centres lie in
such discs; the boat's live coverage and the offline grid and holidays use the same one.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np

DEFAULT_BEAM_DEG = 25.0  # the Blue Robotics Ping sonar's beam


def check_beam(beam_deg: float) -> None:
    """Refuse a beam width that is not in (0, 180) degrees."""
    if not (math.isfinite(beam_deg) and 0.0 < beam_deg < 180.0):
        raise ValueError(f"the beam width must be in (0, 180) degrees, got {beam_deg}")


def radius_m(depth_m: float | np.ndarray, beam_deg: float) -> np.ndarray:
    """The footprint's radius on the bed, d·tan(θ/2) (0 where the depth is not positive)."""
    check_beam(beam_deg)
    d = np.asarray(depth_m, dtype=float)
    return np.where(np.isfinite(d) & (d > 0.0), d, 0.0) * math.tan(math.radians(beam_deg) / 2.0)


def densify(
    x: np.ndarray, y: np.ndarray, r: np.ndarray, t: np.ndarray, max_gap_s: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points between consecutive pings (closer than `max_gap_s`) every r/2 along the track.

    The sonar pings at a few Hz while the boat moves on: the swept area is the footprint
    dragged along the track between two pings, not only the discs at the pings.
    """
    if x.size < 2:
        return x, y, r
    dx, dy = np.diff(x), np.diff(y)
    dist = np.hypot(dx, dy)
    rr = np.minimum(r[:-1], r[1:])
    ok = (np.diff(t) <= max_gap_s) & (rr > 0)
    step = np.maximum(rr / 2.0, 0.05)
    k = np.where(ok, np.ceil(dist / step).astype(int) - 1, 0)
    k = np.clip(k, 0, 1000)
    if not k.any():
        return x, y, r
    seg = np.repeat(np.arange(k.size), k)
    # The j-th of k inserted points of a segment sits at (j + 1) / (k + 1) along it.
    starts = np.cumsum(k) - k
    j = np.arange(seg.size) - np.repeat(starts, k)
    f = (j + 1) / (k[seg] + 1)
    ix = x[seg] + f * dx[seg]
    iy = y[seg] + f * dy[seg]
    return np.concatenate([x, ix]), np.concatenate([y, iy]), np.concatenate([r, rr[seg]])


def stamp_offsets(  # noqa: PLR0917 (points, radii, then the raster's origin and cell)
    x: np.ndarray, y: np.ndarray, r: np.ndarray, x0: float, y0: float, cell: float
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Every (row, col, point) such that the cell's centre lies in the point's disc, in
    batches (one per offset: the caller accumulates, so a million pings stay small).

    The raster's cell (row i, col j) has its centre at (x0 + (j + 0.5)·cell,
    y0 + (i + 0.5)·cell) (rows grow northwards). A disc smaller than half the cell's
    diagonal still marks the cell it falls in, so no sounding is lost between centres.
    Work is by offset, points sorted by radius, so a few deep pings do not cost every one.
    """
    if x.size == 0:
        return
    reff = np.maximum(r, cell * math.sqrt(0.5))
    order = np.argsort(-reff, kind="stable")
    rs = reff[order]
    fj = (x[order] - x0) / cell - 0.5
    fi = (y[order] - y0) / cell - 0.5
    ci = np.rint(fi).astype(np.int64)
    cj = np.rint(fj).astype(np.int64)
    kmax = math.ceil(float(rs[0]) / cell) + 1
    neg = -rs[::-1]  # ascending, for searchsorted on the descending radii
    for di in range(-kmax, kmax + 1):
        for dj in range(-kmax, kmax + 1):
            # The nearest a point can be to this offset's centre is |offset| - half a cell·√2.
            near = max(0.0, (math.hypot(di, dj) - math.sqrt(0.5)) * cell)
            n = int(np.searchsorted(neg, -near, side="right"))  # how many reach this far
            if n <= 0:
                continue
            ii = ci[:n] + di
            jj = cj[:n] + dj
            d2 = ((ii - fi[:n]) ** 2 + (jj - fj[:n]) ** 2) * cell * cell
            inside = d2 <= rs[:n] ** 2
            if di == 0 and dj == 0:
                inside[:] = True  # the cell a point falls in is always its own
            sel = np.flatnonzero(inside)
            yield ii[sel], jj[sel], order[sel]


def stamp(  # noqa: PLR0917 (the raster, the points, then its origin and cell)
    mask: np.ndarray, x: np.ndarray, y: np.ndarray, r: np.ndarray, x0: float, y0: float, cell: float
) -> None:
    """Mark in a boolean raster (rows northwards from y0) every cell a disc covers."""
    h, w = mask.shape
    for ii, jj, _ in stamp_offsets(x, y, r, x0, y0, cell):
        ok = (ii >= 0) & (ii < h) & (jj >= 0) & (jj < w)
        mask[ii[ok], jj[ok]] = True
