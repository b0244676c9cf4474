"""`companiond calibrate`: the instruments' corrections from control-off recorded runs.

The current over ground is the same on every heading, and so is the true wind; the
instruments are wrong by the same scale, offset and mounting angle on every heading. GNSS
is the reference: velocity over ground ``v`` (NED), heading ``ψ``. The corrections are
the ones `[calibration.<port>]` holds: true water speed along a wheel's axis ``= s·x + o``
for its reading ``x``; true apparent air motion ``= g·u``, ``g = k·e^{iδ}`` (speed factor
``k``, angle offset ``δ``), for the raw apparent wind ``u`` (the air's motion relative to
the hull, rotated to NED, as the complex number north + i·east). With ``b`` a wheel axis's
unit vector in NED (the bow, or starboard), ``c`` the current and ``W`` the true air motion:

    wheel:       s·x + o = (v − c)·b     →  x = a·(v·b) − (a·c)·b + β,  a = 1/s, β = −o/s
    anemometer:  g·u = W − v             →  u = h·W − h·v,              h = 1/g

Each is linear in its unknowns (``a``, ``β``, ``a·c`` per axis; ``h``, ``h·W``), with one
``c`` and one ``W`` per log given (or per `current_window_s`). The noisy instrument is the
dependent variable, GNSS the regressor, so neither reading noise nor gusts nor the
current's changes bias the factors (a regression on a noisy regressor shrinks its
slope). Ordinary least squares (numpy); the covariance is the residual variance times
``(XᵀX)⁻¹``, inflated by the residuals' integrated autocorrelation (gusts and the current
are not white noise); the 1σ printed come from it through the reciprocals.

What the equations can and cannot see:
* GNSS is the reference. A common scale of the wheels *and* the GNSS velocity (or of the
  anemometer and the GNSS) scales ``c``, ``W``, ``s`` and ``k`` together and leaves every
  residual the same: it is not observable, and calibrate assumes GNSS is right.
* A wheel offset rotates with the hull, the current does not: they separate only when the
  headings differ (the calibration star's 45° steps). On one heading they trade off exactly;
  so do ``W`` and ``g``. Fewer than `MIN_SECTORS` 45° heading sectors is an error.
* A wheel's scale and its offset separate only when that wheel's speed varies: legs flown
  at one water speed fix ``s·x + o`` at that speed alone. The transverse wheel reads leeway,
  a few tenths of a m/s, and ``v·b`` across the hull is then mostly the current, which the
  current's own columns explain: its scale is seldom observable, nor matters much, for the
  same reason. A current that changes along the track is, to that axis, noise in its
  regressor: the transverse scale comes out pulled towards 1 (the sim: 0.96 for 0.87),
  which its 1σ does not include. A correction whose 1σ exceeds `SIGMA_LIMITS` is held at
  identity (and said so, with why) and the rest refitted: what is printed is what the logs
  support.
* A veering, gusting wind is one more unknown the star cannot average away in a few
  minutes: the anemometer's 1σ says how much; `current_window_s` lets W (and c) follow it.
* The angle offset is relative to the heading the autopilot reports: an anemometer
  mounting error and a compass error are one and the same rotation to these equations.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from companiond import geo
from companiond.config import CalibrationConfig
from companiond.samplelog import RecorderError, read_located

Array = npt.NDArray[np.float64]

# Control modes that leave the boat to the autopilot: the runs calibrate may use.
CONTROL_OFF = ("off", "shadow")
# A reading is paired with the first sample that saw it, if no older than this (s).
MAX_READING_AGE_S = 0.25
# Turning faster than this (deg/s) the reading and the heading are too far apart in time.
MAX_TURN_RATE_DEG_S = 6.0
# The heading diversity asked for: readings in at least this many 45° sectors, each with
# at least MIN_SECTOR_SHARE of them.
MIN_SECTORS = 3
MIN_SECTOR_SHARE = 0.04
MIN_READINGS = 40
# A correction within this many 1σ of identity is not shown by the logs: held at identity.
# Flying it would add its own error (σ) to nothing: on the bench's star the anemometer
# factor came out 1.09 ± 0.06 for a truth of 1.0, and flown it cost 8 % of max error.
MIN_SIGNIFICANCE = 2.0
# A correction whose 1σ would exceed this is not observable from the logs: held at identity.
SIGMA_LIMITS: dict[str, float] = {
    "water_longitudinal_scale": 0.03,
    "water_longitudinal_offset_m_s": 0.05,
    "water_transverse_scale": 0.1,
    "water_transverse_offset_m_s": 0.05,
    "wind_angle_offset_deg": 5.0,
    "wind_speed_factor": 0.08,
}
IDENTITY: dict[str, float] = CalibrationConfig().model_dump()
# Why each is not observable, when it is not.
HOLD_WHY: dict[str, str] = {
    "water_longitudinal_scale": "not observable from these logs",
    "water_longitudinal_offset_m_s": "the wheel's speed hardly varies: scale and offset "
    "trade off (legs at two speeds separate them); the offset is held",
    "water_transverse_scale": "the transverse wheel reads leeway only: its scale is not seen",
    "water_transverse_offset_m_s": "the headings do not separate it from the current",
    "wind_angle_offset_deg": "not observable: the true wind's gusts and veer during the run "
    "outweigh what its headings separate (a longer star, or a steadier day)",
    "wind_speed_factor": "not observable: the true wind's gusts and veer during the run "
    "outweigh what its headings separate (a longer star, or a steadier day)",
}
# When the logs cannot tell several apart at all, hold them in this order (last first).
HOLD_FIRST = (
    "water_longitudinal_scale",
    "water_transverse_offset_m_s",
    "water_longitudinal_offset_m_s",
    "water_transverse_scale",
)


class CalibrationError(ValueError):
    """Logs calibrate cannot use: the message says which file and line, and why."""


@dataclass(frozen=True, slots=True)
class WaterRow:
    """One paddle-wheel reading with the GNSS velocity and heading it was taken at."""

    run: int  # which current it sees (log argument, or time window)
    t: float  # monotonic arrival time (s)
    vn: float
    ve: float
    heading: float
    longitudinal: float
    transverse: float | None  # None: VHW, one wheel


@dataclass(frozen=True, slots=True)
class WindRow:
    """One apparent-wind reading with the GNSS velocity and heading it was taken at."""

    run: int
    t: float
    vn: float
    ve: float
    heading: float
    angle: float  # raw, from the bow, where the air comes from (rad)
    speed: float  # raw, m/s


@dataclass
class Observations:
    """What the logs hold for calibration: rows by port, and what was skipped."""

    water: dict[str, list[WaterRow]] = field(default_factory=dict)
    wind: dict[str, list[WindRow]] = field(default_factory=dict)
    samples: int = 0
    skipped_turning: int = 0
    skipped_stale: int = 0
    runs: int = 0


@dataclass(frozen=True, slots=True)
class Estimate:
    """One correction: its value, its 1σ, and whether the logs could see it."""

    name: str
    value: float
    sigma: float | None  # None when held
    held: bool = False
    why: str | None = None  # why it is held
    # Held as not distinguishable from none: what the logs gave, value and 1σ.
    found: tuple[float, float] | None = None

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {
            "value": self.value,
            "sigma": self.sigma,
            "held": self.held,
            "why": self.why,
            "found": None if self.found is None else list(self.found),
        }


@dataclass(frozen=True, slots=True)
class Fit:
    """The corrections of one port's instrument, with the nuisances found beside them."""

    port: str
    instrument: str  # "water" or "wind"
    estimates: list[Estimate]
    readings: int
    residual_m_s: float  # RMS per axis
    inflation: float  # the autocorrelation factor applied to the covariance
    nuisance: list[tuple[float, float]]  # per run: current (water) or true air motion (wind)
    # The anemometer's fit: the true wind's random walk the logs made most likely (m/s/√s).
    walk_m_s: float | None = None


# -- reading the logs ------------------------------------------------------------------------


def _num(rec: dict[str, Any], key: str, where: str) -> float | None:
    v = rec.get(key)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise CalibrationError(f"{where}: {key} = {v!r} is not a number")
    return float(v)


def _reading(rec: dict[str, Any], key: str, where: str) -> dict[str, Any] | None:
    v = rec.get(key)
    if v is None:
        return None
    if not isinstance(v, dict):
        raise CalibrationError(f"{where}: {key} = {v!r} is not an object")
    return v


def _port(reading: dict[str, Any], default: str | None, where: str, what: str) -> str:
    port = reading.get("port", default)
    if not isinstance(port, str) or not port:
        raise CalibrationError(
            f"{where}: the {what} reading names no port and the log's header names more or "
            "fewer than one sensor; give --wind-port and --water-port"
        )
    return port


def _sector_report(headings: Sequence[float]) -> tuple[int, str]:
    counts = np.bincount(
        (np.round(np.degrees(np.asarray(headings)) / 45.0).astype(int) % 8), minlength=8
    )
    need = max(1, int(MIN_SECTOR_SHARE * len(headings)))
    good = int(np.sum(counts >= need))
    seen = ", ".join(f"{45 * i}° {n}" for i, n in enumerate(counts) if n)
    return good, seen or "none"


def read_observations(
    logs: Sequence[Path | str],
    *,
    wind_port: str | None = None,
    water_port: str | None = None,
    current_window_s: float | None = None,
    progress: Callable[[str], None] | None = None,
) -> Observations:
    """Pair each raw reading of control-off runs with its GNSS velocity and heading."""
    obs = Observations()
    say = progress or (lambda _m: None)
    last_say = time.monotonic()
    lines = 0
    for run_index, log in enumerate(logs):
        default_port: str | None = None
        seen: dict[tuple[str, str], tuple[Any, ...]] = {}
        prev: tuple[float, float] | None = None  # (mono, heading) of the last sample
        t0: float | None = None
        try:
            located = list(read_located([log], strict=True))
        except RecorderError as exc:
            raise CalibrationError(str(exc)) from exc
        if not located:
            raise CalibrationError(f"{log}: no records (an empty log?)")
        windows: set[int] = set()
        for path, line, rec in located:
            lines += 1
            if time.monotonic() - last_say > 1.0:
                last_say = time.monotonic()
                say(f"read {lines} lines ({path.name}); {obs.samples} samples so far")
            where = f"{path}:{line}"
            kind = rec.get("type")
            if kind == "header":
                sensors = rec.get("sensors")
                if isinstance(sensors, list) and len(sensors) == 1:
                    default_port = str(sensors[0])
                continue
            if kind != "sample":
                continue
            mode = rec.get("control_mode")
            if mode is not None and mode not in CONTROL_OFF:
                raise CalibrationError(
                    f"{where}: control_mode {mode!r}: calibrate needs runs flown with control "
                    f"off ({' or '.join(CONTROL_OFF)}); a run with control on is no use to it"
                )
            obs.samples += 1
            mono = _num(rec, "mono", where)
            vn, ve = _num(rec, "vn", where), _num(rec, "ve", where)
            psi = _num(rec, "heading_rad", where)
            if mono is None or vn is None or ve is None or psi is None:
                prev = None
                continue
            if not all(math.isfinite(x) for x in (mono, vn, ve, psi)):
                prev = None
                continue
            turning = False
            if prev is not None and mono > prev[0]:
                rate = abs(geo.wrap_pi(psi - prev[1])) / (mono - prev[0])
                turning = math.degrees(rate) > MAX_TURN_RATE_DEG_S
            prev = (mono, psi)
            if t0 is None:
                t0 = mono
            window = 0 if current_window_s is None else int((mono - t0) // current_window_s)
            run = run_index * 100_000 + window
            windows.add(run)
            for key, what in (("water_vbw", "water"), ("water", "water"), ("wind_app", "wind")):
                r = _reading(rec, key, where)
                if r is None:
                    continue
                if key == "water" and rec.get("water_vbw") is not None:
                    continue  # the VBW it repeats, or a VHW that says less
                if what == "wind" and r.get("reference") != "R":
                    continue  # true wind is the instrument's own sum; see the module doc
                values = tuple(
                    r.get(k)
                    for k in ("angle_rad", "speed_m_s", "longitudinal_m_s", "transverse_m_s")
                )
                age = _num(r, "age_s", where)
                if age is None:
                    continue
                port = _port(r, default_port, where, what)
                ident = (what, port)
                arrived = mono - age
                if ident in seen and seen[ident] == (*values, round(arrived, 2)):
                    continue  # the same reading, seen by a later tick
                seen[ident] = (*values, round(arrived, 2))
                if age > MAX_READING_AGE_S:
                    obs.skipped_stale += 1
                    continue
                if turning:
                    obs.skipped_turning += 1
                    continue
                if what == "water":
                    p = water_port or port
                    lon = _num(r, "longitudinal_m_s", where)
                    tr = _num(r, "transverse_m_s", where)
                    if lon is None or not math.isfinite(lon):
                        continue
                    obs.water.setdefault(p, []).append(WaterRow(run, arrived, vn, ve, psi, lon, tr))
                elif what == "wind":
                    p = wind_port or port
                    ang, spd = _num(r, "angle_rad", where), _num(r, "speed_m_s", where)
                    if ang is None or spd is None or not (math.isfinite(ang + spd)):
                        continue
                    obs.wind.setdefault(p, []).append(WindRow(run, arrived, vn, ve, psi, ang, spd))
        obs.runs += len(windows)
    if obs.samples == 0:
        raise CalibrationError(f"{', '.join(map(str, logs))}: no samples in the log(s)")
    return obs


# -- the least squares ----------------------------------------------------------------------


def _autocorr_inflation(residuals: Array, max_lag: int = 400) -> float:
    """1 + 2 Σ ρ_k over the lags until ρ falls below 0.05: how much less the data know."""
    r = residuals - residuals.mean()
    denom = float(r @ r)
    if denom <= 0.0 or len(r) < 4:
        return 1.0
    total = 1.0
    for k in range(1, min(max_lag, len(r) // 4)):
        rho = float(r[:-k] @ r[k:]) / denom
        if rho < 0.05:
            break
        total += 2.0 * rho
    return total


@dataclass(frozen=True, slots=True)
class _Solved:
    theta: Array
    cov: Array
    residual_rms: float
    inflation: float


def _solve(x: Array, y: Array, order: Sequence[npt.NDArray[np.intp]]) -> _Solved:
    """OLS, its covariance inflated by the residuals' autocorrelation (`order`: their time
    series); an infinite covariance when the columns are (nearly) dependent."""
    p = x.shape[1]
    theta = np.asarray(np.linalg.lstsq(x, y, rcond=None)[0], dtype=np.float64)
    resid = y - x @ theta
    s2 = float(resid @ resid) / max(1, len(y) - p)
    inflation = max(1.0, float(np.mean([_autocorr_inflation(resid[i]) for i in order])))
    # Columns scaled to unit norm, so the test is of their dependence, not of their units.
    norms = np.linalg.norm(x, axis=0)
    xtx = x.T @ x
    if np.any(norms == 0) or np.linalg.cond(xtx / np.outer(norms, norms)) > 1e8:
        return _Solved(theta, np.full((p, p), np.inf), math.sqrt(s2), inflation)
    return _Solved(theta, np.linalg.inv(xtx) * s2 * inflation, math.sqrt(s2), inflation)


def _significance(name: str, value: float, sigma: float) -> float:
    """How many 1σ the correction is from none."""
    if not (math.isfinite(sigma) and sigma > 0):
        return math.inf
    return abs(value - IDENTITY[name]) / sigma


def _insignificant_why(name: str, value: float, sigma: float) -> str:
    return (
        f"not distinguishable from none: {value:.4g} ± {sigma:.2g} (1σ) is within "
        f"{MIN_SIGNIFICANCE:g}σ of {IDENTITY[name]:g}"
    )


def _heading_check(port: str, what: str, headings: Sequence[float]) -> None:
    if len(headings) < MIN_READINGS:
        raise CalibrationError(
            f"{what} ({port}): {len(headings)} usable readings; calibrate needs at least "
            f"{MIN_READINGS} (fly the calibration star: companiond plan calibration)"
        )
    good, seen = _sector_report(headings)
    if good < MIN_SECTORS:
        raise CalibrationError(
            f"{what} ({port}): too little heading diversity: readings by heading {seen}; "
            f"calibrate needs at least {MIN_SECTORS} headings 45° apart, each with "
            f"{100 * MIN_SECTOR_SHARE:.0f}% of the readings (fly `companiond plan "
            "calibration`: the same current and wind seen on headings 45° apart is what "
            "separates them from the instruments' errors)"
        )


def _run_columns(runs: Sequence[int]) -> tuple[dict[int, int], int]:
    ids = sorted(set(runs))
    return {r: i for i, r in enumerate(ids)}, len(ids)


def _time_order(rows: Sequence[WaterRow] | Sequence[WindRow]) -> list[npt.NDArray[np.intp]]:
    """Row indices in time order within each run: the residuals' series."""
    runs = np.array([r.run for r in rows])
    t = np.array([r.t for r in rows])
    return [np.flatnonzero(runs == k)[np.argsort(t[runs == k])] for k in sorted(set(runs))]


@dataclass(frozen=True, slots=True)
class _AxisResult:
    estimates: list[Estimate]
    currents: list[tuple[float, float]]
    residual_m_s: float
    inflation: float


def _fit_axis(axis: str, rows: Sequence[WaterRow], held: dict[str, str]) -> _AxisResult:
    """One wheel, as the reading it gives for the GNSS velocity along its axis.

    The wheel's reading x is the noisy one, so it is the dependent variable (GNSS is not
    noise-free, but far less noisy): with b the axis's unit vector in NED,
        s·x + o = v·b − c·b   →   x = a·(v·b) − (a·c)·b + β,   a = 1/s, β = −o/s
    linear in a, β and a·c (one c per run)."""
    scale, offset = f"water_{axis}_scale", f"water_{axis}_offset_m_s"
    col, nruns = _run_columns([r.run for r in rows])
    held = dict(held)
    found: dict[str, tuple[float, float]] = {}
    x_read = np.array([r.longitudinal if axis == "longitudinal" else r.transverse for r in rows])
    psi = np.array([r.heading for r in rows])
    bn, be = (np.cos(psi), np.sin(psi)) if axis == "longitudinal" else (-np.sin(psi), np.cos(psi))
    vb = np.array([r.vn for r in rows]) * bn + np.array([r.ve for r in rows]) * be
    runs = np.zeros((len(rows), 2 * nruns))
    for i, r in enumerate(rows):
        runs[i, 2 * col[r.run]], runs[i, 2 * col[r.run] + 1] = -bn[i], -be[i]
    order = _time_order(rows)
    while True:
        free_scale, free_offset = scale not in held, offset not in held
        cols = [runs]
        if free_scale:
            cols.insert(0, vb[:, None])
        if free_offset:
            cols.append(np.ones((len(rows), 1)))
        target = x_read - (0.0 if free_scale else vb)
        solved = _solve(np.hstack(cols), target, order)
        th, cov = solved.theta, solved.cov
        a = float(th[0]) if free_scale else 1.0
        values: dict[str, tuple[float, float]] = {}
        if free_scale:
            values[scale] = (1.0 / a, math.sqrt(cov[0, 0]) / a**2 if a else math.inf)
            if not math.isfinite(values[scale][0]):
                values[scale] = (1.0, math.inf)
        if free_offset:
            beta = float(th[-1])
            if free_scale:
                jac = np.array([beta / a**2, -1.0 / a])
                sub = cov[np.ix_([0, -1], [0, -1])]
                var = float(jac @ sub @ jac) if np.all(np.isfinite(sub)) else math.inf
                values[offset] = (-beta / a, math.sqrt(max(0.0, var)))
            else:
                values[offset] = (-beta, math.sqrt(cov[-1, -1]))
        ratios = {
            n: (sig / SIGMA_LIMITS[n] if math.isfinite(sig) else math.inf)
            for n, (_, sig) in values.items()
        }
        bad = [n for n, r in ratios.items() if r > 1.0]
        if bad:
            worst = max(bad, key=lambda n: (ratios[n], HOLD_FIRST.index(n)))
            sig = values[worst][1]
            held[worst] = f"{HOLD_WHY[worst]}" + (
                f" (1σ would be {sig:.3g})"
                if math.isfinite(sig)
                else " (the logs cannot separate it)"
            )
            continue
        z = {n: _significance(n, *values[n]) for n in values}
        weak = [n for n, zn in z.items() if zn < MIN_SIGNIFICANCE]
        if not weak:
            break
        least = min(weak, key=lambda n: z[n])
        held[least] = _insignificant_why(least, *values[least])
        found[least] = values[least]
    estimates = [
        Estimate(n, IDENTITY[n], None, True, held[n], found.get(n))
        if n in held
        else Estimate(n, values[n][0], values[n][1])
        for n in (scale, offset)
    ]
    first = 1 if free_scale else 0
    currents = [
        (float(th[first + 2 * k]) / a, float(th[first + 2 * k + 1]) / a) for k in range(nruns)
    ]
    return _AxisResult(estimates, currents, solved.residual_rms, solved.inflation)


def fit_water(port: str, rows: Sequence[WaterRow]) -> Fit:
    """Each wheel's scale and offset (and the current of each run), axis by axis."""
    _heading_check(port, "water speed", [r.heading for r in rows])
    long_ = _fit_axis("longitudinal", rows, {})
    across = [r for r in rows if r.transverse is not None]
    if across:
        trans = _fit_axis("transverse", across, {})
        trans_estimates = trans.estimates
    else:
        why = "no transverse wheel (VHW only)"
        trans_estimates = [
            Estimate("water_transverse_scale", 1.0, None, True, why),
            Estimate("water_transverse_offset_m_s", 0.0, None, True, why),
        ]
    return Fit(
        port,
        "water",
        long_.estimates + trans_estimates,
        len(rows),
        long_.residual_m_s,
        long_.inflation,
        long_.currents,
    )


# The true wind's random walk (m/s per √s) and the reading noise (m/s) fit_wind tries: the
# pair the logs make most likely flies. The sim's paper weather (gusts 15 % of 7 m/s over
# 8 s, veer 8° over 30 s) comes out at 0.5 and 0.3; a steady wind at the smallest walk.
WIND_WALKS_M_S = (0.01, 0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 0.8, 1.2)
WIND_NOISES_M_S = (0.1, 0.2, 0.3, 0.45, 0.7, 1.0)
_WIND_PRIOR_VAR = 1.0e4  # the true wind's variance at the start of each run ((m/s)²)


def _apparent_vector(r: WindRow) -> complex:
    """The raw air motion relative to the hull, rotated to NED, as north + i·east."""
    return (
        -r.speed
        * complex(math.cos(r.angle), math.sin(r.angle))
        * complex(math.cos(r.heading), math.sin(r.heading))
    )


@dataclass(frozen=True, slots=True)
class _WindKalman:
    """Every (walk, noise) pair's filter run: the final states, covariances, likelihoods."""

    x: Array  # (G, 4): h_r, h_i, (h·W)_n, (h·W)_e
    cov: Array  # (G, 4, 4)
    loglik: Array  # (G,)
    innovation_rms: Array  # (G,) per axis
    winds: list[Array]  # per run: (G, 2) the mean of the filtered h·W over it


def _wind_kalman(rows: Sequence[WindRow], walks: Array, noises: Array) -> _WindKalman:
    """One Kalman filter per (walk, noise) pair, run side by side over the readings.

    State (h_r, h_i, P_n, P_e) with P = h·W: the readings ``u = P − h·v`` are linear in it.
    h is constant (prior: no correction, 1σ 1), P a random walk of ``walk·|h|``≈``walk``
    per √s, restarted at every run."""
    g = len(walks)
    x = np.zeros((g, 4))
    x[:, 0] = 1.0
    cov = np.tile(np.diag([1.0, 1.0, _WIND_PRIOR_VAR, _WIND_PRIOR_VAR]), (g, 1, 1))
    q2 = walks**2
    r2 = noises**2
    eye2 = np.eye(2)
    loglik = np.zeros(g)
    sq = np.zeros(g)
    winds: list[Array] = []
    run: int | None = None
    t_prev = 0.0
    w_sum = np.zeros((g, 2))
    w_n = 0
    for r in rows:
        if r.run != run:
            if run is not None:
                winds.append(w_sum / max(w_n, 1))
            w_sum[:], w_n = 0.0, 0
            run = r.run
            x[:, 2:] = 0.0
            cov[:, 2:, :] = 0.0
            cov[:, :, 2:] = 0.0
            cov[:, 2, 2] = cov[:, 3, 3] = _WIND_PRIOR_VAR
        else:
            dt = max(r.t - t_prev, 0.0)
            cov[:, 2, 2] += q2 * dt
            cov[:, 3, 3] += q2 * dt
        t_prev = r.t
        u = _apparent_vector(r)
        h = np.array([[-r.vn, r.ve, 1.0, 0.0], [-r.ve, -r.vn, 0.0, 1.0]])
        nu = np.array([u.real, u.imag])[None, :] - x @ h.T  # (G, 2)
        ph = cov @ h.T  # (G, 4, 2)
        s_cov = h @ ph + r2[:, None, None] * eye2  # (G, 2, 2)
        s_inv = np.linalg.inv(s_cov)
        loglik -= 0.5 * (np.einsum("gi,gij,gj->g", nu, s_inv, nu) + np.log(np.linalg.det(s_cov)))
        sq += np.einsum("gi,gi->g", nu, nu)
        gain = ph @ s_inv  # (G, 4, 2)
        x = x + np.einsum("gij,gj->gi", gain, nu)
        cov = cov - gain @ np.transpose(ph, (0, 2, 1))
        cov = 0.5 * (cov + np.transpose(cov, (0, 2, 1)))
        w_sum += x[:, 2:]
        w_n += 1
    winds.append(w_sum / max(w_n, 1))
    rms = np.sqrt(sq / max(1, 2 * len(rows)))
    return _WindKalman(x, cov, loglik, rms, winds)


def fit_wind(port: str, rows: Sequence[WindRow]) -> Fit:
    """The anemometer's speed factor and angle offset (and the true wind of each run).

    The raw air motion relative to the hull, rotated to NED, as a complex number u, is the
    reading (the anemometer is the noisy one, and the gusts are in it too):
        g·u = W − v   →   u = h·W − h·v,   h = 1/g = e^{−iδ}/k
    linear in h and h·W. The true wind is not one per run: it gusts and veers, and a star
    of a few minutes cannot average that out. It is a random walk under a Kalman filter,
    so what separates h from W is how the apparent wind changes as the boat's velocity
    turns, against how much the wind itself changes meanwhile; the walk and the reading
    noise are the pair (of `WIND_WALKS_M_S` × `WIND_NOISES_M_S`) the readings make most
    likely. A steady wind picks the smallest walk: one W per run, least squares."""
    _heading_check(port, "apparent wind", [r.heading for r in rows])
    ordered = sorted(rows, key=lambda r: (r.run, r.t))
    walks = np.repeat(np.array(WIND_WALKS_M_S), len(WIND_NOISES_M_S))
    noises = np.tile(np.array(WIND_NOISES_M_S), len(WIND_WALKS_M_S))
    kf = _wind_kalman(ordered, walks, noises)
    best = int(np.argmax(kf.loglik))
    hr, hi = float(kf.x[best, 0]), float(kf.x[best, 1])
    mag = math.hypot(hr, hi)
    if not (mag > 0 and np.all(np.isfinite(kf.cov[best]))):
        raise CalibrationError(
            f"apparent wind ({port}): the anemometer's factor and offset are not observable "
            "from these logs (the true wind and the instrument trade off exactly)"
        )
    jac = np.array([[-hr / mag**3, -hi / mag**3], [hi / mag**2, -hr / mag**2]])
    cov = jac @ kf.cov[best, :2, :2] @ jac.T
    estimates = []
    for name, value, sigma in (
        (
            "wind_angle_offset_deg",
            -math.degrees(math.atan2(hi, hr)),
            math.degrees(math.sqrt(max(0.0, cov[1, 1]))),
        ),
        ("wind_speed_factor", 1.0 / mag, math.sqrt(max(0.0, cov[0, 0]))),
    ):
        if sigma > SIGMA_LIMITS[name]:
            why = f"{HOLD_WHY[name]} (1σ would be {sigma:.3g})"
            estimates.append(Estimate(name, IDENTITY[name], None, True, why))
        elif _significance(name, value, sigma) < MIN_SIGNIFICANCE:
            why = _insignificant_why(name, value, sigma)
            estimates.append(Estimate(name, IDENTITY[name], None, True, why, (value, sigma)))
        else:
            estimates.append(Estimate(name, value, sigma))
    h = complex(hr, hi)
    winds = []
    for w_run in kf.winds:
        w = complex(float(w_run[best, 0]), float(w_run[best, 1])) / h
        winds.append((w.real, w.imag))
    return Fit(
        port,
        "wind",
        estimates,
        len(rows),
        float(kf.innovation_rms[best]),
        1.0,
        winds,
        walk_m_s=float(walks[best]),
    )


def calibrate(obs: Observations) -> list[Fit]:
    """Every port's fit; CalibrationError when there is nothing to fit."""
    if not obs.water and not obs.wind:
        raise CalibrationError(
            f"no usable wind or water-speed readings in {obs.samples} samples "
            f"({obs.skipped_turning} taken while turning, {obs.skipped_stale} too old)"
        )
    fits = [fit_water(p, rows) for p, rows in sorted(obs.water.items())]
    fits += [fit_wind(p, rows) for p, rows in sorted(obs.wind.items())]
    return fits


# -- output ----------------------------------------------------------------------------------


def _fmt_value(name: str, value: float) -> str:
    return f"{value:.2f}" if name.endswith("_deg") else f"{value:.4f}"


def toml_snippet(fits: Iterable[Fit]) -> str:
    """The `[calibration.<port>]` lines, each value with its 1σ (or why held) as a comment."""
    by_port: dict[str, list[Estimate]] = {}
    for f in fits:
        by_port.setdefault(f.port, []).extend(f.estimates)
    out: list[str] = []
    for port, estimates in by_port.items():
        # Validate what is written: the same bounds `config check` applies.
        CalibrationConfig(**{e.name: e.value for e in estimates})
        out.append(f"[calibration.{port}]")
        for e in estimates:
            note = f"held: {e.why}" if e.held else f"± {_fmt_value(e.name, e.sigma or 0.0)} (1σ)"
            out.append(f"{e.name} = {_fmt_value(e.name, e.value)}  # {note}")
        out.append("")
    return "\n".join(out)


def report_lines(fits: Iterable[Fit], obs: Observations) -> list[str]:
    """The human report, as TOML comment lines."""
    lines = [
        f"# companiond calibrate: {obs.samples} samples, {obs.runs} run(s)/window(s); "
        f"skipped {obs.skipped_turning} readings while turning, {obs.skipped_stale} too old",
    ]
    for f in fits:
        if f.walk_m_s is not None:
            lines.append(
                f"# {f.instrument} ({f.port}): {f.readings} readings, innovations "
                f"{f.residual_m_s:.3f} m/s, the true wind a random walk of "
                f"{f.walk_m_s:g} m/s per √s (the likeliest)"
            )
        else:
            lines.append(
                f"# {f.instrument} ({f.port}): {f.readings} readings, residual "
                f"{f.residual_m_s:.3f} m/s, covariance × {f.inflation:.1f} for autocorrelation"
            )
        for i, (n, e) in enumerate(f.nuisance):
            what = "current" if f.instrument == "water" else "true wind, mean"
            speed = math.hypot(n, e)
            direction = (
                f"to {geo.current_to_deg(n, e):.0f}°"
                if f.instrument == "water"
                else f"from {geo.wind_from_deg(n, e):.0f}°"
            )
            lines.append(f"#   run {i}: {what} {speed:.2f} m/s {direction}")
    lines += [
        "# Not observable here: a common scale of the instruments and the GNSS (GNSS is",
        "# taken as right); the anemometer angle offset includes any compass error; a held",
        "# value is one these logs cannot separate (see companiond/maps/calibrate.py).",
    ]
    return lines


def run(
    logs: Sequence[Path],
    *,
    write: Path | None,
    wind_port: str | None,
    water_port: str | None,
    current_window_s: float | None,
    out: Callable[[str], None],
    err: Callable[[str], None],
) -> int:
    """`companiond calibrate`: 0 on success, 2 on logs it cannot use (the reason on `err`)."""
    if current_window_s is not None and not (
        math.isfinite(current_window_s) and current_window_s > 0
    ):
        err(f"calibrate: --current-window {current_window_s}: expected a positive number of s")
        return 2
    if write is not None and write.exists():
        err(
            f"calibrate: {write} exists; --write makes a new snippet file, it never edits a "
            "config (remove the file, or paste the lines printed without --write)"
        )
        return 2
    try:
        obs = read_observations(
            logs,
            wind_port=wind_port,
            water_port=water_port,
            current_window_s=current_window_s,
            progress=lambda m: err(f"calibrate: {m}"),
        )
        fits = calibrate(obs)
        snippet = toml_snippet(fits)
    except CalibrationError as exc:
        err(f"calibrate: {exc}")
        return 2
    text = "\n".join(report_lines(fits, obs)) + "\n" + snippet
    out(text)
    if write is not None:
        try:
            write.write_text(text, encoding="utf-8")
        except OSError as exc:
            err(f"calibrate: cannot write {write}: {exc.strerror or exc}")
            return 2
        err(f"calibrate: wrote {write}")
    return 0
