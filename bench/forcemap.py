"""Force maps at scale: fit time, memory, prediction time and error against the exact GP.

A synthetic survey of a 600 m × 600 m water: lawnmower lines 20 m apart, samples along them
with 1 m of position noise, a current that bends over ~100 m (±0.25 m/s about 0.3 m/s) and
a wind that veers over ~150 m, each sample carrying white noise (0.05 m/s current, 0.5 m/s
wind). For n = 1k, 5k, 20k and 50k samples (random subsets of one 50k pool) it fits the
full map (both fields, as `companiond train forcemap` does, held-out error included) and
prints:

  fit_s       wall time of `fit_forcemap`
  peak_MB     peak traced allocation during the fit (tracemalloc; numpy's buffers are
              traced, OpenBLAS's small work buffers are not), in a separate repeat of the fit
  pred_ms     1000 random points, mean and standard deviation of both fields (median of 20)
  rmse        the map's current error against the TRUE field on 2000 test points (m/s)

The baseline, measured in the same run, is scikit-learn's exact GaussianProcessRegressor
(same kernel family: Constant × Matérn 3/2 + White, hyperparameters fitted) on the common
subset (default the first 4000 samples, about what an exact GP fits here in tens of
seconds), current field only. Every row prints its ratios to it; the common-subset row
compares the sparse map and the exact GP on the same data, which is the accuracy claim
(target: sparse RMSE within 10 % of exact).

Targets of the issue on this 2-core machine: at 50k, fit ≤ 20 s and ≤ 1 GB; 1000 predictions
≤ 5 ms. The cores are shared with other work: time figures are noisy (run twice to see).

Run: .venv/bin/python bench/forcemap.py [--sizes 1000,5000,20000,50000] [--exact-n 4000]
"""

# X, Y, P are the usual names for inputs, targets and query points; kept on purpose.
# ruff: noqa: N803, N806

from __future__ import annotations

import argparse
import resource
import statistics
import time
import tracemalloc
from collections.abc import Callable
from typing import Any

import numpy as np

from companiond import geo
from companiond.maps.forcefit import FieldData, fit_forcemap
from companiond.maps.forcemap import ForceMap, MapParams

ORIGIN = geo.Origin(34.05, -81.21)
HALF_M = 300.0
POOL = 50_000
CURRENT_NOISE = 0.05
WIND_NOISE = 0.5


def current_field(n: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The true current (m/s): bends over ~100 m."""
    return (
        0.3 + 0.25 * np.sin(n / 70.0) * np.cos(e / 90.0),
        0.1 + 0.2 * np.cos(n / 60.0 + e / 110.0),
    )


def wind_field(n: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The true wind (m/s): veers over ~150 m."""
    return 4.0 + np.sin(e / 150.0), 4.0 + np.cos(n / 130.0)


def survey_pool(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """POOL positions (n, e) along lawnmower lines 20 m apart, 1 m of noise, shuffled."""
    lines = np.arange(-HALF_M, HALF_M + 1e-9, 20.0)
    e = rng.choice(lines, POOL) + rng.normal(0.0, 1.0, POOL)
    n = rng.uniform(-HALF_M, HALF_M, POOL)
    return n, e


def field_data(n: np.ndarray, e: np.ndarray, rng: np.random.Generator) -> dict[str, FieldData]:
    lat, lon, _ = _geodetic(n, e)
    cn, ce = current_field(n, e)
    wn, we = wind_field(n, e)
    k = n.shape[0]
    run = np.zeros(k, dtype=np.int64)
    return {
        "current": FieldData(
            lat,
            lon,
            cn + rng.normal(0, CURRENT_NOISE, k),
            ce + rng.normal(0, CURRENT_NOISE, k),
            run,
        ),
        "wind": FieldData(
            lat, lon, wn + rng.normal(0, WIND_NOISE, k), we + rng.normal(0, WIND_NOISE, k), run
        ),
    }


def _geodetic(n: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    import pymap3d

    lat, lon, alt = pymap3d.ned2geodetic(n, e, 0.0, ORIGIN.lat, ORIGIN.lon, 0.0)
    return np.asarray(lat), np.asarray(lon), np.asarray(alt)


def timed(fn: Callable[[], Any]) -> tuple[Any, float]:
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def peak_mb(fn: Callable[[], Any]) -> float:
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1] / 1e6
    finally:
        tracemalloc.stop()


def rmse(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> float:
    """Root mean square vector error of (a, b) against (c, d)."""
    return float(np.sqrt(np.mean((a - c) ** 2 + (b - d) ** 2) / 2.0))


def predict_ms(fmap: ForceMap, P: np.ndarray) -> float:
    times = []
    for _ in range(20):
        _, dt = timed(lambda: fmap.predict_ned(P[:, 0], P[:, 1]))
        times.append(dt)
    return 1000.0 * statistics.median(times)


def exact_baseline(
    n: np.ndarray, e: np.ndarray, data: FieldData, test: np.ndarray, P: np.ndarray
) -> dict[str, Any]:
    """scikit-learn's exact GP on the current field of these samples."""
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import ConstantKernel, Matern, WhiteKernel

    X = np.column_stack([n, e])
    Y = np.column_stack([data.north, data.east])
    kernel = ConstantKernel(1.0, (1e-3, 1e3)) * Matern(
        120.0, (10.0, 20_000.0), nu=1.5
    ) + WhiteKernel(0.1, (1e-4, 10.0))

    def fit() -> Any:
        return GaussianProcessRegressor(kernel, normalize_y=True, random_state=0).fit(X, Y)

    gpr, fit_s = timed(fit)
    mem = peak_mb(fit)
    times = []
    for _ in range(5):
        _, dt = timed(lambda: gpr.predict(P, return_std=True))
        times.append(dt)
    mu = gpr.predict(test)
    tn, te = current_field(test[:, 0], test[:, 1])
    return {
        "fit_s": fit_s,
        "peak_mb": mem,
        "pred_ms": 1000.0 * statistics.median(times),
        "rmse": rmse(mu[:, 0], mu[:, 1], tn, te),
        "mean_n": mu[:, 0],
        "mean_e": mu[:, 1],
        "kernel": str(gpr.kernel_),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument(
        "--sizes", default="1000,5000,20000,50000", help="sample counts, comma-separated"
    )
    ap.add_argument("--exact-n", type=int, default=4000, help="the exact GP's common subset")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    rng = np.random.default_rng(args.seed)
    pn, pe = survey_pool(rng)
    data_all = field_data(pn, pe, rng)
    test = np.column_stack([rng.uniform(-280, 280, 2000), rng.uniform(-280, 280, 2000)])
    P = np.column_stack([rng.uniform(-280, 280, 1000), rng.uniform(-280, 280, 1000)])
    tn, te = current_field(test[:, 0], test[:, 1])

    def subset(k: int) -> dict[str, FieldData]:
        return {
            name: FieldData(d.lat[:k], d.lon[:k], d.north[:k], d.east[:k], d.run[:k])
            for name, d in data_all.items()
        }

    params = MapParams()
    print(f"exact GP baseline on the first {args.exact_n} samples (current only) ...", flush=True)
    base = exact_baseline(
        pn[: args.exact_n], pe[: args.exact_n], subset(args.exact_n)["current"], test, P
    )
    print(f"  fitted kernel {base['kernel']}")
    rows: list[tuple[str, dict[str, Any]]] = []
    for k in [args.exact_n, *sizes]:
        d = subset(k)

        def fit(d: dict[str, FieldData] = d) -> Any:
            return fit_forcemap(d, params=params, origin=ORIGIN)

        (fmap, report), fit_s = timed(fit)
        mem = peak_mb(fit)
        q = fmap.predict_ned(test[:, 0], test[:, 1])
        assert q.current is not None
        row = {
            "fit_s": fit_s,
            "peak_mb": mem,
            "pred_ms": predict_ms(fmap, P),
            "rmse": rmse(q.current.north, q.current.east, tn, te),
            "M": float(report.n_inducing),
            "ell": fmap.fields["current"].hyper.length_scale_m,
        }
        if k == args.exact_n:
            row["vs_exact"] = rmse(q.current.north, q.current.east, base["mean_n"], base["mean_e"])
        rows.append((f"{k} (common)" if k == args.exact_n else str(k), row))
        print(
            f"  n={k}: fit {fit_s:.1f} s, {mem:.0f} MB, M={report.n_inducing}, "
            f"rmse {row['rmse']:.4f}",
            flush=True,
        )

    print()
    print(
        f"baseline: exact sklearn GP, n={args.exact_n}: fit {base['fit_s']:.1f} s, "
        f"peak {base['peak_mb']:.0f} MB, 1000 predictions with std {base['pred_ms']:.1f} ms, "
        f"current RMSE {base['rmse']:.4f} m/s (vs truth)"
    )
    print()
    x = "×exact"
    hdr = (
        f"{'n':>14} {'fit_s':>7} {x:>7} {'peak_MB':>8} {x:>7} {'pred_ms':>8} {x:>7} "
        f"{'rmse':>7} {x:>7} {'M':>4} {'ℓ_m':>5}"
    )
    print(hdr)
    print("-" * len(hdr))
    for name, r in rows:
        print(
            f"{name:>14} {r['fit_s']:7.2f} {r['fit_s'] / base['fit_s']:7.3f} "
            f"{r['peak_mb']:8.0f} {r['peak_mb'] / base['peak_mb']:7.3f} "
            f"{r['pred_ms']:8.2f} {r['pred_ms'] / base['pred_ms']:7.3f} "
            f"{r['rmse']:7.4f} {r['rmse'] / base['rmse']:7.3f} {r['M']:4.0f} {r['ell']:5.0f}"
        )
    common = rows[0][1]
    big = rows[-1][1]
    print()
    print(
        f"common subset: sparse RMSE / exact RMSE = {common['rmse'] / base['rmse']:.3f} "
        f"(target ≤ 1.10); sparse vs exact mean differ by {common['vs_exact']:.4f} m/s RMS"
    )
    print(
        f"largest n: fit {big['fit_s']:.1f} s (target ≤ 20), peak {big['peak_mb']:.0f} MB "
        f"(target ≤ 1000), 1000 predictions {big['pred_ms']:.2f} ms (target ≤ 5)"
    )
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f"process max RSS over the whole run (exact GP included): {rss:.0f} MB")
    print("times are wall clock on a shared 2-core machine: noisy; compare ratios, run twice")


if __name__ == "__main__":
    main()
