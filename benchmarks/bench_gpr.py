"""Batched GPR of mrc.baselines.gpr against a naive per-pair scikit-learn loop.

The naive loop (what the supplement did) fits one ``GaussianProcessRegressor`` per
(vascular, non-vascular) pair and axis; it is timed on a subset of pairs and extrapolated
linearly to all pairs. Needs scikit-learn for the comparison (not an engine dependency).

Usage: ``python benchmarks/bench_gpr.py [--nv 300] [--nn 500] [--k 14] [--subset 200]``
Reports medians of ``--repeats`` runs.
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from mrc.baselines.gpr import combine_gpr_predictions, fit_gpr_model


def synthetic_flows(nv: int, nn: int, k: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Breathing-driven training flows (k, Nv, 2) and (k, Nn, 2) with tracking noise."""
    rng = np.random.default_rng(seed)
    s = rng.uniform(0.0, 1.0, k)
    n = s[:, None, None] * rng.uniform(2, 10, (1, nn, 2)) + rng.normal(0, 0.2, (k, nn, 2))
    v = s[:, None, None] * rng.uniform(2, 10, (1, nv, 2)) + rng.normal(0, 0.1, (k, nv, 2))
    return v, n


def time_batched(v, n, n_partners, repeats):
    fit_t, pred_t = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        model = fit_gpr_model(v, n, n_partners=n_partners)
        t1 = time.perf_counter()
        mean, var = model.predict_pairs(n[3])
        combine_gpr_predictions(mean, var)
        t2 = time.perf_counter()
        fit_t.append(t1 - t0)
        pred_t.append(t2 - t1)
    return float(np.median(fit_t)), float(np.median(pred_t))


def time_sklearn(v, n, subset, seed=0):
    """Seconds per (pair, axis) fit and predict with scikit-learn, on ``subset`` pairs."""
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel

    rng = np.random.default_rng(seed)
    nv, nn = v.shape[1], n.shape[1]
    pairs = np.stack([rng.integers(0, nv, subset), rng.integers(0, nn, subset)], axis=1)
    fit_s = pred_s = 0.0
    for i, j in pairs:
        for a in (0, 1):
            gp = GaussianProcessRegressor(
                kernel=ConstantKernel(1.0) * RBF(1.0), alpha=0.01**2, normalize_y=False
            )
            t0 = time.perf_counter()
            with warnings.catch_warnings():  # length-scale bound warnings of sklearn
                warnings.simplefilter("ignore")
                gp.fit(n[:, j, a : a + 1], v[:, i, a])
            t1 = time.perf_counter()
            gp.predict(n[3:4, j, a : a + 1], return_std=True)
            t2 = time.perf_counter()
            fit_s += t1 - t0
            pred_s += t2 - t1
    return fit_s / (2 * subset), pred_s / (2 * subset)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--nv", type=int, default=300)
    p.add_argument("--nn", type=int, default=500)
    p.add_argument("--k", type=int, default=14)
    p.add_argument("--subset", type=int, default=200, help="pairs for the sklearn loop")
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    v, n = synthetic_flows(args.nv, args.nn, args.k)
    n_axes = 2 * args.nv * args.nn
    print(f"{args.nv} x {args.nn} pairs x 2 axes = {n_axes} GPs, k = {args.k}")
    for partners in (None, 50):
        f, q = time_batched(v, n, partners, args.repeats)
        label = "all pairs" if partners is None else f"top-{partners}"
        print(f"batched ({label}): fit {f:.2f} s, predict {q * 1e3:.1f} ms/frame")
    try:
        sf, sp = time_sklearn(v, n, args.subset)
    except ImportError:
        print("scikit-learn not installed: no naive comparison")
        return
    print(
        f"sklearn loop: {sf * 1e3:.2f} ms fit + {sp * 1e3:.3f} ms predict per GP -> "
        f"extrapolated fit {sf * n_axes:.0f} s, predict {sp * n_axes:.1f} s/frame (all pairs)"
    )
    f, q = time_batched(v, n, None, 1)
    print(f"speed-up (all pairs): fit x{sf * n_axes / f:.0f}, predict x{sp * n_axes / q:.0f}")


if __name__ == "__main__":
    main()
