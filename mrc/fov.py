"""Field of view: the exposed (collimated) region of the detector in a cine.

Real cath-lab cines have a circular or rectangular collimator: outside it the image is
near-constant over time, flat in space and usually dark (sometimes with burnt-in text or
black borders). Corners found there, or on the static collimator edge, do not move with
the patient and must not feed the motion model.
"""

from __future__ import annotations

import logging

import numpy as np
from scipy import ndimage as ndi

from mrc.engine.checks import check_shape
from mrc.errors import InputError

__all__ = ["detect_field_of_view"]

LOGGER = logging.getLogger("mrc.fov")

# Tolerance of "same as the border" as a fraction of the robust dynamic range (p1..p99).
_TOL_FRACTION = 0.05
# At least this fraction of the image's outer ring must look unexposed to call it collimated.
_MIN_RING_OUTSIDE = 0.25
# Below this fraction of unexposed pixels there is no collimator worth masking.
_MIN_OUTSIDE_FRACTION = 0.02
# A detected field of view smaller than this fraction of the image is not trusted.
_MIN_FOV_FRACTION = 0.05


def detect_field_of_view(
    frames: np.ndarray, *, margin_px: int = 10, max_frames: int = 32
) -> np.ndarray:
    """Detect the exposed region of the detector (inside the collimator).

    A pixel is unexposed when its temporal mean is within a tolerance of the image
    border's median value, its temporal standard deviation is below that tolerance and
    it lies within 2 px of a pixel whose 5x5 neighbourhood is flat. The exposed region is
    the largest connected component of the rest (after a small opening that detaches
    burnt-in text and thin lines), with its holes filled, then eroded by `margin_px` from
    the unexposed region so that no corner sits on the static collimator edge.

    Parameters
    ----------
    frames : ndarray, shape (T, H, W) or (H, W)
        Any numeric dtype; statistics are accumulated in float64.
    margin_px : int
        Erosion from the collimator edge, in pixels (about half the LK window).
    max_frames : int
        At most this many frames, evenly spaced, enter the temporal statistics.

    Returns
    -------
    ndarray, shape (H, W), bool
        True inside the field of view; all True when no collimator is detected.

    Raises
    ------
    InputError
        `frames` is not 2D or 3D, or `margin_px` is negative.

    Notes
    -----
    Convention: the mask is indexed ``[row, col]`` like the frames.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> frames = np.zeros((4, 64, 64), np.uint8)
    >>> frames[:, 8:56, 8:56] = rng.integers(60, 200, (4, 48, 48))
    >>> fov = detect_field_of_view(frames, margin_px=0)
    >>> bool(fov[32, 32]), bool(fov[2, 2])
    (True, False)
    """
    arr = np.asarray(frames)
    if arr.ndim == 2:
        arr = arr[np.newaxis]
    check_shape(arr, "frames", (None, None, None), layout="(T, H, W) or (H, W)")
    if min(arr.shape) == 0:
        raise InputError(
            f"frames: expected a non-empty stack, got shape {np.shape(frames)}",
            param="frames",
        )
    if margin_px < 0:
        raise InputError(f"margin_px must be >= 0; got {margin_px}")
    t, h, w = arr.shape
    all_true = np.ones((h, w), bool)
    idx = np.unique(np.linspace(0, t - 1, min(t, max(1, max_frames))).round().astype(int))
    acc = np.zeros((h, w), np.float64)
    acc2 = np.zeros((h, w), np.float64)
    for i in idx:
        f = np.nan_to_num(arr[i].astype(np.float64))
        acc += f
        acc2 += f * f
    mean = acc / len(idx)
    tstd = np.sqrt(np.maximum(acc2 / len(idx) - mean * mean, 0.0))

    p1, p99 = np.percentile(mean[:: max(1, h // 256), :: max(1, w // 256)], (1.0, 99.0))
    dyn = float(p99 - p1)
    if dyn <= 0.0:
        return all_true
    tol = _TOL_FRACTION * dyn

    ring_w = max(2, min(h, w) // 64)
    ring = np.zeros((h, w), bool)
    ring[:ring_w] = ring[-ring_w:] = True
    ring[:, :ring_w] = ring[:, -ring_w:] = True
    border_value = float(np.median(mean[ring]))

    local_mean = ndi.uniform_filter(mean, size=5, mode="nearest")
    local_var = ndi.uniform_filter(mean * mean, size=5, mode="nearest") - local_mean**2
    flat = np.sqrt(np.maximum(local_var, 0.0)) <= tol
    like_border = (np.abs(mean - border_value) <= tol) & (tstd <= tol)
    # Flatness seeds the unexposed region; pixels like the border next to a seed join it,
    # so the 5x5 flatness window does not push the edge 2 px outwards.
    seeds = like_border & flat
    outside = like_border & ndi.binary_dilation(seeds, structure=np.ones((5, 5), bool))

    if outside[ring].mean() < _MIN_RING_OUTSIDE or outside.mean() < _MIN_OUTSIDE_FRACTION:
        return all_true

    inside = ndi.binary_opening(~outside, structure=np.ones((5, 5), bool))
    labels, n = ndi.label(inside)
    if n == 0:
        LOGGER.info("no exposed region found; using the whole image as field of view")
        return all_true
    sizes = np.bincount(labels.ravel())[1:]
    fov = ndi.binary_fill_holes(labels == (int(np.argmax(sizes)) + 1))
    if fov.mean() < _MIN_FOV_FRACTION:
        LOGGER.info("field of view of %.1f %% of the image not trusted", 100 * fov.mean())
        return all_true
    if margin_px > 0:
        # Distance to the nearest unexposed pixel; the image edge itself is not a border.
        fov = ndi.distance_transform_edt(fov) > margin_px
    return fov
