"""Cardiac phase of every frame: from the file's heartbeat, or estimated from the images.

The phase of a frame is its position in the heart cycle, the fraction of the R-R interval
elapsed since the last R wave: 0 at an R wave, rising linearly to 1 at the next one. Three
sources, in the order ``mode="auto"`` tries them:

1. the heartbeat the file carries, read by the loader into ``Sequence.metadata``:
   ``"r_wave_frames"`` from DICOM (0028,6040) R Wave Pointer (or a phantom folder's
   ``meta.json``), or ``"ecg_r_wave_frames"``, the R peaks of an ECG in the DICOM
   (5400,0100) Waveform Sequence mapped onto the frames (see :mod:`mrc.io.dicom`);
2. the images: the periodic part of the image motion in the cardiac band, 40-180 bpm
   (:func:`estimate_from_images`); its phase is 0 at an image landmark of each cycle, a
   constant offset from the true R wave (which a phase-matched library does not need);
3. nothing: a run without a periodic cardiac component (the respiratory phantom, a liver
   run) is reported as ``source="none"``, phase NaN, and changes nothing downstream.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from scipy.signal import find_peaks

from mrc.engine.checks import check_shape
from mrc.errors import InputError

__all__ = [
    "CARDIAC_MODES",
    "CardiacPhase",
    "cardiac_phase",
    "cycle_note",
    "detect_r_peaks",
    "estimate_from_images",
    "phase_from_r_waves",
]

CARDIAC_MODES = ("auto", "dicom", "image", "off")

# Heart rates the image estimate looks for (bpm); outside it is not a heartbeat.
_BAND_BPM = (40.0, 180.0)
# Frame time assumed when neither the caller nor the file states one (30 fps cine).
_DEFAULT_FRAME_TIME_MS = 33.0
# Image side (at most) for the motion estimate: the cardiac motion is coarse.
_GRID = 128
# Blur (px at that side) so that the flow follows the anatomy, not vessels or noise.
_BLUR_SIGMA = 2.0
# Temporal trends slower than this (contrast arrival, breathing, table) are removed.
_HIGHPASS_BPM = 30.0
# Leading spatial patterns of the slow motion (breathing) projected out of the fast part.
_N_BREATHING_MODES = 3
# Periodogram length (zero-padded) for a fine peak position.
_NFFT = 2048
# The band stops short of the Nyquist rate, where the sampling folds motion back.
_MAX_NYQUIST_SHARE = 0.9
# A heartbeat is declared when this share of the cardiac band's power lies within one
# resolution cell of its peak (measured: 0.45-0.87 on beating phantoms and 0.62 on the
# shared RCA run, at most 0.28 on breathing-only phantoms; docs/CARDIAC.md) ...
_MIN_CONCENTRATION = 0.37
# ... and the run holds at least this many of its cycles.
_MIN_CYCLES = 3.0
# Landmarks spaced by less than this fraction of the period are one cycle.
_MIN_SPACING = 0.6
# A landmark's maximum rises by at least this share of the smoothed speed's range.
_MIN_LANDMARK_PROMINENCE = 0.25

_FILE_SOURCES = {
    "r_wave_frames": ("dicom-r-wave", "(0028,6040) R Wave Pointer"),
    "ecg_r_wave_frames": ("dicom-ecg", "the ECG in (5400,0100) Waveform Sequence"),
}


@dataclass(frozen=True, eq=False)
class CardiacPhase:
    """The cardiac phase of every frame of a run, with where it comes from.

    Attributes
    ----------
    phase : ndarray, shape (T,), float64
        Fraction of the R-R interval at each frame, in [0, 1); NaN where unknown (all NaN
        without a heartbeat).
    r_waves : tuple of float
        Frame positions (0-based) of the R waves: whole frames from DICOM R Wave Pointer,
        fractional from an ECG or from the images (where they mark an image landmark of
        the cycle, a constant offset from the electrical R wave).
    period_frames : float
        Median R-R interval in frames; NaN without a heartbeat.
    source : str
        ``"dicom-r-wave"``, ``"dicom-ecg"``, ``"phantom"``, ``"image"``, ``"none"`` (no
        heartbeat found) or ``"off"`` (not asked for).
    note : str
        One sentence for a person: the source, the period in frames (ms and bpm when the
        frame time is known) and how confident the estimate is.

    Examples
    --------
    >>> cp = CardiacPhase(np.array([0.0, 0.5]), (0.0,), 2.0, "image", "demo")
    >>> cp.has_heartbeat, cp.period_ms(33.0), round(cp.heart_rate_bpm(33.0), 1)
    (True, 66.0, 909.1)
    """

    phase: np.ndarray
    r_waves: tuple[float, ...]
    period_frames: float
    source: str
    note: str

    @property
    def has_heartbeat(self) -> bool:
        """True when a period is known and some frame has a phase."""
        return bool(math.isfinite(self.period_frames) and np.isfinite(self.phase).any())

    def period_ms(self, frame_time_ms: float | np.ndarray | None) -> float:
        """Median R-R interval in ms; NaN without a heartbeat or a frame time.

        Parameters
        ----------
        frame_time_ms : float, ndarray of shape (T,), or None
            As :attr:`mrc.io.Sequence.frame_time_ms`: an interval, or per-frame timestamps
            (their median interval is used).
        """
        ft = _frame_interval(frame_time_ms)
        if ft is None or not math.isfinite(self.period_frames):
            return math.nan
        return float(self.period_frames * ft)

    def heart_rate_bpm(self, frame_time_ms: float | np.ndarray | None) -> float:
        """Heart rate in beats per minute; NaN without a heartbeat or a frame time."""
        ms = self.period_ms(frame_time_ms)
        return 60000.0 / ms if math.isfinite(ms) and ms > 0 else math.nan


# --------------------------------------------------------------------------- helpers


def _frame_interval(frame_time_ms: float | np.ndarray | None) -> float | None:
    """A constant frame interval in ms from a float or timestamps; None when unknown."""
    if frame_time_ms is None:
        return None
    if isinstance(frame_time_ms, np.ndarray):
        if frame_time_ms.ndim != 1 or frame_time_ms.shape[0] < 2:
            return None
        steps = np.diff(frame_time_ms.astype(np.float64))
        value = float(np.median(steps))
    else:
        value = float(frame_time_ms)
    return value if math.isfinite(value) and value > 0 else None


def _check_frame_time(frame_time_ms: Any, n_frames: int) -> float | np.ndarray | None:
    if frame_time_ms is None:
        return None
    if isinstance(frame_time_ms, np.ndarray) and frame_time_ms.ndim == 1:
        if frame_time_ms.shape[0] != n_frames or not np.all(np.diff(frame_time_ms) > 0):
            raise InputError(
                f"frame_time_ms: timestamps must be increasing, one per frame ({n_frames}); "
                f"got shape {frame_time_ms.shape}"
            )
        return frame_time_ms
    try:
        value = float(frame_time_ms)
    except (TypeError, ValueError) as exc:
        raise InputError(
            f"frame_time_ms: expected a positive number of ms or timestamps of shape "
            f"({n_frames},); got {frame_time_ms!r}"
        ) from exc
    if not math.isfinite(value) or value <= 0:
        raise InputError(f"frame_time_ms: expected a positive number of ms; got {value!r}")
    return value


def _rate_text(period_frames: float, frame_time_ms: float | None) -> str:
    """``"28.5 frames (940 ms, 64 bpm)"``, or without the brackets when time is unknown."""
    text = f"{period_frames:.1f} frames"
    if frame_time_ms is not None and math.isfinite(period_frames) and period_frames > 0:
        ms = period_frames * frame_time_ms
        text += f" ({ms:.0f} ms, {60000.0 / ms:.0f} bpm)"
    return text


def _nan_phase(n_frames: int, source: str, note: str) -> CardiacPhase:
    return CardiacPhase(np.full(n_frames, np.nan), (), math.nan, source, note)


# --------------------------------------------------------------------------- R waves


def phase_from_r_waves(
    r_waves: Sequence[float] | np.ndarray,
    n_frames: int,
    *,
    period_frames: float | None = None,
) -> np.ndarray:
    """Cardiac phase of every frame from the frame positions of the R waves.

    Between two R waves the phase rises linearly from 0 to 1. Before the first and after
    the last R wave it is extrapolated with the median R-R interval when there are at
    least two R waves; with a single R wave, with `period_frames` (e.g. the period the
    images give); with neither, only a frame on the R wave itself has a phase (0).

    Parameters
    ----------
    r_waves : sequence of float
        Frame positions (0-based, may be fractional and outside ``0..T-1``); sorted and
        de-duplicated here.
    n_frames : int
        ``T``.
    period_frames : float, optional
        Period in frames for a single R wave; ignored when there are two or more.

    Returns
    -------
    ndarray, shape (T,), float64
        Phase in [0, 1), NaN where unknown.

    Raises
    ------
    InputError
        `n_frames` is not a positive integer, an R wave is not a finite number, or
        `period_frames` is not positive.

    Examples
    --------
    >>> phase_from_r_waves([2, 6], 8).tolist()
    [0.5, 0.75, 0.0, 0.25, 0.5, 0.75, 0.0, 0.25]
    """
    if isinstance(n_frames, bool) or not isinstance(n_frames, int | np.integer) or n_frames < 1:
        raise InputError(f"phase_from_r_waves: n_frames must be a positive int; got {n_frames!r}")
    try:
        r = np.asarray(r_waves, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise InputError(
            f"phase_from_r_waves: r_waves must be frame positions (numbers); got {r_waves!r}"
        ) from exc
    if not np.isfinite(r).all():
        raise InputError(
            f"phase_from_r_waves: r_waves must be finite frame positions; got {r.tolist()[:8]}"
        )
    if period_frames is not None and not (
        math.isfinite(float(period_frames)) and float(period_frames) > 0
    ):
        raise InputError(
            f"phase_from_r_waves: period_frames must be a positive number of frames; "
            f"got {period_frames!r}"
        )
    r = np.unique(r)
    t = np.arange(n_frames, dtype=np.float64)
    phase = np.full(n_frames, np.nan)
    if r.size == 0:
        return phase
    period = float(np.median(np.diff(r))) if r.size >= 2 else period_frames
    if r.size >= 2:
        inside = (t >= r[0]) & (t <= r[-1])
        k = np.clip(np.searchsorted(r, t[inside], side="right") - 1, 0, r.size - 2)
        phase[inside] = (t[inside] - r[k]) / (r[k + 1] - r[k])
    if period is not None:
        before, after = t < r[0], t > r[-1]
        phase[before] = np.mod((t[before] - r[0]) / period, 1.0)
        phase[after] = np.mod((t[after] - r[-1]) / period, 1.0)
        if r.size == 1:
            phase[t == r[0]] = 0.0
    elif r.size == 1:
        phase[t == r[0]] = 0.0
    # A phase of exactly 1 (the next R wave, or rounding in mod) is 0 of the next cycle.
    phase[phase >= 1.0] = 0.0
    return phase


def detect_r_peaks(ecg: np.ndarray, sampling_hz: float) -> np.ndarray:
    """R peaks of one ECG lead.

    A light Pan-Tompkins: the QRS energy (squared derivative summed over 100 ms) gives
    candidate beats at least 250 ms apart (at most 240 bpm) and above 30 % of its 99th
    percentile; each R peak is then the largest deflection of the lead within 80 ms of
    the candidate, with the lead's polarity (an inverted lead has negative R waves),
    refined to a fraction of a sample by a parabola.

    Parameters
    ----------
    ecg : ndarray, shape (N,)
        Samples of one lead, any unit.
    sampling_hz : float
        Sampling frequency (003A,001A).

    Returns
    -------
    ndarray, shape (K,), float64
        Sample positions of the R peaks, increasing.

    Raises
    ------
    InputError
        `ecg` is not 1-D or `sampling_hz` is not positive.

    Examples
    --------
    >>> fs = 250.0
    >>> x = np.zeros(1000)
    >>> x[[100, 350, 600, 850]] = 1.0
    >>> detect_r_peaks(x, fs).round().tolist()
    [100.0, 350.0, 600.0, 850.0]
    """
    x = np.asarray(ecg, dtype=np.float64)
    if x.ndim != 1:
        raise InputError(f"detect_r_peaks: ecg must have shape (N,); got {x.shape}")
    if not (math.isfinite(float(sampling_hz)) and float(sampling_hz) > 0):
        raise InputError(
            f"detect_r_peaks: sampling_hz must be positive; got {sampling_hz!r}"
        )
    fs = float(sampling_hz)
    if x.size < 3 or not np.isfinite(x).all() or np.ptp(x) == 0:
        return np.zeros(0)
    x = x - np.median(x)
    width = max(1, round(0.1 * fs))
    energy = np.convolve(np.gradient(x) ** 2, np.ones(width) / width, mode="same")
    height = 0.3 * float(np.percentile(energy, 99))
    cand, _ = find_peaks(energy, height=height, distance=max(1, round(0.25 * fs)))
    sign = 1.0 if np.percentile(x, 99.5) >= -np.percentile(x, 0.5) else -1.0
    half = max(1, round(0.08 * fs))
    peaks: list[float] = []
    for c in cand:
        lo, hi = max(0, c - half), min(x.size, c + half + 1)
        j = lo + int(np.argmax(sign * x[lo:hi]))
        peaks.append(j + _parabola_offset(sign * x, j))
    return np.unique(np.asarray(peaks, dtype=np.float64))


def _parabola_offset(y: np.ndarray, j: int) -> float:
    """Sub-sample offset in (-0.5, 0.5) of the maximum of `y` near index `j`."""
    if j <= 0 or j >= y.size - 1:
        return 0.0
    a, b, c = float(y[j - 1]), float(y[j]), float(y[j + 1])
    den = a - 2.0 * b + c
    if den >= 0:
        return 0.0
    return float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))


# --------------------------------------------------------------------------- images


def _image_motion(frames: np.ndarray, fov_mask: np.ndarray | None) -> np.ndarray:
    """Dense motion of heavily blurred frames from the middle frame: (T, 2 P) float64.

    Each frame is shrunk to at most ``_GRID`` px a side, taken to the log domain (X-ray
    attenuation is multiplicative: an overlying structure adds) and blurred by
    ``_BLUR_SIGMA`` px, so that the flow follows the anatomy (heart, diaphragm), not a
    vessel filling or the noise. DIS optical flow from the middle frame to every frame is
    kept at every cell P; `fov_mask` (its cells wholly inside) sets each frame's grey-level
    stretch.
    """
    t, h, w = frames.shape
    scale = min(1.0, _GRID / max(h, w))
    gh, gw = max(8, round(h * scale)), max(8, round(w * scale))
    small = np.empty((t, gh, gw), np.float32)
    for i in range(t):
        small[i] = cv2.resize(
            np.asarray(frames[i], dtype=np.float32), (gw, gh), interpolation=cv2.INTER_AREA
        )
    keep = np.ones((gh, gw), bool)
    if fov_mask is not None:
        cover = cv2.resize(fov_mask.astype(np.float32), (gw, gh), interpolation=cv2.INTER_AREA)
        keep = cover >= 0.99
        if not keep.any():
            raise InputError(
                f"fov_mask: no {h // gh}x{w // gw} cell lies wholly inside it "
                f"({int(fov_mask.sum())} of {h * w} pixels are True); pass a larger field "
                f"of view or none"
            )
    # Grey levels are taken as intensities from 0 (signed data: from their minimum).
    small = np.log1p(small - min(0.0, float(small.min())))
    for i in range(t):
        small[i] = cv2.GaussianBlur(small[i], (0, 0), _BLUR_SIGMA)
    # One grey-level stretch for the whole run (inside the field of view).
    lo, hi = np.percentile(small[:, keep], [1.0, 99.0])
    u8 = np.clip((small - lo) * (255.0 / max(float(hi - lo), 1e-9)), 0, 255).astype(np.uint8)
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    ref = u8[t // 2]
    # The flow is kept everywhere: outside the field it is about 0, and the significance
    # criterion was measured so (restricted to the field, a breathing-only phantom passed it).
    flow = np.stack([dis.calc(ref, u8[i], None) for i in range(t)])
    return flow.reshape(t, -1).astype(np.float64)


def _dct_lowpass_basis(t: int, frame_time_ms: float) -> np.ndarray:
    """Orthonormal DCT-II basis (T, n) of the time courses slower than ``_HIGHPASS_BPM``.

    The DCT basis reflects at the ends, so a contrast step or a breathing drift leaves no
    edge artefact, as a moving average would.
    """
    duration_min = t * frame_time_ms / 60000.0
    n_slow = min(t, max(1, math.floor(2.0 * duration_min * _HIGHPASS_BPM) + 1))
    k = np.arange(n_slow)[None, :]
    basis = np.cos(np.pi * (np.arange(t)[:, None] + 0.5) * k / t)
    return basis / np.linalg.norm(basis, axis=0)


def _cardiac_motion(motion: np.ndarray, frame_time_ms: float) -> np.ndarray:
    """The motion less its slow part and less the breathing's spatial modes: (T, 2 P).

    The slow part (below ``_HIGHPASS_BPM``: breathing, table, contrast arrival) gives the
    breathing's ``_N_BREATHING_MODES`` leading spatial patterns; they are projected out of
    the fast part too, where the breathing's harmonics (an irregular, non-sinusoidal
    breath) lie in the same patterns. What is left moves with the heart.
    """
    x = motion - motion.mean(axis=0)
    basis = _dct_lowpass_basis(x.shape[0], frame_time_ms)
    slow = basis @ (basis.T @ x)
    fast = x - slow
    _, _, vt = np.linalg.svd(slow, full_matrices=False)
    modes = vt[:_N_BREATHING_MODES]
    return fast - (fast @ modes.T) @ modes


def _spectrum(x: np.ndarray, frame_time_ms: float) -> tuple[np.ndarray, np.ndarray]:
    """``(bpm, power)``: the Hann-windowed periodogram summed over the columns of `x`."""
    t = x.shape[0]
    nfft = max(_NFFT, 1 << math.ceil(math.log2(t)))
    coef = np.fft.rfft(x * np.hanning(t)[:, None], n=nfft, axis=0)
    power = np.einsum("ij,ij->i", coef.real, coef.real) + np.einsum("ij,ij->i", coef.imag,
                                                                      coef.imag)
    return np.fft.rfftfreq(nfft, frame_time_ms / 1000.0) * 60.0, power


def _find_rate(
    bpm: np.ndarray, power: np.ndarray, cell_bpm: float
) -> tuple[float, float] | None:
    """``(rate_bpm, concentration)`` of the cardiac peak, None when the band has no power.

    The peak is the highest power in the band; its concentration is the share of the
    band's power within one frequency resolution cell (``cell_bpm``) of it.
    """
    nyquist = float(bpm[-1])
    band = (bpm >= _BAND_BPM[0]) & (bpm <= min(_BAND_BPM[1], _MAX_NYQUIST_SHARE * nyquist))
    total = float(power[band].sum())
    if not band.any() or total <= 0:
        return None
    j = int(np.argmax(np.where(band, power, -1.0)))
    near = band & (np.abs(bpm - bpm[j]) <= cell_bpm)
    return float(bpm[j]) + _parabola_offset(power, j) * float(bpm[1] - bpm[0]), float(
        power[near].sum() / total
    )


def _landmarks(speed: np.ndarray, period: float) -> tuple[np.ndarray, str]:
    """One landmark per cycle: the fastest cardiac motion (systole), and how it was found.

    ``speed[i]`` is the cardiac motion between frames i and i + 1, so a maximum there lies
    at frame i + 0.5. It is smoothed over a sixth of the period (the systolic burst), and
    its maxima at least ``_MIN_SPACING`` periods apart and rising by a quarter of its range
    are the landmarks; with fewer than two, a regular grid at the period.
    """
    width = max(1, round(period / 6.0))
    smooth = np.convolve(speed, np.ones(width) / width, mode="same")
    peaks, _ = find_peaks(smooth, distance=max(1, int(_MIN_SPACING * period)),
                          prominence=_MIN_LANDMARK_PROMINENCE * float(np.ptp(smooth)))
    found = np.array([p + 0.5 + _parabola_offset(smooth, int(p)) for p in peaks], np.float64)
    if found.size >= 2:
        # A beat whose systole was not clear leaves a gap of n periods: split it evenly.
        filled = [found[0]]
        for b in found[1:]:
            n = max(1, round((b - filled[-1]) / period))
            filled += [filled[-1] + (b - filled[-1]) * k / n for k in range(1, n + 1)]
        return np.asarray(filled), "the fastest cardiac motion of each cycle (systole)"
    # A regular grid at the period, placed where the cycle-folded speed peaks.
    t = np.arange(speed.size) + 0.5
    bins = max(2, round(period))
    idx = np.minimum((np.mod(t, period) / period * bins).astype(int), bins - 1)
    mean_cycle = np.bincount(idx, weights=speed, minlength=bins) / np.maximum(
        np.bincount(idx, minlength=bins), 1
    )
    offset = (int(np.argmax(mean_cycle)) + 0.5) / bins * period
    grid = np.arange(offset, speed.size + 1, period)
    return grid, "a regular grid at the period (no clear fastest motion per cycle)"


def estimate_from_images(
    frames: np.ndarray,
    *,
    frame_time_ms: float | np.ndarray | None = None,
    fov_mask: np.ndarray | None = None,
) -> CardiacPhase:
    """Estimate the cardiac phase from the periodic part of the image motion (no ECG).

    1. **Motion.** Every frame is shrunk to at most 128 px a side, taken to the log
       domain and blurred (sigma 2 px there); the DIS optical flow from the middle frame
       to each frame is the motion of the anatomy.
    2. **Breathing removed.** Each flow component loses its time course slower than
       30 bpm (breathing, table, contrast arrival); the three leading spatial patterns of
       that slow part are projected out of the rest, which removes the breathing's
       harmonics (they move in the breathing's patterns). What is left is the heart's.
    3. **Periodogram and significance.** The Hann-windowed periodogram of what is left,
       summed over the flow, is searched for its highest peak in the cardiac band
       40-180 bpm. **Criterion**: a heartbeat is declared when at least 37 % of the
       band's power lies within one frequency resolution cell (60000 / (T dt) bpm) of the
       peak and the run holds at least three of its cycles; otherwise the run is reported
       as ``source="none"`` (phase NaN).
    4. **Period and phase.** The period is the peak's (refined by a parabola). One
       landmark per cycle, the fastest cardiac motion (systole: the maximum of the
       frame-to-frame change of what is left, smoothed over a sixth of the period), is
       phase 0; between landmarks the phase rises linearly, so an irregular rhythm is
       followed. Without two clear landmarks, a regular grid at the period.

    The landmarks follow the R wave by the electromechanical delay (a constant offset,
    which a phase-matched library does not need); on the shared right-coronary run they
    fall within a few frames of its R Wave Pointer (docs/CARDIAC.md).

    Parameters
    ----------
    frames : ndarray, shape (T, H, W)
        Any numeric dtype; never modified.
    frame_time_ms : float or ndarray of shape (T,), optional
        Frame interval in ms, or timestamps (their median interval is used). Unknown:
        33 ms is assumed, and the note says so.
    fov_mask : ndarray, shape (H, W), bool, optional
        Exposed field of view; only flow cells wholly inside it are used.

    Returns
    -------
    CardiacPhase
        ``source`` ``"image"`` or ``"none"``.

    Raises
    ------
    InputError
        `frames` is not (T, H, W), `fov_mask` has the wrong shape or leaves no cell, or
        `frame_time_ms` is not positive.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> cp = estimate_from_images(rng.normal(100, 5, (40, 32, 32)), frame_time_ms=33.0)
    >>> cp.source, cp.has_heartbeat
    ('none', False)
    """
    frames = check_shape(np.asarray(frames), "frames", (None, None, None), layout="(T, H, W)")
    t = int(frames.shape[0])
    ft_in = _check_frame_time(frame_time_ms, t)
    if fov_mask is not None:
        fov_mask = check_shape(np.asarray(fov_mask), "fov_mask", frames.shape[1:],
                               layout="(H, W)").astype(bool)
    ft = _frame_interval(ft_in)
    assumed = ""
    if ft is None:
        ft = _DEFAULT_FRAME_TIME_MS
        assumed = f" (frame time unknown: {ft:.0f} ms assumed)"
    elif isinstance(ft_in, np.ndarray):
        assumed = f" (variable frame rate: median interval {ft:.1f} ms used)"
    # Three cycles at the fastest rate of the band, and at least 8 frames.
    need = max(8, math.ceil(_MIN_CYCLES * 60000.0 / _BAND_BPM[1] / ft))
    if t < need:
        return _nan_phase(
            t, "none",
            f"no heartbeat estimated: {t} frames ({t * ft / 1000.0:.1f} s){assumed} are too "
            f"few to see three heart cycles at 40-180 bpm (at least {need} frames needed)",
        )
    motion = _image_motion(frames, fov_mask)
    heart = _cardiac_motion(motion, ft)
    bpm, power = _spectrum(heart, ft)
    cell = 60000.0 / (t * ft)
    found = _find_rate(bpm, power, cell)
    if found is None:
        return _nan_phase(t, "none", f"no heartbeat in the images{assumed}: no motion left "
                          "once the breathing is removed")
    rate, concentration = found
    period = 60000.0 / rate / ft
    cycles = t / period
    if concentration < _MIN_CONCENTRATION or cycles < _MIN_CYCLES:
        why = (
            f"{cycles:.1f} cycles of it in the run (3 needed)"
            if concentration >= _MIN_CONCENTRATION
            else f"{concentration:.0%} of the band's power at it (needs "
                 f"{_MIN_CONCENTRATION:.0%})"
        )
        return _nan_phase(
            t, "none",
            f"no heartbeat in the images{assumed}: once the breathing is removed, the motion's "
            f"highest peak in the cardiac band 40-180 bpm ({rate:.0f} bpm, "
            f"{period:.1f} frames) is not a heartbeat: {why}",
        )
    speed = np.sqrt(np.mean(np.diff(heart, axis=0) ** 2, axis=1))
    r_waves, how = _landmarks(speed, period)
    phase = phase_from_r_waves(r_waves, t, period_frames=period)
    note = (
        f"cardiac phase estimated from the images{assumed}: period "
        f"{_rate_text(period, ft)}, {concentration:.0%} of the cardiac band's motion at "
        f"{rate:.0f} bpm once the breathing is removed (needs {_MIN_CONCENTRATION:.0%}); "
        f"phase 0 at {how}, a constant offset after the R wave"
    )
    return CardiacPhase(phase, tuple(float(v) for v in r_waves), period, "image", note)


# --------------------------------------------------------------------------- entry point


def _file_r_waves(
    metadata: Mapping[str, Any], n_frames: int
) -> tuple[list[float], str, str] | None:
    """``(r_waves, source, what)`` from the loader's metadata, None when it has none."""
    phantom = metadata.get("format") == "mrc-phantom"
    for key, (source, what) in _FILE_SOURCES.items():
        values = metadata.get(key)
        if values is None or (key == "ecg_r_wave_frames" and phantom):
            continue
        try:
            r = [float(v) for v in values]
        except (TypeError, ValueError) as exc:
            raise InputError(
                f"metadata[{key!r}]: expected frame positions (numbers); got {values!r}"
            ) from exc
        r = [v for v in r if math.isfinite(v) and -1.0 < v < n_frames + 1.0]
        if r:
            if phantom:
                return r, "phantom", "the phantom's meta.json (r_wave_frames)"
            return r, source, what
    return None


def _file_period(metadata: Mapping[str, Any], ft: float | None) -> float | None:
    """Period in frames from a heart rate the file states (phantom or (0018,1088))."""
    for key in ("heart_rate_bpm", "HeartRate"):
        bpm = metadata.get(key)
        try:
            bpm = float(bpm) if bpm is not None else None
        except (TypeError, ValueError):
            bpm = None
        if bpm and math.isfinite(bpm) and bpm > 0 and ft is not None:
            return 60000.0 / bpm / ft
    return None


def cardiac_phase(
    seq_or_frames: Any,
    *,
    mode: str = "auto",
    frame_time_ms: float | np.ndarray | None = None,
    fov_mask: np.ndarray | None = None,
    metadata: Mapping[str, Any] | None = None,
) -> CardiacPhase:
    """The cardiac phase of every frame, from the file's heartbeat or from the images.

    Parameters
    ----------
    seq_or_frames : Sequence, Phantom or ndarray of shape (T, H, W)
        A :class:`mrc.io.Sequence` (its ``frames``, ``frame_time_ms``, ``fov_mask`` and
        ``metadata`` are used unless given here), a :class:`mrc.phantom.Phantom` (the
        same, its heartbeat from ``r_wave_frames`` and ``heart_rate_bpm`` as its folder's
        ``meta.json`` gives it) or bare frames.
    mode : {"auto", "dicom", "image", "off"}
        ``"auto"``: the file's heartbeat when there is one, else the image estimate.
        ``"dicom"``: the file's heartbeat only (R Wave Pointer, ECG, or a phantom's
        ``r_wave_frames``); InputError when there is none. ``"image"``: the image
        estimate, whatever the file says. ``"off"``: no phase (``source="off"``).
    frame_time_ms : float or ndarray of shape (T,), optional
        Frame interval or timestamps in ms (default: the sequence's).
    fov_mask : ndarray, shape (H, W), bool, optional
        Field of view for the image estimate (default: the sequence's).
    metadata : mapping, optional
        Loader metadata with ``"r_wave_frames"`` (0-based frame numbers) and/or
        ``"ecg_r_wave_frames"`` (fractional), optionally ``"heart_rate_bpm"`` or
        ``"HeartRate"`` (default: the sequence's).

    Returns
    -------
    CardiacPhase

    Raises
    ------
    InputError
        `mode` is not one of :data:`CARDIAC_MODES`; ``mode="dicom"`` and the file has no
        heartbeat; bad frames, mask or frame time.

    Examples
    --------
    >>> frames = np.zeros((10, 8, 8), np.uint8)
    >>> cp = cardiac_phase(frames, metadata={"r_wave_frames": [2, 6]}, frame_time_ms=100.0)
    >>> cp.source, cp.period_frames, cp.phase[:4].tolist()
    ('dicom-r-wave', 4.0, [0.5, 0.75, 0.0, 0.25])
    """
    if not isinstance(mode, str) or mode not in CARDIAC_MODES:
        raise InputError(
            f"cardiac_phase: mode must be one of {', '.join(map(repr, CARDIAC_MODES))}; "
            f"got {mode!r}"
        )
    if hasattr(seq_or_frames, "frames") and not isinstance(seq_or_frames, np.ndarray):
        frames = seq_or_frames.frames
        if frame_time_ms is None:
            frame_time_ms = getattr(seq_or_frames, "frame_time_ms", None)
        fov_mask = getattr(seq_or_frames, "fov_mask", None) if fov_mask is None else fov_mask
        if metadata is None:
            metadata = getattr(seq_or_frames, "metadata", None)
        if metadata is None and hasattr(seq_or_frames, "r_wave_frames"):
            # An in-memory phantom: its heartbeat as its folder's meta.json would state it.
            metadata = {"format": "mrc-phantom"}
            if getattr(seq_or_frames, "heart_rate_bpm", None) is not None:
                metadata["r_wave_frames"] = list(seq_or_frames.r_wave_frames)
                metadata["heart_rate_bpm"] = seq_or_frames.heart_rate_bpm
    else:
        frames = seq_or_frames
    frames = check_shape(np.asarray(frames), "frames", (None, None, None), layout="(T, H, W)")
    t = int(frames.shape[0])
    ft_in = _check_frame_time(frame_time_ms, t)
    ft = _frame_interval(ft_in)
    metadata = {} if metadata is None else metadata
    if mode == "off":
        return _nan_phase(t, "off", "cardiac phase off (not asked for): every frame is NaN")
    if mode == "image":
        return estimate_from_images(frames, frame_time_ms=ft_in, fov_mask=fov_mask)
    from_file = _file_r_waves(metadata, t)
    if from_file is None and mode == "auto" and metadata.get("format") == "mrc-phantom":
        # A phantom folder states its heartbeat exactly: none written means none made.
        return _nan_phase(
            t, "none", "no heartbeat: the phantom folder's meta.json has no r_wave_frames "
            "(a breathing-only phantom)"
        )
    if from_file is None:
        if mode == "dicom":
            raise InputError(
                "cardiac_phase: mode 'dicom' needs a heartbeat in the file, and it has none: "
                "no (0028,6040) R Wave Pointer, no ECG in (5400,0100) Waveform Sequence "
                "(nor r_wave_frames in a phantom's meta.json); use mode 'auto' or 'image' "
                "to estimate the phase from the images"
            )
        return estimate_from_images(frames, frame_time_ms=ft_in, fov_mask=fov_mask)
    r, source, what = from_file
    if len(r) >= 2:
        phase = phase_from_r_waves(r, t)
        period = float(np.median(np.diff(np.unique(r))))
        note = (
            f"cardiac phase from {what}: {len(r)} R waves, median period "
            f"{_rate_text(period, ft)}"
        )
        return CardiacPhase(phase, tuple(float(v) for v in r), period, source, note)
    period = _file_period(metadata, ft)
    how = "the heart rate the file states"
    if period is None and mode == "auto":
        est = estimate_from_images(frames, frame_time_ms=ft_in, fov_mask=fov_mask)
        if est.has_heartbeat:
            period, how = est.period_frames, "the image estimate"
    if period is None:
        phase = phase_from_r_waves(r, t)
        note = (
            f"cardiac phase from {what}: a single R wave (frame {r[0]:g}) and no period "
            f"(no heart rate in the file{', none in the images' if mode == 'auto' else ''}):"
            f" only that frame has a phase"
        )
        return CardiacPhase(phase, (float(r[0]),), math.nan, source, note)
    phase = phase_from_r_waves(r, t, period_frames=period)
    note = (
        f"cardiac phase from {what}: a single R wave (frame {r[0]:g}) with the period of "
        f"{how}, {_rate_text(period, ft)}"
    )
    return CardiacPhase(phase, (float(r[0]),), float(period), source, note)


def cycle_note(heart: CardiacPhase, frames: Sequence[int]) -> str:
    """A warning when ``frames`` (the learning frames) do not cover one heart cycle.

    A phase-matched library needs a roadmap for every phase: the learning frames'
    phases should leave no gap wider than a tenth of the cycle.

    Parameters
    ----------
    heart : CardiacPhase
    frames : sequence of int
        The learning (contrasted) frames.

    Returns
    -------
    str
        ``""`` when they cover the cycle (or there is no heartbeat), else the warning.

    Examples
    --------
    >>> heart = CardiacPhase(np.arange(40) / 20 % 1, (0.0, 20.0), 20.0, "dicom-r-wave", "")
    >>> cycle_note(heart, range(0, 20))
    ''
    >>> cycle_note(heart, range(0, 8))[:44]
    'the learning frames cover 40 % of the heart '
    """
    if not heart.has_heartbeat:
        return ""
    ph = np.sort(heart.phase[np.asarray(list(frames), int)])
    ph = ph[np.isfinite(ph)]
    if ph.size == 0:
        return "the learning frames have no cardiac phase: no roadmap is matched by phase"
    gaps = np.diff(np.concatenate([ph, ph[:1] + 1.0]))
    widest = float(gaps.max())
    # A gap of one frame interval is the sampling itself, not a missing phase.
    step = 1.0 / max(float(heart.period_frames), 1.0)
    if widest <= max(0.1, 1.5 * step) + 1e-9:
        return ""
    return (
        f"the learning frames cover {100 * min(1.0, 1 - widest + step):.0f} % of the heart "
        f"cycle (a gap of {widest:.2f} of the cycle without a roadmap): learn "
        "over at least one heart cycle for a roadmap in every phase"
    )
