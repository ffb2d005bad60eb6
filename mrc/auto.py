"""Automatic choices: contrast phase, reference frame and vessel mask.

These give a clinician a starting point (``--contrast-frames auto``, ``--reference auto``,
``--mask auto``); every choice can be overridden.

Convention: frames are ``(T, H, W)`` with vessels darker than the background (X-ray
MONOCHROME2 display); masks are ``(H, W)`` bool.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from skimage.filters import sato, threshold_otsu
from skimage.morphology import remove_small_holes, remove_small_objects

from mrc.errors import InputError

__all__ = [
    "ContrastPhase",
    "detect_contrast_phase",
    "pick_reference",
    "respiratory_shift",
    "segment_vessels",
    "vesselness",
]

# Frames are analysed at about this size for the time curves (speed; vessels stay visible).
_ANALYSIS_SIZE = 256


def _normalised(frames: np.ndarray) -> np.ndarray:
    f = frames.astype(np.float32)
    lo, hi = np.percentile(f, (0.5, 99.5))
    return np.clip((f - lo) / max(hi - lo, 1e-6), 0, 1)


def _downsample(frame: np.ndarray) -> tuple[np.ndarray, float]:
    h, w = frame.shape
    scale = min(1.0, _ANALYSIS_SIZE / max(h, w))
    if scale == 1.0:
        return frame, 1.0
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    return cv2.resize(frame, size, interpolation=cv2.INTER_AREA), scale


def vesselness(frame: np.ndarray, *, sigmas: tuple[float, ...] = (1.0, 2.0, 3.0)) -> np.ndarray:
    """Multi-scale ridge filter response of dark tubular structures (Sato).

    Parameters
    ----------
    frame : ndarray, shape (H, W)
        Any grey-level dtype; normalised to [0, 1] by its robust range.
    sigmas : tuple of float
        Scales in pixels of ``frame``.

    Returns
    -------
    ndarray, shape (H, W), float32
        Non-negative response, large on dark vessels.

    References
    ----------
    .. [1] Y. Sato et al., "Three-dimensional multi-scale line filter for segmentation and
       visualization of curvilinear structures in medical images", MedIA 2(2), 1998.
    """
    if frame.ndim != 2:
        raise InputError(f"frame: expected (H, W), got shape {frame.shape}")
    f = _normalised(frame)
    return sato(f, sigmas=sigmas, black_ridges=True, mode="reflect").astype(np.float32)


@dataclass(frozen=True)
class ContrastPhase:
    """The detected contrast phase.

    Attributes
    ----------
    frames : tuple of int
        Contiguous indices of the contrasted frames.
    energy : ndarray, shape (T,), float64
        Vesselness energy of every frame (the curve shown to the user).
    threshold : float
        Energy above which a frame counts as contrasted.
    peak : int
        Frame of maximum energy.
    """

    frames: tuple[int, ...]
    energy: np.ndarray
    threshold: float
    peak: int


def _energy_curve(frames: np.ndarray) -> np.ndarray:
    energy = np.empty(frames.shape[0])
    norm = _normalised(frames)
    for t in range(frames.shape[0]):
        small, _ = _downsample(norm[t])
        v = sato(small, sigmas=(1.0, 2.0), black_ridges=True, mode="reflect")
        # The strongest ridges carry the contrast; the top 5 % ignore texture noise.
        energy[t] = float(np.mean(np.sort(v, axis=None)[-max(1, v.size // 20) :]))
    return energy


def detect_contrast_phase(frames: np.ndarray, *, min_frames: int = 3) -> ContrastPhase:
    """Find the contrasted frames from the vesselness energy over time.

    The energy of the strongest ridges rises when contrast fills the vessels. The
    baseline is the median energy of the least contrasted half of the sequence; frames
    whose energy exceeds the baseline by more than a third of the peak's excess form the
    contrast phase (the contiguous run around the peak).

    Parameters
    ----------
    frames : ndarray, shape (T, H, W)
    min_frames : int
        The run is widened around the peak to at least this many frames.

    Returns
    -------
    ContrastPhase

    Raises
    ------
    InputError
        Fewer than ``min_frames`` frames, or no contrast rise at all.
    """
    if frames.ndim != 3:
        raise InputError(f"frames: expected (T, H, W), got shape {frames.shape}")
    t = frames.shape[0]
    if t < min_frames:
        raise InputError(
            f"frames: need at least {min_frames} frames to find a contrast phase, got {t}"
        )
    energy = _energy_curve(frames)
    baseline = float(np.median(np.sort(energy)[: max(1, t // 2)]))
    peak = int(np.argmax(energy))
    excess = energy[peak] - baseline
    if excess <= 1e-3 * max(abs(baseline), 1e-6):
        raise InputError(
            "no contrast phase found: the vesselness energy is flat over the sequence; "
            "give --contrast-frames A-B"
        )
    threshold = baseline + excess / 3.0
    above = energy > threshold
    lo = hi = peak
    while lo > 0 and above[lo - 1]:
        lo -= 1
    while hi < t - 1 and above[hi + 1]:
        hi += 1
    while hi - lo + 1 < min_frames:
        if lo > 0 and (hi == t - 1 or energy[lo - 1] >= energy[hi + 1]):
            lo -= 1
        else:
            hi += 1
    return ContrastPhase(
        frames=tuple(range(lo, hi + 1)), energy=energy, threshold=threshold, peak=peak
    )


def respiratory_shift(frames: np.ndarray, indices: tuple[int, ...] | list[int]) -> np.ndarray:
    """Cranio-caudal shift of each frame relative to the first, pixels (y down positive).

    Estimated by phase correlation of the (downsampled, high-pass) frames; the sign is the
    image y axis, so a smaller value is more cranial (towards end-expiration, when the
    diaphragm and liver rise).

    Returns
    -------
    ndarray, shape (len(indices),), float64
    """
    norm = _normalised(frames[list(indices)])
    out = np.zeros(len(indices))
    first = None
    window = None
    for k in range(len(indices)):
        small, scale = _downsample(norm[k])
        hp = small - cv2.GaussianBlur(small, (0, 0), 8)
        if window is None:
            window = cv2.createHanningWindow(hp.shape[::-1], cv2.CV_32F)
        if first is None:
            first = hp
            continue
        (_, dy), _ = cv2.phaseCorrelate(first.astype(np.float32), hp.astype(np.float32), window)
        out[k] = dy / scale
    return out


def pick_reference(frames: np.ndarray, contrast_frames: tuple[int, ...] | list[int]) -> int:
    """Best-contrasted frame near end-expiration among the contrasted frames.

    Among the contrasted frames whose vesselness energy is within 85 % of the best, take the
    most cranial one (end-expiration is the most reproducible breathing state).

    Returns
    -------
    int
        An index into ``frames``.
    """
    cf = tuple(int(i) for i in contrast_frames)
    if not cf:
        raise InputError("pick_reference: no contrasted frames given")
    energy = _energy_curve(frames[list(cf)])
    lo, hi = energy.min(), energy.max()
    good = energy >= lo + 0.85 * (hi - lo) if hi > lo else np.ones(len(cf), bool)
    shift = respiratory_shift(frames, cf)
    candidates = np.flatnonzero(good)
    return cf[int(candidates[np.argmin(shift[candidates])])]


def segment_vessels(
    frame: np.ndarray,
    *,
    threshold: float | None = None,
    min_size: int = 64,
    sigmas: tuple[float, ...] = (1.0, 2.0, 3.0),
    fov_mask: np.ndarray | None = None,
) -> np.ndarray:
    """Vessel mask of a contrasted frame: thresholded multi-scale vesselness, cleaned.

    Parameters
    ----------
    frame : ndarray, shape (H, W)
        The contrasted reference frame.
    threshold : float, optional
        Vesselness threshold; by default Otsu's threshold of the response inside the
        field of view.
    min_size : int
        Connected components smaller than this many pixels are removed.
    sigmas : tuple of float
        Vesselness scales, pixels.
    fov_mask : ndarray, shape (H, W), bool, optional
        Only vessels inside the field of view are kept.

    Returns
    -------
    ndarray, shape (H, W), bool

    Raises
    ------
    InputError
        When nothing vessel-like is found.
    """
    v = vesselness(frame, sigmas=sigmas)
    inside = v if fov_mask is None else v[fov_mask]
    if threshold is None:
        positive = inside[inside > 0]
        if positive.size < 16:
            raise InputError("segment_vessels: no vessel-like structure in the frame")
        threshold = float(threshold_otsu(positive))
    mask = v > threshold
    if fov_mask is not None:
        mask &= fov_mask
    mask = remove_small_objects(mask, max_size=min_size - 1) if min_size > 1 else mask
    mask = remove_small_holes(mask, max_size=16)
    if not mask.any():
        raise InputError(
            f"segment_vessels: no vessel left after thresholding at {threshold:.4g} and removing "
            f"components under {min_size} px; lower the threshold or min_size"
        )
    return mask
