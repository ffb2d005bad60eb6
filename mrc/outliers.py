"""Gaussian-based outlier filter (GOF) of Algorithm 2.

Convention: predictions are vascular flows ``(dx, dy)`` in pixels, reference -> frame.
"""

from __future__ import annotations

import numpy as np

__all__ = ["gaussian_outlier_filter", "grouped_mean_std"]

# Deviations this small (pixels) are rounding, not motion: they never make an outlier. It
# also keeps groups whose spread underflows to zero.
_ABS_TOL_PX = 1e-9


def grouped_mean_std(
    values: np.ndarray, groups: np.ndarray, n_groups: int, active: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unweighted mean and population standard deviation of values per group (Eq. 6).

    Parameters
    ----------
    values : ndarray, shape (P, 2)
        One row per pair.
    groups : ndarray, shape (P,), int
        Group (vascular corner) of each row, in ``[0, n_groups)``.
    n_groups : int
        Number of groups.
    active : ndarray, shape (P,), bool, optional
        Rows that take part; the others are ignored.

    Returns
    -------
    mean, std : ndarray, shape (n_groups, 2), float64
        NaN for groups without an active row.
    count : ndarray, shape (n_groups,), int
    """
    w = np.ones(len(groups)) if active is None else np.asarray(active, np.float64)
    count = np.bincount(groups, weights=w, minlength=n_groups)
    safe = np.where(count > 0, count, np.nan)
    mean = np.empty((n_groups, 2))
    std = np.empty((n_groups, 2))
    for axis in (0, 1):
        mean[:, axis] = np.bincount(groups, weights=w * values[:, axis], minlength=n_groups) / safe
        dev = values[:, axis] - mean[groups, axis]
        dev = np.where(w > 0, dev, 0.0)
        std[:, axis] = np.sqrt(
            np.bincount(groups, weights=w * dev * dev, minlength=n_groups) / safe
        )
    return mean, std, count.astype(int)


def gaussian_outlier_filter(
    predictions: np.ndarray,
    groups: np.ndarray,
    n_groups: int,
    *,
    active: np.ndarray | None = None,
    n_sigma: float = 3.0,
) -> np.ndarray:
    """Flag per-pair predictions outside the ``n_sigma`` bound of their vascular corner.

    For vascular corner i, the predictions of its pairs are modelled per axis as i.i.d.
    Gaussian with the mean and population standard deviation of Eq. (6); a prediction is
    an outlier when it leaves ``mu +- n_sigma * sigma`` on the x or the y axis.

    Parameters
    ----------
    predictions : ndarray, shape (P, 2)
        Per-pair predictions P_hat (Eq. 5).
    groups : ndarray, shape (P,), int
        Vascular corner of each pair.
    n_groups : int
        N_v.
    active : ndarray, shape (P,), bool, optional
        Pairs whose non-vascular corner was tracked in this frame; inactive pairs are
        neither used for the statistics nor kept.
    n_sigma : float
        Width of the bound (paper: 3).

    Returns
    -------
    ndarray, shape (P,), bool
        True for inliers.

    Notes
    -----
    A pair exactly on the bound, or in a group whose spread is zero, is kept (the paper's
    open interval would drop every pair of a group with sigma = 0). By Chebyshev's
    inequality on the empirical distribution, fewer than ``1 / n_sigma**2`` of a group's
    pairs leave the bound on each axis, so for ``n_sigma >= sqrt(2)`` the filter never
    removes all pairs of a group, and with the paper's 3 sigma it keeps more than 7/9.

    References
    ----------
    .. [1] Yang et al., Algorithm 2 and Eq. (6).

    Examples
    --------
    >>> p = np.array([[1.0, 1.0]] * 20 + [[50.0, 1.0]])
    >>> gaussian_outlier_filter(p, np.zeros(21, int), 1).tolist()[-2:]
    [True, False]
    """
    active_b = np.ones(len(groups), bool) if active is None else np.asarray(active, bool)
    mean, std, _ = grouped_mean_std(predictions, groups, n_groups, active_b)
    dev = np.abs(predictions - mean[groups])
    bound = n_sigma * std[groups] + _ABS_TOL_PX
    with np.errstate(invalid="ignore"):
        inside = (dev <= bound).all(axis=1)
    return inside & active_b
