"""Evaluation criteria of the paper: R (centerline coverage) and MD (mean distance).

Convention: masks are ``(H, W)`` bool arrays indexed ``[row, col]``; distances are in
millimetres when a pixel spacing is given, else in pixels.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy import ndimage
from skimage.morphology import skeletonize

from mrc.engine.checks import check_image
from mrc.errors import InputError

if TYPE_CHECKING:
    from mrc.run import RunResult

__all__ = [
    "FrameScore",
    "SequenceSummary",
    "centerline",
    "confidence_counts",
    "coverage_ratio",
    "mean_distance",
    "score_frame",
    "score_run",
    "summarize",
]


def centerline(mask: np.ndarray) -> np.ndarray:
    """Centerline of a vessel mask by skeletonisation (the paper's g), (H, W) bool."""
    check_image(mask, "mask")
    return skeletonize(mask.astype(bool))


def coverage_ratio(true_centerline: np.ndarray, predicted_mask: np.ndarray) -> float:
    """R of Eq. (8): share of the true centerline covered by the predicted mask.

    Parameters
    ----------
    true_centerline : ndarray, shape (H, W), bool
        M_gt, the labelled centerline.
    predicted_mask : ndarray, shape (H, W), bool
        The mapped roadmap M(M_r, F~^v_q).

    Returns
    -------
    float
        In [0, 1]; NaN when the true centerline is empty.

    Examples
    --------
    >>> gt = np.zeros((10, 10), bool); gt[5, 2:8] = True
    >>> pred = np.zeros((10, 10), bool); pred[4:7, 2:5] = True
    >>> coverage_ratio(gt, pred)
    0.5
    """
    n = int(true_centerline.sum())
    if n == 0:
        return float("nan")
    return float((true_centerline & predicted_mask).sum()) / n


def mean_distance(
    true_centerline: np.ndarray, predicted_centerline: np.ndarray, pixel_spacing_mm: float | None
) -> float:
    """MD of Eq. (9): mean distance from each true centerline point to the predicted one.

    Parameters
    ----------
    true_centerline, predicted_centerline : ndarray, shape (H, W), bool
    pixel_spacing_mm : float or None
        mm per pixel; None gives pixels.

    Returns
    -------
    float
        NaN when either centerline is empty.

    Examples
    --------
    >>> a = np.zeros((20, 20), bool); a[5, 2:18] = True
    >>> b = np.roll(a, 3, axis=0)
    >>> mean_distance(a, b, 0.5)
    1.5
    """
    if not true_centerline.any() or not predicted_centerline.any():
        return float("nan")
    dist = ndimage.distance_transform_edt(~predicted_centerline)
    scale = 1.0 if pixel_spacing_mm is None else float(pixel_spacing_mm)
    return float(dist[true_centerline].mean()) * scale


@dataclass(frozen=True)
class FrameScore:
    """R and MD of one frame (MD in mm, or pixels when ``unit == "px"``)."""

    frame: int
    r: float
    md: float
    unit: str


def score_frame(
    true_mask: np.ndarray,
    predicted_mask: np.ndarray,
    *,
    pixel_spacing_mm: float | None,
    frame: int = 0,
    true_centerline: np.ndarray | None = None,
) -> FrameScore:
    """Score one predicted roadmap against the true vessel mask.

    Parameters
    ----------
    true_mask : ndarray, shape (H, W), bool
        True vessel mask (its centerline is the reference of R and MD).
    predicted_mask : ndarray, shape (H, W), bool
    pixel_spacing_mm : float or None
    frame : int
        Frame index, carried into the result.
    true_centerline : ndarray, shape (H, W), bool, optional
        Precomputed centerline of ``true_mask``.

    Returns
    -------
    FrameScore
        ``md`` is NaN when the prediction is empty (e.g. tracking lost).
    """
    check_image(true_mask, "true_mask")
    check_image(predicted_mask, "predicted_mask", true_mask.shape, why=" (the true mask's size)")
    gt = centerline(true_mask) if true_centerline is None else true_centerline
    pred_cl = centerline(predicted_mask)
    return FrameScore(
        frame=int(frame),
        r=coverage_ratio(gt, predicted_mask),
        md=mean_distance(gt, pred_cl, pixel_spacing_mm),
        unit="px" if pixel_spacing_mm is None else "mm",
    )


@dataclass(frozen=True)
class SequenceSummary:
    """Per-sequence summary over the scored frames.

    ``n_lost`` frames had no roadmap; their MD is NaN and they are excluded from the MD
    statistics but count as R = 0.
    """

    n_frames: int
    n_lost: int
    md_mean: float
    md_median: float
    r_mean: float
    r_median: float
    unit: str

    def line(self) -> str:
        """One human-readable line."""
        return (
            f"MD {self.md_mean:.3f} {self.unit} (median {self.md_median:.3f}), "
            f"R {self.r_mean:.3f} (median {self.r_median:.3f}), "
            f"{self.n_frames} frames, {self.n_lost} without roadmap"
        )


def summarize(scores: list[FrameScore]) -> SequenceSummary:
    """Mean and median of R and MD over frames."""
    if not scores:
        raise InputError("summarize: no frame scores")
    md = np.array([s.md for s in scores], float)
    r = np.array([0.0 if math.isnan(s.r) else s.r for s in scores], float)
    ok = np.isfinite(md)
    nan = float("nan")
    return SequenceSummary(
        n_frames=len(scores),
        n_lost=int((~ok).sum()),
        md_mean=float(md[ok].mean()) if ok.any() else nan,
        md_median=float(np.median(md[ok])) if ok.any() else nan,
        r_mean=float(r.mean()),
        r_median=float(np.median(r)),
        unit=scores[0].unit,
    )


def confidence_counts(run: RunResult) -> tuple[int, int, int]:
    """Low-confidence live frames of a run: ``(all, by the expected error only, fallback)``.

    Lost frames are never counted (they have no roadmap). A fallback frame whose expected
    error also passed the threshold counts as fallback. What the command line, the
    recordings, the app, the batch table and the exports report is
    :func:`mrc.summary.frame_counts`, over every frame, contrasted ones included.

    Returns
    -------
    tuple of int
        ``n_low == n_expected_only + n_fallback``.
    """
    live = np.zeros(len(run.lost), bool)
    live[run.live_frames] = True
    low = run.low_confidence & ~run.lost & live
    fallback = low & (run.fallback != "")
    return int(low.sum()), int((low & ~fallback).sum()), int(fallback.sum())


def score_run(
    masks: np.ndarray,
    true_masks: np.ndarray,
    frames: Sequence[int],
    *,
    pixel_spacing_mm: float | None,
    lost: np.ndarray | None = None,
) -> list[FrameScore]:
    """R and MD of the given frames of a run against the true masks."""
    if masks.shape != true_masks.shape:
        raise InputError(
            f"the run has masks of shape {masks.shape} but the truth has {true_masks.shape}: "
            "they are not from the same sequence"
        )
    scores = []
    for i in frames:
        pred = masks[i] if lost is None or not lost[i] else np.zeros_like(masks[i])
        scores.append(
            score_frame(
                true_masks[i],
                pred,
                pixel_spacing_mm=pixel_spacing_mm,
                frame=int(i),
                true_centerline=centerline(true_masks[i]),
            )
        )
    return scores
