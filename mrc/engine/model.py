"""The motion-related model (Algorithm 1 of the paper), vectorised and sparse.

For every (vascular corner i, non-vascular corner j) pair the Pearson coefficient of their
flows over the k contrasted frames is the product of the x and y coefficients (Eq. 1,
:mod:`mrc.engine.pearson`). The
pairs above ``rho_th`` get a per-axis least-squares line ``d_v = a * d_n + b`` (Eq. 2) and
a weight equal to their coefficient, normalised over the selected pairs of the vascular
corner. Only selected pairs are stored, so the model stays small and fast when most pairs
are rejected.

Not in the paper: with ``fallback_rho_floor`` set, :func:`fit_motion_model` also fits a
*floor* model, for every vascular corner its best pairs above the lower floor (at most
``fallback_max_pairs``), with the same least squares. It is attached to the paper model as
:attr:`MotionModel.floor` and used only on frames the paper model cannot predict; when no
pair passes ``rho_th`` at all, the floor selection *is* the model (``fallback="floor"``)
instead of a :class:`~mrc.errors.ModelError`.

Not in the paper either: with ``pair_model_2d`` each selected pair's map uses both axes of
the non-vascular flow, ``d_v = A d_n + b`` with ``A`` a 2x2 matrix fitted by least squares
and pulled towards the paper's diagonal ``diag(a_x, a_y)`` by a ridge prior. The selection
(rho) and the weights are the paper's. Two breathing modes ``m(t)`` moving both corners
linearly (``d_n = A_n m``, ``d_v = A_v m``) give ``d_v = A_v A_n^{-1} d_n`` exactly, a map
that holds beyond the trained range, where per-axis lines need the modes to mix as they
did in the contrasted frames.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mrc.engine.checks import check_shape, check_training_flows
from mrc.engine.outliers import PairGroups
from mrc.engine.pearson import PairStats, pair_rho, pair_stats, pearson_matrix
from mrc.errors import InputError, ModelError

__all__ = ["FALLBACK_TIERS", "MotionModel", "fit_motion_model", "pearson_matrix"]

#: Fallback tiers, in order: "" (the paper's method), "floor" (pairs above the lower
#: ``fallback_rho_floor``), "affine" (a robust affine fit of the non-vascular flows),
#: "global" (one similarity or translation of the whole roadmap, ``fallback_global``).
FALLBACK_TIERS = ("", "floor", "affine", "global")

@dataclass(frozen=True)
class MotionModel:
    """Selected pairs of the motion-related model, in sparse form.

    Attributes
    ----------
    n_vascular, n_nonvascular : int
        N_v and N_n, the number of corners the indices refer to.
    pair_vascular, pair_nonvascular : ndarray, shape (P,), int32
        Indices of the selected pairs, sorted by vascular index.
    rho : ndarray, shape (P,), float64
        Pearson coefficient of each selected pair (> rho_th; > the floor for a
        ``fallback="floor"`` model).
    weight : ndarray, shape (P,), float64
        rho normalised over the pairs of the same vascular corner (W of Algorithm 1).
    slope, intercept : ndarray, shape (P, 2), float64
        Per-axis least-squares lines (L^A and L^B), columns x and y. With a 2-D pair model
        (``cross`` set), the diagonal of ``A`` and ``b``.
    rho_th : float
        The threshold used.
    fallback : {"", "floor", "affine"}
        How the pairs were selected. ``""``: the paper's rule (rho > rho_th). ``"floor"``:
        no pair passed rho_th, so these are each vascular corner's best pairs above the
        lower floor; every prediction of such a model is low-confidence. ``"affine"``: no
        pair at all (an empty model, see :meth:`empty`); predictions come from the affine
        fallback of :class:`~mrc.engine.compensator.Compensator`.
    note : str
        Why a fallback model was made ("" for the paper's model).
    floor : MotionModel or None
        Only on a paper model fitted with ``fallback_rho_floor``: the floor selection (each
        vascular corner's best pairs with rho above the floor), used only on frames the
        paper model cannot predict. None otherwise.
    cross : ndarray, shape (P, 2), float64, or None
        Not in the paper (None there). The off-diagonal terms of a 2-D pair model
        (``fit_motion_model(pair_model_2d=True)``): column 0 is ``A_xy`` (the x flow of the
        vascular corner per pixel of y flow of the non-vascular one), column 1 ``A_yx``.
        A pair then predicts ``slope * d + cross * d[::-1] + intercept`` per axis.

    Examples
    --------
    >>> d_n = np.arange(5.0)[:, None, None] * np.ones((1, 1, 2))      # (k, 1, 2)
    >>> d_v = 2 * d_n + 1                                             # a = 2, b = 1
    >>> m = fit_motion_model(d_v, d_n)
    >>> m.slope.tolist(), m.intercept.tolist()
    ([[2.0, 2.0]], [[1.0, 1.0]])
    """

    n_vascular: int
    n_nonvascular: int
    pair_vascular: np.ndarray
    pair_nonvascular: np.ndarray
    rho: np.ndarray
    weight: np.ndarray
    slope: np.ndarray
    intercept: np.ndarray
    rho_th: float
    fallback: str = ""
    note: str = ""
    floor: MotionModel | None = field(default=None, repr=False, compare=False)
    cross: np.ndarray | None = None
    groups: PairGroups = field(init=False, repr=False, compare=False)
    _slope_t: np.ndarray = field(init=False, repr=False, compare=False)
    _intercept_t: np.ndarray = field(init=False, repr=False, compare=False)
    _cross_t: np.ndarray | None = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        # Axis-major copies and the group index make per-frame prediction a few
        # contiguous passes over memory (see mrc.engine.outliers).
        object.__setattr__(
            self, "groups", PairGroups.from_sorted(self.pair_vascular, self.n_vascular)
        )
        object.__setattr__(self, "_slope_t", np.ascontiguousarray(self.slope.T))
        object.__setattr__(self, "_intercept_t", np.ascontiguousarray(self.intercept.T))
        cross_t = None if self.cross is None else np.ascontiguousarray(self.cross.T)
        object.__setattr__(self, "_cross_t", cross_t)

    @classmethod
    def empty(
        cls, n_vascular: int, n_nonvascular: int, rho_th: float, *, note: str = ""
    ) -> MotionModel:
        """A model without any pair (``fallback="affine"``): no corner is modelled."""
        return cls(
            n_vascular=int(n_vascular),
            n_nonvascular=int(n_nonvascular),
            pair_vascular=np.empty(0, np.int32),
            pair_nonvascular=np.empty(0, np.int32),
            rho=np.empty(0),
            weight=np.empty(0),
            slope=np.empty((0, 2)),
            intercept=np.empty((0, 2)),
            rho_th=float(rho_th),
            fallback="affine",
            note=note,
        )

    @property
    def n_pairs(self) -> int:
        """Number of selected pairs P."""
        return int(self.pair_vascular.size)

    @property
    def pairs_per_vascular(self) -> np.ndarray:
        """Number of selected pairs of each vascular corner, shape (N_v,), int."""
        return np.bincount(self.pair_vascular, minlength=self.n_vascular)

    @property
    def unmodelled(self) -> np.ndarray:
        """Indices of vascular corners with no selected pair (no prediction possible)."""
        return np.flatnonzero(self.pairs_per_vascular == 0)

    def predict_pairs(self, nonvascular_flow: np.ndarray) -> np.ndarray:
        """Per-pair predictions of the vascular flow (Eq. 5).

        Parameters
        ----------
        nonvascular_flow : ndarray, shape (N_n, 2)
            Live non-vascular flows F^n_q.

        Returns
        -------
        ndarray, shape (P, 2), float64
            ``slope * F^n_q[pair_nonvascular] + intercept``; with a 2-D pair model
            (:attr:`cross`), ``A @ F^n_q[pair_nonvascular] + b``.
        """
        return self.predict_pairs_t(np.ascontiguousarray(np.asarray(nonvascular_flow).T)).T

    def predict_pairs_t(self, nonvascular_flow_t: np.ndarray) -> np.ndarray:
        """Axis-major :meth:`predict_pairs`: flows (2, N_n) -> predictions (2, P), float64."""
        flow_t = np.asarray(nonvascular_flow_t, np.float64)
        out = np.take(flow_t, self.pair_nonvascular, axis=1)
        if self._cross_t is not None:
            # The other axis of the same corner: row 0 takes d_y, row 1 d_x.
            other = np.take(flow_t[::-1], self.pair_nonvascular, axis=1)
            other *= self._cross_t
            out *= self._slope_t
            out += other
        else:
            out *= self._slope_t
        out += self._intercept_t
        return out

    def to_dense(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The model as the paper's dense matrices.

        Returns
        -------
        W : ndarray, shape (N_v, N_n)
            Normalised weights, zero for unselected pairs.
        LA, LB : ndarray, shape (N_v, N_n, 2)
            Slopes and intercepts, zero for unselected pairs (the diagonal of a 2-D pair
            model; :attr:`cross` is not included).
        """
        w = np.zeros((self.n_vascular, self.n_nonvascular))
        la = np.zeros((self.n_vascular, self.n_nonvascular, 2))
        lb = np.zeros_like(la)
        w[self.pair_vascular, self.pair_nonvascular] = self.weight
        la[self.pair_vascular, self.pair_nonvascular] = self.slope
        lb[self.pair_vascular, self.pair_nonvascular] = self.intercept
        return w, la, lb


def fit_motion_model(
    vascular_flows: np.ndarray,
    nonvascular_flows: np.ndarray,
    *,
    rho_th: float = 0.9,
    vascular_tracked: np.ndarray | None = None,
    nonvascular_tracked: np.ndarray | None = None,
    min_common_fraction: float = 0.5,
    locality_sigma_px: float | None = None,
    vascular_points: np.ndarray | None = None,
    nonvascular_points: np.ndarray | None = None,
    fallback_rho_floor: float | None = None,
    fallback_max_pairs: int = 20,
    through_origin: bool = False,
    pair_model_2d: bool = False,
    pair_model_ridge: float = 0.1,
    pair_model_prior: str = "lines",
) -> MotionModel:
    """Learn the motion-related model from the contrasted frames (Algorithm 1).

    Parameters
    ----------
    vascular_flows : ndarray, shape (k, N_v, 2)
        Flows of the vascular corners, reference -> contrasted frame m.
    nonvascular_flows : ndarray, shape (k, N_n, 2)
        Flows of the non-vascular corners.
    rho_th : float
        Pairs with rho > rho_th are selected (paper: 0.9).
    vascular_tracked, nonvascular_tracked : ndarray, shape (k, N_v) / (k, N_n), bool, optional
        Frames in which each corner was tracked. A pair is fitted on the frames where both
        corners are tracked (pairwise-complete); all frames when omitted, which is the
        paper's setting.
    min_common_fraction : float
        A pair needs at least this share of the k frames (and at least 3) in common.
    locality_sigma_px : float, optional
        Not in the paper (None there). When set, each selected pair's weight is its rho
        times ``exp(-d^2 / (2 sigma^2))``, d the distance between the two corners in the
        reference frame, so nearby tissue, whose motion mixes the breathing modes like the
        vessel's, dominates the prediction.
    vascular_points, nonvascular_points : ndarray, shape (N_v, 2) / (N_n, 2), optional
        Reference corner positions ``(x, y)``, needed with ``locality_sigma_px``.
    fallback_rho_floor : float, optional
        Not in the paper (None there: strict). When set, also select for every vascular
        corner its best pairs (at most ``fallback_max_pairs``, by rho) with rho above this
        lower floor, fitted by the same least squares. Where some pair passes ``rho_th`` the
        returned model is exactly the paper's and carries this selection as
        :attr:`MotionModel.floor` (for frames the paper model cannot predict); where none
        does, the floor selection is returned itself with ``fallback="floor"``.
    fallback_max_pairs : int
        Cap of floor pairs per vascular corner.
    through_origin : bool
        Not in the paper (False: the least squares of Eq. 2 with an intercept). Fit each
        line through the origin (``intercept = 0``, ``slope = sum(d_n d_v) / sum(d_n^2)``):
        both flows are zero at the reference by definition, and the contrasted frames
        cover one side of it only, so a free intercept trades a smaller training residual
        for a noisier slope, which the live frames beyond the trained range multiply.
        The selection (rho) is unchanged.
    pair_model_2d : bool
        Not in the paper (False). Fit each selected pair's map on both axes of the
        non-vascular flow, ``d_v = A d_n + b`` with ``A`` 2x2, over the frames where both
        corners are tracked (through the origin, ``b = 0``, with ``through_origin``). The
        selection (rho) and the weights are the paper's; the result carries
        :attr:`MotionModel.cross`. See :func:`_fit_pairs_2d` for the ridge prior.
    pair_model_ridge : float
        Strength (>= 0, dimensionless) of the prior pulling ``A`` towards the paper's
        diagonal ``diag(a_x, a_y)``: the penalty ``lam |A - diag(a)|_F^2`` with ``lam`` this
        value times the mean eigenvalue of the pair's non-vascular scatter matrix. Where the
        non-vascular corner moved along one direction only in the contrasted frames (both
        modes move it alike), the unseen direction keeps the paper's lines. 0 is plain
        least squares; a large value gives the paper's lines.
    pair_model_prior : {"lines", "identity"}
        What the ridge pulls ``A`` towards: ``"lines"``, the paper's per-axis slopes
        ``diag(a_x, a_y)``; ``"identity"``, ``I``: the vessel moves as the tissue of its
        partner corner (the respiratory field is smooth and the locality weighting makes
        the partners near), with the offset ``b`` still fitted. The slopes of the lines are
        fitted on a fraction of one inhale, and their error grows with the live breath's
        depth; the identity has no such error, only the field's change between the two
        corners, which the data term fits.

    Returns
    -------
    MotionModel

    Raises
    ------
    InputError
        Inconsistent shapes or fewer than 3 frames.
    ModelError
        No pair passes the threshold (nor, with ``fallback_rho_floor``, the floor).

    Convention
    ----------
    Flows are ``(dx, dy)`` pixels, reference -> frame.

    References
    ----------
    .. [1] Yang et al., Algorithm 1 and Eqs. (1)-(2).
    """
    v, n = check_training_flows(vascular_flows, nonvascular_flows, "fit_motion_model")
    k, nv, _ = v.shape
    nn = n.shape[1]
    mv = _tracking_mask(vascular_tracked, "vascular_tracked", (k, nv))
    mn = _tracking_mask(nonvascular_tracked, "nonvascular_tracked", (k, nn))
    if fallback_rho_floor is not None and not -1.0 <= fallback_rho_floor < 1.0:
        raise InputError(
            f"fit_motion_model: fallback_rho_floor must be None or in [-1, 1), got "
            f"{fallback_rho_floor!r}"
        )
    if (
        isinstance(pair_model_ridge, bool)
        or not isinstance(pair_model_ridge, (int, float))
        or not pair_model_ridge >= 0
        or not np.isfinite(pair_model_ridge)
    ):
        raise InputError(
            f"fit_motion_model: pair_model_ridge must be a finite number >= 0, got "
            f"{pair_model_ridge!r}"
        )
    if pair_model_prior not in ("lines", "identity"):
        raise InputError(
            f"fit_motion_model: pair_model_prior must be 'lines' or 'identity', got "
            f"{pair_model_prior!r}"
        )
    if isinstance(fallback_max_pairs, bool) or int(fallback_max_pairs) < 1:
        raise InputError(
            f"fit_motion_model: fallback_max_pairs must be a positive int, got "
            f"{fallback_max_pairs!r}"
        )
    stats = pair_stats(v, n, mv, mn)
    rho = pair_rho(stats)
    min_common = max(3, int(np.ceil(min_common_fraction * k)))
    eligible = stats.count >= min_common
    selected = (rho > rho_th) & eligible
    floor_sel = None
    if fallback_rho_floor is not None:
        floor_sel = _top_pairs(rho, eligible & (rho > fallback_rho_floor), int(fallback_max_pairs))
    locality = (locality_sigma_px, vascular_points, nonvascular_points, bool(through_origin))
    if pair_model_2d:
        locality += ((v, n, mv, mn, float(pair_model_ridge), pair_model_prior),)
    if not selected.any():
        message = (
            f"no (vascular, non-vascular) corner pair has a Pearson coefficient above rho_th="
            f"{rho_th} over the {k} contrasted frames: the contrasted frames may show too "
            "little breathing motion; use more contrasted frames or lower rho_th"
        )
        if floor_sel is None:
            raise ModelError(message)
        if not floor_sel.any():
            raise ModelError(
                f"{message} (no pair is above the fallback floor fallback_rho_floor="
                f"{fallback_rho_floor} either)"
            )
        best = float(rho[eligible].max()) if eligible.any() else float("nan")
        note = (
            f"no pair has rho > rho_th={rho_th:g} (best {best:.3f}); the model uses each "
            f"vascular corner's best pairs with rho > fallback_rho_floor="
            f"{fallback_rho_floor:g} (at most {int(fallback_max_pairs)})"
        )
        return _build_model(stats, rho, floor_sel, rho_th, *locality, fallback="floor", note=note)
    floor = None
    if floor_sel is not None and floor_sel.any():
        floor = _build_model(
            stats,
            rho,
            floor_sel,
            rho_th,
            *locality,
            fallback="floor",
            note=(
                f"pairs with rho > fallback_rho_floor={fallback_rho_floor:g} (at most "
                f"{int(fallback_max_pairs)} per vascular corner)"
            ),
        )
    return _build_model(stats, rho, selected, rho_th, *locality, floor=floor)


def _top_pairs(rho: np.ndarray, candidate: np.ndarray, max_pairs: int) -> np.ndarray:
    """The ``max_pairs`` candidates of highest rho in each row, shape (N_v, N_n), bool."""
    nv, nn = rho.shape
    if nn <= max_pairs:
        return candidate.copy()
    score = np.where(candidate, rho, -np.inf)
    top = np.argpartition(-score, max_pairs - 1, axis=1)[:, :max_pairs]
    out = np.zeros((nv, nn), bool)
    rows = np.arange(nv)[:, None]
    out[rows, top] = candidate[rows, top]
    return out


def _gather(a: np.ndarray, iv: np.ndarray, jn: np.ndarray) -> np.ndarray:
    """``a[:, iv, jn].T`` of a (2, N_v, N_n) moment array, shape (P, 2), C-contiguous.

    ``np.take`` on flat indices is several times faster than fancy indexing (measured);
    the per-corner moments of :func:`mrc.engine.pearson.pair_stats` (every corner tracked
    in every frame) are broadcast views, read from their (2, N_v) or (2, N_n) base. The
    values are the same.
    """
    _, nv, nn = a.shape
    if a.strides[2] == 0:
        picked = np.take(a[:, :, 0], iv, axis=1)
    elif a.strides[1] == 0:
        picked = np.take(a[:, 0, :], jn, axis=1)
    else:
        picked = np.take(np.ascontiguousarray(a).reshape(2, nv * nn), iv * nn + jn, axis=1)
    return np.ascontiguousarray(picked.T)


def _build_model(
    stats: PairStats,
    rho: np.ndarray,
    selected: np.ndarray,
    rho_th: float,
    locality_sigma_px: float | None,
    vascular_points: np.ndarray | None,
    nonvascular_points: np.ndarray | None,
    through_origin: bool = False,
    pair_2d: tuple | None = None,
    *,
    fallback: str = "",
    note: str = "",
    floor: MotionModel | None = None,
) -> MotionModel:
    """Least squares (Eq. 2) and weights of the ``selected`` (N_v, N_n) pairs."""
    nv, nn = rho.shape
    iv, jn = np.nonzero(selected)
    # Least squares of Eq. (2): a = cov(d_n, d_v) / var(d_n), b = mean(d_v) - a mean(d_n);
    # var_n > 0 for every selected pair (rho would be 0 otherwise).
    cov, var_n = _gather(stats.cov, iv, jn), _gather(stats.var_n, iv, jn)
    mean_n, mean_v = _gather(stats.mean_n, iv, jn), _gather(stats.mean_v, iv, jn)
    if through_origin:
        # Raw second moments from the central ones: E[n v] and E[n^2] over the common frames.
        slope = (cov + mean_n * mean_v) / (var_n + mean_n * mean_n)
        intercept = np.zeros_like(slope)
    else:
        slope = cov / var_n
        intercept = mean_v - slope * mean_n
    cross = None
    if pair_2d is not None:
        slope, cross, intercept = _fit_pairs_2d(
            *pair_2d[:4],
            iv,
            jn,
            slope if pair_2d[5] == "lines" else np.ones_like(slope),
            pair_2d[4],
            through_origin,
        )
    r = np.take(rho.reshape(-1), iv * nn + jn)
    prior = r
    if locality_sigma_px is not None:
        if vascular_points is None or nonvascular_points is None:
            raise InputError("fit_motion_model: locality_sigma_px needs the corner positions")
        d2 = np.sum(
            (
                np.take(np.asarray(vascular_points, np.float64), iv, axis=0)
                - np.take(np.asarray(nonvascular_points, np.float64), jn, axis=0)
            )
            ** 2,
            axis=1,
        )
        prior = r * np.exp(-d2 / (2.0 * locality_sigma_px**2))
    sums = np.bincount(iv, weights=prior, minlength=nv)
    weight = prior / sums[iv]
    return MotionModel(
        n_vascular=nv,
        n_nonvascular=nn,
        pair_vascular=iv.astype(np.int32),
        pair_nonvascular=jn.astype(np.int32),
        rho=r,
        weight=weight,
        slope=slope,
        intercept=intercept,
        rho_th=float(rho_th),
        fallback=fallback,
        note=note,
        floor=floor,
        cross=cross,
    )


def _fit_pairs_2d(
    v: np.ndarray,
    n: np.ndarray,
    mv: np.ndarray | None,
    mn: np.ndarray | None,
    iv: np.ndarray,
    jn: np.ndarray,
    diagonal: np.ndarray,
    ridge: float,
    through_origin: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """2-D least squares of the pairs ``(iv, jn)``: ``d_v = A d_n + b`` with a ridge prior.

    For each pair, over the frames where both corners are tracked, with ``S_nn`` the 2x2
    scatter matrix of the non-vascular flows and ``S_vn`` the cross scatter (centred on the
    pair's means; raw with ``through_origin``), the minimiser of
    ``sum |d_v - A d_n - b|^2 + lam |A - diag(a)|_F^2`` is
    ``A = (S_vn + lam diag(a)) (S_nn + lam I)^{-1}`` and ``b = mean(d_v) - A mean(d_n)``
    (``b = 0`` through the origin), with ``lam = ridge * trace(S_nn) / 2`` and ``a`` the
    paper's per-axis slopes (``diagonal``, shape (P, 2)).

    Returns
    -------
    slope, cross, intercept : ndarray, shape (P, 2), float64
        ``(A_xx, A_yy)``, ``(A_xy, A_yx)`` and ``b``.
    """
    # Axis-major gathers, (2, k, P): the moments below are contiguous passes over memory.
    vt = np.take(np.moveaxis(v, 2, 0), iv, axis=2)
    nt = np.take(np.moveaxis(n, 2, 0), jn, axis=2)
    w = np.ones(vt.shape[1:])
    if mv is not None:
        w = w * np.take(mv, iv, axis=1)
    if mn is not None:
        w = w * np.take(mn, jn, axis=1)
    wsum = w.sum(axis=0)  # >= 3 for every selected pair (min_common_fraction)
    if through_origin:
        mean_v = mean_n = np.zeros((2, iv.size))
    else:
        mean_v = (vt * w).sum(axis=1) / wsum
        mean_n = (nt * w).sum(axis=1) / wsum
    cv = (vt - mean_v[:, None]) * w
    cn = nt - mean_n[:, None]
    cnw = cn * w
    s_nn00, s_nn11 = (cnw[0] * cn[0]).sum(axis=0), (cnw[1] * cn[1]).sum(axis=0)
    s_nn01 = (cnw[0] * cn[1]).sum(axis=0)
    s_vn = [[(cv[a] * cn[b]).sum(axis=0) for b in (0, 1)] for a in (0, 1)]
    lam = ridge * 0.5 * (s_nn00 + s_nn11)
    m00, m11 = s_nn00 + lam, s_nn11 + lam
    m01 = s_nn01
    det = m00 * m11 - m01 * m01
    # The paper's lines where the scatter is singular (a corner moved along one line and
    # no ridge): the 2-D fit is undefined there.
    ok = det > 1e-12 * np.maximum(m00 * m11, 1e-300)
    safe = np.where(ok, det, 1.0)
    n00 = s_vn[0][0] + lam * diagonal[:, 0]
    n01 = s_vn[0][1]
    n10 = s_vn[1][0]
    n11 = s_vn[1][1] + lam * diagonal[:, 1]
    # A = N M^{-1}, M symmetric: M^{-1} = [[m11, -m01], [-m01, m00]] / det.
    a00 = (n00 * m11 - n01 * m01) / safe
    a01 = (n01 * m00 - n00 * m01) / safe
    a10 = (n10 * m11 - n11 * m01) / safe
    a11 = (n11 * m00 - n10 * m01) / safe
    slope = np.where(ok[:, None], np.stack([a00, a11], axis=1), diagonal)
    cross = np.where(ok[:, None], np.stack([a01, a10], axis=1), 0.0)
    mean_v, mean_n = mean_v.T, mean_n.T
    intercept = mean_v - slope * mean_n - cross * mean_n[:, ::-1]
    return slope, cross, intercept


def _tracking_mask(
    tracked: np.ndarray | None, name: str, shape: tuple[int, int]
) -> np.ndarray | None:
    """A ``(k, N)`` tracking status as bool, or None when not given."""
    if tracked is None:
        return None
    return check_shape(tracked, name, shape, layout=str(shape)).astype(bool)
