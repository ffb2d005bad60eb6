"""Helpers shared by the baselines: their base class, affine mask mapping, result assembly.

Input checks are the engine's (:mod:`mrc.engine.checks`), the contrasted-frame tracking is
:func:`mrc.engine.tracking.track_contrasted` and the loss policy of methods with
non-vascular corners :func:`mrc.engine.predict.too_few_tracked` /
:func:`~mrc.engine.predict.too_few_predicted`.

Convention: points are ``(x, y)`` pixels, origin top-left; flows go reference -> frame; a
2x3 affine ``A`` maps a reference point ``p`` to ``A @ [x, y, 1]`` in the frame.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from mrc.engine.prediction import Prediction, StageTimings

__all__: list[str] = []

EMPTY_POINTS = np.empty((0, 2), np.float32)


class BaselineMethod:
    """What every baseline shares of :class:`mrc.methods.Method` without writing it out.

    A baseline is the method as published: it never falls back.
    """

    model_fallback: str = ""
    model_note: str = ""


def warp_mask_affine(mask: np.ndarray, affine: np.ndarray) -> np.ndarray:
    """Map a reference mask forward through a 2x3 affine (bilinear, threshold one half).

    Convention: ``affine`` maps reference ``(x, y)`` to frame ``(x, y)``.
    """
    h, w = mask.shape
    src = np.where(mask, np.uint8(255), np.uint8(0))
    out = cv2.warpAffine(
        src,
        np.asarray(affine, np.float64),
        (w, h),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    return out >= 128


def apply_affine(affine: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Images of ``points`` (N, 2) under a 2x3 affine, (N, 2) float64."""
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    a = np.asarray(affine, np.float64)
    return pts @ a[:, :2].T + a[:, 2]


def affine_prediction(
    affine: np.ndarray,
    reference_mask: np.ndarray,
    vascular_corners: np.ndarray,
    *,
    lost_reason: str,
    t_start: float,
    t_tracked: float,
) -> Prediction:
    """The prediction of a global-affine method: ``reference_mask`` and its corners moved
    by ``affine`` (2, 3); a lost frame's mask is not warped (it is emptied).

    ``t_start`` and ``t_tracked`` are :func:`time.perf_counter` readings at the start of
    the frame and at the end of its tracking; what happened since is the prediction stage.
    Convention: ``affine`` maps reference ``(x, y)`` to frame ``(x, y)``.
    """
    flow = apply_affine(affine, vascular_corners) - vascular_corners
    t_predicted = time.perf_counter()
    mask = reference_mask if lost_reason else warp_mask_affine(reference_mask, affine)
    t_warped = time.perf_counter()
    return make_prediction(
        mask=mask,
        vascular_ref=vascular_corners,
        vascular_flow=flow,
        t_start=t_start,
        track_ms=(t_tracked - t_start) * 1e3,
        predict_ms=(t_predicted - t_tracked) * 1e3,
        warp_ms=(t_warped - t_predicted) * 1e3,
        lost_reason=lost_reason,
    )


def mask_grid_points(mask: np.ndarray, step: int) -> np.ndarray:
    """Pixels of ``mask`` on a regular grid of ``step`` pixels, (N, 2) float32 ``(x, y)``.

    When the grid misses a thin mask entirely, every mask pixel is returned instead.
    """
    sub = np.zeros_like(mask)
    sub[step // 2 :: step, step // 2 :: step] = True
    rows, cols = np.nonzero(mask & sub)
    if rows.size == 0:
        rows, cols = np.nonzero(mask)
    return np.stack([cols, rows], axis=1).astype(np.float32)


def even_subsample(points: np.ndarray, n_max: int) -> np.ndarray:
    """At most ``n_max`` rows of ``points`` taken evenly along their order."""
    if len(points) <= n_max:
        return points
    idx = np.linspace(0, len(points) - 1, n_max).round().astype(int)
    return points[idx]


def make_prediction(
    *,
    mask: np.ndarray,
    vascular_ref: np.ndarray,
    vascular_flow: np.ndarray,
    nonvascular_ref: np.ndarray = EMPTY_POINTS,
    nonvascular_flow: np.ndarray = EMPTY_POINTS,
    nonvascular_tracked: np.ndarray | None = None,
    t_start: float,
    track_ms: float,
    predict_ms: float,
    warp_ms: float,
    lost_reason: str = "",
    n_inlier_pairs: int = 0,
) -> Prediction:
    """Assemble a :class:`~mrc.engine.compensator.Prediction` for a method without GOF.

    ``n_inlier_pairs`` counts the pairs that took part (0 for methods without pairs).
    ``pair_spread_px`` is all NaN: no baseline combines per-pair predictions.

    ``vascular_flow`` rows with NaN are "not predicted". The mask is emptied when the
    prediction is lost.
    """
    flow_v = np.asarray(vascular_flow, np.float32).reshape(-1, 2)
    ref_v = np.asarray(vascular_ref, np.float32).reshape(-1, 2)
    flow_n = np.asarray(nonvascular_flow, np.float32).reshape(-1, 2)
    ref_n = np.asarray(nonvascular_ref, np.float32).reshape(-1, 2)
    tracked = (
        np.ones(len(ref_n), bool)
        if nonvascular_tracked is None
        else np.asarray(nonvascular_tracked, bool)
    )
    valid = np.isfinite(flow_v).all(axis=1)
    norms = np.linalg.norm(flow_v[valid], axis=1)
    lost = bool(lost_reason)
    return Prediction(
        mask=np.zeros_like(mask) if lost else mask,
        vascular_points=ref_v + flow_v,
        vascular_flow=flow_v,
        vascular_valid=valid,
        nonvascular_points=ref_n + flow_n,
        nonvascular_flow=flow_n,
        nonvascular_tracked=tracked,
        failed_points=ref_n[~tracked],
        gof_rejected_pairs=np.empty((0, 2), np.int32),
        gof_rejected_points=EMPTY_POINTS.copy(),
        n_inlier_pairs=int(n_inlier_pairs),
        gof_rejection_rate=0.0,
        mean_displacement=float(norms.mean()) if norms.size else float("nan"),
        timings=StageTimings(
            track_ms=track_ms,
            predict_ms=predict_ms,
            gof_ms=0.0,
            warp_ms=warp_ms,
            total_ms=(time.perf_counter() - t_start) * 1e3,
        ),
        lost=lost,
        lost_reason=lost_reason,
        pair_spread_px=np.full(len(flow_v), np.nan, np.float32),  # no pairs
    )
