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
    "VesselResponse",
    "detect_contrast_phase",
    "pick_reference",
    "respiratory_shift",
    "segment_vessels",
    "vessel_response",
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


def _ridge_stack(
    frames: np.ndarray, max_frames: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Downsampled vesselness of frames, shape (T', h, w), and the frame indices used."""
    t = frames.shape[0]
    idx = (
        np.arange(t)
        if max_frames is None or t <= max_frames
        else np.linspace(0, t - 1, max_frames).round().astype(int)
    )
    norm = _normalised(frames[idx])
    out = []
    for k in range(len(idx)):
        small, _ = _downsample(norm[k])
        out.append(
            sato(small, sigmas=(1.0, 2.0), black_ridges=True, mode="reflect").astype(np.float32)
        )
    return np.stack(out), idx


def _persistent_ridges(ridges: np.ndarray, reach_px: int, percentile: float = 25.0) -> np.ndarray:
    """What is ridge-like in most frames (catheter, ribs, edges), tolerant to breathing.

    A grey dilation by ``reach_px`` lets a structure that moves by up to that much still
    cover its own ridge in every frame; the low temporal percentile keeps what is present
    in most frames and drops the vessels, which are visible only while contrasted.
    """
    k = 2 * reach_px + 1
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    dilated = np.stack([cv2.dilate(r, kernel) for r in ridges])
    return np.percentile(dilated, percentile, axis=0).astype(np.float32)


def _energy_curve(frames: np.ndarray) -> np.ndarray:
    """Energy of the transient ridges of every frame (contrast filling the vessels)."""
    ridges, _ = _ridge_stack(frames)
    background = _persistent_ridges(ridges, reach_px=max(2, ridges.shape[1] // 12))
    excess = np.maximum(ridges - background, 0.0)
    return excess.reshape(len(ridges), -1).mean(axis=1).astype(np.float64)


def detect_contrast_phase(frames: np.ndarray, *, min_frames: int = 3) -> ContrastPhase:
    """Find the contrasted frames from the vesselness energy over time.

    Ridges (multi-scale Sato vesselness) that are present in most frames, such as the
    catheter, ribs and edges, are removed with a breathing-tolerant temporal background;
    what remains rises when contrast fills the vessels. The baseline is the median energy
    of the least contrasted half of the sequence; frames whose energy exceeds the baseline
    by more than a third of the peak's excess form the contrast phase (the contiguous run
    around the peak). This assumes the contrast phase covers under three quarters of the
    sequence.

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


def pick_reference(
    frames: np.ndarray,
    contrast_frames: tuple[int, ...] | list[int],
    *,
    energy: np.ndarray | None = None,
) -> int:
    """Best-contrasted frame near end-expiration among the contrasted frames.

    Among the contrasted frames whose vesselness energy is within 85 % of the best, take the
    most cranial one (end-expiration is the most reproducible breathing state).

    Parameters
    ----------
    frames : ndarray, shape (T, H, W)
    contrast_frames : sequence of int
    energy : ndarray, shape (T,), optional
        The contrast energy of every frame (:attr:`ContrastPhase.energy`); computed when
        omitted.

    Returns
    -------
    int
        An index into ``frames``.
    """
    cf = tuple(int(i) for i in contrast_frames)
    if not cf:
        raise InputError("pick_reference: no contrasted frames given")
    energy = (_energy_curve(frames) if energy is None else np.asarray(energy))[list(cf)]
    lo, hi = energy.min(), energy.max()
    good = energy >= lo + 0.85 * (hi - lo) if hi > lo else np.ones(len(cf), bool)
    shift = respiratory_shift(frames, cf)
    candidates = np.flatnonzero(good)
    return cf[int(candidates[np.argmin(shift[candidates])])]


@dataclass(frozen=True)
class VesselResponse:
    """A map that is large on the contrasted vessels of the reference frame.

    Attributes
    ----------
    image : ndarray, shape (H, W), float32
        The response (zero outside the field of view).
    kind : str
        ``"subtraction"`` (a breathing-matched non-contrast frame minus the reference, the
        digital-subtraction image) or ``"vesselness"`` (Sato filter of the reference alone,
        when no non-contrast frame exists).
    threshold : float
        Otsu's threshold of the response inside the field of view (the default cut).
    matched_frame : int or None
        The non-contrast frame subtracted.
    """

    image: np.ndarray
    kind: str
    threshold: float
    matched_frame: int | None


def vessel_response(
    frames: np.ndarray,
    reference: int,
    contrast_frames: tuple[int, ...] | list[int],
    *,
    fov_mask: np.ndarray | None = None,
) -> VesselResponse:
    """Vessel response of the reference frame, by digital subtraction where possible.

    Among the frames without contrast, the one closest to the reference in appearance
    (same breathing state) is registered onto it with DIS optical flow computed on
    heavily blurred images (so the flow follows breathing, not the vessels), and the
    reference is subtracted from it: contrast-filled vessels are the bright part of the
    difference. With no frame outside the contrast phase, the Sato vesselness of the
    reference is used instead.

    Parameters
    ----------
    frames : ndarray, shape (T, H, W)
    reference : int
    contrast_frames : sequence of int
    fov_mask : ndarray, shape (H, W), bool, optional

    Returns
    -------
    VesselResponse
    """
    if frames.ndim != 3:
        raise InputError(f"frames: expected (T, H, W), got shape {frames.shape}")
    t, h, w = frames.shape
    fov = np.ones((h, w), bool) if fov_mask is None else fov_mask
    norm = _normalised(frames)
    ref = norm[reference]
    others = [i for i in range(t) if i not in set(contrast_frames)]
    if not others:
        v = vesselness(frames[reference])
        v[~fov] = 0
        return VesselResponse(v, "vesselness", float(threshold_otsu(v[fov])), None)

    def blur(x: np.ndarray, sigma: float) -> np.ndarray:
        return cv2.GaussianBlur(x, (0, 0), sigma)

    ref_b = blur(ref, 3.0)
    cost = [float(np.mean(np.abs(blur(norm[i], 3.0) - ref_b)[fov])) for i in others]
    match = others[int(np.argmin(cost))]
    to8 = lambda x: np.clip(blur(x, 4.0) * 255, 0, 255).astype(np.uint8)  # noqa: E731
    flow = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM).calc(
        to8(ref), to8(norm[match]), None
    )
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    warped = cv2.remap(
        norm[match],
        xx + flow[..., 0],
        yy + flow[..., 1],
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    diff = blur(warped - ref, 1.0).astype(np.float32)
    diff[~fov] = 0
    return VesselResponse(diff, "subtraction", float(threshold_otsu(diff[fov])), match)


def segment_vessels(
    response: VesselResponse | np.ndarray,
    *,
    threshold: float | None = None,
    min_size: int = 100,
    fov_mask: np.ndarray | None = None,
) -> np.ndarray:
    """Vessel mask: the response thresholded, small components removed, holes filled.

    Parameters
    ----------
    response : VesselResponse or ndarray, shape (H, W)
        From :func:`vessel_response`; a bare frame is segmented by its vesselness.
    threshold : float, optional
        Cut on the response; Otsu's threshold by default (the app's slider moves it).
    min_size : int
        Connected components of this many pixels or fewer are removed (scale it with the
        image area: 100 at 512x512).
    fov_mask : ndarray, shape (H, W), bool, optional
        Used only when ``response`` is a bare frame.

    Returns
    -------
    ndarray, shape (H, W), bool

    Raises
    ------
    InputError
        When nothing is left.
    """
    if not isinstance(response, VesselResponse):
        frame = np.asarray(response)
        v = vesselness(frame)
        fov = np.ones(frame.shape, bool) if fov_mask is None else fov_mask
        v[~fov] = 0
        response = VesselResponse(v, "vesselness", float(threshold_otsu(v[fov])), None)
    cut = response.threshold if threshold is None else float(threshold)
    mask = response.image > cut
    if min_size > 1:
        mask = remove_small_objects(mask, max_size=min_size)
    mask = remove_small_holes(mask, max_size=16)
    if not mask.any():
        raise InputError(
            f"segment_vessels: no vessel left after thresholding the {response.kind} image at "
            f"{cut:.4g} and removing components of {min_size} px or fewer; lower the "
            "threshold or min_size"
        )
    return mask
