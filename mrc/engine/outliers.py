"""Gaussian-based outlier filter (GOF) of Algorithm 2.

The pairs of one vascular corner are contiguous (the model stores them sorted by vascular
index), so every per-corner statistic is a segmented reduction (``np.add.reduceat``) over
axis-major ``(2, P)`` arrays, which keeps the filter well under a millisecond for tens of
thousands of pairs.

Convention: predictions are vascular flows ``(dx, dy)`` in pixels, reference -> frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mrc.errors import InputError

__all__ = ["PairGroups", "gaussian_outlier_filter", "gof_inliers", "grouped_mean_std"]

# Deviations this small (pixels) are rounding, not motion: they never make an outlier. It
# also keeps groups whose spread underflows to zero.
_ABS_TOL_PX = 1e-9


@dataclass(frozen=True)
class PairGroups:
    """Contiguous groups of pairs (one group per vascular corner that has pairs).

    Attributes
    ----------
    offsets : ndarray, shape (G,), int64
        Start of each non-empty group in the pair arrays.
    segment : ndarray, shape (P,), int64
        Index of each pair's group in ``0..G-1``.
    group_ids : ndarray, shape (G,), int64
        Vascular index of each group.
    n_groups : int
        N_v, the number of vascular corners (groups may be empty).
    """

    offsets: np.ndarray
    segment: np.ndarray
    group_ids: np.ndarray
    n_groups: int

    @classmethod
    def from_sorted(cls, groups: np.ndarray, n_groups: int) -> PairGroups:
        """Build from group indices sorted in ascending order, shape (P,)."""
        g = np.asarray(groups, np.int64)
        if g.size and (np.diff(g) < 0).any():
            raise InputError("PairGroups.from_sorted: group indices must be sorted")
        starts = np.flatnonzero(np.r_[True, g[1:] != g[:-1]]) if g.size else np.empty(0, np.int64)
        segment = np.repeat(np.arange(starts.size), np.diff(np.r_[starts, g.size]))
        return cls(offsets=starts, segment=segment, group_ids=g[starts], n_groups=int(n_groups))

    def sum(self, values: np.ndarray) -> np.ndarray:
        """Sum over each group along the last axis: (..., P) -> (..., G)."""
        if self.offsets.size == 0:
            return np.zeros((*values.shape[:-1], 0))
        return np.add.reduceat(values, self.offsets, axis=-1)

    def spread(self, per_group: np.ndarray) -> np.ndarray:
        """Broadcast per-group values back to the pairs: (..., G) -> (..., P)."""
        return np.take(per_group, self.segment, axis=-1)

    def scatter(self, per_group: np.ndarray, fill: float = np.nan) -> np.ndarray:
        """Per-group values onto all N_v vascular corners: (..., G) -> (..., N_v)."""
        out = np.full((*per_group.shape[:-1], self.n_groups), fill, dtype=np.float64)
        out[..., self.group_ids] = per_group
        return out


def _moments(
    values_t: np.ndarray, pg: PairGroups, active: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Mean, variance and count per group, and deviations per pair, over active pairs."""
    a = active.astype(np.float64)
    count = pg.sum(a)
    inv = 1.0 / np.maximum(count, 1.0)
    mean = pg.sum(values_t * a) * inv
    dev = values_t - pg.spread(mean)
    var = pg.sum(dev * dev * a) * inv
    return mean, var, count, dev


def gof_inliers(
    values_t: np.ndarray, pg: PairGroups, active: np.ndarray, n_sigma: float = 3.0
) -> np.ndarray:
    """GOF on axis-major predictions ``(2, P)``; True for kept pairs, shape (P,).

    The fast core of :func:`gaussian_outlier_filter`, for pairs sorted by group.
    """
    _, var, _, dev = _moments(values_t, pg, active)
    bound = n_sigma * np.sqrt(var) + _ABS_TOL_PX
    with np.errstate(invalid="ignore"):
        inside = (dev * dev <= pg.spread(bound * bound)).all(axis=0)
    return inside & active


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
    _, pg, vt, act = _sorted(values, groups, n_groups, active)
    mean, var, count, _ = _moments(vt, pg, act)
    mean = np.where(count > 0, mean, np.nan)
    std = np.where(count > 0, np.sqrt(var), np.nan)
    counts = pg.scatter(count, fill=0.0).astype(int)
    return pg.scatter(mean).T, pg.scatter(std).T, counts


def _sorted(
    values: np.ndarray, groups: np.ndarray, n_groups: int, active: np.ndarray | None
) -> tuple[np.ndarray, PairGroups, np.ndarray, np.ndarray]:
    g = np.asarray(groups, np.int64)
    order = np.argsort(g, kind="stable")
    pg = PairGroups.from_sorted(g[order], n_groups)
    vt = np.ascontiguousarray(np.asarray(values, np.float64)[order].T)
    act = np.ones(g.size, bool) if active is None else np.asarray(active, bool)[order]
    return order, pg, vt, act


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
    order, pg, vt, act = _sorted(predictions, groups, n_groups, active)
    inl_sorted = gof_inliers(vt, pg, act, n_sigma)
    out = np.empty_like(inl_sorted)
    out[order] = inl_sorted
    return out
