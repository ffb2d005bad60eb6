"""What the methods return: the roadmap of one live frame and the tracks a fit learnt on.

:class:`Prediction` (with its :class:`StageTimings`) is what every method's ``predict``
returns, MRC's and the baselines'; :class:`TrainingResult` holds the tracking of the
contrasted frames a fit used. Plain frozen dataclasses of numpy arrays, shapes documented.

Convention: points are ``(x, y)`` pixels, origin top-left; flows go reference -> frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mrc.engine.model import MotionModel

__all__ = ["Prediction", "StageTimings", "TrainingResult"]


@dataclass(frozen=True)
class StageTimings:
    """Wall time of each stage of one prediction, milliseconds."""

    track_ms: float
    predict_ms: float
    gof_ms: float
    warp_ms: float
    total_ms: float


@dataclass(frozen=True)
class Prediction:
    """The roadmap of one live frame and everything that produced it.

    Attributes
    ----------
    mask : ndarray, shape (H, W), bool
        Predicted roadmap; all False when ``lost``.
    vascular_points : ndarray, shape (N_v, 2), float32
        Predicted positions of the vascular corners (NaN where not predicted).
    vascular_flow : ndarray, shape (N_v, 2), float32
        Predicted flows (NaN where not predicted).
    vascular_valid : ndarray, shape (N_v,), bool
    nonvascular_points : ndarray, shape (N_n, 2), float32
        Tracked positions of the non-vascular corners.
    nonvascular_flow : ndarray, shape (N_n, 2), float32
    nonvascular_tracked : ndarray, shape (N_n,), bool
    failed_points : ndarray, shape (F, 2), float32
        Reference positions of the non-vascular corners that failed tracking.
    gof_rejected_pairs : ndarray, shape (R, 2), int32
        ``(vascular index, non-vascular index)`` of the pairs removed by GOF.
    gof_rejected_points : ndarray, shape (R, 2), float32
        Where each rejected pair predicted its vascular corner.
    n_inlier_pairs : int
    gof_rejection_rate : float
        Rejected / (rejected + inliers); 0 without GOF.
    mean_displacement : float
        Mean norm of the valid vascular flows, pixels (NaN when none).
    timings : StageTimings
    lost : bool
        True when tracking is too poor for any roadmap (the mask is empty).
    lost_reason : str
    low_confidence : bool
        Not in the paper. True when the roadmap came through a fallback tier (the paper's
        method gave no answer for this frame): usable, but not the paper's prediction.
        Never True on a lost frame.
    fallback : {"", "floor", "affine", "global"}
        The deepest fallback tier used: ``""`` the paper's method, ``"floor"`` pairs
        above ``fallback_rho_floor`` (tier 1), ``"affine"`` a RANSAC affine fit of the
        non-vascular flows (tier 2), ``"global"`` one similarity or translation of the
        whole roadmap (tier 3, ``fallback_global``). See :class:`~mrc.config.MRCConfig`.
    confidence_reason : str
        Why the frame is low-confidence (which tier and why); "" otherwise.
    pair_spread_px : ndarray, shape (N_v,), float32
        Not in the paper. Weighted standard deviation ``sqrt(var_x + var_y)`` of the
        per-pair predictions of each vascular corner over the pairs its prediction used
        (after tracking and GOF, with the renormalised weights of Eq. 7; floor pairs for a
        corner filled by the floor tier), pixels; NaN where no pair predicted the corner
        (unmodelled, affine-filled, lost pairs) and everywhere for methods without pairs
        (the baselines). Read by :mod:`mrc.confidence`. None when constructing means all
        NaN.
    library_frame : int
        Not in the paper. For the cardiac-gated method (:mod:`mrc.engine.gated`): the
        position among the contrasted frames of the library roadmap this frame was given;
        -1 for every other method.
    """

    mask: np.ndarray
    vascular_points: np.ndarray
    vascular_flow: np.ndarray
    vascular_valid: np.ndarray
    nonvascular_points: np.ndarray
    nonvascular_flow: np.ndarray
    nonvascular_tracked: np.ndarray
    failed_points: np.ndarray
    gof_rejected_pairs: np.ndarray
    gof_rejected_points: np.ndarray
    n_inlier_pairs: int
    gof_rejection_rate: float
    mean_displacement: float
    timings: StageTimings
    lost: bool = False
    lost_reason: str = ""
    low_confidence: bool = False
    fallback: str = ""
    confidence_reason: str = ""
    pair_spread_px: np.ndarray | None = None
    library_frame: int = -1

    def __post_init__(self) -> None:
        if self.pair_spread_px is None:
            n = len(self.vascular_valid)
            object.__setattr__(self, "pair_spread_px", np.full(n, np.nan, np.float32))


@dataclass(frozen=True)
class TrainingResult:
    """Tracking of the contrasted frames used to learn the model.

    Attributes
    ----------
    vascular_flows : ndarray, shape (k, N_v, 2), float32
    nonvascular_flows : ndarray, shape (k, N_n, 2), float32
    vascular_tracked : ndarray, shape (k, N_v), bool
    nonvascular_tracked : ndarray, shape (k, N_n), bool
    pairs_per_vascular : ndarray, shape (N_v,), int
        Selected pairs of each vascular corner (0: unmodelled).
    track_s, fit_s : float
        Time spent tracking the contrasted frames and fitting the model.
    """

    vascular_flows: np.ndarray
    nonvascular_flows: np.ndarray
    vascular_tracked: np.ndarray
    nonvascular_tracked: np.ndarray
    pairs_per_vascular: np.ndarray
    track_s: float
    fit_s: float

    @classmethod
    def from_tracks(
        cls,
        flows: np.ndarray,
        tracked: np.ndarray,
        n_vascular: int,
        model: MotionModel,
        *,
        track_s: float,
        fit_s: float,
    ) -> TrainingResult:
        """Split tracks ``(k, N_v + N_n, 2)`` / ``(k, N_v + N_n)``, vascular corners first."""
        return cls(
            vascular_flows=flows[:, :n_vascular],
            nonvascular_flows=flows[:, n_vascular:],
            vascular_tracked=tracked[:, :n_vascular],
            nonvascular_tracked=tracked[:, n_vascular:],
            pairs_per_vascular=model.pairs_per_vascular,
            track_s=track_s,
            fit_s=fit_s,
        )
