"""The linear effect model: from wind and current to the displacement they cause.

The target is the *displacement rate* (m/s, NED): the velocity over ground minus what the
autopilot was asked to do, a commanded speed along the heading::

    drift = v_og - speed_cmd * (cos heading, sin heading)

It is current + leeway + the autopilot's speed error, and it is exactly what guidance must
cancel. The features are, in this order and with these names::

    wind_n, wind_e        true wind, air-motion vector (m/s)
    current_n, current_e  water-motion vector (m/s)
    speed_cmd             commanded speed (m/s)

One caveat decides how training logs are read. PX4's rover speed loop (and the simulated
boat's) holds speed *over ground* along the heading, so it absorbs the along-heading part of
the current itself, and the drift above keeps only the cross-heading part. That depends on
the heading, which is not a feature: a linear model cannot learn it across legs. When the
log has the hull's speed through the water (VBW/VHW longitudinal), the training target
takes that speed instead of the commanded one, ``v_og - u_water * (cos h, sin h)``: current
plus leeway, the same on every heading, which is what guidance's crab geometry needs (and
the default model's form). `effecttraining.training_set_from_samples(reference=...)` chooses
``"commanded"`` (the definition above), ``"water"``, or ``"auto"`` (water when at least 90 %
of the usable samples have a fresh water-speed reading); the model's metadata records which.

Until a model is trained, `DefaultEffectModel` flies: drift = current + leeway. Told the
leg's direction (`track_rad`, as reactive steering does) the leeway is the hull's, from the
*apparent* wind across it: the air past a hull making the commanded speed along the track,
``A = wind − speed·t̂``, pushes it sideways at ``apparent_leeway · |A| · A⊥`` (the wind's
force grows with |A|², the hull's lateral resistance at speed with the sway speed), so a
beam or head wind drifts it more than a following one of the same strength. On the
simulated hull's straight legs (3 seeds of the paper's and the hard weather) its sway fits
this form with 0.0034 s/m (residual 0.06 m/s, against 0.09 for 0.03 × the true wind); on
bench/hull.py 0.002-0.003 flew alike, and 0.0025 took the max cross-track error the
dynamics add (GNSS noise off, 12 seeds) from 0.48 to 0.33 m in the paper's weather and from
1.33 to 1.19 m in the hard, calm water unchanged. Without a direction (station keeping, the
training comparisons) it is the textbook first guess for a small hull, leeway_coeff × wind.

`fit_effect_model` fits a scikit-learn ridge
regression on logs recorded with control off, shrunk towards that linear guess (so forces that
hardly varied keep their physical coefficients), reports cross-validated R² and RMSE next to
the default model's RMSE on the same data, and the result
is saved as a skops file (`skops.io`, no pickle) with its metadata inside. Loading refuses
any file whose types are not on an explicit allow-list, and any file whose feature names do
not match, with an `EffectModelError` that says why.

Cross-validation uses contiguous folds (`KFold(shuffle=False)`), or `GroupKFold` by run when
groups are given: neighbouring samples of one run are nearly identical, so shuffled folds
would leak them into the test fold and flatter the score.
"""

# X and Y are the scikit-learn names for features and targets; kept on purpose.
# ruff: noqa: N803, N806

from __future__ import annotations

import datetime as dt
import hashlib
import json
import logging
import math
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from companiond import __version__
from companiond.control.forces import ForceEstimate

log = logging.getLogger(__name__)

FEATURES: tuple[str, ...] = ("wind_n", "wind_e", "current_n", "current_e", "speed_cmd")
TARGETS: tuple[str, ...] = ("drift_n", "drift_e")
FORMAT = "companiond.effect/1"

# Types a model file may contain beyond skops' own defaults. scikit-learn's linear models,
# Pipeline and StandardScaler are trusted by skops already; anything skops reports as
# untrusted must be named here or the file is refused.
TRUSTED_EXTRA_TYPES: frozenset[str] = frozenset()
# What the loaded estimator's steps may be: a second line of defence after skops.
ALLOWED_STEPS: frozenset[str] = frozenset(
    {
        "sklearn.pipeline.Pipeline",
        "sklearn.preprocessing._data.StandardScaler",
        "sklearn.linear_model._base.LinearRegression",
        "sklearn.linear_model._ridge.Ridge",
    }
)

FloatArray = npt.NDArray[np.float64]


class EffectModelError(ValueError):
    """A model file or training set that cannot be used; the message says why."""


class EffectModel(ABC):
    """Predicts the displacement rate (N, E, m/s) from a force estimate and commanded speed."""

    name: str

    @abstractmethod
    def predict(
        self, force: ForceEstimate, speed_cmd: float, track_rad: float | None = None
    ) -> tuple[float, float]:
        """The predicted displacement rate (north, east) in m/s.

        `track_rad` is the direction (from north) the boat is made to go, when known; a model
        that has no use for it ignores it.
        """

    @abstractmethod
    def describe(self) -> dict[str, Any]:
        """A JSON-ready description for the state: which model flies and what it is."""


def _force_features(force: ForceEstimate, speed_cmd: float) -> list[float]:
    # An absent part contributes nothing: zero its features rather than guess.
    wn = force.wind_n if force.wind_valid and force.wind_n is not None else 0.0
    we = force.wind_e if force.wind_valid and force.wind_e is not None else 0.0
    cn = force.current_n if force.current_valid and force.current_n is not None else 0.0
    ce = force.current_e if force.current_valid and force.current_e is not None else 0.0
    return [wn, we, cn, ce, speed_cmd]


def _checked(pred: tuple[float, float], model: str) -> tuple[float, float]:
    if not (math.isfinite(pred[0]) and math.isfinite(pred[1])):
        raise EffectModelError(f"{model} predicted a non-finite drift {pred}")
    return pred


class DefaultEffectModel(EffectModel):
    """drift = current + leeway (see the module doc); absent parts count as nothing."""

    name = "default"

    def __init__(self, leeway_coeff: float = 0.03, apparent_leeway: float = 0.0025) -> None:
        if not (math.isfinite(leeway_coeff) and 0.0 <= leeway_coeff < 1.0):
            raise ValueError(f"leeway_coeff must be in [0, 1), got {leeway_coeff}")
        if not (math.isfinite(apparent_leeway) and 0.0 <= apparent_leeway < 0.1):
            raise ValueError(f"apparent_leeway must be in [0, 0.1) s/m, got {apparent_leeway}")
        self.leeway_coeff = leeway_coeff
        self.apparent_leeway = apparent_leeway

    def predict(
        self, force: ForceEstimate, speed_cmd: float, track_rad: float | None = None
    ) -> tuple[float, float]:
        """current + leeway, using whichever of the two is present."""
        wn, we, cn, ce, _ = _force_features(force, speed_cmd)
        if track_rad is None or not (math.isfinite(track_rad) and math.isfinite(speed_cmd)):
            return _checked((cn + self.leeway_coeff * wn, ce + self.leeway_coeff * we), self.name)
        tn, te = math.cos(track_rad), math.sin(track_rad)
        an, ae = wn - speed_cmd * tn, we - speed_cmd * te  # the air past the hull
        sn, se = -te, tn  # starboard of the track
        sway = self.apparent_leeway * math.hypot(an, ae) * (an * sn + ae * se)
        return _checked((cn + sway * sn, ce + sway * se), self.name)

    def describe(self) -> dict[str, Any]:
        """Name and leeway coefficients."""
        return {
            "name": self.name,
            "leeway_coeff": self.leeway_coeff,
            "apparent_leeway": self.apparent_leeway,
        }


@dataclass(frozen=True, slots=True)
class FitReport:
    """How well a fitted model explains held-out data."""

    n_samples: int
    n_splits: int
    cv_r2: float  # mean over folds, uniform over the two targets
    cv_rmse_m_s: float  # root of the mean squared error over folds and both targets
    cv_r2_folds: tuple[float, ...]
    grouped: bool  # folds were whole runs
    train_r2: float
    # The default model's RMSE on the same data: what training has to beat.
    default_rmse_m_s: float = math.nan

    @property
    def beats_default(self) -> bool:
        """True when the fit's held-out RMSE is below the default model's on the same data."""
        return self.cv_rmse_m_s < self.default_rmse_m_s

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        d = asdict(self)
        d["cv_r2_folds"] = list(self.cv_r2_folds)
        d["beats_default"] = self.beats_default
        return d


class LinearEffectModel(EffectModel):
    """A fitted scikit-learn linear Pipeline over `FEATURES`, with its metadata."""

    name = "linear"

    def __init__(self, pipeline: Any, metadata: Mapping[str, Any]) -> None:
        self.pipeline = pipeline
        self.metadata: dict[str, Any] = dict(metadata)

    def predict(
        self, force: ForceEstimate, speed_cmd: float, track_rad: float | None = None
    ) -> tuple[float, float]:
        """The pipeline's prediction for one force estimate; absent parts enter as zero.

        Trained on the features alone, it has no use for `track_rad`.
        """
        x = np.asarray([_force_features(force, speed_cmd)], dtype=np.float64)
        y = np.asarray(self.pipeline.predict(x), dtype=np.float64).reshape(-1)
        return _checked((float(y[0]), float(y[1])), self.name)

    def predict_many(self, X: FloatArray) -> FloatArray:
        """Vectorised prediction for an n×5 feature array."""
        return np.asarray(self.pipeline.predict(np.asarray(X, dtype=np.float64)), np.float64)

    @property
    def coefficients(self) -> tuple[FloatArray, FloatArray]:
        """(coef 2×5, intercept 2) in the units of the raw features (scaling undone)."""
        reg = self.pipeline[-1]
        coef = np.asarray(reg.coef_, dtype=np.float64)
        intercept = np.asarray(reg.intercept_, dtype=np.float64)
        if len(self.pipeline) > 1:
            scaler = self.pipeline[0]
            scale = np.asarray(scaler.scale_, dtype=np.float64)
            mean = np.asarray(scaler.mean_, dtype=np.float64)
            coef = coef / scale
            intercept = intercept - coef @ mean
        return coef, intercept

    def describe(self) -> dict[str, Any]:
        """Name, fit quality, data hash and creation time."""
        keep = (
            "created",
            "data_sha256",
            "n_samples",
            "cv_r2",
            "cv_rmse_m_s",
            "target_reference",
            "source",
        )
        return {"name": self.name, **{k: self.metadata[k] for k in keep if k in self.metadata}}

    def save(self, path: str | Path) -> Path:
        """Write the model and its metadata to a skops file; return the path."""
        payload = {"format": FORMAT, "model": self.pipeline, "metadata": json.dumps(self.metadata)}
        return dump_skops(payload, path, what="model", error=EffectModelError)


def dump_skops(payload: Any, path: str | Path, *, what: str, error: type[ValueError]) -> Path:
    """Write `payload` to a skops file atomically; an OSError becomes `error` naming `what`."""
    import skops.io as sio

    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        sio.dump(payload, tmp)
        # Atomic replace: a crash mid-write never leaves half a file where the daemon looks.
        tmp.replace(path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise error(f"{path}: cannot write the {what} file: {exc}") from exc
    return path


def load_skops(
    path: str | Path, *, what: str, trusted: frozenset[str], error: type[ValueError]
) -> Any:
    """Read a skops file, refusing any type skops does not trust and `trusted` does not name."""
    import skops.io as sio

    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise error(f"{path}: cannot read the {what} file: {exc}") from exc
    try:
        untrusted = sio.get_untrusted_types(data=data)
    except Exception as exc:
        # skops raises zipfile/JSON/key errors on garbage; all mean the same to the operator.
        raise error(f"{path}: not a readable skops file ({exc})") from exc
    refused = sorted(set(untrusted) - trusted)
    if refused:
        raise error(f"{path}: refusing a {what} file with untrusted types: {', '.join(refused)}")
    try:
        return sio.loads(data, trusted=sorted(trusted) or None)
    except Exception as exc:
        raise error(f"{path}: the {what} file is corrupt ({exc})") from exc


def data_sha256(X: FloatArray, Y: FloatArray) -> str:
    """A hash of the training data, to tell which logs a model came from."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(X, dtype="<f8").tobytes())
    h.update(np.ascontiguousarray(Y, dtype="<f8").tobytes())
    return h.hexdigest()


def _check_xy(X: Any, Y: Any) -> tuple[FloatArray, FloatArray]:
    Xa = np.asarray(X, dtype=np.float64)
    Ya = np.asarray(Y, dtype=np.float64)
    if Xa.ndim != 2 or Xa.shape[1] != len(FEATURES):
        raise EffectModelError(f"X must be n×{len(FEATURES)} ({', '.join(FEATURES)})")
    if Ya.ndim != 2 or Ya.shape[1] != len(TARGETS) or Ya.shape[0] != Xa.shape[0]:
        raise EffectModelError(f"Y must be n×{len(TARGETS)} with as many rows as X")
    if not (np.isfinite(Xa).all() and np.isfinite(Ya).all()):
        raise EffectModelError("training data contains non-finite values")
    return Xa, Ya


def prior_coefficients(leeway_coeff: float | None) -> FloatArray:
    """The default model as a 2×5 coefficient matrix (zeros for None): the fit's prior."""
    c = np.zeros((len(TARGETS), len(FEATURES)), dtype=np.float64)
    if leeway_coeff is not None:
        c[0, 0] = c[1, 1] = leeway_coeff
        c[0, 2] = c[1, 3] = 1.0
    return c


def _fit_pipeline(X: FloatArray, Y: FloatArray, alpha: float, prior: FloatArray) -> Any:
    from sklearn.linear_model import LinearRegression, Ridge
    from sklearn.pipeline import Pipeline

    reg = Ridge(alpha=alpha) if alpha > 0 else LinearRegression()
    # Fit what the prior does not explain, then fold the prior back into the coefficients:
    # the ridge penalty then pulls towards the physics, not towards zero, and the saved
    # model is one plain linear map.
    reg.fit(X, Y - X @ prior.T)
    reg.coef_ = np.asarray(reg.coef_, dtype=np.float64) + prior
    return Pipeline([("reg", reg)])


def fit_effect_model(
    X: Any,
    Y: Any,
    *,
    groups: Sequence[int] | npt.NDArray[np.int64] | None = None,
    ridge_alpha: float = 10.0,
    prior_leeway: float | None = 0.03,
    n_splits: int = 5,
    min_samples: int = 20,
    source: str | None = None,
    reference: str = "commanded",
) -> tuple[LinearEffectModel, FitReport]:
    """Fit the linear effect model with a cross-validated report.

    A ridge regression on the raw features (all in m/s, so no scaling), shrunk towards the
    default model (current + `prior_leeway` × wind; None shrinks towards zero) rather than
    towards zero: a force that hardly varied in the logs keeps its physical coefficient
    instead of an arbitrary one. `ridge_alpha` is in samples × (m/s)²: a feature whose
    variance × n is well above it is fitted freely; 0 gives ordinary least squares.
    """
    from sklearn import __version__ as sklearn_version
    from sklearn.metrics import mean_squared_error, r2_score
    from sklearn.model_selection import GroupKFold, KFold

    if not (math.isfinite(ridge_alpha) and ridge_alpha >= 0):
        raise EffectModelError(f"ridge_alpha must be finite and non-negative, got {ridge_alpha}")
    Xa, Ya = _check_xy(X, Y)
    n = Xa.shape[0]
    if n < min_samples:
        raise EffectModelError(f"only {n} usable samples; need at least {min_samples}")
    prior = prior_coefficients(prior_leeway)

    g = None if groups is None else np.asarray(groups)
    grouped = g is not None and len(np.unique(g)) >= 2
    if grouped and g is not None:
        k = min(n_splits, len(np.unique(g)))
        splits = list(GroupKFold(n_splits=k).split(Xa, Ya, g))
    else:
        k = min(n_splits, n // 2)
        splits = list(KFold(n_splits=k, shuffle=False).split(Xa))
    r2s: list[float] = []
    sq_err = 0.0
    count = 0
    for train_idx, test_idx in splits:
        m = _fit_pipeline(Xa[train_idx], Ya[train_idx], ridge_alpha, prior)
        pred = m.predict(Xa[test_idx])
        r2s.append(float(r2_score(Ya[test_idx], pred)))
        sq_err += float(mean_squared_error(Ya[test_idx], pred)) * len(test_idx)
        count += len(test_idx)
    pipeline = _fit_pipeline(Xa, Ya, ridge_alpha, prior)
    default = Xa @ prior_coefficients(0.03).T
    report = FitReport(
        n_samples=n,
        n_splits=len(splits),
        cv_r2=float(np.mean(r2s)),
        cv_rmse_m_s=math.sqrt(sq_err / count),
        cv_r2_folds=tuple(r2s),
        grouped=grouped,
        train_r2=float(r2_score(Ya, pipeline.predict(Xa))),
        default_rmse_m_s=float(np.sqrt(mean_squared_error(Ya, default))),
    )
    metadata = {
        "format": FORMAT,
        "features": list(FEATURES),
        "targets": list(TARGETS),
        "sklearn_version": sklearn_version,
        "companiond_version": __version__,
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "data_sha256": data_sha256(Xa, Ya),
        "n_samples": n,
        "cv_r2": report.cv_r2,
        "cv_rmse_m_s": report.cv_rmse_m_s,
        "default_rmse_m_s": report.default_rmse_m_s,
        "ridge_alpha": ridge_alpha,
        "prior_leeway": prior_leeway,
        "source": source,
        "target_reference": reference,
    }
    return LinearEffectModel(pipeline, metadata), report


def _type_name(obj: Any) -> str:
    t = type(obj)
    return f"{t.__module__}.{t.__qualname__}"


def load_effect_model(path: str | Path) -> LinearEffectModel:
    """Load a skops model file, refusing untrusted types, wrong features or corruption."""
    path = Path(path)
    payload = load_skops(path, what="model", trusted=TRUSTED_EXTRA_TYPES, error=EffectModelError)
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise EffectModelError(f"{path}: not a companiond effect model ({FORMAT})")
    try:
        metadata = json.loads(payload["metadata"])
    except (KeyError, TypeError, json.JSONDecodeError) as exc:
        raise EffectModelError(f"{path}: the model's metadata is missing or corrupt") from exc
    if not isinstance(metadata, dict):
        raise EffectModelError(f"{path}: the model's metadata is not an object")
    if metadata.get("features") != list(FEATURES):
        raise EffectModelError(
            f"{path}: feature names {metadata.get('features')} do not match {list(FEATURES)}"
        )
    if metadata.get("targets") != list(TARGETS):
        raise EffectModelError(
            f"{path}: target names {metadata.get('targets')} do not match {list(TARGETS)}"
        )
    # A fit that lost to the default model on its own held-out data would fly worse than
    # no file at all (bench/tracking.py's (D): 1.89x the calm floor in hard weather, where
    # the default flew 1.29x): refused, so the daemon flies the default and says why.
    cv = finite_number(metadata.get("cv_rmse_m_s"))
    default = finite_number(metadata.get("default_rmse_m_s"))
    if cv is not None and default is not None and cv >= default:
        raise EffectModelError(
            f"{path}: on held-out data the fit (RMSE {cv:.3f} m/s) does not beat the default "
            f"model ({default:.3f} m/s); retrain on logs that vary the forces more (the "
            "calibration star's headings), or leave [control] effect_model unset"
        )
    pipeline = payload.get("model")
    steps = getattr(pipeline, "steps", None)
    if _type_name(pipeline) != "sklearn.pipeline.Pipeline" or not steps:
        raise EffectModelError(f"{path}: the model is a {_type_name(pipeline)}, not a Pipeline")
    for _, step in steps:
        if _type_name(step) not in ALLOWED_STEPS:
            raise EffectModelError(f"{path}: unexpected model step {_type_name(step)}")
    n_in = getattr(steps[-1][1], "n_features_in_", None)
    if n_in != len(FEATURES):
        raise EffectModelError(f"{path}: the model takes {n_in} features, not {len(FEATURES)}")
    model = LinearEffectModel(pipeline, metadata)
    try:
        model.predict_many(np.zeros((1, len(FEATURES))))
    except Exception as exc:
        raise EffectModelError(f"{path}: the model does not predict ({exc})") from exc
    log.info(
        "loaded effect model %s (%s samples, R² %s)",
        path,
        metadata.get("n_samples"),
        metadata.get("cv_r2"),
    )
    return model


def finite_number(v: Any) -> float | None:
    """`v` as a float when it is a finite number (not a bool), else None."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    f = float(v)
    return f if math.isfinite(f) else None
