"""Pearson coefficients of every (vascular, non-vascular) corner pair (Eq. 1 of the paper).

:func:`pair_stats` gives the pairwise-complete moments of the training flows (the frames
where both corners of a pair are tracked), :func:`pair_rho` the coefficient of every pair
from them, and :func:`pearson_matrix` both at once. :func:`mrc.engine.model.fit_motion_model`
selects its pairs on these coefficients and fits its lines on the same moments.

Convention: flows ``(k, N, 2)`` are ``(dx, dy)`` reference -> frame over the k contrasted
frames; moments are axis first, ``(2, N_v, N_n)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["PairStats", "pair_rho", "pair_stats", "pearson_matrix"]

# Standard deviations below this (pixels) make a Pearson coefficient undefined: a corner
# that does not move carries no correlation information.
_MIN_STD_PX = 1e-6


@dataclass(frozen=True)
class PairStats:
    """Moments of every (vascular, non-vascular) pair over their common tracked frames.

    Arrays of shape (2, N_v, N_n), axis first (each axis's plane is contiguous, so the
    moments are computed in place without strided writes), except ``count`` (N_v, N_n).
    """

    count: np.ndarray
    mean_v: np.ndarray
    mean_n: np.ndarray
    cov: np.ndarray
    var_v: np.ndarray
    var_n: np.ndarray


def pair_stats(
    v: np.ndarray, n: np.ndarray, mv: np.ndarray | None, mn: np.ndarray | None
) -> PairStats:
    """Pairwise-complete moments; v (k, Nv, 2), n (k, Nn, 2), masks (k, Nv) / (k, Nn)."""
    if (mv is None or mv.all()) and (mn is None or mn.all()):
        return _complete_stats(v, n)
    mv = np.ones(v.shape[:2]) if mv is None else mv.astype(np.float64)
    mn = np.ones(n.shape[:2]) if mn is None else mn.astype(np.float64)
    count = np.ascontiguousarray(mv.T) @ mn  # frames where both corners are tracked
    safe = np.maximum(count, 1.0)
    out = {
        name: np.empty((2, *count.shape)) for name in ("mean_v", "mean_n", "cov", "var_v", "var_n")
    }
    # Contiguous operands: numpy's matmul is ~10x slower on strided views here.
    mvt = np.ascontiguousarray(mv.T)
    for axis in (0, 1):
        # Centre each corner on its own mean first: the moments below then lose no precision.
        vbar = (v[..., axis] * mv).sum(0) / np.maximum(mv.sum(0), 1.0)
        nbar = (n[..., axis] * mn).sum(0) / np.maximum(mn.sum(0), 1.0)
        cv = (v[..., axis] - vbar) * mv
        cn = (n[..., axis] - nbar) * mn
        cvt = np.ascontiguousarray(cv.T)
        # In place, operation for operation: mean = sum / count, cov = E[vn] - mean mean,
        # var = max(E[x^2] - mean^2, 0).
        mean_v = np.divide(cvt @ mn, safe, out=out["mean_v"][axis])
        mean_n = np.divide(mvt @ cn, safe, out=out["mean_n"][axis])
        cov = np.matmul(cvt, cn, out=out["cov"][axis])
        cov /= safe
        cov -= mean_v * mean_n
        var_v = np.matmul(cvt * cvt, mn, out=out["var_v"][axis])
        var_v /= safe
        var_v -= np.square(mean_v)
        np.maximum(var_v, 0.0, out=var_v)
        var_n = np.matmul(mvt, cn * cn, out=out["var_n"][axis])
        var_n /= safe
        var_n -= np.square(mean_n)
        np.maximum(var_n, 0.0, out=var_n)
        # Back to absolute means for the intercepts.
        mean_v += vbar[:, None]
        mean_n += nbar[None, :]
    return PairStats(count=count, **out)


def _complete_stats(v: np.ndarray, n: np.ndarray) -> PairStats:
    """Moments when every corner is tracked in every frame (the common case).

    Per-corner means and variances are broadcast views, so only the covariances take
    (2, N_v, N_n) memory.
    """
    k, nv, _ = v.shape
    nn = n.shape[1]
    mean_v, mean_n = v.mean(axis=0), n.mean(axis=0)
    cv, cn = v - mean_v, n - mean_n
    cov = np.empty((2, nv, nn))
    for axis in (0, 1):
        # Contiguous operands: numpy's matmul is ~10x slower on strided views here.
        a = np.ascontiguousarray(cv[..., axis].T)
        b = np.ascontiguousarray(cn[..., axis])
        np.matmul(a, b, out=cov[axis])
        cov[axis] /= k
    full = (2, nv, nn)
    return PairStats(
        count=np.broadcast_to(np.float64(k), (nv, nn)),
        mean_v=np.broadcast_to(mean_v.T[:, :, None], full),
        mean_n=np.broadcast_to(mean_n.T[:, None, :], full),
        cov=cov,
        var_v=np.broadcast_to((cv * cv).mean(axis=0).T[:, :, None], full),
        var_n=np.broadcast_to((cn * cn).mean(axis=0).T[:, None, :], full),
    )


def pair_rho(stats: PairStats) -> np.ndarray:
    """rho of every pair from its moments: x-coefficient times y-coefficient (Eq. 1),
    (N_v, N_n) float64; 0 where a corner does not move along an axis."""
    denom = np.sqrt(stats.var_v * stats.var_n)
    defined = denom > _MIN_STD_PX**2
    r = np.divide(stats.cov, denom, out=np.zeros_like(stats.cov), where=defined)
    r = np.clip(r, -1.0, 1.0, out=r)
    return r[0] * r[1]


def pearson_matrix(
    vascular_flows: np.ndarray,
    nonvascular_flows: np.ndarray,
    vascular_tracked: np.ndarray | None = None,
    nonvascular_tracked: np.ndarray | None = None,
) -> np.ndarray:
    """Pearson coefficient of every pair, x-coefficient times y-coefficient (Eq. 1).

    Parameters
    ----------
    vascular_flows : ndarray, shape (k, N_v, 2)
        Training flows D^v of the vascular corners over the k contrasted frames.
    nonvascular_flows : ndarray, shape (k, N_n, 2)
        Training flows D^n of the non-vascular corners.
    vascular_tracked, nonvascular_tracked : ndarray, shape (k, N_v) / (k, N_n), bool, optional
        Frames in which each corner was tracked; a pair's coefficient uses the frames where
        both are tracked (pairwise-complete). All frames when omitted.

    Returns
    -------
    ndarray, shape (N_v, N_n), float64
        rho_ij in [-1, 1]; 0 where a corner does not move along an axis (undefined).

    References
    ----------
    .. [1] Yang et al., Eq. (1).
    """
    v = np.asarray(vascular_flows, dtype=np.float64)
    n = np.asarray(nonvascular_flows, dtype=np.float64)
    return pair_rho(pair_stats(v, n, vascular_tracked, nonvascular_tracked))
