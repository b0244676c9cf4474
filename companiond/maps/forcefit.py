"""Fitting a force map: training samples from recorder logs, the kernel's hyperparameters and
the sparse GP's solve (the map, its file and its queries are `companiond.maps.forcemap`).

The method is the one `companiond.maps.forcemap`'s module doc describes; this module runs
offline (`companiond map train`, the fleet's shared map), never in the boat's control loop.
"""

# X, Y, K, L, B, F are the usual names in the linear algebra; kept on purpose.
# ruff: noqa: N803, N806

from __future__ import annotations

import datetime as dt
import hashlib
import logging
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from companiond import __version__, geo
from companiond.control.forces import ForceParams, true_wind, water_current
from companiond.maps.forcemap import (
    FIELDS,
    Extent,
    FieldModel,
    FloatArray,
    ForceMap,
    ForceMapError,
    Hyper,
    MapParams,
    Progress,
    _cdist,
    matern32,
)
from companiond.sensors.readings import WaterSpeed, Wind

log = logging.getLogger(__name__)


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
