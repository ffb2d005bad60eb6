"""The library frames' own vessels: the branches that filled after the first contrasted frame.

Not in the paper. The gated method's library roadmap of contrasted frame ``j`` is the
reference mask carried to ``j``; a branch that fills after the reference frame (the
contrast reaches distal branches late) is missing from it. Each library frame shows its
own vessels, so the roadmap of frame ``j`` is fused with the vessels of ``j`` that the
carried tree lacks:

1. **Subtraction.** The first contrasted frame is registered onto frame ``j`` (DIS
   optical flow on heavily blurred frames, so the flow follows breathing and the heart,
   not the vessels) and ``j`` is subtracted from it: what became darker since is
   contrast. Its z-score (median and MAD inside the field of view) is grown by hysteresis
   between ``z_low`` and ``z_high``.
2. **Connected to the tree.** Outside a band of ``band_px`` along the carried tree (where
   the blurred subtraction's halo and a heartbeat's misregistration lie), only the parts
   at least as big as the automatic mask's smallest vessel component that come within
   ``reach_px`` of the band are kept, with the band between them and the tree: a branch
   grows from the tree; a subtraction artefact off the tree (a rib edge that moved,
   noise) does not.
3. **Seen twice.** A part is kept where the neighbouring library frame (the next one, the
   previous for the last frame), carried onto ``j`` by the DIS flow between them, shows it
   too (within ``agree_px``): one frame's noise is not a branch.

Where every frame was contrasted from the start the first frame already holds every
branch, the subtraction is flat and nothing is added.

Convention: masks are ``(H, W)`` bool, stacks ``(k, H, W)``; flows go from the frame that
is warped onto to the other (``p`` of frame ``a`` lies at ``p + flow[p]`` in frame ``b``).
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage as ndi
from skimage.filters import apply_hysteresis_threshold

from mrc._morphology import disk
from mrc.auto import default_min_size
from mrc.engine.cancel import check_cancelled

__all__ = ["own_vessels", "splat_mask"]

# Blur of the frames the registration flow is measured on (px at 512x512): breathing and
# the heart, not the vessels.
_REGISTER_SIGMA = 4.0


def _flow(a8: np.ndarray, b8: np.ndarray, dis: cv2.DISOpticalFlow, sigma: float) -> np.ndarray:
    """DIS flow (H, W, 2) float32 from ``a8`` to ``b8`` (uint8), measured on blurred copies
    when ``sigma`` > 0."""
    if sigma <= 0:
        return dis.calc(a8, b8, None)
    # Blurred this much, half the resolution loses nothing and takes a quarter of the time.
    h, w = a8.shape
    a2 = cv2.resize(cv2.GaussianBlur(a8, (0, 0), sigma), (w // 2, h // 2),
                    interpolation=cv2.INTER_AREA)
    b2 = cv2.resize(cv2.GaussianBlur(b8, (0, 0), sigma), (w // 2, h // 2),
                    interpolation=cv2.INTER_AREA)
    return 2.0 * cv2.resize(dis.calc(a2, b2, None), (w, h), interpolation=cv2.INTER_LINEAR)


def _pull(img: np.ndarray, flow: np.ndarray, interpolation: int) -> np.ndarray:
    """``img`` (of frame b) sampled at ``p + flow[p]``: frame b warped onto frame a."""
    h, w = flow.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    return cv2.remap(img, xx + flow[..., 0], yy + flow[..., 1], interpolation,
                     borderMode=cv2.BORDER_REPLICATE)


def _subtraction_z(base8: np.ndarray, frame8: np.ndarray, inner: np.ndarray,
                   dis: cv2.DISOpticalFlow, sigma: float) -> np.ndarray:
    """z-score of how much darker ``frame8`` is than ``base8`` registered onto it (H, W)."""
    warped = _pull(base8.astype(np.float32), _flow(frame8, base8, dis, sigma), cv2.INTER_LINEAR)
    diff = cv2.GaussianBlur(warped - frame8.astype(np.float32), (0, 0), 1.0)
    vals = diff[inner]
    med = float(np.median(vals))
    noise = float(1.4826 * np.median(np.abs(vals - med))) or 1e-6
    z = (diff - med) / noise
    z[~inner] = 0.0
    return z


def _touching(parts: np.ndarray, near: np.ndarray) -> np.ndarray:
    """The connected components of ``parts`` with a pixel in ``near``."""
    lab, _ = ndi.label(parts)
    ids = np.unique(lab[parts & near])
    return np.isin(lab, ids[ids > 0])


def own_vessels(
    frames8: np.ndarray,
    trees: np.ndarray,
    *,
    fov_mask: np.ndarray | None = None,
    z_low: float = 3.0,
    z_high: float = 8.0,
    reach_px: float = 7.0,
    agree_px: float = 2.0,
    band_px: float = 3.0,
) -> np.ndarray:
    """The vessels each library frame shows beyond the first contrasted frame's (module doc).

    Parameters
    ----------
    frames8 : ndarray, shape (k, H, W), uint8
        The contrasted frames in the display window.
    trees : ndarray, shape (k, H, W), bool
        The reference mask carried to each of them.
    fov_mask : ndarray, shape (H, W), bool, optional
    z_low, z_high : float
        Hysteresis thresholds of the subtraction's z-score.
    reach_px : float
        How close to the carried tree a part must come, pixels at 512x512.
    agree_px : float
        How far the neighbouring frame's part may lie, pixels at 512x512.
    band_px : float
        Width of the band along the carried tree whose subtraction is not evidence of a
        branch (the blur's halo, a heartbeat's misregistration), pixels at 512x512.

    Returns
    -------
    ndarray, shape (k, H, W), bool
        Frame ``j``'s vessels that passed the three tests (the first frame's: none); the
        carried tree itself is not included.
    """
    k, h, w = frames8.shape
    out = np.zeros((k, h, w), bool)
    if k < 3:
        return out
    scale = max(h, w) / 512.0
    sigma = _REGISTER_SIGMA * scale
    margin = max(3, round(12 * scale))
    inner = np.ones((h, w), bool) if fov_mask is None else fov_mask.astype(bool)
    inner = cv2.erode(inner.astype(np.uint8), disk(margin)) > 0
    if not inner.any():
        return out
    min_size = default_min_size((h, w))
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_FAST)
    reach = disk(max(1, round(reach_px * scale)))
    band = disk(max(1, round(band_px * scale)))
    candidates = np.zeros_like(out)
    for j in range(1, k):
        check_cancelled()
        z = _subtraction_z(frames8[0], frames8[j], inner, dis, sigma)
        grown = apply_hysteresis_threshold(z, z_low, z_high)
        tree8 = trees[j].astype(np.uint8)
        # Off the tree's edge band (the blurred subtraction's halo, a heartbeat's
        # misregistration), big enough, and reaching the band: a branch.
        part = grown & (cv2.dilate(tree8, band) == 0)
        lab, n = ndi.label(part)
        if n:
            sizes = ndi.sum(part, lab, np.arange(1, n + 1))
            part = np.isin(lab, 1 + np.flatnonzero(sizes >= min_size))
        kept = _touching(part, cv2.dilate(tree8, reach) > 0)
        # The band between the branch and the tree, where the subtraction shows it.
        kept |= grown & (cv2.dilate(kept.astype(np.uint8), band) > 0)
        candidates[j] = kept & ~trees[j]
    agree = disk(max(1, round(agree_px * scale)))
    for j in range(1, k):
        if not candidates[j].any():
            continue
        n = j + 1 if j + 1 < k else j - 1
        seen = _pull(candidates[n].astype(np.uint8), _flow(frames8[j], frames8[n], dis, 0.0),
                     cv2.INTER_NEAREST)
        out[j] = candidates[j] & (cv2.dilate(seen, agree) > 0)
    return out


def splat_mask(mask: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """``mask`` (H, W) bool moved forward by ``flow`` (H, W, 2): pixel ``p`` to
    ``p + flow[p]``, rounded, the gaps of one pixel closed; pixels moved outside drop."""
    h, w = mask.shape
    ys, xs = np.nonzero(mask)
    out = np.zeros((h, w), np.uint8)
    if ys.size:
        x = np.rint(xs + flow[ys, xs, 0]).astype(np.int64)
        y = np.rint(ys + flow[ys, xs, 1]).astype(np.int64)
        ok = (x >= 0) & (x < w) & (y >= 0) & (y < h)
        out[y[ok], x[ok]] = 1
        out = cv2.morphologyEx(out, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    return out > 0
