"""Prediction of the vascular flows from the live non-vascular flows (Eqs. 3-7).

Convention: flows are ``(dx, dy)`` pixels, reference -> frame.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from mrc.config import MRCConfig
from mrc.engine.model import MotionModel
from mrc.engine.outliers import gof_inliers

__all__ = [
    "VascularFlowPrediction",
    "active_pairs",
    "combine_pair_predictions",
    "predict_vascular_flow",
    "too_far_beyond",
    "too_few_predicted",
    "too_few_tracked",
]


@dataclass(frozen=True)
class VascularFlowPrediction:
    """Predicted vascular flows of one live frame.

    Attributes
    ----------
    flow : ndarray, shape (N_v, 2), float64
        Predicted flow of every vascular corner; NaN where no pair is left.
    valid : ndarray, shape (N_v,), bool
        Vascular corners with a prediction.
    pair_predictions : ndarray, shape (P, 2), float64
        Per-pair predictions P_hat (Eq. 5) (a transposed view of the axis-major array).
    active : ndarray, shape (P,), bool
        Pairs whose non-vascular corner was tracked.
    inlier : ndarray, shape (P,), bool
        Pairs kept after GOF (equal to ``active`` when GOF is off).
    spread : ndarray, shape (N_v,), float64
        Weighted standard deviation of the kept pairs' predictions of each vascular corner,
        ``sqrt(var_x + var_y)`` pixels, with the weights of ``flow``; NaN where no pair is
        left (see :func:`combine_pair_predictions`).
    gof_ms : float
        Wall time of the outlier filter, milliseconds (0 without GOF).
    """

    flow: np.ndarray
    valid: np.ndarray
    pair_predictions: np.ndarray
    active: np.ndarray
    inlier: np.ndarray
    spread: np.ndarray
    gof_ms: float = 0.0

    @property
    def rejected(self) -> np.ndarray:
        """Pairs that GOF removed, shape (P,), bool."""
        return self.active & ~self.inlier


def predict_vascular_flow(
    model: MotionModel,
    nonvascular_flow: np.ndarray,
    nonvascular_tracked: np.ndarray | None = None,
    *,
    gof: bool = True,
    n_sigma: float = 3.0,
) -> VascularFlowPrediction:
    """Predict every vascular flow as the weighted mean of its pairs' predictions.

    Without GOF this is Eq. (3); with GOF the outlying pairs are dropped and the weights of
    the remaining ones renormalised (Algorithm 2, Eq. 7). Pairs whose non-vascular corner
    was not tracked in this frame are dropped the same way, before GOF.

    Parameters
    ----------
    model : MotionModel
    nonvascular_flow : ndarray, shape (N_n, 2)
        Live flows F^n_q of the non-vascular corners.
    nonvascular_tracked : ndarray, shape (N_n,), bool, optional
        Tracking status; all tracked when omitted.
    gof : bool
        Apply the Gaussian outlier filter.
    n_sigma : float
        GOF bound.

    Returns
    -------
    VascularFlowPrediction

    References
    ----------
    .. [1] Yang et al., Eqs. (3)-(7), Algorithm 2.

    Examples
    --------
    >>> from mrc.engine.model import fit_motion_model
    >>> t = np.linspace(0, 1, 8)[:, None, None]
    >>> d_n = np.concatenate([t, 2 * t], axis=1) * np.ones((1, 1, 2))   # (8, 2, 2)
    >>> m = fit_motion_model(3 * d_n[:, :1], d_n)                       # vascular = 3 * first
    >>> pred = predict_vascular_flow(m, np.array([[1.0, 1.0], [2.0, 2.0]]))
    >>> np.round(pred.flow, 6).tolist()
    [[3.0, 3.0]]
    """
    flow_t = np.ascontiguousarray(np.asarray(nonvascular_flow, dtype=np.float64).T)
    tracked = None if nonvascular_tracked is None else np.asarray(nonvascular_tracked, bool)
    pairs_t = model.predict_pairs_t(flow_t)
    active = active_pairs(model, tracked, flow_t)
    t_gof = time.perf_counter()
    inlier = gof_inliers(pairs_t, model.groups, active, n_sigma) if gof else active
    gof_ms = (time.perf_counter() - t_gof) * 1e3
    flow, valid, spread = combine_pair_predictions(model, pairs_t, inlier)
    return VascularFlowPrediction(
        flow=flow,
        valid=valid,
        pair_predictions=pairs_t.T,
        active=active,
        inlier=inlier,
        spread=spread,
        gof_ms=gof_ms,
    )


def active_pairs(
    model: MotionModel, nonvascular_tracked: np.ndarray | None, nonvascular_flow_t: np.ndarray
) -> np.ndarray:
    """Pairs whose non-vascular corner is tracked with a finite flow, shape (P,), bool.

    ``nonvascular_flow_t`` is the axis-major flow array, shape (2, N_n).
    """
    ok = np.isfinite(nonvascular_flow_t).all(axis=0)
    if nonvascular_tracked is not None:
        ok &= nonvascular_tracked
    return np.take(ok, model.pair_nonvascular)


def combine_pair_predictions(
    model: MotionModel, pairs_t: np.ndarray, keep: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted mean of the kept pair predictions of each vascular corner (Eq. 7), and
    their weighted spread.

    The weights of the kept pairs are renormalised per vascular corner. The spread (not
    in the paper) is the weighted standard deviation of the same predictions with the
    same weights, ``sqrt(var_x + var_y)``: pairs that disagree about a corner mean a
    motion the model does not explain (:mod:`mrc.confidence`). It costs one more
    segmented sum over the pairs.

    Parameters
    ----------
    model : MotionModel
    pairs_t : ndarray, shape (2, P)
        Per-pair predictions, axis-major.
    keep : ndarray, shape (P,), bool
        Pairs to use.

    Returns
    -------
    flow : ndarray, shape (N_v, 2), float64
        NaN where no pair is kept.
    valid : ndarray, shape (N_v,), bool
    spread : ndarray, shape (N_v,), float64
        Pixels; NaN where no pair is kept, 0 for a single pair.

    Examples
    --------
    >>> from mrc.engine.model import fit_motion_model
    >>> t = np.linspace(0, 1, 8)[:, None, None]
    >>> d_n = np.concatenate([t, 2 * t], axis=1) * np.ones((1, 1, 2))   # (8, 2, 2)
    >>> m = fit_motion_model(3 * d_n[:, :1], d_n)                       # two pairs
    >>> pairs_t = np.array([[1.0, 3.0], [0.0, 0.0]])                   # they disagree in x
    >>> flow, valid, spread = combine_pair_predictions(m, pairs_t, np.array([True, True]))
    >>> flow.tolist(), spread.tolist()
    ([[2.0, 0.0]], [1.0])
    """
    pg = model.groups
    w = model.weight * keep
    wsum = pg.sum(w)
    wp = pairs_t * w
    second = wp * pairs_t
    with np.errstate(invalid="ignore", divide="ignore"):
        flow_g = pg.sum(wp) / wsum
        var_g = pg.sum(second[0] + second[1]) / wsum - (flow_g * flow_g).sum(axis=0)
    flow_g[:, wsum <= 0] = np.nan
    # E[p^2] - E[p]^2 may round below zero for pairs that agree.
    spread_g = np.sqrt(np.maximum(var_g, 0.0))
    spread_g[wsum <= 0] = np.nan
    flow = pg.scatter(flow_g).T
    valid = np.isfinite(flow).all(axis=1)
    return flow, valid, pg.scatter(spread_g)


def too_few_tracked(config: MRCConfig, nonvascular_tracked: np.ndarray) -> str:
    """Why a live frame is lost for lack of tracked non-vascular corners; "" if it is not.

    The frame is lost when fewer than ``config.min_tracked_nonvascular_fraction`` of the
    non-vascular corners (shape (N_n,), bool) were tracked; no corner at all is 0%.

    Examples
    --------
    >>> too_few_tracked(MRCConfig.paper(), np.array([True, False, False, False, False]))
    'only 20% of the non-vascular corners were tracked (minimum 25%)'
    """
    return _too_few(
        nonvascular_tracked,
        config.min_tracked_nonvascular_fraction,
        "of the non-vascular corners were tracked",
    )


def too_few_predicted(
    config: MRCConfig,
    vascular_valid: np.ndarray,
    *,
    what: str = "of the modelled vascular corners could be predicted",
) -> str:
    """Why a live frame is lost for lack of predicted vascular corners; "" if it is not.

    The frame is lost when fewer than ``config.min_valid_vascular_fraction`` of the
    vascular corners given (shape (N,), bool: those the method models) have a prediction;
    ``what`` says what "predicted" means for the method, in the message.
    """
    return _too_few(vascular_valid, config.min_valid_vascular_fraction, what)


def too_far_beyond(config: MRCConfig, ratio: float) -> str:
    """Why a live frame is lost for moving too far beyond the contrasted frames; "" if not.

    Not in the paper (``config.max_beyond_range``, None in both presets: never). ``ratio``
    is :meth:`mrc.engine.subspace.TrainingRange.ratio` of the frame: how many times its
    non-vascular corners moved as far as in any contrasted frame. A NaN ratio (nothing
    measured) does not lose the frame.

    Examples
    --------
    >>> too_far_beyond(MRCConfig(max_beyond_range=4.0), 5.2)
    'the tissue moved 5.2 times as far as in any contrasted frame (maximum 4)'
    >>> too_far_beyond(MRCConfig(), 5.2)
    ''
    """
    limit = config.max_beyond_range
    if limit is None or not np.isfinite(ratio) or ratio <= limit:
        return ""
    return (
        f"the tissue moved {ratio:.1f} times as far as in any contrasted frame (maximum {limit:g})"
    )


def _too_few(flags: np.ndarray, minimum: float, what: str) -> str:
    flags = np.asarray(flags, bool)
    frac = float(flags.mean()) if flags.size else 0.0
    if frac >= minimum:
        return ""
    return f"only {frac:.0%} {what} (minimum {minimum:.0%})"
