"""Automatic choices: contrast phase, reference frame and vessel mask.

These give a clinician a starting point (``--contrast-frames auto``, ``--reference auto``,
``--mask auto``); every choice can be overridden, and each one exposes the numbers it was
made from (the per-frame contrast score, the vessel response) so a user can see why.

They are built for real X-ray angiograms (checked on the real runs of the test data) as
well as the phantom:

* X-ray attenuation is multiplicative, so every image is analysed in the log domain: a
  vessel then has the same contrast over a bright lung field and a dark spine.
* The contrast score of a frame is the energy of the dark ridges that are *not* present in
  every frame (catheter, collimator edge, ribs and spine edges are; vessels are only while
  contrasted), so no share of contrasted frames is assumed: contrast may come late and
  last to the end (a coronary run) or come first and wash out (a TACE roadmap run).
* The vessel mask is grown by hysteresis from seeds that are both tubular and darker than
  a registered frame without contrast (digital subtraction), through the multi-scale
  vesselness; the collimator border is suppressed and the catheter, connected to the
  vessels it injects, is kept.

Convention: frames are ``(T, H, W)`` with vessels darker than the background (X-ray
MONOCHROME2 display); masks are ``(H, W)`` bool.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage as ndi
from skimage.filters import frangi
from skimage.morphology import remove_small_holes, remove_small_objects

from mrc._morphology import disk as _disk
from mrc.engine.checks import check_image, check_shape
from mrc.errors import InputError

__all__ = [
    "ContrastPhase",
    "VesselResponse",
    "contrast_score",
    "default_min_size",
    "detect_contrast_phase",
    "fuse_filled_phase",
    "mask_area_note",
    "pick_reference",
    "respiratory_shift",
    "segment_vessels",
    "vessel_response",
    "vesselness",
]

log = logging.getLogger("mrc")

# Frames are analysed at about this size for the time curves (speed; vessels stay visible).
_ANALYSIS_SIZE = 256
# Ridge scales (pixels at the analysis size) of the contrast score.
_SCORE_SIGMAS = (1.0, 2.0)
# Vesselness scales at 512x512 (scaled with the image): thin branches to a proximal RCA.
_VESSEL_SIGMAS_512 = (1.0, 2.0, 3.0, 4.5, 6.0)
# Contrast-phase decision: a frame is contrasted when its score exceeds the baseline by
# this many noise standard deviations and by this share of the peak's excess.
_PHASE_NOISE_K = 6.0
_PHASE_PEAK_FRACTION = 0.04
# A rise smaller than this share of the peak score is no contrast injection at all.
_PHASE_MIN_RISE = 0.5
# Default cut of the vessel response (in units of its 99.5th percentile in the field of
# view) and the hysteresis ratio of the growing cut.
_MASK_THRESHOLD = 0.2
_MASK_LOW_FRACTION = 0.5
# Subtraction z-score at which a pixel counts as fully "darker than without contrast".
_SUBTRACTION_Z = 3.0
# A subtraction z-score that seeds as strongly as a typical vessel's vesselness (1.0).
_SUBTRACTION_UNIT = 20.0
# Lumen: pixels this much darker than without contrast (z-score), near the grown mask.
_LUMEN_Z = 5.0
_LUMEN_REACH_512 = 4
# Surroundings (Gaussian sigma at 512x512) and the darkness a mask pixel must exceed.
_DARKNESS_SIGMA_512 = 8.0
_MIN_DARKNESS = 0.0
# Share of a mask component that must be tubular (vesselness above the growing cut).
_MIN_TUBE_SHARE = 0.1
# Smoothing of the coarse flow that carries a frame's vessels to the reference (px at 512).
_FUSE_FLOW_SIGMA_512 = 16.0
# Half-width (px at 512) of the band along the reference tree's edge inside which fused
# pixels are the tree's own edge seen a little off (the heartbeat the coarse flow does not
# undo), not a branch: a fused component counts only for what reaches beyond it.
_FUSE_EDGE_BAND_512 = 4.0
# The usual area of a vessel mask, as a share of the field of view.
MASK_AREA_RANGE = (0.01, 0.15)


def _normalised(frames: np.ndarray) -> np.ndarray:
    f = frames.astype(np.float32)
    lo, hi = np.percentile(f, (0.5, 99.5))
    return np.clip((f - lo) / max(hi - lo, 1e-6), 0, 1)


def _log_image(frame: np.ndarray) -> np.ndarray:
    """Log of the grey levels (attenuation is multiplicative), float32, (H, W)."""
    f = frame.astype(np.float32)
    lo = float(f.min())
    # An offset keeps the log finite and stops the darkest pixels from dominating.
    scale = max(float(np.percentile(f, 99.5)) - lo, 1e-6)
    return np.log1p(50.0 * (f - lo) / scale).astype(np.float32)


def _downsample(frame: np.ndarray) -> tuple[np.ndarray, float]:
    h, w = frame.shape
    scale = min(1.0, _ANALYSIS_SIZE / max(h, w))
    if scale == 1.0:
        return frame, 1.0
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    return cv2.resize(frame, size, interpolation=cv2.INTER_AREA), scale


def _inner_fov(fov: np.ndarray | None, shape: tuple[int, int], margin: int) -> np.ndarray:
    """The field of view shrunk by ``margin`` pixels; the image border counts as outside."""
    inside = np.ones(shape, bool) if fov is None else np.asarray(fov, bool)
    if margin <= 0:
        return inside.copy()
    out = cv2.erode(
        inside.astype(np.uint8), _disk(margin), borderType=cv2.BORDER_CONSTANT, borderValue=0
    )
    return out.astype(bool)


def _hessian_ridges(image: np.ndarray, sigmas: tuple[float, ...]) -> np.ndarray:
    """Fast dark-ridge response: scale-normalised largest Hessian eigenvalue, clipped at 0."""
    out = np.zeros(image.shape, np.float32)
    for s in sigmas:
        g = cv2.GaussianBlur(image, (0, 0), s)
        hxx = cv2.Sobel(g, cv2.CV_32F, 2, 0, ksize=3)
        hyy = cv2.Sobel(g, cv2.CV_32F, 0, 2, ksize=3)
        hxy = cv2.Sobel(g, cv2.CV_32F, 1, 1, ksize=3)
        lam = 0.5 * (hxx + hyy + np.sqrt((hxx - hyy) ** 2 + 4.0 * hxy**2))
        np.maximum(out, np.maximum(lam, 0.0) * (s * s), out=out)
    return out


def vesselness(
    frame: np.ndarray,
    *,
    sigmas: tuple[float, ...] | None = None,
    fov_mask: np.ndarray | None = None,
) -> np.ndarray:
    """Multi-scale Frangi vesselness of dark tubular structures, in the log domain.

    Parameters
    ----------
    frame : ndarray, shape (H, W)
        Any grey-level dtype.
    sigmas : tuple of float, optional
        Scales in pixels; by default 1-6 px at 512x512, scaled with the image size.
    fov_mask : ndarray, shape (H, W), bool, optional
        Field of view: the response is zero outside it and within the largest scale of its
        border (the collimator edge is a strong, static ridge).

    Returns
    -------
    ndarray, shape (H, W), float32
        Non-negative, in units of its 99.5th percentile inside the field of view (so 1 is
        a typical vessel value and a threshold transfers between runs).

    References
    ----------
    .. [1] A. F. Frangi et al., "Multiscale vessel enhancement filtering", MICCAI 1998.
    """
    frame = np.asarray(frame)
    check_image(frame, "frame")
    return _vesselness_of_log(_log_image(frame), sigmas, fov_mask)


def _vesselness_of_log(
    log_img: np.ndarray, sigmas: tuple[float, ...] | None, fov_mask: np.ndarray | None
) -> np.ndarray:
    """:func:`vesselness` of an image already in the log domain (:func:`_log_image`)."""
    shape = log_img.shape
    if sigmas is None:
        k = max(shape) / 512.0
        sigmas = tuple(max(0.75, s * k) for s in _VESSEL_SIGMAS_512)
    v = frangi(log_img, sigmas=sigmas, black_ridges=True, mode="reflect")
    v = np.asarray(v, np.float32)
    inner = _inner_fov(fov_mask, shape, margin=int(np.ceil(2 * max(sigmas))))
    if not inner.any():
        inner = np.ones(shape, bool)
    v[~inner] = 0.0
    scale = float(np.percentile(v[inner], 99.5))
    return v / scale if scale > 0 else v


@dataclass(frozen=True)
class ContrastPhase:
    """The detected contrast phase.

    Attributes
    ----------
    frames : tuple of int
        Contiguous indices of the contrasted frames.
    energy : ndarray, shape (T,), float64
        Contrast score of every frame (:func:`contrast_score`; the curve shown to the
        user and logged to recordings).
    threshold : float
        Score above which a frame counts as contrasted.
    peak : int
        Frame of maximum score.
    baseline : float
        Score of the frames without contrast (median of those below the threshold).
    kind : str
        ``"rise"`` when the score rises clearly above its baseline; ``"uniform"`` when it
        does not (contrast in every frame, or in none): then every frame is returned and
        ``note`` says so.
    note : str
        Why these frames were chosen, in one line.
    """

    frames: tuple[int, ...]
    energy: np.ndarray
    threshold: float
    peak: int
    baseline: float = 0.0
    kind: str = "rise"
    note: str = ""

    @property
    def onset(self) -> int:
        """First contrasted frame."""
        return self.frames[0]


def contrast_score(frames: np.ndarray, *, fov_mask: np.ndarray | None = None) -> np.ndarray:
    """Per-frame energy of the dark ridges that are not present in every frame.

    Each frame is downsampled to about 256 px, taken to the log domain and filtered by a
    fast multi-scale Hessian ridge detector. The temporal minimum of the ridge maps,
    grey-dilated by about 1/12 of the image so that structures moving with breathing or
    the heart still cover themselves, is what every frame shows (catheter, collimator
    edge, ribs, spine); the score is the mean excess over it inside the field of view.

    Parameters
    ----------
    frames : ndarray, shape (T, H, W)
    fov_mask : ndarray, shape (H, W), bool, optional
        Field of view; detected from the frames when omitted.

    Returns
    -------
    ndarray, shape (T,), float64
        Non-negative; near zero on frames without contrast, largest when the vessels are
        filled.
    """
    frames = np.asarray(frames)
    check_shape(frames, "frames", (None, None, None), layout="(T, H, W)")
    if fov_mask is None:
        from mrc.fov import detect_field_of_view

        fov_mask = detect_field_of_view(frames)
    small = [_downsample(_log_image(f))[0] for f in frames]
    h, w = small[0].shape
    fov_small = cv2.resize(
        np.asarray(fov_mask, np.uint8), (w, h), interpolation=cv2.INTER_NEAREST
    ).astype(bool)
    inner = _inner_fov(fov_small, (h, w), margin=4)
    if not inner.any():
        inner = np.ones((h, w), bool)
    ridges = np.stack([_hessian_ridges(s, _SCORE_SIGMAS) for s in small])
    kernel = _disk(max(2, h // 12))
    background = np.min([cv2.dilate(r, kernel) for r in ridges], axis=0)
    excess = np.maximum(ridges - background, 0.0)[:, inner]
    return excess.mean(axis=1, dtype=np.float64)


def _phase_threshold(score: np.ndarray) -> tuple[float, float, float]:
    """(threshold, baseline, noise) of a contrast curve, assuming no share of contrast.

    The baseline is the median of the lowest 5 % of the frames (at least 3): frames
    without contrast exist in any run that has a contrast rise, however short. The noise
    is read from the frame-to-frame changes of the frames in the lower quarter of the
    score's range, through their lower quartile (the slow wash-in ramp also lives there,
    and is a minority of those changes).
    """
    t = score.size
    peak = float(score.max())
    n0 = min(t, max(3, int(np.ceil(0.05 * t))))
    base = float(np.median(np.sort(score)[:n0]))
    low = score <= base + 0.25 * (peak - base)
    both = low[1:] & low[:-1]
    steps = np.abs(np.diff(score))[both]
    # For Gaussian noise the lower quartile of |x_t - x_t-1| is 0.3186 * sqrt(2) * sigma.
    noise = float(np.percentile(steps, 25) / (0.3186 * np.sqrt(2))) if steps.size >= 3 else 0.0
    thr = base + max(_PHASE_NOISE_K * noise, _PHASE_PEAK_FRACTION * (peak - base))
    return thr, base, noise


def detect_contrast_phase(
    frames: np.ndarray,
    *,
    min_frames: int = 3,
    fov_mask: np.ndarray | None = None,
) -> ContrastPhase:
    """Find the contrasted frames from the per-frame contrast score.

    The baseline of the score is that of its lowest frames and its noise is read from the
    frame-to-frame changes of the low frames; a frame is contrasted when its score exceeds
    the baseline by 6 noise standard deviations and by 4 % of the peak's excess. The phase
    is the contiguous run of such frames around the peak, so no share of contrasted frames
    and no order (contrast first or last) is assumed. When the score does not rise from a
    baseline to at least twice it, or stays in its upper half on fewer than ``min_frames``
    frames (contrast in every frame, or in none, or a transient), every frame is returned
    with ``kind="uniform"`` and a note saying so.

    Parameters
    ----------
    frames : ndarray, shape (T, H, W)
    min_frames : int
        The run is widened around the peak to at least this many frames.
    fov_mask : ndarray, shape (H, W), bool, optional
        Field of view; detected from the frames when omitted.

    Returns
    -------
    ContrastPhase

    Raises
    ------
    InputError
        Fewer than ``min_frames`` frames, or a flat sequence (no ridge in any frame).
    """
    frames = np.asarray(frames)
    check_shape(frames, "frames", (None, None, None), layout="(T, H, W)")
    t = frames.shape[0]
    if t < min_frames:
        raise InputError(
            f"frames: need at least {min_frames} frames to find a contrast phase, got {t}",
            param="frames",
        )
    score = contrast_score(frames, fov_mask=fov_mask)
    peak = int(np.argmax(score))
    if score[peak] <= 1e-9:
        raise InputError(
            "no contrast phase found: no frame shows a vessel-like structure that the "
            "others lack; give the contrasted frames (--contrast-frames A-B)"
        )
    thr, base, noise = _phase_threshold(score)
    rise = score[peak] - base
    # An injection fills the vessels for several frames; a one- or two-frame spike (a
    # device moving, a flash) is not one.
    n_high = int(np.sum(score >= base + 0.5 * rise))

    def phase(indices: range, kind: str, note: str) -> ContrastPhase:
        # Both outcomes report the same score and its statistics.
        return ContrastPhase(frames=tuple(indices), energy=score, threshold=float(thr),
                             peak=peak, baseline=base, kind=kind, note=note)

    if (
        rise < _PHASE_MIN_RISE * score[peak]
        or rise < 2 * _PHASE_NOISE_K * noise
        or n_high < min_frames
    ):
        why = (
            f"the score peaks on {n_high} frame{'s' if n_high != 1 else ''} only, a transient"
            if n_high < min_frames and rise >= _PHASE_MIN_RISE * score[peak]
            else f"the score rises only {rise / max(base, 1e-12):.1f} times its baseline"
        )
        return phase(
            range(t),
            "uniform",
            f"no contrast injection found in the {t} frames ({why}): contrast is in "
            "every frame or in none; all frames are taken as contrasted, so there is no "
            "live frame; give the contrasted frames if this is wrong",
        )
    above = score > thr
    lo = hi = peak
    while lo > 0 and above[lo - 1]:
        lo -= 1
    while hi < t - 1 and above[hi + 1]:
        hi += 1
    while hi - lo + 1 < min_frames:
        if lo > 0 and (hi == t - 1 or score[lo - 1] >= score[hi + 1]):
            lo -= 1
        else:
            hi += 1
    return phase(
        range(lo, hi + 1),
        "rise",
        f"contrast score above {thr:.3g} (baseline {base:.3g}, peak "
        f"{score[peak]:.3g} at frame {peak}) from frame {lo} to {hi}",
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
    fov_mask: np.ndarray | None = None,
) -> int:
    """Best-filled frame near end-expiration among the contrasted frames.

    Among the contrasted frames whose contrast score is within 85 % of the best (the
    well-filled part of the phase, never the wash-in), take the most cranial one
    (end-expiration is the most reproducible breathing state). With a field of view, the
    breathing shift is measured inside it only: the collimator's edge and the blank outside
    do not move with breathing and would pull the estimate towards no shift.

    Parameters
    ----------
    frames : ndarray, shape (T, H, W)
    contrast_frames : sequence of int
    energy : ndarray, shape (T,), optional
        The contrast score of every frame (:attr:`ContrastPhase.energy`); computed when
        omitted (inside ``fov_mask``).
    fov_mask : ndarray, shape (H, W), bool, optional
        The exposed region (:func:`mrc.fov.detect_field_of_view`); None: the whole image
        for the shift (and a detected one for a computed score).

    Returns
    -------
    int
        An index into ``frames``.
    """
    cf = tuple(int(i) for i in contrast_frames)
    if not cf:
        raise InputError("pick_reference: no contrasted frames given")
    frames = np.asarray(frames)
    if fov_mask is not None:
        fov_mask = np.asarray(fov_mask, bool)
        check_shape(fov_mask, "fov_mask", frames.shape[1:], layout="(H, W)")
    if energy is None:
        energy = contrast_score(frames, fov_mask=fov_mask)
    energy = np.asarray(energy)[list(cf)]
    lo, hi = energy.min(), energy.max()
    good = energy >= lo + 0.85 * (hi - lo) if hi > lo else np.ones(len(cf), bool)
    chosen = frames[list(cf)]
    if fov_mask is not None and not fov_mask.all():
        inner = _inner_fov(fov_mask, fov_mask.shape, max(2, max(fov_mask.shape) // 64))
        if inner.any():
            # cropped to the field of view, the outside at the inside's level: no edge
            # there, and the phase correlation's window falls on the exposed region
            rows, cols = np.flatnonzero(inner.any(axis=1)), np.flatnonzero(inner.any(axis=0))
            box = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
            chosen = chosen[:, box[0], box[1]].astype(np.float32)
            outside = ~inner[box]
            for frame in chosen:
                frame[outside] = np.median(frame[~outside])
    shift = respiratory_shift(chosen, list(range(len(cf))))
    candidates = np.flatnonzero(good)
    return cf[int(candidates[np.argmin(shift[candidates])])]


@dataclass(frozen=True)
class VesselResponse:
    """A map that is large on the contrasted vessels of the reference frame.

    Attributes
    ----------
    image : ndarray, shape (H, W), float32
        The seed response: the vesselness, gated by the subtraction image where there is
        one (zero outside the field of view). A pixel above ``threshold`` seeds a vessel.
    kind : str
        ``"subtraction"`` (vesselness gated by a registered frame without contrast minus
        the reference: the digital-subtraction image) or ``"vesselness"`` (the reference
        alone, when every frame is contrasted).
    threshold : float
        The default cut of ``image`` (the app's slider moves it).
    matched_frame : int or None
        The frame without contrast that was subtracted.
    support : ndarray, shape (H, W), float32, optional
        The vesselness alone, through which seeds grow (hysteresis at
        ``low_fraction * threshold``): it carries the catheter and the faint ends of
        branches that the subtraction misses.
    low_fraction : float
        Ratio of the growing cut to the seed cut.
    subtraction : ndarray, shape (H, W), float32, optional
        Z-score of the digital-subtraction image (positive where the reference is darker
        than the registered frame without contrast); fills the lumen around the grown
        centre lines.
    darkness : ndarray, shape (H, W), float32, optional
        How much darker than its surroundings each pixel is (log domain, in robust
        standard deviations); the mask keeps only pixels darker than their surroundings,
        so the wide responses of the large scales do not fatten thin vessels.
    """

    image: np.ndarray
    kind: str
    threshold: float
    matched_frame: int | None
    support: np.ndarray | None = None
    low_fraction: float = _MASK_LOW_FRACTION
    subtraction: np.ndarray | None = None
    darkness: np.ndarray | None = None


def _darkness(log_img: np.ndarray) -> np.ndarray:
    """Local darkness of each pixel of a log image: (surroundings - pixel) / robust std."""
    sigma = _DARKNESS_SIGMA_512 * max(log_img.shape) / 512.0
    diff = cv2.GaussianBlur(log_img, (0, 0), sigma) - log_img
    noise = float(1.4826 * np.median(np.abs(diff - np.median(diff)))) or 1e-6
    return (diff / noise).astype(np.float32)


def _coarse_flow(ref_log: np.ndarray, other_log: np.ndarray, inner: np.ndarray) -> np.ndarray:
    """DIS optical flow (H, W, 2) from one log image to another, both heavily blurred.

    Blurred images: the flow follows breathing and the heart, not the vessels. The flow
    at a reference pixel ``p`` is where ``p`` lies in the other image, minus ``p``.
    """
    lo, hi = np.percentile(ref_log[inner], (0.5, 99.5))

    def to8(x: np.ndarray) -> np.ndarray:
        b = cv2.GaussianBlur(x, (0, 0), 4.0)
        return np.clip((b - lo) / max(hi - lo, 1e-6) * 255, 0, 255).astype(np.uint8)

    return cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM).calc(
        to8(ref_log), to8(other_log), None
    )


def _subtraction_z(
    frames: np.ndarray, ref: np.ndarray, others: list[int], inner: np.ndarray
) -> tuple[np.ndarray, int]:
    """Log-domain digital subtraction of the log reference ``ref``: (z-score, frame used)."""
    h, w = frames.shape[1:]

    def blur(x: np.ndarray, sigma: float) -> np.ndarray:
        return cv2.GaussianBlur(x, (0, 0), sigma)

    ref_b = blur(ref, 3.0)
    cost = [float(np.mean(np.abs(blur(_log_image(frames[i]), 3.0) - ref_b)[inner])) for i in others]
    match = others[int(np.argmin(cost))]
    matched = _log_image(frames[match])
    flow = _coarse_flow(ref, matched, inner)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    warped = cv2.remap(
        matched,
        xx + flow[..., 0],
        yy + flow[..., 1],
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    diff = blur(warped - ref, 1.0).astype(np.float32)
    vals = diff[inner]
    med = float(np.median(vals))
    noise = float(1.4826 * np.median(np.abs(vals - med))) or 1e-6
    z = (diff - med) / noise
    z[~inner] = 0.0
    return z, match


def vessel_response(
    frames: np.ndarray,
    reference: int,
    contrast_frames: tuple[int, ...] | list[int],
    *,
    fov_mask: np.ndarray | None = None,
) -> VesselResponse:
    """Vessel response of the reference frame: vesselness gated by digital subtraction.

    The vesselness (:func:`vesselness`) finds every dark tube, including the catheter,
    rib and spine edges and noise texture. Among the frames without contrast (before the
    injection or after the wash-out), the one closest to the reference in appearance is
    registered onto it with DIS optical flow on heavily blurred log images and the
    reference is subtracted from it: contrast-filled vessels are the bright part of the
    difference. The seed response is the vesselness times the subtraction's z-score
    clipped to [0, 1] at 3 standard deviations, so only tubes that became darker with
    contrast seed the mask. With no frame outside the contrast phase, the vesselness
    alone seeds it.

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
    frames = np.asarray(frames)
    check_shape(frames, "frames", (None, None, None), layout="(T, H, W)")
    t, h, w = frames.shape
    if not 0 <= int(reference) < t:
        raise InputError(
            f"reference: frame {reference} is out of range for {t} frames",
            param="reference",
        )
    ref_log = _log_image(frames[reference])
    support = _vesselness_of_log(ref_log, None, fov_mask)
    darkness = _darkness(ref_log)
    contrast = {int(i) for i in contrast_frames}
    others = [i for i in range(t) if i not in contrast]
    if not others:
        return VesselResponse(
            support, "vesselness", _MASK_THRESHOLD, None, support, darkness=darkness
        )
    inner = _inner_fov(fov_mask, (h, w), margin=4)
    if not inner.any():
        inner = np.ones((h, w), bool)
    z, match = _subtraction_z(frames, ref_log, others, inner)
    gate = np.clip(z / _SUBTRACTION_Z, 0.0, 1.0)
    seed = (gate * np.maximum(support, z / _SUBTRACTION_UNIT)).astype(np.float32)
    return VesselResponse(
        seed, "subtraction", _MASK_THRESHOLD, match, support, subtraction=z, darkness=darkness
    )


def default_min_size(shape: tuple[int, ...]) -> int:
    """The smallest vessel component kept by default: 100 px at 512x512, scaled by area.

    Parameters
    ----------
    shape : tuple of int
        ``(H, W)`` or ``(T, H, W)``; the last two are the frame size.
    """
    h, w = shape[-2:]
    return max(16, round(100 * h * w / 512**2))


def segment_vessels(
    response: VesselResponse | np.ndarray,
    *,
    threshold: float | None = None,
    min_size: int = 100,
    fov_mask: np.ndarray | None = None,
) -> np.ndarray:
    """Vessel mask: seeds above the threshold grown by hysteresis, small parts removed.

    Parameters
    ----------
    response : VesselResponse or ndarray, shape (H, W)
        From :func:`vessel_response`; a bare frame is segmented by its vesselness.
    threshold : float, optional
        Seed cut on ``response.image`` (``response.threshold`` by default); the growing
        cut on ``response.support`` is ``response.low_fraction`` times it.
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
        check_image(frame, "response")
        log_img = _log_image(frame)
        v = _vesselness_of_log(log_img, None, fov_mask)
        response = VesselResponse(
            v, "vesselness", _MASK_THRESHOLD, None, v, darkness=_darkness(log_img)
        )
    cut = response.threshold if threshold is None else float(threshold)
    seeds = response.image > cut
    if response.support is not None:
        # Hysteresis: a component of the growing cut is kept when it holds enough seed
        # pixels (a few noise seeds must not pull in a rib or spine edge).
        grown = response.support > cut * response.low_fraction
        labels, n = ndi.label(grown | seeds)
        n_seeds = np.bincount(labels[seeds], minlength=n + 1)
        n_seeds[0] = 0
        mask = (n_seeds >= max(1, min_size // 2))[labels]
    else:
        mask = seeds
    if response.subtraction is not None and mask.any():
        # The vesselness peaks on the centre line; the subtraction shows the whole lumen.
        reach = max(2, round(_LUMEN_REACH_512 * max(mask.shape) / 512))
        near = cv2.dilate(mask.astype(np.uint8), _disk(reach)).astype(bool)
        dark = cv2.morphologyEx(
            (response.subtraction > _LUMEN_Z).astype(np.uint8), cv2.MORPH_OPEN, _disk(1)
        ).astype(bool)
        mask |= near & dark
        if response.support is not None:
            # A vessel is a tube: drop blobs that the lumen step grew around a stray seed.
            labels, n = ndi.label(mask)
            tube = response.support > cut * response.low_fraction
            share = np.bincount(labels[tube & mask], minlength=n + 1) / np.maximum(
                np.bincount(labels.ravel(), minlength=n + 1), 1
            )
            share[0] = 0.0
            mask = (share >= _MIN_TUBE_SHARE)[labels]
    if response.darkness is not None:
        mask &= response.darkness > _MIN_DARKNESS
    if min_size > 1:
        mask = remove_small_objects(mask, max_size=min_size)
    mask = remove_small_holes(mask, max_size=64)
    if not mask.any():
        raise InputError(
            f"segment_vessels: no vessel left after thresholding the {response.kind} image at "
            f"{cut:.4g} and removing components of {min_size} px or fewer; lower the "
            "threshold or min_size"
        )
    return mask


@dataclass(frozen=True)
class FusedMask:
    """The reference's vessel mask with the vessels seen over the filled phase.

    Attributes
    ----------
    mask : ndarray, shape (H, W), bool
        The reference mask and the branches added to it.
    added : ndarray, shape (H, W), bool
        What was added (branches that fill after, or fade before, the reference).
    frames : tuple of int
        The contrasted frames whose vessels were carried to the reference.
    note : str
        One sentence for the user.
    """

    mask: np.ndarray
    added: np.ndarray
    frames: tuple[int, ...]
    note: str


def fuse_filled_phase(
    frames: np.ndarray,
    reference: int,
    contrast_frames: tuple[int, ...] | list[int],
    mask: np.ndarray,
    *,
    fov_mask: np.ndarray | None = None,
    n_frames: int = 8,
    min_votes: int = 2,
) -> FusedMask:
    """The whole tree: the reference mask with the vessels seen over the filled phase.

    A branch that fills after the reference frame (or whose contrast has left it) is not in
    the reference's segmentation. ``n_frames`` contrasted frames, evenly spread over the
    contrast phase, are segmented as the reference is (:func:`vessel_response`,
    :func:`segment_vessels`) and carried back to the reference by the coarse optical flow
    between the two (heavily blurred log images: the heart's and the breathing's motion, not
    the vessels'). A pixel seen in at least ``min_votes`` of them, outside the reference
    mask, joins it when its component touches the reference's tree (grown from it, not a
    stray response elsewhere) and reaches beyond a band of 4 px (at 512 px) along the
    tree's edge: within the band it is the tree's own edge seen a little off in another
    phase of the heartbeat, not a branch. Of such a component, what lies beyond the band
    is added, with the part of the band that joins it to the tree. A frame whose vessel
    response is the vesselness alone (no frame without contrast to subtract: every dark
    tube, the moving devices and wires among them) does not vote; with none that votes
    the mask comes back unchanged, ``frames`` empty, and the note says why.

    Parameters
    ----------
    frames : ndarray, shape (T, H, W)
    reference : int
    contrast_frames : sequence of int
    mask : ndarray, shape (H, W), bool
        The reference's vessel mask.
    fov_mask : ndarray, shape (H, W), bool, optional
    n_frames : int
        How many other contrasted frames are segmented (at most).
    min_votes : int
        In how many of them a pixel must be a vessel.

    Returns
    -------
    FusedMask

    Convention: the flow at a reference pixel ``p`` is ``(dx, dy)``: ``p`` lies at ``p +
    flow`` in the other frame.
    """
    frames = np.asarray(frames)
    check_shape(frames, "frames", (None, None, None), layout="(T, H, W)")
    t, h, w = frames.shape
    mask = check_image(mask, "mask", (h, w)).astype(bool)
    if int(n_frames) < 1 or int(min_votes) < 1:
        raise InputError(
            f"fuse_filled_phase: n_frames and min_votes must be >= 1, got {n_frames} and "
            f"{min_votes}"
        )
    contrast = tuple(sorted({int(i) for i in contrast_frames}))
    pool = [i for i in contrast if i != int(reference) and 0 <= i < t]
    if len(pool) > n_frames:
        pool = [pool[round(k)] for k in np.linspace(0, len(pool) - 1, int(n_frames))]
    inner = _inner_fov(fov_mask, (h, w), margin=4)
    if not inner.any():
        inner = np.ones((h, w), bool)
    ref_log = _log_image(frames[reference])
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    votes = np.zeros((h, w), np.int32)
    used = []
    min_size = default_min_size((h, w))
    for i in pool:
        try:
            response = vessel_response(frames, i, contrast, fov_mask=fov_mask)
            if response.kind == "vesselness":
                # No frame without contrast to subtract: every dark tube is a "vessel" in
                # every frame, and the devices and wires that move between them would vote.
                continue
            seg = segment_vessels(response, min_size=min_size)
        except InputError:
            continue
        # Smoothed further: a vessel that fills between the two frames must not pull the
        # flow around itself (the motion to undo is the heart's and the breathing's).
        flow = cv2.GaussianBlur(_coarse_flow(ref_log, _log_image(frames[i]), inner), (0, 0),
                                _FUSE_FLOW_SIGMA_512 * max(h, w) / 512)
        back = cv2.remap(seg.astype(np.uint8), xx + flow[..., 0], yy + flow[..., 1],
                         cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        votes += back.astype(bool)
        used.append(i)
    seen = (votes >= int(min_votes)) & ~mask
    if fov_mask is not None:
        seen &= fov_mask
    near = cv2.dilate(mask.astype(np.uint8), _disk(2)).astype(bool)
    labels, _n = ndi.label(seen | (near & (votes >= int(min_votes))))
    touching = np.unique(labels[near & (labels > 0)])
    added = np.isin(labels, touching[touching > 0]) & seen
    band_r = max(1, round(_FUSE_EDGE_BAND_512 * max(h, w) / 512))
    band = cv2.dilate(mask.astype(np.uint8), _disk(band_r)).astype(bool)
    beyond = added & ~band
    if beyond.any():
        beyond = remove_small_objects(beyond, max_size=max(1, min_size // 4))
    # The band's part of a kept component: what joins the branch to the tree.
    joins = added & band & cv2.dilate(beyond.astype(np.uint8), _disk(band_r + 1)).astype(bool)
    added = beyond | joins
    fused = mask | added
    note = (
        f"vessel mask fused over {len(used)} filled frames: {int(added.sum())} pixels of "
        f"branches seen in at least {min_votes} of them added to the reference's "
        f"{int(mask.sum())}"
    ) if used else (
        "vessel mask not fused over the other contrasted frames: with no frame without "
        "contrast to subtract, their dark tubes are not branches that filled"
    )
    return FusedMask(fused, added, tuple(used), note)


def mask_area_note(mask: np.ndarray, fov_mask: np.ndarray | None = None) -> str | None:
    """A warning when a vessel mask's area is outside the usual 1-15 % of the field of view.

    Returns
    -------
    str or None
        The warning, or None when the area is usual.
    """
    mask = np.asarray(mask, bool)
    fov = np.ones(mask.shape, bool) if fov_mask is None else np.asarray(fov_mask, bool)
    share = float(mask[fov].mean()) if fov.any() else float(mask.mean())
    lo, hi = MASK_AREA_RANGE
    if share < lo:
        return (
            f"the vessel mask covers only {share:.1%} of the field of view (usual: "
            f"{lo:.0%}-{hi:.0%}): vessels may be missing; lower the threshold or paint them"
        )
    if share > hi:
        return (
            f"the vessel mask covers {share:.1%} of the field of view (usual: {lo:.0%}-"
            f"{hi:.0%}): it likely holds background; raise the threshold or erase it"
        )
    return None
