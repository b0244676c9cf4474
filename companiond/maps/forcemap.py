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

import json
import logging
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from companiond import geo
from companiond.control.effect import dump_skops, load_skops
from companiond.control.params import require_positive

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
