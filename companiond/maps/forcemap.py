"""Force maps: wind and current over the water, as Gaussian processes with a Matérn 3/2 kernel.

A map holds two fields, ``wind`` (air motion) and ``current`` (water motion), each as its
north and east components (never an angle: angles wrap). Each field is a Gaussian process
with kernel ``amplitude · Matérn(ℓ, ν = 1.5) + white noise`` on a constant mean; the two
components of one field share the kernel (they are one physical flow, so one length scale),
each normalised by its own mean and spread. The map predicts a mean and a standard
deviation (of the mean field, not of one noisy reading) at any point, and knows its extent.

Coordinates: a map is geodetic. It has its own origin (the mean position of its samples)
and works in that origin's local NED metres, so logs flown from different mission origins,
on different days, train one map: samples are placed by their latitude and longitude, not
by their mission's n/e.

The approximation (an exact GP cannot hold a day of logging: at 50 000 samples its kernel
matrix alone is 20 GB) is the one the issue suggests first:

1. The hyperparameters (amplitude, ℓ, noise) are fitted by scikit-learn's
   `GaussianProcessRegressor` (maximum marginal likelihood, L-BFGS) on a random thinned
   subset of ``hyper_subset`` samples (default 1000).
2. The map is then the DTC / projected-process sparse GP (Seeger et al. 2003; the
   predictive of Titsias' VFE) on M inducing points over *all* the samples: a square grid
   with spacing ``ℓ · inducing_spacing`` (default ℓ/4, coarsened until M ≤
   ``max_inducing``), kept where the map has data. It costs O(N·M²) time and O(M²) memory,
   the samples streamed in chunks. A grid rather than k-means: it is deterministic, costs
   nothing, and covers the water evenly, which is what a map needs. At ℓ/2 the projection
   of a Matérn 3/2 field is visibly smoothed (its error was 6× that at ℓ/4 on the bench's
   field); at ℓ/4 it is within a few per cent of the exact GP (bench/forcemap.py measures
   it; docs/forcemap.md has the figures).

With B = I + σ⁻²·L⁻¹K_uf K_fu L⁻ᵀ (K_uu = L Lᵀ), the predictive mean is k_*u·w with
w = L⁻ᵀ B⁻¹ L⁻¹ K_uf y / σ², and the variance is k_** − ‖k_*u F‖² with
F = L⁻ᵀ Q diag(√(1 − 1/λ)) from the eigendecomposition B = Q diag(λ) Qᵀ: one matrix
product per field at query time. Held-out error is computed on contiguous blocks of samples
(``block_samples``, one block in ``n_folds`` held out in turn): the sums that make B are
kept per fold, so leaving a fold out costs one M×M solve, not a refit.

The extent is an occupancy grid: cells of ``cell_m`` that hold a sample, dilated by
``reach_m``; a point outside it is ``inside = False`` (the prediction there is the prior:
the mean of the data, with the prior's standard deviation).

Files are skops (`skops.io`, no pickle) holding only plain arrays and a JSON metadata
string; loading refuses untrusted types, another format version, and arrays that do not fit
the metadata, with a `ForceMapError` that says why. The loaders and the type allow-list work
as `companiond.control.effect`'s do.
"""

# X, Y, K, L, B, F are the usual names in the linear algebra; kept on purpose.
# ruff: noqa: N803, N806

from __future__ import annotations

import datetime as dt
import hashlib
import json
import logging
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from companiond import __version__, geo
from companiond.control.effect import dump_skops, load_skops
from companiond.control.forces import ForceParams, true_wind, water_current
from companiond.control.params import require_positive
from companiond.sensors.readings import WaterSpeed, Wind

log = logging.getLogger(__name__)

FORMAT = "companiond.forcemap/1"
FIELDS: tuple[str, ...] = ("wind", "current")
# A map file holds a dict of plain arrays and strings: nothing beyond skops' own defaults
# is trusted.
TRUSTED_EXTRA_TYPES: frozenset[str] = frozenset()
_SQRT3 = math.sqrt(3.0)

FloatArray = npt.NDArray[np.float64]
Progress = Callable[[str], None]


class ForceMapError(ValueError):
    """A map file, training set or query that cannot be used; the message says why."""


@dataclass(frozen=True, slots=True)
class MapParams:
    """Every knob of map fitting, named, documented and defaulted in one place."""

    # Samples the hyperparameters are fitted on (an exact GP: O(n³)).
    hyper_subset: int = 1000
    # Bounds of the fitted length scale (m): below 10 m is GPS noise, not a field.
    length_bounds_m: tuple[float, float] = (10.0, 20_000.0)
    # Bounds of the white-noise variance, in units of the normalised data.
    noise_bounds: tuple[float, float] = (1e-4, 10.0)
    # Inducing grid spacing as a fraction of the smallest fitted length scale, and its cap.
    inducing_spacing: float = 0.25
    max_inducing: int = 400
    # Extent: occupancy cells (m) and how far from a sample the map still counts (m).
    cell_m: float = 5.0
    reach_m: float = 25.0
    # Held-out error: contiguous blocks of this many samples, one fold in n_folds.
    n_folds: int = 5
    block_samples: int = 200
    # A field with fewer usable samples is left out of the map.
    min_samples: int = 50
    # Samples streamed per chunk in the sparse fit (bounds its memory: M × chunk floats).
    chunk: int = 4096
    seed: int = 0

    def __post_init__(self) -> None:
        lo, hi = self.length_bounds_m
        if not (0 < lo < hi and math.isfinite(hi)):
            raise ValueError(f"MapParams.length_bounds_m must be 0 < lo < hi, got {lo}, {hi}")
        require_positive(self, ("inducing_spacing", "cell_m", "reach_m"))
        for name in ("hyper_subset", "max_inducing", "block_samples", "min_samples", "chunk"):
            if getattr(self, name) < 1:
                raise ValueError(f"MapParams.{name} must be at least 1")
        if self.n_folds < 2:
            raise ValueError("MapParams.n_folds must be at least 2")


def matern32(D: FloatArray, length_scale: float) -> FloatArray:
    """The Matérn ν = 3/2 correlation of distances D (m): (1 + √3 r/ℓ)·exp(−√3 r/ℓ).

    The same as scikit-learn's `Matern(nu=1.5)`, written out so one distance matrix serves
    both fields of a map (the tests check the two agree).
    """
    r = D * (_SQRT3 / length_scale)
    return (1.0 + r) * np.exp(-r)


def _cdist(P: FloatArray, U: FloatArray) -> FloatArray:
    from scipy.spatial.distance import cdist

    return np.asarray(cdist(P, U), dtype=np.float64)


@dataclass(frozen=True, slots=True)
class Hyper:
    """A field's fitted kernel, in units of the normalised data."""

    amplitude: float  # signal variance
    length_scale_m: float
    noise: float  # white-noise variance


def fit_hyperparameters(
    X: FloatArray, Yn: FloatArray, params: MapParams, rng: np.random.Generator
) -> Hyper:
    """Maximum-likelihood kernel of normalised data Yn (n×2) on a thinned subset of X (n×2)."""
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import ConstantKernel, Matern, WhiteKernel

    n = X.shape[0]
    idx = rng.choice(n, params.hyper_subset, replace=False) if n > params.hyper_subset else None
    Xs, Ys = (X, Yn) if idx is None else (X[idx], Yn[idx])
    lo, hi = params.length_bounds_m
    span = float(np.hypot(*(Xs.max(axis=0) - Xs.min(axis=0))))
    start = min(max(span / 5.0, 2.0 * lo), hi / 2.0)
    kernel = ConstantKernel(1.0, (1e-3, 1e3)) * Matern(
        length_scale=start, length_scale_bounds=(lo, hi), nu=1.5
    ) + WhiteKernel(0.1, params.noise_bounds)
    gpr = GaussianProcessRegressor(kernel, normalize_y=False, random_state=params.seed)
    gpr.fit(Xs, Ys)
    k = gpr.kernel_
    return Hyper(
        amplitude=float(k.k1.k1.constant_value),
        length_scale_m=float(k.k1.k2.length_scale),
        noise=float(k.k2.noise_level),
    )


@dataclass(frozen=True, slots=True)
class FieldModel:
    """One field (wind or current) of a map: its kernel and the sparse GP's solution."""

    name: str
    hyper: Hyper
    mean: FloatArray  # (2,) component means (m/s), the GP's constant mean
    scale: FloatArray  # (2,) component spreads (m/s) the data were normalised by
    weights: FloatArray  # (M, 2): mean = k_*u @ weights (normalised units)
    var_factor: FloatArray  # (M, M): var = amplitude − ‖k_*u @ var_factor‖²
    n_samples: int
    holdout_rmse_m_s: tuple[float, float]  # north, east; NaN when not computed

    def predict_from_distances(self, D: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Mean (n×2, m/s) and standard deviation (n×2, m/s) at points D (n×M) from the grid."""
        K = self.hyper.amplitude * matern32(D, self.hyper.length_scale_m)
        mean = K @ self.weights * self.scale + self.mean
        V = K @ self.var_factor
        var = np.maximum(self.hyper.amplitude - np.einsum("ij,ij->i", V, V), 0.0)
        std = np.sqrt(var)[:, None] * self.scale
        return mean, std

    def describe(self) -> dict[str, Any]:
        """JSON-ready: kernel, normalisation, samples, held-out error."""
        return {
            "amplitude": self.hyper.amplitude,
            "length_scale_m": self.hyper.length_scale_m,
            "noise": self.hyper.noise,
            "mean_m_s": [float(v) for v in self.mean],
            "scale_m_s": [float(v) for v in self.scale],
            "n_samples": self.n_samples,
            "holdout_rmse_north_m_s": _json_float(self.holdout_rmse_m_s[0]),
            "holdout_rmse_east_m_s": _json_float(self.holdout_rmse_m_s[1]),
        }


def _json_float(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def _fold_of(n: int, params: MapParams) -> npt.NDArray[np.int64]:
    # Contiguous blocks: neighbouring 10 Hz samples are nearly the same, so a shuffled split
    # would leak them into the held-out fold and flatter the error.
    return (np.arange(n, dtype=np.int64) // params.block_samples) % params.n_folds


def _solve(G: FloatArray, r: FloatArray, L: FloatArray, noise: float) -> FloatArray:
    """Weights w = L⁻ᵀ B⁻¹ r / σ² with B = I + G / σ²."""
    from scipy.linalg import cho_factor, cho_solve, solve_triangular

    B = np.eye(G.shape[0]) + G / noise
    c = cho_solve(cho_factor(B, lower=True), r / noise)
    return np.asarray(solve_triangular(L, c, lower=True, trans="T"), dtype=np.float64)


def fit_field(
    name: str,
    X: FloatArray,
    Y: FloatArray,
    U: FloatArray,
    *,
    hyper: Hyper,
    mean: FloatArray,
    scale: FloatArray,
    params: MapParams,
    holdout: bool = True,
) -> FieldModel:
    """The DTC sparse GP of one field over all its samples X (n×2 m), Y (n×2 m/s)."""
    from scipy.linalg import cholesky, solve_triangular

    n, M = X.shape[0], U.shape[0]
    amp, ell, noise = hyper.amplitude, hyper.length_scale_m, hyper.noise
    Yn = (Y - mean) / scale
    Kuu = amp * matern32(_cdist(U, U), ell)
    # Jitter relative to the amplitude: a dense grid makes K_uu nearly singular.
    Kuu[np.diag_indices(M)] += 1e-6 * amp
    L = np.asarray(cholesky(Kuu, lower=True), dtype=np.float64)
    folds = _fold_of(n, params) if holdout else np.zeros(n, dtype=np.int64)
    k = params.n_folds if holdout else 1
    G = np.zeros((k, M, M))
    r = np.zeros((k, M, 2))
    for s in range(0, n, params.chunk):
        sl = slice(s, s + params.chunk)
        A = solve_triangular(L, amp * matern32(_cdist(U, X[sl]), ell), lower=True)
        f = folds[sl]
        for j in np.unique(f):
            Aj = A[:, f == j]
            G[j] += Aj @ Aj.T
            r[j] += Aj @ Yn[sl][f == j]
    Gall, rall = G.sum(axis=0), r.sum(axis=0)
    weights = _solve(Gall, rall, L, noise)
    from scipy.linalg import eigh

    lam, Q = eigh(np.eye(M) + Gall / noise)
    lam = np.maximum(lam, 1.0)
    var_factor = solve_triangular(L, Q * np.sqrt(1.0 - 1.0 / lam), lower=True, trans="T")
    rmse = (math.nan, math.nan)
    if holdout and n >= 2 * params.block_samples:
        fold_w = [_solve(Gall - G[j], rall - r[j], L, noise) for j in range(k)]
        sq = np.zeros(2)
        for s in range(0, n, params.chunk):
            sl = slice(s, s + params.chunk)
            Kfu = amp * matern32(_cdist(X[sl], U), ell)
            f = folds[sl]
            for j in np.unique(f):
                pred = Kfu[f == j] @ fold_w[j] * scale + mean
                sq += ((pred - Y[sl][f == j]) ** 2).sum(axis=0)
        rmse = (math.sqrt(sq[0] / n), math.sqrt(sq[1] / n))
    return FieldModel(
        name=name,
        hyper=hyper,
        mean=np.asarray(mean, dtype=np.float64),
        scale=np.asarray(scale, dtype=np.float64),
        weights=weights,
        var_factor=np.asarray(var_factor, dtype=np.float64),
        n_samples=n,
        holdout_rmse_m_s=rmse,
    )


@dataclass(frozen=True, slots=True)
class Extent:
    """Where a map has data: an occupancy grid in the map's NED metres, dilated by reach."""

    n0: float  # north of the first row's lower edge (m)
    e0: float
    cell_m: float
    mask: npt.NDArray[np.bool_]  # rows along north, columns along east

    @classmethod
    def from_points(cls, X: FloatArray, cell_m: float, reach_m: float) -> Extent:
        """Cells holding a sample, dilated by a disc of `reach_m`."""
        from scipy.ndimage import binary_dilation

        pad = reach_m + cell_m
        n0, e0 = float(X[:, 0].min() - pad), float(X[:, 1].min() - pad)
        rows = math.ceil((float(X[:, 0].max()) + pad - n0) / cell_m) + 1
        cols = math.ceil((float(X[:, 1].max()) + pad - e0) / cell_m) + 1
        if rows * cols > 25_000_000:
            raise ForceMapError(
                f"the samples span {rows * cell_m / 1000:.0f} × {cols * cell_m / 1000:.0f} km: "
                "too large for one map (logs from far-apart waters?)"
            )
        mask = np.zeros((rows, cols), dtype=bool)
        mask[((X[:, 0] - n0) // cell_m).astype(int), ((X[:, 1] - e0) // cell_m).astype(int)] = True
        rad = math.ceil(reach_m / cell_m)
        yy, xx = np.mgrid[-rad : rad + 1, -rad : rad + 1]
        disc = (yy * yy + xx * xx) * cell_m * cell_m <= reach_m * reach_m
        return cls(n0, e0, cell_m, np.asarray(binary_dilation(mask, structure=disc), dtype=bool))

    def inside(self, n: FloatArray, e: FloatArray) -> npt.NDArray[np.bool_]:
        """True where (n, e) lies in the map's extent."""
        i = np.floor((np.asarray(n, dtype=np.float64) - self.n0) / self.cell_m)
        j = np.floor((np.asarray(e, dtype=np.float64) - self.e0) / self.cell_m)
        rows, cols = self.mask.shape
        ok = np.isfinite(i) & np.isfinite(j) & (i >= 0) & (i < rows) & (j >= 0) & (j < cols)
        out = np.zeros(ok.shape, dtype=bool)
        out[ok] = self.mask[i[ok].astype(int), j[ok].astype(int)]
        return out

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(n_min, n_max, e_min, e_max) of the grid (m)."""
        rows, cols = self.mask.shape
        return self.n0, self.n0 + rows * self.cell_m, self.e0, self.e0 + cols * self.cell_m

    @property
    def area_m2(self) -> float:
        """The area inside (m²)."""
        return float(self.mask.sum()) * self.cell_m * self.cell_m


def inducing_grid(extent: Extent, spacing_m: float, max_points: int) -> tuple[FloatArray, float]:
    """Grid nodes inside the extent, spacing coarsened until there are at most `max_points`."""
    n_min, n_max, e_min, e_max = extent.bounds
    h = max(spacing_m, math.sqrt(extent.area_m2 / max_points))
    while True:
        nn, ee = np.meshgrid(np.arange(n_min + h / 2, n_max, h), np.arange(e_min + h / 2, e_max, h))
        keep = extent.inside(nn.ravel(), ee.ravel())
        U = np.column_stack([nn.ravel()[keep], ee.ravel()[keep]])
        if U.shape[0] <= max_points:
            break
        h *= math.sqrt(U.shape[0] / max_points) * 1.02
    if U.shape[0] == 0:
        # A map smaller than one grid cell: one inducing point in its middle.
        U = np.asarray([[(n_min + n_max) / 2, (e_min + e_max) / 2]])
    return U, h


@dataclass(frozen=True, slots=True)
class FieldPrediction:
    """One field at n query points: mean and standard deviation per component (m/s)."""

    north: FloatArray
    east: FloatArray
    north_std: FloatArray
    east_std: FloatArray

    @property
    def std_max(self) -> FloatArray:
        """The larger of the two components' standard deviations at each point."""
        return np.maximum(self.north_std, self.east_std)


@dataclass(frozen=True, slots=True)
class MapQuery:
    """A map's answer at n points: inside its extent or not, and each field it holds."""

    inside: npt.NDArray[np.bool_]
    wind: FieldPrediction | None
    current: FieldPrediction | None

    def field(self, name: str) -> FieldPrediction | None:
        """The prediction of field `name` (``wind`` or ``current``)."""
        return self.wind if name == "wind" else self.current


@dataclass(slots=True)
class ForceMap:
    """A wind and current map around its own geodetic origin; see the module doc."""

    origin: geo.Origin
    inducing: FloatArray  # (M, 2) in the map's NED metres
    extent: Extent
    fields: dict[str, FieldModel]
    track: FloatArray  # (k, 2) a thinned copy of the training positions, for plots
    metadata: dict[str, Any] = field(default_factory=dict)

    def predict_ned(self, n: Any, e: Any) -> MapQuery:
        """Mean and std of each field at points in the map's own NED metres."""
        P = np.column_stack([np.ravel(n), np.ravel(e)]).astype(np.float64)
        if not np.isfinite(P).all():
            raise ForceMapError("query points must be finite")
        out: dict[str, FieldPrediction] = {}
        means: dict[str, list[FloatArray]] = {k: [] for k in self.fields}
        stds: dict[str, list[FloatArray]] = {k: [] for k in self.fields}
        for s in range(0, max(P.shape[0], 1), 8192):
            D = _cdist(P[s : s + 8192], self.inducing)
            for name, fm in self.fields.items():
                mu, sd = fm.predict_from_distances(D)
                means[name].append(mu)
                stds[name].append(sd)
        for name in self.fields:
            mu = np.concatenate(means[name]) if means[name] else np.zeros((0, 2))
            sd = np.concatenate(stds[name]) if stds[name] else np.zeros((0, 2))
            out[name] = FieldPrediction(mu[:, 0], mu[:, 1], sd[:, 0], sd[:, 1])
        return MapQuery(self.extent.inside(P[:, 0], P[:, 1]), out.get("wind"), out.get("current"))

    def to_ned(self, lat: Any, lon: Any) -> tuple[FloatArray, FloatArray]:
        """WGS84 degrees to the map's NED metres, refusing non-finite or out-of-range input."""
        la = np.asarray(lat, dtype=np.float64).ravel()
        lo = np.asarray(lon, dtype=np.float64).ravel()
        bad = ~(np.isfinite(la) & np.isfinite(lo) & (np.abs(la) <= 90) & (np.abs(lo) <= 180))
        if bad.any():
            i = int(np.argmax(bad))
            raise ForceMapError(f"point {i} ({la[i]}, {lo[i]}) is not a valid latitude/longitude")
        return self.origin.to_ned_many(la, lo)

    def predict(self, lat: Any, lon: Any) -> MapQuery:
        """Mean and std of each field at WGS84 points (degrees)."""
        return self.predict_ned(*self.to_ned(lat, lon))

    def distance_to_m(self, lat: float, lon: float) -> float:
        """How far (m) a point lies from the map's extent (0 inside), for error messages."""
        n, e = self.to_ned([lat], [lon])
        if self.extent.inside(n, e)[0]:
            return 0.0
        rows, cols = np.nonzero(self.extent.mask)
        cn = self.extent.n0 + (rows + 0.5) * self.extent.cell_m
        ce = self.extent.e0 + (cols + 0.5) * self.extent.cell_m
        return float(np.min(np.hypot(cn - n[0], ce - e[0])))

    def describe(self) -> dict[str, Any]:
        """JSON-ready: what the state shows of the map."""
        keep = ("created", "n_samples", "source", "data_sha256")
        return {
            "format": FORMAT,
            "origin": [self.origin.lat, self.origin.lon],
            "fields": {k: v.describe() for k, v in self.fields.items()},
            "n_inducing": int(self.inducing.shape[0]),
            **{k: self.metadata[k] for k in keep if k in self.metadata},
        }

    def save(self, path: str | Path) -> Path:
        """Write the map with its metadata to a skops file (atomically); return the path."""
        arrays: dict[str, Any] = {
            "inducing": self.inducing,
            "extent_mask": self.extent.mask.astype(np.uint8),
            "track": self.track,
        }
        for name, fm in self.fields.items():
            arrays[f"{name}_weights"] = fm.weights
            arrays[f"{name}_var_factor"] = fm.var_factor
        meta = dict(self.metadata)
        meta.update(
            format=FORMAT,
            origin=[self.origin.lat, self.origin.lon],
            extent={"n0": self.extent.n0, "e0": self.extent.e0, "cell_m": self.extent.cell_m},
            fields={k: v.describe() for k, v in self.fields.items()},
        )
        payload = {"format": FORMAT, "arrays": arrays, "metadata": json.dumps(meta)}
        return dump_skops(payload, path, what="map", error=ForceMapError)


def _array(arrays: Mapping[str, Any], key: str, shape: tuple[int | None, ...], where: str) -> Any:
    a = arrays.get(key)
    if not isinstance(a, np.ndarray) or a.ndim != len(shape):
        raise ForceMapError(f"{where}: array {key!r} is missing or not {len(shape)}-D")
    for got, want in zip(a.shape, shape, strict=True):
        if want is not None and got != want:
            raise ForceMapError(f"{where}: array {key!r} has shape {a.shape}, expected {shape}")
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise ForceMapError(f"{where}: array {key!r} holds non-finite values")
    return a


def _field_from(
    meta: Mapping[str, Any], arrays: Mapping[str, Any], name: str, M: int, where: str
) -> FieldModel:
    d = meta.get(name)
    if not isinstance(d, Mapping):
        raise ForceMapError(f"{where}: field {name!r} has no description")
    try:
        hyper = Hyper(float(d["amplitude"]), float(d["length_scale_m"]), float(d["noise"]))
        mean = np.asarray(d["mean_m_s"], dtype=np.float64)
        scale = np.asarray(d["scale_m_s"], dtype=np.float64)
        n_samples = int(d["n_samples"])
        rmse = tuple(
            math.nan if d.get(k) is None else float(d[k])
            for k in ("holdout_rmse_north_m_s", "holdout_rmse_east_m_s")
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ForceMapError(f"{where}: field {name!r} is incomplete ({exc})") from exc
    vals = (hyper.amplitude, hyper.length_scale_m, hyper.noise, *mean, *scale)
    if mean.shape != (2,) or scale.shape != (2,) or not all(math.isfinite(v) for v in vals):
        raise ForceMapError(f"{where}: field {name!r} has a malformed kernel or normalisation")
    if min(hyper.amplitude, hyper.length_scale_m, hyper.noise, *scale) <= 0:
        raise ForceMapError(f"{where}: field {name!r} has a non-positive kernel parameter")
    return FieldModel(
        name=name,
        hyper=hyper,
        mean=mean,
        scale=scale,
        weights=np.asarray(_array(arrays, f"{name}_weights", (M, 2), where), dtype=np.float64),
        var_factor=np.asarray(
            _array(arrays, f"{name}_var_factor", (M, M), where), dtype=np.float64
        ),
        n_samples=n_samples,
        holdout_rmse_m_s=(rmse[0], rmse[1]),
    )


def load_forcemap(path: str | Path) -> ForceMap:
    """Load a skops map file, refusing untrusted types, other versions, and malformed maps."""
    path = Path(path)
    payload = load_skops(path, what="map", trusted=TRUSTED_EXTRA_TYPES, error=ForceMapError)
    if not isinstance(payload, dict) or not isinstance(payload.get("format"), str):
        raise ForceMapError(f"{path}: not a companiond force map")
    fmt = payload["format"]
    if fmt != FORMAT:
        if fmt.startswith("companiond.forcemap/"):
            raise ForceMapError(
                f"{path}: a force map of format {fmt}; this companiond reads {FORMAT}"
            )
        raise ForceMapError(f"{path}: not a companiond force map (format {fmt!r})")
    try:
        meta = json.loads(payload["metadata"])
    except (KeyError, TypeError, json.JSONDecodeError) as exc:
        raise ForceMapError(f"{path}: the map's metadata is missing or corrupt") from exc
    arrays = payload.get("arrays")
    if not isinstance(meta, dict) or not isinstance(arrays, dict):
        raise ForceMapError(f"{path}: the map's metadata or arrays are malformed")
    where = str(path)
    try:
        origin = geo.Origin(float(meta["origin"][0]), float(meta["origin"][1]))
        ext = meta["extent"]
        n0, e0, cell = float(ext["n0"]), float(ext["e0"]), float(ext["cell_m"])
        fields_meta = meta["fields"]
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise ForceMapError(f"{path}: the map's origin, extent or fields are missing") from exc
    if not (math.isfinite(n0) and math.isfinite(e0) and math.isfinite(cell) and cell > 0):
        raise ForceMapError(f"{path}: the map's extent is malformed")
    U = np.asarray(_array(arrays, "inducing", (None, 2), where), dtype=np.float64)
    mask = _array(arrays, "extent_mask", (None, None), where).astype(bool)
    track = np.asarray(_array(arrays, "track", (None, 2), where), dtype=np.float64)
    if not isinstance(fields_meta, dict) or not set(fields_meta) <= set(FIELDS) or not fields_meta:
        raise ForceMapError(f"{path}: the map names no known field (expected {FIELDS})")
    fields = {k: _field_from(fields_meta, arrays, k, U.shape[0], where) for k in fields_meta}
    fmap = ForceMap(origin, U, Extent(n0, e0, cell, mask), fields, track, meta)
    try:
        fmap.predict_ned([0.0], [0.0])
    except Exception as exc:
        raise ForceMapError(f"{path}: the map does not predict ({exc})") from exc
    log.info("loaded force map %s (%s, %d inducing points)", path, ", ".join(fields), len(U))
    return fmap


# -- training data ---------------------------------------------------------------------------

# A reading older than this at its first sample does not match the sample's motion (s).
MAX_READING_AGE_S = 0.5
# A vehicle position older than this is stale motion (s).
MAX_POSITION_AGE_S = 1.0
# Faster turns than this make the vector triangle unreliable: the heading moves between the
# reading and the sample (rad/s; 6°/s).
MAX_YAW_RATE_RAD_S = math.radians(6.0)
# Samples further apart than this break the turn-rate check: a gap in the log (s).
MAX_SAMPLE_GAP_S = 1.0
# Outliers: further than this many robust sigmas from the run's running median.
OUTLIER_K = 4.0
OUTLIER_WINDOW = 15
# Floors of that sigma (m/s), as the estimator's gates have.
_SIGMA_FLOOR = {"wind": 0.5, "current": 0.1}


def _num(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    f = float(v)
    return f if math.isfinite(f) else None


@dataclass(slots=True)
class FieldData:
    """Samples of one field: where (lat, lon), the force vector (m/s), and which run."""

    lat: FloatArray
    lon: FloatArray
    north: FloatArray
    east: FloatArray
    run: npt.NDArray[np.int64]

    @property
    def n(self) -> int:
        """Samples held."""
        return int(self.lat.shape[0])


@dataclass(slots=True)
class _Rows:
    lat: list[float] = field(default_factory=list)
    lon: list[float] = field(default_factory=list)
    north: list[float] = field(default_factory=list)
    east: list[float] = field(default_factory=list)
    run: list[int] = field(default_factory=list)


@dataclass(frozen=True, slots=True)
class _Motion:
    """The vehicle at one sample: which run, where, its velocity over ground and heading."""

    run: int
    lat: float
    lon: float
    vn: float
    ve: float
    h: float
    t: float


@dataclass(slots=True)
class _RunState:
    t: float | None = None
    heading: float | None = None
    # The last reading of each field (values and receipt time): its copies are repeats.
    last_reading: dict[str, tuple[float, ...]] = field(default_factory=dict)


class ForceSampleBuilder:
    """Per-sample forces from recorder samples (the vector triangles), with skip counts.

    Each instrument reading is used once, at the first sample that carries it (its age is
    then smallest, so the sample's velocity and heading are the reading's): the later copies
    are counted as ``repeated_reading``, not as data.
    """

    def __init__(
        self,
        *,
        min_sog_m_s: float = 0.5,
        force_params: ForceParams | None = None,
    ) -> None:
        self.min_sog_m_s = min_sog_m_s
        self.force_params = force_params or ForceParams()
        self.rows = {k: _Rows() for k in FIELDS}
        self.skipped: dict[str, dict[str, int]] = {k: {} for k in FIELDS}
        self._runs: dict[Any, int] = {}
        self._state: dict[int, _RunState] = {}

    def _skip(self, reason: str, *names: str) -> None:
        for name in names or FIELDS:
            d = self.skipped[name]
            d[reason] = d.get(reason, 0) + 1

    def add(self, sample: Mapping[str, Any], run: Any = None) -> None:
        """Fold in one recorder sample of run `run` (samples of a run in time order)."""
        rid = self._runs.setdefault(run, len(self._runs))
        st = self._state.setdefault(rid, _RunState())
        t = _num(sample.get("mono"))
        if t is None:
            t = _num(sample.get("t"))
        h = _num(sample.get("heading_rad"))
        prev_t, prev_h = st.t, st.heading
        st.t, st.heading = t, h
        lat, lon = _num(sample.get("lat")), _num(sample.get("lon"))
        vn, ve = _num(sample.get("vn")), _num(sample.get("ve"))
        wind, water = sample.get("wind_app"), sample.get("water")
        if not isinstance(wind, Mapping) and not isinstance(water, Mapping):
            self._skip("no_instrument_reading")
            return
        if t is None or lat is None or lon is None or not geo.valid_lat_lon(lat, lon):
            self._skip("no_position_or_time")
            return
        if vn is None or ve is None or h is None:
            self._skip("nan_or_missing_motion")
            return
        age = _num(sample.get("position_age_s"))
        if sample.get("connected") is False or (age is not None and age > MAX_POSITION_AGE_S):
            self._skip("stale_motion")
            return
        if math.hypot(vn, ve) > self.force_params.max_ground_speed_m_s:
            self._skip("implausible_motion")
            return
        if prev_t is None or prev_h is None or not 0 < t - prev_t <= MAX_SAMPLE_GAP_S:
            self._skip("first_or_after_gap")
            return
        if abs(geo.wrap_pi(h - prev_h)) / (t - prev_t) > MAX_YAW_RATE_RAD_S:
            self._skip("turning")
            return
        if math.hypot(vn, ve) < self.min_sog_m_s:
            self._skip("not_moving")
            return
        motion = _Motion(rid, lat, lon, vn, ve, h, t)
        self._add_wind(wind, st, motion)
        # A VHW sent after each VBW hides it in `water`; `water_vbw` keeps the two-axis one.
        vbw = sample.get("water_vbw")
        self._add_water(vbw if isinstance(vbw, Mapping) else water, st, motion)

    def _fresh(
        self, reading: Any, name: str, keys: tuple[str, ...], t: float
    ) -> tuple[float, ...] | None:
        """The reading's values and receipt time, or None (counted) when it cannot be used."""
        if not isinstance(reading, Mapping):
            self._skip("no_reading", name)
            return None
        vals = [_num(reading.get(k)) for k in keys]
        age = _num(reading.get("age_s"))
        if age is None or any(v is None for v in vals[:2]):
            self._skip("nan_or_missing_reading", name)
            return None
        return (*(v if v is not None else math.nan for v in vals), round(t - age, 3), age)

    def _new_and_fresh(self, name: str, got: tuple[float, ...], st: _RunState) -> bool:
        """True for a reading not seen before in this run and fresh; else counted."""
        key, age = got[:-1], got[-1]
        if key == st.last_reading.get(name):
            self._skip("repeated_reading", name)
            return False
        st.last_reading[name] = key
        if age > MAX_READING_AGE_S:
            self._skip("stale_reading", name)
            return False
        return True

    def _add_wind(self, wind: Any, st: _RunState, m: _Motion) -> None:
        got = self._fresh(wind, "wind", ("angle_rad", "speed_m_s"), m.t)
        if got is None:
            return
        angle, speed, recv, _ = got
        if not self._new_and_fresh("wind", got, st):
            return
        if not 0 <= speed <= self.force_params.max_wind_m_s:
            self._skip("out_of_range", "wind")
            return
        reading = Wind(angle, speed, "T" if wind.get("reference") == "T" else "R", recv, "")
        self._append("wind", m, true_wind(reading, m.vn, m.ve, m.h))

    def _add_water(self, water: Any, st: _RunState, m: _Motion) -> None:
        if isinstance(water, Mapping) and water.get("transverse_m_s") is None:
            self._skip("along_hull_only", "current")
            return
        got = self._fresh(water, "current", ("longitudinal_m_s", "transverse_m_s"), m.t)
        if got is None:
            return
        along, across, recv, _ = got
        if not self._new_and_fresh("current", got, st):
            return
        if max(abs(along), abs(across)) > self.force_params.max_water_m_s:
            self._skip("out_of_range", "current")
            return
        force, _ = water_current(WaterSpeed(along, across, recv, ""), m.vn, m.ve, m.h)
        self._append("current", m, force)

    def _append(self, name: str, m: _Motion, force: tuple[float, float]) -> None:
        r = self.rows[name]
        r.lat.append(m.lat)
        r.lon.append(m.lon)
        r.north.append(force[0])
        r.east.append(force[1])
        r.run.append(m.run)

    def build(self, name: str) -> FieldData:
        """The samples of field `name`, outliers removed (counted as ``outlier``)."""
        from scipy.ndimage import median_filter

        r = self.rows[name]
        d = FieldData(
            np.asarray(r.lat, dtype=np.float64),
            np.asarray(r.lon, dtype=np.float64),
            np.asarray(r.north, dtype=np.float64),
            np.asarray(r.east, dtype=np.float64),
            np.asarray(r.run, dtype=np.int64),
        )
        keep = np.ones(d.n, dtype=bool)
        for rid in np.unique(d.run):
            idx = np.nonzero(d.run == rid)[0]
            if idx.size < OUTLIER_WINDOW:
                continue
            for comp in (d.north, d.east):
                x = comp[idx]
                res = x - median_filter(x, size=OUTLIER_WINDOW, mode="nearest")
                mad = 1.4826 * float(np.median(np.abs(res)))
                keep[idx[np.abs(res) > OUTLIER_K * max(mad, _SIGMA_FLOOR[name])]] = False
        dropped = int((~keep).sum())
        if dropped:
            self.skipped[name]["outlier"] = self.skipped[name].get("outlier", 0) + dropped
        return FieldData(d.lat[keep], d.lon[keep], d.north[keep], d.east[keep], d.run[keep])


# -- fitting ---------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class MapReport:
    """What training did: samples per field, what was skipped, fitted kernels, error."""

    fields: dict[str, dict[str, Any]]  # per field: FieldModel.describe() or {"absent": why}
    skipped: dict[str, dict[str, int]]
    n_inducing: int
    inducing_spacing_m: float
    seconds: float

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {
            "fields": self.fields,
            "skipped": self.skipped,
            "n_inducing": self.n_inducing,
            "inducing_spacing_m": self.inducing_spacing_m,
            "seconds": self.seconds,
        }


def data_sha256(data: Mapping[str, FieldData]) -> str:
    """A hash of the training data, to tell which logs a map came from."""
    h = hashlib.sha256()
    for name in sorted(data):
        d = data[name]
        for a in (d.lat, d.lon, d.north, d.east):
            h.update(np.ascontiguousarray(a, dtype="<f8").tobytes())
    return h.hexdigest()


def fit_forcemap(
    data: Mapping[str, FieldData],
    *,
    params: MapParams | None = None,
    origin: geo.Origin | None = None,
    skipped: Mapping[str, Mapping[str, int]] | None = None,
    source: str | None = None,
    progress: Progress | None = None,
    holdout: bool = True,
) -> tuple[ForceMap, MapReport]:
    """Fit a map on the samples of each field (`wind`, `current`; either may be absent)."""
    from sklearn import __version__ as sklearn_version

    p = params or MapParams()
    say = progress or (lambda _msg: None)
    t0 = time.perf_counter()
    unknown = set(data) - set(FIELDS)
    if unknown:
        raise ForceMapError(f"unknown fields {sorted(unknown)}; a map holds {FIELDS}")
    absent: dict[str, str] = {}
    usable: dict[str, FieldData] = {}
    for name in FIELDS:
        d = data.get(name)
        if d is None or d.n == 0:
            absent[name] = "no usable samples"
        elif d.n < p.min_samples:
            absent[name] = f"only {d.n} usable samples (need {p.min_samples})"
        elif not all(np.isfinite(a).all() for a in (d.lat, d.lon, d.north, d.east)):
            raise ForceMapError(f"{name} samples hold non-finite values")
        else:
            usable[name] = d
    if not usable:
        why = "; ".join(f"{k}: {v}" for k, v in absent.items())
        raise ForceMapError(f"no field has enough usable samples to make a map ({why})")
    if origin is None:
        lat = np.concatenate([d.lat for d in usable.values()])
        lon = np.concatenate([d.lon for d in usable.values()])
        origin = geo.Origin(round(float(lat.mean()), 7), round(float(lon.mean()), 7))
    pos = {k: np.column_stack(origin.to_ned_many(d.lat, d.lon)) for k, d in usable.items()}
    allpos = np.concatenate(list(pos.values()))
    extent = Extent.from_points(allpos, p.cell_m, p.reach_m)
    rng = np.random.default_rng(p.seed)
    hypers: dict[str, Hyper] = {}
    norm: dict[str, tuple[FloatArray, FloatArray]] = {}
    for name, d in usable.items():
        Y = np.column_stack([d.north, d.east])
        mean = Y.mean(axis=0)
        # A floor on the spread: a perfectly steady component must not divide by zero.
        scale = np.maximum(Y.std(axis=0), 1e-3)
        norm[name] = (mean, scale)
        say(f"{name}: fitting the kernel on {min(d.n, p.hyper_subset)} of {d.n} samples")
        hypers[name] = fit_hyperparameters(pos[name], (Y - mean) / scale, p, rng)
        h = hypers[name]
        say(
            f"{name}: length scale {h.length_scale_m:.0f} m, signal {h.amplitude:.3g}, "
            f"noise {h.noise:.3g} (normalised)"
        )
    ell = min(h.length_scale_m for h in hypers.values())
    U, spacing = inducing_grid(extent, p.inducing_spacing * ell, p.max_inducing)
    if spacing > 0.5 * ell:
        log.warning(
            "force map: inducing spacing %.0f m is coarse for a length scale of %.0f m "
            "(raise max_inducing for a finer map)",
            spacing,
            ell,
        )
    fields: dict[str, FieldModel] = {}
    for name, d in usable.items():
        say(f"{name}: sparse fit on {d.n} samples, {U.shape[0]} inducing points")
        Y = np.column_stack([d.north, d.east])
        fields[name] = fit_field(
            name,
            pos[name],
            Y,
            U,
            hyper=hypers[name],
            mean=norm[name][0],
            scale=norm[name][1],
            params=p,
            holdout=holdout,
        )
        rm = fields[name].holdout_rmse_m_s
        if math.isfinite(rm[0]):
            say(f"{name}: held-out RMSE north {rm[0]:.3f} m/s, east {rm[1]:.3f} m/s")
    step = max(1, allpos.shape[0] // 3000)
    report_fields: dict[str, dict[str, Any]] = {k: v.describe() for k, v in fields.items()}
    report_fields.update({k: {"absent": v} for k, v in absent.items()})
    skipped_d = {k: dict(v) for k, v in (skipped or {}).items()}
    meta = {
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "companiond_version": __version__,
        "sklearn_version": sklearn_version,
        "n_samples": {k: d.n for k, d in usable.items()},
        "absent_fields": absent,
        "skipped": skipped_d,
        "inducing_spacing_m": spacing,
        "reach_m": p.reach_m,
        "data_sha256": data_sha256(usable),
        "source": source,
        "approximation": "DTC sparse GP on a grid of inducing points; "
        f"hyperparameters on {p.hyper_subset} thinned samples",
    }
    fmap = ForceMap(origin, U, extent, fields, allpos[::step].copy(), meta)
    report = MapReport(report_fields, skipped_d, int(U.shape[0]), spacing, time.perf_counter() - t0)
    return fmap, report


def training_data_from_logs(
    paths: Sequence[str | Path],
    *,
    min_sog_m_s: float = 0.5,
    progress: Progress | None = None,
) -> tuple[dict[str, FieldData], dict[str, dict[str, int]], list[Path]]:
    """Per-field samples of recorder logs (files or directories), what was skipped, the files."""
    from companiond.samplelog import log_files, read_samples, recording_name

    say = progress or (lambda _msg: None)
    files = log_files(paths)
    if not files:
        raise ForceMapError("no log files found in the given paths")
    builder = ForceSampleBuilder(min_sog_m_s=min_sog_m_s)
    for i, path in enumerate(files, 1):
        before = {k: len(builder.rows[k].lat) for k in FIELDS}
        count = 0
        for sample in read_samples([path]):
            builder.add(sample, run=(str(path.parent), recording_name(path)))
            count += 1
        got = ", ".join(f"{k} {len(builder.rows[k].lat) - before[k]}" for k in FIELDS)
        say(f"[{i}/{len(files)}] {path}: {count} samples; forces kept: {got}")
    data = {k: builder.build(k) for k in FIELDS}
    for k in FIELDS:
        if builder.skipped[k]:
            say(
                f"{k} skipped: "
                + ", ".join(f"{r} {n}" for r, n in sorted(builder.skipped[k].items()))
            )
    if all(d.n == 0 for d in data.values()):
        reasons = {r: n for k in FIELDS for r, n in builder.skipped[k].items()}
        detail = (
            ", ".join(f"{r} {n}" for r, n in sorted(reasons.items())) or "the logs hold no samples"
        )
        raise ForceMapError(f"no usable samples in {len(files)} log file(s): {detail}")
    return data, builder.skipped, files


def train_from_logs(
    paths: Sequence[str | Path],
    output: str | Path,
    *,
    params: MapParams | None = None,
    min_sog_m_s: float = 0.5,
    progress: Progress | None = None,
) -> tuple[ForceMap, MapReport]:
    """Read recorder logs, fit a map, save it to `output`; report progress."""
    say = progress or (lambda _msg: None)
    data, skipped, files = training_data_from_logs(paths, min_sog_m_s=min_sog_m_s, progress=say)
    fmap, report = fit_forcemap(
        data,
        params=params,
        skipped=skipped,
        source=", ".join(str(f) for f in files),
        progress=say,
    )
    fmap.save(output)
    say(f"saved {output} ({report.seconds:.1f} s)")
    return fmap, report


# -- queries and plots (the CLI's edges) -----------------------------------------------------


def query_points(fmap: ForceMap, points: Iterable[tuple[float, float]]) -> list[dict[str, Any]]:
    """One JSON-ready object per point: inside, and each field's vector and std (m/s)."""
    pts = list(points)
    if not pts:
        return []
    q = fmap.predict([p[0] for p in pts], [p[1] for p in pts])
    out: list[dict[str, Any]] = []
    for i, (lat, lon) in enumerate(pts):
        obj: dict[str, Any] = {"lat": lat, "lon": lon, "inside": bool(q.inside[i])}
        for name in FIELDS:
            fp = q.field(name)
            obj[name] = (
                None
                if fp is None
                else {
                    "north_m_s": float(fp.north[i]),
                    "east_m_s": float(fp.east[i]),
                    "north_std_m_s": float(fp.north_std[i]),
                    "east_std_m_s": float(fp.east_std[i]),
                }
            )
        out.append(obj)
    return out


def plot_forcemap(
    fmap: ForceMap,
    out: str | Path,
    *,
    plan: Sequence[tuple[float, float]] | None = None,
    show_track: bool = True,
    resolution: int = 120,
) -> None:
    """Speed maps with direction arrows for each field, and their standard deviation."""
    from matplotlib.figure import Figure  # the object API: no pyplot state, Agg on savefig

    n_min, n_max, e_min, e_max = fmap.extent.bounds
    ns = np.linspace(n_min, n_max, resolution)
    es = np.linspace(e_min, e_max, resolution)
    E, N = np.meshgrid(es, ns)
    q = fmap.predict_ned(N.ravel(), E.ravel())
    outside = ~q.inside.reshape(N.shape)
    names = [k for k in FIELDS if k in fmap.fields]
    fig = Figure(figsize=(11, 5.0 * len(names)), layout="constrained")
    axes = fig.subplots(len(names), 2, squeeze=False)
    plan_ne = None
    if plan:
        plan_ne = fmap.to_ned([p[0] for p in plan], [p[1] for p in plan])
    step = max(1, resolution // 20)
    for row, name in enumerate(names):
        fp = q.field(name)
        assert fp is not None  # every name in fmap.fields is predicted
        vn, ve = fp.north.reshape(N.shape), fp.east.reshape(N.shape)
        speed = np.ma.masked_where(outside, np.hypot(vn, ve))
        std = np.ma.masked_where(outside, np.hypot(fp.north_std, fp.east_std).reshape(N.shape))
        ax_s, ax_d = axes[row]
        im = ax_s.pcolormesh(E, N, speed, shading="auto", cmap="viridis")
        fig.colorbar(im, ax=ax_s, label=f"{name} speed (m/s)")
        sl = (slice(None, None, step), slice(None, None, step))
        ax_s.quiver(
            E[sl],
            N[sl],
            np.ma.masked_where(outside, ve)[sl],
            np.ma.masked_where(outside, vn)[sl],
            color="w",
        )
        ax_s.set_title(f"{name}: speed and direction (toward)")
        im2 = ax_d.pcolormesh(E, N, std, shading="auto", cmap="magma")
        fig.colorbar(im2, ax=ax_d, label=f"{name} std (m/s)")
        ax_d.set_title(f"{name}: standard deviation")
        for ax in (ax_s, ax_d):
            if show_track and fmap.track.size:
                ax.plot(fmap.track[:, 1], fmap.track[:, 0], ".", ms=1, color="0.8", alpha=0.6)
            if plan_ne is not None:
                ax.plot(plan_ne[1], plan_ne[0], "r-o", ms=3, lw=1, label="plan")
            ax.set_xlabel("east (m)")
            ax.set_ylabel("north (m)")
            ax.set_aspect("equal", adjustable="box")
    fig.suptitle(
        f"force map around {fmap.origin.lat:.5f}, {fmap.origin.lon:.5f} "
        f"({fmap.inducing.shape[0]} inducing points)"
    )
    fig.savefig(out, dpi=110)
