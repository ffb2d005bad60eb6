"""Priors on the live motion: the contrasted frames' motion fields, smooth vessel motion.

:class:`MotionSubspace`: the consistency of the live non-vascular tracks with the motion the
contrasted frames showed. :class:`VascularNeighbours`: a smoothness prior across
neighbouring vascular corners. :class:`TrainingRange`: how far beyond the contrasted
frames' motion a live frame is.

Not in the paper (``MRCConfig.nonvascular_subspace_rank``, off in both presets). Breathing
moves the soft tissue with a few spatial modes, so the non-vascular flows of any frame are
close to a combination of a few fields. The fields are learnt from the contrasted frames'
tracks (the leading right singular vectors of the ``(k, 2 N)`` matrix of flows: no centring,
the reference has zero flow); in a live frame the combination is fitted robustly to the
tracked corners (iteratively reweighted least squares, Tukey's biweight), and a track that
departs from the fit by more than ``nonvascular_subspace_px`` pixels plus
``nonvascular_subspace_rel`` of its fitted flow is dropped. The tracks this catches pass LK's
status and the forward-backward check but follow something else: the static collimator edge
where the tissue leaves the field of view, a static structure, or the texture locked on at
a wrong position when the live motion is larger than any contrasted one. The fitted
combination is linear in the fields, so it stays valid beyond the trained amplitude.

Convention: points are ``(x, y)`` pixels, origin top-left; flows go reference -> frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["MotionSubspace", "TrainingRange", "VascularNeighbours", "clean_vascular_training"]

_IRLS_ITERATIONS = 8
_TUKEY_C = 4.685  # 95 % efficiency at the Gaussian


@dataclass(frozen=True)
class MotionSubspace:
    """A few flow fields of the non-vascular corners learnt on the contrasted frames.

    Attributes
    ----------
    basis : ndarray, shape (r, N_c, 2), float64
        Orthonormal flow fields (as one vector each) over the checked corners.
    checked : ndarray, shape (N,), int64
        Indices of the corners tracked in every contrasted frame (the others are never
        dropped by the check: there is no field for them).
    n_corners : int
        N, the number of non-vascular corners.
    px, rel : float
        Tolerance of the check: ``px + rel * |fitted flow|`` pixels.

    Examples
    --------
    >>> t = np.linspace(0.0, 1.0, 6)[:, None, None]
    >>> field = np.random.default_rng(0).normal(size=(1, 20, 2))
    >>> sub = MotionSubspace.fit(5 * t * field, np.ones((6, 20), bool), rank=1)
    >>> live = 8 * field[0]                # deeper than any training frame
    >>> live[3] = 0.0                      # a track stuck on a static edge
    >>> ok = sub.consistent(live, np.ones(20, bool))
    >>> bool(ok[3]), int(ok.sum())
    (False, 19)
    """

    basis: np.ndarray
    checked: np.ndarray
    n_corners: int
    px: float = 2.0
    rel: float = 0.1

    @classmethod
    def fit(
        cls,
        flows: np.ndarray,
        tracked: np.ndarray,
        *,
        rank: int,
        px: float = 2.0,
        rel: float = 0.1,
    ) -> MotionSubspace:
        """Learn ``rank`` fields from training flows (k, N, 2) and their status (k, N)."""
        flows = np.asarray(flows, np.float64)
        k, n, _ = flows.shape
        full = np.asarray(tracked, bool).all(axis=0) & np.isfinite(flows).all(axis=(0, 2))
        checked = np.flatnonzero(full)
        x = flows[:, checked].reshape(k, -1)
        r = min(int(rank), k, x.shape[1])
        if r == 0 or not np.any(x):
            return cls(np.zeros((0, checked.size, 2)), checked, n, float(px), float(rel))
        _, s, vt = np.linalg.svd(x, full_matrices=False)
        keep = s[:r] > 1e-9 * max(float(s[0]), 1e-300)
        basis = vt[:r][keep].reshape(-1, checked.size, 2)
        return cls(basis, checked, n, float(px), float(rel))

    @property
    def rank(self) -> int:
        """Number of fields r."""
        return int(self.basis.shape[0])

    def consistent(self, flow: np.ndarray, tracked: np.ndarray) -> np.ndarray:
        """Which tracks agree with the robust fit of the fields, shape (N,), bool.

        Parameters
        ----------
        flow : ndarray, shape (N, 2)
            Live flows of the non-vascular corners.
        tracked : ndarray, shape (N,), bool
            Their tracking status; untracked corners take no part in the fit.

        Returns
        -------
        ndarray, shape (N,), bool
            False where a checked, tracked corner departs from the fit by more than the
            tolerance; True elsewhere (unchecked corners, untracked ones, and every corner
            when there are fewer tracked checked corners than ``2 * rank``).
        """
        ok = np.ones(self.n_corners, bool)
        if self.rank == 0:
            return ok
        sel = np.asarray(tracked, bool)[self.checked]
        f = np.asarray(flow, np.float64)[self.checked]
        sel &= np.isfinite(f).all(axis=1)
        if int(sel.sum()) < 2 * self.rank:
            return ok
        a = self.basis[:, sel].reshape(self.rank, -1).T  # (2 n_s, r)
        b = f[sel].reshape(-1)
        w = np.ones(int(sel.sum()))
        for _ in range(_IRLS_ITERATIONS):
            ww = np.repeat(w, 2)
            coef, *_ = np.linalg.lstsq(a * ww[:, None], b * ww, rcond=None)
            fit = (a @ coef).reshape(-1, 2)
            res = np.linalg.norm(f[sel] - fit, axis=1)
            scale = max(1.4826 * float(np.median(res)), self.px / _TUKEY_C * 2.0)
            u = res / (_TUKEY_C * scale)
            w_new = np.where(u < 1.0, (1.0 - u * u) ** 2, 0.0)
            if not w_new.any():
                break
            w = w_new
        fit_all = np.tensordot(coef, self.basis, axes=1)  # (n_c, 2)
        res_all = np.linalg.norm(f - fit_all, axis=1)
        bad = sel & (res_all > self.px + self.rel * np.linalg.norm(fit_all, axis=1))
        ok[self.checked[bad]] = False
        return ok


@dataclass(frozen=True)
class VascularNeighbours:
    """A smoothness prior across neighbouring vascular corners.

    Not in the paper (``MRCConfig.vascular_prior_neighbours``). A vessel moves with the
    tissue around it, smoothly: a predicted vascular flow that departs from the median of
    its ``k`` nearest vascular corners' flows by more than ``px + rel * |median|`` pixels is
    replaced by that median (a corner predicted from a few bad pairs, e.g. where its
    neighbourhood left the field of view).

    Attributes
    ----------
    neighbours : ndarray, shape (N_v, k), int64
        The ``k`` nearest other vascular corners of each corner (reference positions).
    px, rel : float
        Tolerance.
    min_valid : int or None
        The fewest valid neighbours a corner is compared with; None: half of ``k``, at
        least 2.

    Examples
    --------
    >>> pts = np.array([[float(i), 0.0] for i in range(6)])
    >>> prior = VascularNeighbours.of(pts, k=4)
    >>> flow = np.ones((6, 2)); flow[2] = [9.0, 9.0]
    >>> out = prior.apply(flow, np.ones(6, bool))
    >>> out[2].tolist(), int((out == 1.0).all(axis=1).sum())
    ([1.0, 1.0], 6)
    """

    neighbours: np.ndarray
    px: float = 2.0
    rel: float = 0.1
    min_valid: int | None = None

    @classmethod
    def of(
        cls,
        points: np.ndarray,
        *,
        k: int,
        px: float = 2.0,
        rel: float = 0.1,
        min_valid: int | None = None,
    ) -> VascularNeighbours:
        """The ``k`` nearest neighbours of every reference corner ``(N_v, 2)``."""
        pts = np.asarray(points, np.float64)
        n = len(pts)
        k = min(int(k), max(n - 1, 0))
        least = None if min_valid is None else int(min_valid)
        if k == 0:
            return cls(np.zeros((n, 0), np.int64), float(px), float(rel), least)
        d2 = ((pts[:, None, :] - pts[None, :, :]) ** 2).sum(axis=-1)
        np.fill_diagonal(d2, np.inf)
        nb = np.argpartition(d2, k - 1, axis=1)[:, :k]
        return cls(nb.astype(np.int64), float(px), float(rel), least)

    def apply(self, flow: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """Flows ``(N_v, 2)`` with the outlying valid ones replaced (a new array)."""
        out = np.array(flow, dtype=np.float64)
        if self.neighbours.shape[1] == 0:
            return out
        nb = np.where(valid[:, None], out, np.nan)[self.neighbours]  # (N_v, k, 2)
        nb_ok = np.isfinite(nb).all(axis=-1)
        least = max(2, self.neighbours.shape[1] // 2) if self.min_valid is None else self.min_valid
        enough = nb_ok.sum(axis=1) >= least
        med = _nanmedian_rows(nb)
        with np.errstate(invalid="ignore"):
            dev = np.linalg.norm(out - med, axis=1)
        bad = valid & enough & (dev > self.px + self.rel * np.linalg.norm(med, axis=1))
        out[bad] = med[bad]
        return out


def clean_vascular_training(
    points: np.ndarray, flows: np.ndarray, tracked: np.ndarray, *, k: int, px: float
) -> tuple[np.ndarray, np.ndarray]:
    """Replace the contrasted-frame tracks of vascular corners that leave their neighbours.

    Not in the paper (``MRCConfig.vascular_training_neighbours``). In every contrasted
    frame, a tracked vascular corner whose flow departs by more than ``px`` pixels from
    the median flow of the ``k`` nearest vascular corners (itself included; untracked ones
    left out) is given that median. A vessel moves smoothly, but its corners are tracked
    on the contrasted frames while the contrast fills and washes out, and LK's status and
    the forward-backward check pass tracks that slid along the vessel or onto the
    background; the model would learn their error and multiply it on breaths deeper than
    the contrasted ones.

    Parameters
    ----------
    points : ndarray, shape (N_v, 2)
        Reference positions ``(x, y)`` of the vascular corners.
    flows : ndarray, shape (k_frames, N_v, 2)
        Their training flows, reference -> contrasted frame.
    tracked : ndarray, shape (k_frames, N_v), bool
        Their tracking status; untracked flows are neither used nor changed.
    k : int
        Corners in each median, the corner itself included (>= 1).
    px : float
        Tolerance, pixels (> 0).

    Returns
    -------
    flows : ndarray, shape (k_frames, N_v, 2), float32
        A new array.
    replaced : ndarray, shape (k_frames, N_v), bool
        The flows that were replaced.

    Examples
    --------
    >>> pts = np.array([[float(i), 0.0] for i in range(5)])
    >>> fl = np.ones((1, 5, 2), np.float32); fl[0, 2] = [4.0, 1.0]
    >>> out, replaced = clean_vascular_training(pts, fl, np.ones((1, 5), bool), k=3, px=1.0)
    >>> out[0, 2].tolist(), replaced[0].tolist()
    ([1.0, 1.0], [False, False, True, False, False])
    """
    pts = np.asarray(points, np.float64)
    out = np.array(flows, dtype=np.float32)
    ok = np.asarray(tracked, bool)
    replaced = np.zeros(ok.shape, bool)
    n = len(pts)
    if n == 0:
        return out, replaced
    k = min(int(k), n)
    d2 = ((pts[:, None, :] - pts[None, :, :]) ** 2).sum(axis=-1)
    near = np.argsort(d2, axis=1, kind="stable")[:, :k]  # itself first (distance 0)
    for m in range(out.shape[0]):
        f = np.where(ok[m][:, None], out[m].astype(np.float64), np.nan)
        med = _nanmedian_rows(f[near])
        with np.errstate(invalid="ignore"):
            bad = ok[m] & (np.linalg.norm(f - med, axis=1) > px)
        out[m, bad] = med[bad]
        replaced[m] = bad
    return out, replaced


def _nanmedian_rows(x: np.ndarray) -> np.ndarray:
    """``np.nanmedian(x, axis=1)`` of ``(N, k, 2)`` without its per-row cost (all-NaN: NaN).

    ``np.sort`` puts NaN last, so the median of the ``c`` finite values of a row is the
    mean of its sorted values ``(c - 1) // 2`` and ``c // 2``.
    """
    srt = np.sort(x, axis=1)
    count = np.isfinite(srt).sum(axis=1)  # (N, 2)
    lo = np.clip((count - 1) // 2, 0, None)[:, None, :]
    hi = np.clip(count // 2, 0, x.shape[1] - 1)[:, None, :]
    med = 0.5 * (
        np.take_along_axis(srt, lo, axis=1) + np.take_along_axis(srt, hi, axis=1)
    )[:, 0, :]
    return np.where(count > 0, med, np.nan)


@dataclass(frozen=True)
class TrainingRange:
    """The largest motion of each non-vascular corner on the contrasted frames.

    Not in the paper (``MRCConfig.max_beyond_range``). A live frame whose tissue moved
    several times as far as in any contrasted frame makes the model extrapolate (the pair
    lines, Eq. 2, are fitted on a fraction of one inhale); how far is measured here, per
    corner, along the direction it moved most in the contrasted frames.

    Attributes
    ----------
    direction : ndarray, shape (N, 2), float64
        Unit vector of each corner's largest contrasted flow (zero where not measured).
    top : ndarray, shape (N,), float64
        Norm of that flow, pixels; NaN where the corner was never tracked or moved less
        than ``min_px`` (its ratio would be noise).

    Examples
    --------
    >>> t = np.linspace(0.0, 1.0, 5)[:, None, None]
    >>> train = 4.0 * t * np.array([[1.0, 0.0], [0.0, 2.0]])         # (5, 2, 2)
    >>> rng = TrainingRange.fit(train, np.ones((5, 2), bool))
    >>> rng.top.tolist()
    [4.0, 8.0]
    >>> rng.ratio(np.array([[12.0, 0.0], [0.0, 24.0]]), np.ones(2, bool))
    3.0
    """

    direction: np.ndarray
    top: np.ndarray

    @classmethod
    def fit(cls, flows: np.ndarray, tracked: np.ndarray, *, min_px: float = 1.0) -> TrainingRange:
        """From the training flows (k, N, 2) and their status (k, N)."""
        flows = np.asarray(flows, np.float64)
        ok = np.asarray(tracked, bool) & np.isfinite(flows).all(axis=2)
        norm = np.where(ok, np.linalg.norm(np.nan_to_num(flows), axis=2), -1.0)
        best = np.argmax(norm, axis=0)
        cols = np.arange(flows.shape[1])
        top = norm[best, cols]
        peak = np.nan_to_num(flows[best, cols])
        measured = top >= min_px
        direction = np.where(measured[:, None], peak / np.where(measured, top, 1.0)[:, None], 0.0)
        return cls(direction, np.where(measured, top, np.nan))

    def ratio(self, flow: np.ndarray, tracked: np.ndarray) -> float:
        """Median over the tracked, measured corners of the live flow along each corner's
        direction divided by its largest contrasted flow (absolute value); NaN when no
        corner qualifies.

        Parameters
        ----------
        flow : ndarray, shape (N, 2)
            Live flows of the non-vascular corners.
        tracked : ndarray, shape (N,), bool
        """
        f = np.asarray(flow, np.float64)
        sel = np.asarray(tracked, bool) & np.isfinite(self.top) & np.isfinite(f).all(axis=1)
        if not sel.any():
            return float("nan")
        along = np.einsum("na,na->n", f[sel], self.direction[sel]) / self.top[sel]
        return float(abs(np.median(along)))
