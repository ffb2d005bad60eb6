"""Shi-Tomasi corners on the reference frame, split by the vessel mask.

Convention: points are ``(x, y)`` in pixels, origin at the top-left pixel centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mrc._morphology import disk as _disk
from mrc.config import MRCConfig
from mrc.engine.checks import check_image
from mrc.errors import NotEnoughCornersError

__all__ = ["CornerSet", "corner_regions", "detect_corners"]


@dataclass(frozen=True)
class CornerSet:
    """Corners of the reference frame.

    Attributes
    ----------
    vascular : ndarray, shape (Nv, 2), float32
        Corners inside the dilated vessel mask, ``(x, y)``.
    nonvascular : ndarray, shape (Nn, 2), float32
        Corners outside the vessel mask (with a margin) and inside the field of view.
    """

    vascular: np.ndarray
    nonvascular: np.ndarray


def corner_regions(
    vessel_mask: np.ndarray, config: MRCConfig, fov_mask: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Regions where vascular and non-vascular corners may be taken.

    Parameters
    ----------
    vessel_mask : ndarray, shape (H, W), bool
        Vessel mask of the reference frame.
    config : MRCConfig
        Uses ``vessel_dilation_px``, ``nonvascular_margin_px`` and ``fov_margin_px``.
    fov_mask : ndarray, shape (H, W), bool, optional
        Exposed field of view; corners near its border are excluded.

    Returns
    -------
    vascular_region, nonvascular_region : ndarray, shape (H, W), uint8
        0/255 masks in OpenCV's format.
    """
    m = vessel_mask.astype(np.uint8)
    vascular = (
        m if config.vessel_dilation_px == 0 else cv2.dilate(m, _disk(config.vessel_dilation_px))
    )
    margin = config.vessel_dilation_px + config.nonvascular_margin_px
    grown = m if margin == 0 else cv2.dilate(m, _disk(margin))
    nonvascular = (grown == 0).astype(np.uint8)
    if fov_mask is not None:
        fov = fov_mask.astype(np.uint8)
        if config.fov_margin_px > 0:
            fov = cv2.erode(fov, _disk(config.fov_margin_px))
        vascular = vascular & fov
        nonvascular = nonvascular & fov
    return vascular * 255, nonvascular * 255


def _good_features(
    image: np.ndarray, region: np.ndarray, max_corners: int, config: MRCConfig
) -> np.ndarray:
    pts = cv2.goodFeaturesToTrack(
        image,
        maxCorners=max_corners,
        qualityLevel=config.quality_level,
        minDistance=config.min_distance,
        mask=region,
        blockSize=config.block_size,
    )
    if pts is None:  # OpenCV returns None, not an empty array, when nothing is found
        return np.empty((0, 2), np.float32)
    return pts.reshape(-1, 2).astype(np.float32)


def detect_corners(
    reference: np.ndarray,
    vessel_mask: np.ndarray,
    config: MRCConfig | None = None,
    *,
    fov_mask: np.ndarray | None = None,
) -> CornerSet:
    """Detect Shi-Tomasi corners and split them into vascular and non-vascular sets.

    Each region gets its own corner budget, so faint vessels are not starved by the
    stronger texture of the background.

    Parameters
    ----------
    reference : ndarray, shape (H, W), uint8
        The contrasted reference frame I_r.
    vessel_mask : ndarray, shape (H, W), bool
        Its vessel mask M_r.
    config : MRCConfig, optional
        Defaults to the paper preset.
    fov_mask : ndarray, shape (H, W), bool, optional
        Field of view (collimator); static borders give no corners.

    Returns
    -------
    CornerSet

    Raises
    ------
    NotEnoughCornersError
        Fewer than ``config.min_vascular_corners`` or ``config.min_nonvascular_corners``.

    Convention
    ----------
    Points are ``(x, y)`` pixels, origin top-left.

    References
    ----------
    .. [1] Yang et al., Sec. III-B (sparse corners alignment); J. Shi and C. Tomasi, "Good
       features to track", CVPR 1994.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> img = cv2.GaussianBlur(rng.integers(0, 255, (128, 128)).astype(np.uint8), (5, 5), 1)
    >>> mask = np.zeros((128, 128), bool); mask[60:68, 10:120] = True
    >>> cs = detect_corners(img, mask)
    >>> rows, cols = cs.vascular[:, 1].round().astype(int), cs.vascular[:, 0].round().astype(int)
    >>> bool(mask[rows, cols].any())
    True
    """
    config = config or MRCConfig.default()
    check_image(reference, "reference", dtype=np.uint8)
    check_image(vessel_mask, "mask", reference.shape, why=" (the frame size)")
    if fov_mask is not None:
        check_image(fov_mask, "fov_mask", reference.shape, why=" (the frame size)")
    vascular_region, nonvascular_region = corner_regions(vessel_mask, config, fov_mask)
    vascular = _good_features(reference, vascular_region, config.max_vascular_corners, config)
    nonvascular = _good_features(
        reference, nonvascular_region, config.max_nonvascular_corners, config
    )
    if len(vascular) < config.min_vascular_corners:
        raise NotEnoughCornersError(
            f"only {len(vascular)} vascular corners found inside the vessel mask "
            f"(need >= {config.min_vascular_corners}): check that the mask covers the "
            "contrasted vessels of the reference frame, or lower quality_level"
        )
    if len(nonvascular) < config.min_nonvascular_corners:
        raise NotEnoughCornersError(
            f"only {len(nonvascular)} non-vascular corners found outside the vessel mask "
            f"(need >= {config.min_nonvascular_corners}): the field of view may be too small "
            "or the image too flat; lower quality_level or min_distance"
        )
    return CornerSet(vascular=vascular, nonvascular=nonvascular)
