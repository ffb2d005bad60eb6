"""Image statistics that compare a phantom with a real angiogram, measured the same way.

:func:`measure_realism` takes a run's frames without contrast (the before-contrast frames of
a real run, the live frames of a phantom), one contrasted frame and the field of view, and
returns the numbers a motion compensator is sensitive to:

* **noise**: the standard deviation of the quantum noise, from consecutive frames
  (``std(f[k+1] - f[k]) / sqrt(2)`` over the flat half of the field of view; the mean of
  the three quietest frame pairs, so that motion does not count as noise);
* **vessel contrast**: grey-level drop from a ring 3-6 px around the artery to the artery,
  in grey levels and relative to the ring, on an approximate artery mask found the same way
  in both (Sato ridge filter above its 95th percentile within the field of view, where the
  frame is at least 8 grey levels darker than the median frame without contrast);
* **contrast by size**: the mean grey-level ratio (artery / local ring) on the artery
  mask's skeleton, by the mask's half-width there (1-2, 2-3, 3-4, 4-6 px): how dark a
  vessel of a given calibre is, whatever the mix of calibres;
* **vesselness**: percentiles of the Sato response (``black_ridges=True``, sigmas 1-4 px)
  on the artery mask and away from it (background ridges: catheter, ribs, lung texture,
  collimator-free edges).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np
from scipy import ndimage as ndi

from mrc._morphology import disk
from mrc.errors import InputError
from mrc.phantom._background import inside_by, match_gain

__all__ = ["HALFWIDTH_BINS", "Realism", "artery_mask", "measure_realism", "noise_std"]

_SATO_SIGMAS = (1.0, 2.0, 3.0, 4.0)
_MARGIN_PX = 15          # statistics stay this far inside the field of view
_SATO_PERCENTILE = 95.0
_DARKENING_MIN = 8.0     # grey levels
_MIN_COMPONENT_PX = 30
_QUIET_PAIRS = 3
HALFWIDTH_BINS = ((1, 2), (2, 3), (3, 4), (4, 6))


@dataclass(frozen=True)
class Realism:
    """Realism statistics of one run (see the module docstring).

    Attributes
    ----------
    noise_std : float
        Grey levels.
    contrast : float
        Ring minus artery mean grey level.
    contrast_relative : float
        ``contrast / ring mean``.
    contrast_peak : float
        Relative darkening of the darkest tenth of the artery pixels, each against the
        ring around it within 15 px (``1 - p10(frame / local ring mean)``): the contrast of
        the largest vessels, little sensitive to how many small ones there are.
    artery_px : int
        Pixels of the approximate artery mask.
    ratio_by_halfwidth : tuple of float
        Artery / local ring grey-level ratio on the skeleton, half-width 1-2, 2-3, 3-4 and
        4-6 px (NaN where no skeleton pixel has that half-width).
    vesselness_in : tuple of float
        Sato response percentiles 10, 50, 90 on the artery mask.
    vesselness_out : tuple of float
        Sato response percentiles 50, 90, 99 away from it (more than 7 px).
    """

    noise_std: float
    contrast: float
    contrast_relative: float
    contrast_peak: float
    artery_px: int
    ratio_by_halfwidth: tuple[float, float, float, float]
    vesselness_in: tuple[float, float, float]
    vesselness_out: tuple[float, float, float]

    def as_dict(self) -> dict[str, object]:
        """Plain dictionary of the fields."""
        return asdict(self)


def noise_std(frames: np.ndarray, fov: np.ndarray) -> float:
    """Quantum noise standard deviation (grey levels) from consecutive frames.

    Parameters
    ----------
    frames : ndarray, shape (K, H, W)
        Frames of a scene without contrast change, ``K >= 2``.
    fov : ndarray, shape (H, W), bool

    Returns
    -------
    float
        ``std(f[k+1] - f[k]) / sqrt(2)`` over the flat half of the field of view (gradient
        magnitude of the pair's mean below its median, 15 px inside the field of view, the
        second frame matched to the first by gain and offset), averaged over the
        ``_QUIET_PAIRS`` quietest pairs: the noise of a still scene, whatever the motion
        between the other frames.
    """
    frames = np.asarray(frames, dtype=np.float32)
    if frames.ndim != 3 or frames.shape[0] < 2:
        raise InputError(f"noise_std: need (K >= 2, H, W) frames, got {frames.shape}")
    inner = inside_by(fov, _MARGIN_PX)
    sig = []
    for k in range(frames.shape[0] - 1):
        pair = frames[k:k + 2]
        g = cv2.GaussianBlur(pair.mean(axis=0), (0, 0), 2.0)
        mag = np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1))
        flat = inner & (mag <= np.percentile(mag[inner], 50))
        second = match_gain(pair[1:], pair[0], flat)[0]
        sig.append(float(np.std((second - pair[0])[flat])) / np.sqrt(2.0))
    return float(np.mean(np.sort(sig)[:_QUIET_PAIRS]))


def artery_mask(filled: np.ndarray, before: np.ndarray, fov: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """Approximate artery mask of a contrasted frame, and its Sato response.

    Parameters
    ----------
    filled : ndarray, shape (H, W)
        A frame with the arteries filled.
    before : ndarray, shape (H, W)
        The median of frames without contrast.
    fov : ndarray, shape (H, W), bool

    Returns
    -------
    mask : ndarray, shape (H, W), bool
    sato : ndarray, shape (H, W), float64
    """
    from skimage.filters import sato

    filled = np.asarray(filled, dtype=np.float32)
    inner = inside_by(fov, _MARGIN_PX)
    response = sato(filled.astype(np.float64), sigmas=_SATO_SIGMAS, black_ridges=True)
    ridge = inner & (response > np.percentile(response[inner], _SATO_PERCENTILE))
    plain = inner & ~(cv2.dilate(ridge.astype(np.uint8), disk(3)) > 0)
    before_m = match_gain(np.asarray(before, np.float32)[np.newaxis], filled, plain)[0]
    darker = cv2.GaussianBlur(before_m - filled, (0, 0), 1.0)
    mask = ridge & (darker > _DARKENING_MIN)
    labels, n = ndi.label(mask)
    if n:
        sizes = np.bincount(labels.ravel())
        keep = sizes >= _MIN_COMPONENT_PX
        keep[0] = False
        mask = keep[labels]
    return mask, response


def measure_realism(no_contrast: np.ndarray, filled: np.ndarray, fov: np.ndarray
                    ) -> Realism:
    """Noise, vessel contrast and vesselness of a run (see the module docstring).

    Parameters
    ----------
    no_contrast : ndarray, shape (K, H, W)
        Frames without contrast (``K >= 2``): a real run's before-contrast frames, a
        phantom's live frames.
    filled : ndarray, shape (H, W)
        One frame with the arteries filled (a phantom's reference).
    fov : ndarray, shape (H, W), bool
        Field of view.

    Returns
    -------
    Realism
    """
    from skimage.morphology import skeletonize

    no_contrast = np.asarray(no_contrast, dtype=np.float32)
    fov = np.asarray(fov, dtype=bool)
    filled = np.asarray(filled, dtype=np.float32)
    before = np.median(no_contrast, axis=0)
    mask, response = artery_mask(filled, before, fov)
    inner = inside_by(fov, _MARGIN_PX)
    m8 = mask.astype(np.uint8)
    ring = (cv2.dilate(m8, disk(6)) > 0) & ~(cv2.dilate(m8, disk(3)) > 0) & inner
    away = inner & ~(cv2.dilate(m8, disk(7)) > 0)
    by_size = (float("nan"),) * len(HALFWIDTH_BINS)
    if mask.sum() == 0 or ring.sum() == 0:
        contrast = rel = peak = float("nan")
        v_in = (float("nan"),) * 3
    else:
        ring_mean = float(filled[ring].mean())
        contrast = ring_mean - float(filled[mask].mean())
        rel = contrast / max(ring_mean, 1e-6)
        ring_f = ring.astype(np.float32)
        local = cv2.blur(filled * ring_f, (31, 31)) / np.maximum(cv2.blur(ring_f, (31, 31)),
                                                                  1e-6)
        ok = mask & (cv2.blur(ring_f, (31, 31)) > 0.01)
        ratio = filled / np.maximum(local, 1e-6)
        peak = 1.0 - float(np.percentile(ratio[ok], 10))
        half = ndi.distance_transform_edt(mask)
        skel = skeletonize(mask) & ok
        sizes = []
        for lo, hi in HALFWIDTH_BINS:
            sel = skel & (half >= lo) & (half < hi)
            sizes.append(float(ratio[sel].mean()) if sel.sum() >= 5 else float("nan"))
        by_size = tuple(sizes)
        v_in = tuple(float(v) for v in np.percentile(response[mask], (10, 50, 90)))
    v_out = tuple(float(v) for v in np.percentile(response[away], (50, 90, 99)))
    return Realism(noise_std=noise_std(no_contrast, fov), contrast=float(contrast),
                   contrast_relative=float(rel), contrast_peak=float(peak),
                   artery_px=int(mask.sum()), ratio_by_halfwidth=by_size,  # type: ignore[arg-type]
                   vesselness_in=v_in, vesselness_out=v_out)  # type: ignore[arg-type]
