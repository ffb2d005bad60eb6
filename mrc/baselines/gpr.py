"""GPR baseline (supplement of Yang et al.): per-pair Gaussian process regression.

For every (vascular corner i, non-vascular corner j) pair and axis, a 1-D Gaussian process
with an RBF kernel ``k(x, x') = c exp(-|x - x'|^2 / (2 eta^2))`` and noise ``sigma_n``
maps the non-vascular flow to the vascular flow over the k contrasted frames
(Algorithm 1 of the supplement). A live frame gets one prediction and one variance per
pair; the pairs are combined with inverse-variance weights normalised per vascular corner
and axis, the combined variance is Eq. (combination variance), and vascular corners whose
combined variance exceeds ``variance_threshold_px2`` are not predicted (Algorithm 2).

Efficiency. All pairs are tiny (k ~ 14 points), and the kernel matrix of a pair depends on
the non-vascular corner's inputs and ``eta`` only, not on the vascular corner. The
hyperparameters are chosen on a shared grid of ``(c, eta)`` by the log marginal likelihood:
for each non-vascular corner, axis and ``eta`` the kernel ``K`` is eigendecomposed once,
``K = U diag(lambda) U^T``, so for *every* vascular corner and every ``c``,
``log|cK + s^2 I| = sum log(c lambda + s^2)`` and ``y^T (cK + s^2 I)^-1 y =
sum (U^T y)^2 / (c lambda + s^2)`` cost O(k) instead of a Cholesky each. That beats
batched per-pair Cholesky factorisations by a factor N_v * n_c on the factorisations,
and the grid (unlike gradient steps) cannot diverge on the near-singular kernels that
``sigma_n = 0.01`` px gives.

Convention: points are ``(x, y)`` pixels, origin top-left; flows go reference -> frame.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from mrc.baselines._common import BaselineMethod, make_prediction
from mrc.config import MRCConfig
from mrc.engine.checks import (
    check_fit_inputs,
    check_nonvascular_flow,
    check_shape,
    check_training_flows,
)
from mrc.engine.corners import detect_corners
from mrc.engine.pearson import pearson_matrix
from mrc.engine.predict import too_few_predicted, too_few_tracked
from mrc.engine.prediction import Prediction
from mrc.engine.tracking import LiveCornerTracking, ReferenceTracker, track_contrasted
from mrc.engine.warp import MaskMapper
from mrc.engine.window import IntensityWindow
from mrc.errors import InputError, ModelError

__all__ = ["GPRCompensator", "GPRModel", "fit_gpr_model"]

#: Kernel length scales, in units of the training standard deviation of the input.
ETA_GRID = np.geomspace(0.3, 10.0, 8)
#: Kernel amplitudes, in units of the training variance of the output.
C_GRID = np.geomspace(0.1, 1000.0, 9)
_MIN_INPUT_STD_PX = 0.1  # inputs that barely move are scaled as if they moved this much
_MIN_VARIANCE = 1e-12
_CHUNK_PAIRS = 20_000  # pairs per block of the hyperparameter search (memory bound)


@dataclass(frozen=True)
class GPRModel:
    """Fitted per-pair Gaussian processes, batched.

    ``M`` is the number of non-vascular partners of each vascular corner (``N_n`` for all
    pairs). Axis order of the last-but-one dimension is ``(x, y)``.

    Attributes
    ----------
    partners : ndarray, shape (N_v, M), int64
        Non-vascular index of each pair (only corners tracked in every training frame).
    x_train : ndarray, shape (N_n, 2, k), float64
        Standardised training inputs.
    x_mean, x_std : ndarray, shape (N_n, 2), float64
        Standardisation of the inputs (pixels).
    y_mean : ndarray, shape (N_v, 2), float64
        Constant mean function of each vascular corner and axis (training mean).
    eta_index : ndarray, shape (N_v, M, 2), int8
        Chosen ``eta`` (index into :data:`ETA_GRID`).
    c : ndarray, shape (N_v, M, 2), float64
        Chosen kernel amplitude, pixels^2.
    basis : ndarray, shape (N_n, 2, E, k, k), float64
        Eigenvectors ``U`` of the unit-amplitude kernels.
    inv_diag : ndarray, shape (N_v, M, 2, k), float32
        ``1 / (c lambda + sigma_n^2)`` of each pair.
    beta : ndarray, shape (N_v, M, 2, k), float32
        ``inv_diag * U^T (y - y_mean)``.
    noise_std_px : float
    log_likelihood : ndarray, shape (N_v, M, 2), float32
        Log marginal likelihood at the chosen hyperparameters.
    modelled : ndarray, shape (N_v,), bool
        Vascular corners tracked in every training frame; the others are never predicted.
    """

    partners: np.ndarray
    x_train: np.ndarray
    x_mean: np.ndarray
    x_std: np.ndarray
    y_mean: np.ndarray
    eta_index: np.ndarray
    c: np.ndarray
    basis: np.ndarray
    inv_diag: np.ndarray
    beta: np.ndarray
    noise_std_px: float
    log_likelihood: np.ndarray
    modelled: np.ndarray

    def predict_pairs(self, nonvascular_flow: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and variance of every pair's prediction (Eq. GPR predicting).

        Parameters
        ----------
        nonvascular_flow : ndarray, shape (N_n, 2)

        Returns
        -------
        mean, var : ndarray, shape (N_v, M, 2), float64
            Predicted vascular flow and its variance (pixels, pixels^2); the variance is
            infinite for the vascular corners that are not :attr:`modelled`.
        """
        f = np.asarray(nonvascular_flow, np.float64)
        xq = (f - self.x_mean) / self.x_std  # (Nn, 2)
        diff = self.x_train - xq[..., None]  # (Nn, 2, k)
        eta = ETA_GRID[None, None, :, None]
        kvec = np.exp(-0.5 * (diff[:, :, None, :] / eta) ** 2)  # (Nn, 2, E, k)
        proj = np.einsum("naemk,naem->naek", self.basis, kvec)  # U^T k, (Nn, 2, E, k)
        axis = np.arange(2)[None, None, :]
        q = proj[self.partners[..., None], axis, self.eta_index]  # (Nv, M, 2, k)
        mean = self.y_mean[:, None, :] + self.c * np.einsum("vmak,vmak->vma", q, self.beta)
        var = self.c - self.c**2 * np.einsum("vmak,vmak->vma", q * q, self.inv_diag)
        var = np.where(self.modelled[:, None, None], np.maximum(var, _MIN_VARIANCE), np.inf)
        return mean, var


def fit_gpr_model(
    vascular_flows: np.ndarray,
    nonvascular_flows: np.ndarray,
    *,
    vascular_tracked: np.ndarray | None = None,
    nonvascular_tracked: np.ndarray | None = None,
    noise_std_px: float = 0.01,
    n_partners: int | None = None,
) -> GPRModel:
    """Fit one GP per (vascular, non-vascular) pair and axis (supplement, Algorithm 1).

    Hyperparameters ``(c, eta)`` maximise the log marginal likelihood over the grid
    ``C_GRID * var(y)`` x ``ETA_GRID * std(x)``, evaluated in batch through one
    eigendecomposition per non-vascular corner, axis and ``eta`` (see the module notes).

    A corner whose track failed in any training frame is left out, since its failed flow
    would enter every GP it is part of: a non-vascular one is never a partner, a vascular
    one is not modelled (never predicted). Every pair shares the k frames, so dropping a
    pair's failed samples instead would cost one decomposition per pair.

    Parameters
    ----------
    vascular_flows : ndarray, shape (k, N_v, 2)
        Training flows of the vascular corners, reference -> contrasted frame.
    nonvascular_flows : ndarray, shape (k, N_n, 2)
    vascular_tracked, nonvascular_tracked : ndarray, shape (k, N_v) / (k, N_n), bool, optional
        Tracking status of each training flow (all tracked when omitted).
    noise_std_px : float
        ``sigma_n`` (supplement: 0.01).
    n_partners : int, optional
        Keep only the ``n_partners`` non-vascular corners with the largest ``|rho|``
        (Eq. 1) per vascular corner; all ``N_n`` when omitted (the supplement). Fitting and
        prediction cost grow linearly with it.

    Returns
    -------
    GPRModel

    Raises
    ------
    InputError
    ModelError
        No non-vascular corner was tracked in every training frame.

    References
    ----------
    .. [1] Yang et al., supplementary material, Algorithm 1 and Eqs. (GPR function) and
       (hyperpara optimize).
    .. [2] C. E. Rasmussen, C. K. I. Williams, "Gaussian Processes for Machine Learning",
       MIT Press, 2006, Ch. 2 and 5.

    Examples
    --------
    >>> t = np.linspace(-1, 1, 12)[:, None, None] * np.ones((1, 1, 2))
    >>> m = fit_gpr_model(np.sin(2 * t), 3 * t)
    >>> mean, var = m.predict_pairs(np.array([[1.5, 1.5]]))
    >>> bool(np.allclose(mean, np.sin(1.0), atol=0.05)), bool((var < 0.01).all())
    (True, True)
    """
    v, n = check_training_flows(vascular_flows, nonvascular_flows, "fit_gpr_model")
    if noise_std_px <= 0:
        raise InputError(f"noise_std_px: expected > 0, got {noise_std_px!r}", param="noise_std_px")
    if n_partners is not None and n_partners < 1:
        raise InputError(
            f"n_partners: expected None or >= 1, got {n_partners!r}",
            param="n_partners",
        )
    ok_v = _tracked_throughout(vascular_tracked, v, "vascular_tracked")
    ok_n = _tracked_throughout(nonvascular_tracked, n, "nonvascular_tracked")
    if not ok_n.any():
        raise ModelError(
            "fit_gpr_model: no non-vascular corner was tracked in every training frame; "
            "use contrasted frames with less motion or a more tolerant tracker"
        )
    # A left-out corner's flows are zeroed: finite, so the batched algebra stays defined.
    v = np.where(ok_v[None, :, None], v, 0.0)
    n = np.where(ok_n[None, :, None], n, 0.0)
    partners = _select_partners(v, n, ok_n, n_partners)
    inputs = _input_kernels(n)
    search = _search_hyperparameters(v, partners, inputs, noise_std_px**2)
    return GPRModel(
        partners=partners,
        x_train=inputs.xs,
        x_mean=inputs.x_mean,
        x_std=inputs.x_std,
        noise_std_px=float(noise_std_px),
        modelled=ok_v,
        **search,
    )


def _tracked_throughout(tracked: np.ndarray | None, flows: np.ndarray, name: str) -> np.ndarray:
    """Corners tracked in every frame, shape (N,), bool (all when ``tracked`` is None)."""
    k, n_corners = flows.shape[:2]
    if tracked is None:
        return np.ones(n_corners, bool)
    flags = check_shape(tracked, name, (k, n_corners), layout=f"({k}, {n_corners})")
    return flags.astype(bool).all(axis=0)


def _select_partners(
    v: np.ndarray, n: np.ndarray, eligible: np.ndarray, n_partners: int | None
) -> np.ndarray:
    """Non-vascular partners of each vascular corner, shape (N_v, M), int64, sorted.

    All eligible corners, or the ``n_partners`` eligible ones with the largest ``|rho|``.
    """
    nv = v.shape[1]
    candidates = np.flatnonzero(eligible)
    if n_partners is None or n_partners >= len(candidates):
        return np.broadcast_to(candidates, (nv, len(candidates))).copy()
    score = np.where(eligible[None, :], np.abs(pearson_matrix(v, n)), -np.inf)
    return np.sort(np.argsort(-score, axis=1, kind="stable")[:, :n_partners], axis=1)


@dataclass(frozen=True)
class _InputKernels:
    """Standardised training inputs and the eigendecomposed unit-amplitude kernels."""

    xs: np.ndarray  # (N_n, 2, k)
    x_mean: np.ndarray  # (N_n, 2)
    x_std: np.ndarray  # (N_n, 2)
    lam: np.ndarray  # (N_n, 2, E, k), clipped at 0
    basis: np.ndarray  # (N_n, 2, E, k, k)


def _input_kernels(n: np.ndarray) -> _InputKernels:
    """``K = U diag(lambda) U^T`` of every non-vascular corner, axis and ``eta``."""
    x = np.moveaxis(n, 0, -1)  # (Nn, 2, k)
    x_mean = x.mean(axis=-1)
    x_std = np.maximum(x.std(axis=-1), _MIN_INPUT_STD_PX)
    xs = (x - x_mean[..., None]) / x_std[..., None]
    d2 = (xs[..., :, None] - xs[..., None, :]) ** 2  # (Nn, 2, k, k)
    kern = np.exp(-0.5 * d2[:, :, None] / ETA_GRID[None, None, :, None, None] ** 2)
    lam, basis = np.linalg.eigh(kern)  # (Nn, 2, E, k), (Nn, 2, E, k, k)
    return _InputKernels(xs, x_mean, x_std, np.maximum(lam, 0.0), basis)


def _search_hyperparameters(
    v: np.ndarray, partners: np.ndarray, inputs: _InputKernels, s2: float
) -> dict[str, np.ndarray]:
    """The grid search of ``(c, eta)`` for every pair, in blocks of vascular corners.

    Returns the :class:`GPRModel` fields ``y_mean``, ``eta_index``, ``c``, ``basis``,
    ``inv_diag``, ``beta`` and ``log_likelihood``.
    """
    k, nv, _ = v.shape
    nn = inputs.lam.shape[0]
    m_p = partners.shape[1]
    y = np.moveaxis(v, 0, -1)  # (Nv, 2, k)
    y_mean = y.mean(axis=-1)
    yc = y - y_mean[..., None]
    y_var = np.maximum(yc.var(axis=-1), 1e-6)  # (Nv, 2)
    out = {
        "eta_index": np.zeros((nv, m_p, 2), np.int8),
        "c": np.zeros((nv, m_p, 2)),
        "log_likelihood": np.zeros((nv, m_p, 2), np.float32),
        "inv_diag": np.zeros((nv, m_p, 2, k), np.float32),
        "beta": np.zeros((nv, m_p, 2, k), np.float32),
    }
    # U^T y for every vascular corner as one matrix product per axis: (k, Nn E k) columns.
    u_cols = [
        np.ascontiguousarray(np.moveaxis(inputs.basis[:, a], 2, 0).reshape(k, -1)) for a in (0, 1)
    ]
    rows_per_chunk = max(1, _CHUNK_PAIRS // max(m_p, 1))
    for i0 in range(0, nv, rows_per_chunk):
        sl = slice(i0, min(i0 + rows_per_chunk, nv))
        jn = partners[sl]  # (b, M)
        z = np.empty((jn.shape[0], m_p, 2, len(ETA_GRID), k))
        for a in (0, 1):
            za = (yc[sl, a] @ u_cols[a]).reshape(jn.shape[0], nn, len(ETA_GRID), k)
            z[:, :, a] = np.take_along_axis(za, jn[:, :, None, None], 1)
        lam_p = inputs.lam[jn]  # (b, M, 2, E, k)
        c = y_var[sl][:, None, :, None] * C_GRID  # (b, 1, 2, C)
        best, best_e, best_c = _best_on_grid(z, lam_p, c, s2)
        lam_sel = np.take_along_axis(lam_p, best_e[..., None, None], 3)[:, :, :, 0]
        z_sel = np.take_along_axis(z, best_e[..., None, None], 3)[:, :, :, 0]
        inv = 1.0 / (best_c[..., None] * lam_sel + s2)
        out["eta_index"][sl] = best_e
        out["c"][sl] = best_c
        out["log_likelihood"][sl] = best
        out["inv_diag"][sl] = inv
        out["beta"][sl] = inv * z_sel
    return {"y_mean": y_mean, "basis": inputs.basis, **out}


def _best_on_grid(
    z: np.ndarray, lam_p: np.ndarray, c: np.ndarray, s2: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Largest log marginal likelihood over ``eta`` and ``c`` of a block of pairs.

    ``z`` (b, M, 2, E, k) is ``U^T (y - y_mean)``, ``lam_p`` (b, M, 2, E, k) the kernel
    eigenvalues, ``c`` (b, 1, 2, C) the amplitudes. Returns the likelihood, the ``eta``
    index and the amplitude, each (b, M, 2).
    """
    k = z.shape[-1]
    # The grid search only ranks likelihoods: float32 halves its cost.
    z32, lam32, c32 = z.astype(np.float32), lam_p.astype(np.float32), c.astype(np.float32)
    best = np.full(z.shape[:3], -np.inf)
    best_e = np.zeros(z.shape[:3], np.int64)
    best_c = np.zeros(z.shape[:3])
    for e in range(len(ETA_GRID)):
        den = c32[..., None] * lam32[:, :, :, e, None, :] + np.float32(s2)  # (b,M,2,C,k)
        ll = -0.5 * (
            np.log(den).sum(-1)
            + (z32[:, :, :, e, None, :] ** 2 / den).sum(-1)
            + np.float32(k * np.log(2 * np.pi))
        )  # (b, M, 2, C)
        ci = ll.argmax(-1)
        val = np.take_along_axis(ll, ci[..., None], -1)[..., 0]
        better = val > best
        best = np.where(better, val, best)
        best_e = np.where(better, e, best_e)
        c_sel = np.take_along_axis(np.broadcast_to(c, ll.shape), ci[..., None], -1)
        best_c = np.where(better, c_sel[..., 0], best_c)
    return best, best_e, best_c


def combine_gpr_predictions(
    mean: np.ndarray, var: np.ndarray, active: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Inverse-variance combination per vascular corner and axis (supplement, Algorithm 2).

    Parameters
    ----------
    mean, var : ndarray, shape (N_v, M, 2)
        Pair predictions and variances.
    active : ndarray, shape (N_v, M), bool, optional
        Pairs whose non-vascular corner is tracked.

    Returns
    -------
    flow : ndarray, shape (N_v, 2), float64
        ``sum_j w_j p_j`` with ``w_j = (1 / v_j) / sum_j (1 / v_j)``; NaN without pairs.
    combined_var : ndarray, shape (N_v, 2), float64
        ``sum_j w_j v_j`` (Eq. combination variance), the harmonic mean of the variances.
    """
    inv = 1.0 / var
    if active is not None:
        inv = np.where(active[..., None], inv, 0.0)
    total = inv.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        flow = (inv * np.where(inv > 0, mean, 0.0)).sum(axis=1) / total
        combined = (inv * var).sum(axis=1) / total
    flow[total <= 0] = np.nan
    combined[total <= 0] = np.inf
    return flow, combined


class GPRCompensator(LiveCornerTracking, BaselineMethod):
    """MRC with per-pair Gaussian processes in place of the linear pairs (supplement).

    Use :meth:`fit`. Corners and Lucas-Kanade tracking are MRC's; the model is
    :func:`fit_gpr_model`; the mask is mapped by :class:`~mrc.engine.warp.MaskMapper`.

    Attributes
    ----------
    model : GPRModel
    vascular_corners, nonvascular_corners : ndarray, shape (N_v, 2) / (N_n, 2), float32
    variance_threshold_px2 : float
        ``v_th``: vascular corners with a larger combined variance on either axis are not
        predicted.

    References
    ----------
    .. [1] Yang et al., supplementary material, Algorithms 1-2.

    Examples
    --------
    >>> from mrc.phantom import make_phantom
    >>> ph = make_phantom(seed=0, n_frames=20, n_contrast=14)
    >>> m = GPRCompensator.fit(ph.frames[:14], ph.reference, ph.reference_mask,
    ...                        fov_mask=ph.fov_mask, n_partners=50)
    >>> m.predict(ph.frames[10]).lost  # inside the training range of the breathing
    False
    """

    method_name = "gpr"

    def __init__(
        self,
        *,
        config: MRCConfig,
        reference_mask: np.ndarray,
        window: IntensityWindow,
        tracker: ReferenceTracker,
        vascular_corners: np.ndarray,
        nonvascular_corners: np.ndarray,
        model: GPRModel,
        variance_threshold_px2: float,
        learning_time_s: float,
    ) -> None:
        self.config = config
        self.reference_mask = reference_mask
        self.window = window
        self.vascular_corners = vascular_corners
        self.nonvascular_corners = nonvascular_corners
        self.model = model
        self.variance_threshold_px2 = variance_threshold_px2
        self.learning_time_s = learning_time_s
        self._tracker = tracker
        self._mapper = MaskMapper(
            reference_mask,
            sigma_px=config.warp_sigma_px,
            step=config.warp_grid_step,
            method=config.mask_mapping,
        )

    @classmethod
    def fit(
        cls,
        contrast_frames: np.ndarray,
        reference: int,
        mask: np.ndarray,
        config: MRCConfig | None = None,
        *,
        fov_mask: np.ndarray | None = None,
        window: IntensityWindow | None = None,
        noise_std_px: float = 0.01,
        n_partners: int | None = 50,
        variance_threshold_px2: float = 1.0,
    ) -> GPRCompensator:
        """Track the contrasted frames and fit the per-pair GPs (supplement, Algorithm 1).

        The parameters below are GPR's own; the common ones are :meth:`mrc.Compensator.fit`'s
        (``config`` for corners, tracking, loss and mask mapping, as MRC).

        Parameters
        ----------
        noise_std_px : float, keyword-only
            ``sigma_n`` (0.01, supplement).
        n_partners : int, keyword-only, optional
            Non-vascular partners per vascular corner, the most correlated (``|rho|``)
            first; ``None`` uses all pairs as the supplement does. Default 50: with all
            pairs the many uncorrelated pairs that happen to get a small variance dominate
            the inverse-variance weights (MD 0.99 mm instead of 0.27 mm on
            ``make_phantom(seed=0)``). Measured for 300 x 500 corners and k = 14: all pairs
            fit in about 5 s and predict in 35 ms per frame, 50 partners in 1 s and 6 ms.
        variance_threshold_px2 : float, keyword-only
            ``v_th`` of Algorithm 2, pixels^2.

        Returns
        -------
        GPRCompensator

        Raises
        ------
        InputError, NotEnoughCornersError
        """
        t0 = time.perf_counter()
        inp = check_fit_inputs(contrast_frames, reference, mask, config, fov_mask, window)
        if variance_threshold_px2 <= 0:
            raise InputError(
                f"variance_threshold_px2: expected > 0, got {variance_threshold_px2!r}",
                param="variance_threshold_px2",
            )
        cfg = inp.config
        corners = detect_corners(inp.reference8, inp.mask, cfg, fov_mask=inp.fov_mask)
        tracker = ReferenceTracker(inp.reference8, cfg)
        nv = len(corners.vascular)
        flows, tracked = track_contrasted(
            tracker,
            inp.frames8,
            inp.reference,
            np.concatenate([corners.vascular, corners.nonvascular]),
        )
        model = fit_gpr_model(
            flows[:, :nv],
            flows[:, nv:],
            vascular_tracked=tracked[:, :nv],
            nonvascular_tracked=tracked[:, nv:],
            noise_std_px=noise_std_px,
            n_partners=n_partners,
        )
        return cls(
            config=cfg,
            reference_mask=inp.mask,
            window=inp.window,
            tracker=tracker,
            vascular_corners=corners.vascular,
            nonvascular_corners=corners.nonvascular,
            model=model,
            variance_threshold_px2=float(variance_threshold_px2),
            learning_time_s=time.perf_counter() - t0,
        )

    def predict_from_flow(
        self,
        nonvascular_flow: np.ndarray,
        nonvascular_tracked: np.ndarray | None = None,
        *,
        track_ms: float = 0.0,
        t_start: float | None = None,
    ) -> Prediction:
        """Roadmap from given non-vascular flows, shape (N_n, 2) (no image tracking).

        Lost as MRC's frames are (:func:`~mrc.engine.predict.too_few_tracked`), or when
        too few of the modelled vascular corners have a combined variance under ``v_th``.
        """
        t_start = time.perf_counter() if t_start is None else t_start
        tp = time.perf_counter()
        flow_n, tracked = check_nonvascular_flow(
            nonvascular_flow, nonvascular_tracked, len(self.nonvascular_corners)
        )
        mean, var = self.model.predict_pairs(flow_n)
        active = tracked[self.model.partners]
        flow_v, combined = combine_gpr_predictions(mean, var, active)
        confident = (combined <= self.variance_threshold_px2).all(axis=1)
        flow_v[~confident] = np.nan
        valid = confident & np.isfinite(flow_v).all(axis=1)
        t_warp = time.perf_counter()
        reason = too_few_tracked(self.config, tracked) or too_few_predicted(
            self.config,
            valid[self.model.modelled],
            what=f"of the modelled vascular corners have a GPR variance below "
            f"v_th={self.variance_threshold_px2:g} px^2",
        )
        mask = (
            np.zeros_like(self.reference_mask)
            if reason
            else self._mapper(self.vascular_corners, flow_v)
        )
        return make_prediction(
            mask=mask,
            vascular_ref=self.vascular_corners,
            vascular_flow=flow_v,
            nonvascular_ref=self.nonvascular_corners,
            nonvascular_flow=flow_n,
            nonvascular_tracked=tracked,
            t_start=t_start,
            track_ms=track_ms,
            predict_ms=(t_warp - tp) * 1e3,
            warp_ms=(time.perf_counter() - t_warp) * 1e3,
            lost_reason=reason,
            n_inlier_pairs=int(active.sum()),
        )
