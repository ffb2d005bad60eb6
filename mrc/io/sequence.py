"""The :class:`Sequence` container and its 8-bit conversions (display and tracking)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mrc.engine.checks import check_shape
from mrc.engine.window import IntensityWindow

__all__ = [
    "DISPLAY_PERCENTILES",
    "Sequence",
    "frame_timestamps_ms",
    "sample_percentiles",
    "to_display_uint8",
    "to_tracking_uint8",
]

#: Robust display window when the file brings none: percentiles over the whole sequence.
DISPLAY_PERCENTILES = (0.5, 99.5)
# Pixels sampled at most to estimate the robust display window (speed on long 1024^2 cines).
_MAX_WINDOW_SAMPLES = 4_000_000


@dataclass(frozen=True, eq=False, repr=False)
class Sequence:
    """A 2D grey-level cine with its acquisition geometry and timing.

    Attributes
    ----------
    frames : ndarray, shape (T, H, W)
        Pixel values at full bit depth after the DICOM Modality LUT: ``uint8``/``uint16``
        (``int16`` for signed stored data) when no rescale applies, ``float32`` when a
        non-identity rescale slope/intercept applies; images and arrays keep their dtype.
        MONOCHROME1 data are inverted so that vessels are dark on bright (as MONOCHROME2).
    pixel_spacing_mm : float or None
        Isotropic pixel size in mm in the plane of the patient (or as the source states).
    spacing_source : str
        Where the spacing comes from, e.g. ``"(0028,0030) PixelSpacing"``, ``"--pixel-mm"``,
        ``"meta.json"`` or ``"none"``.
    frame_time_ms : float, ndarray of shape (T,) float64, or None
        A float is the constant interval between frames; an array holds the time of each
        frame relative to frame 0 (``frame_time_ms[0] == 0``), for variable frame rates.
    name : str
        Safe display name (the file or folder stem; never a patient name).
    source : str
        The path the sequence was read from.
    metadata : dict
        Non-identifying fields only (allow-listed), plus ``"identifiers"`` when the caller
        opted in with ``keep_identifiers=True``.
    bits_stored : int
        Significant bits per pixel (8 for uint8 images, 16 for uint16, 32 for float32).
    window : tuple of (float, float) or None
        Display window ``(center, width)`` from the file (VOI), in the units of `frames`.
    reference : int or None
        Phantom folders only: index of the reference frame.
    contrast_frames : tuple of int or None
        Phantom folders only: indices of the contrasted frames.
    mask : ndarray, shape (H, W), bool, or None
        Phantom folders only: vessel mask of the reference frame.
    fov_mask : ndarray, shape (H, W), bool, or None
        Phantom folders only (when ``fov.png`` exists): exposed field of view.

    Examples
    --------
    >>> import numpy as np
    >>> seq = Sequence(frames=np.zeros((2, 4, 5), np.uint8), name="demo", source="demo")
    >>> seq.shape, seq.n_frames
    ((2, 4, 5), 2)
    """

    frames: np.ndarray
    pixel_spacing_mm: float | None = None
    spacing_source: str = "none"
    frame_time_ms: float | np.ndarray | None = None
    name: str = ""
    source: str = ""
    metadata: dict[str, Any] = field(default_factory=dict)
    bits_stored: int = 8
    window: tuple[float, float] | None = None
    reference: int | None = None
    contrast_frames: tuple[int, ...] | None = None
    mask: np.ndarray | None = None
    fov_mask: np.ndarray | None = None

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(T, H, W)`` of :attr:`frames`."""
        return tuple(self.frames.shape)  # type: ignore[return-value]

    @property
    def n_frames(self) -> int:
        """Number of frames ``T``."""
        return int(self.frames.shape[0])

    def display_frames(self) -> np.ndarray:
        """Frames windowed for display, ``uint8`` of shape (T, H, W).

        Uses :attr:`window` when the file brings one, else robust percentiles over the whole
        sequence (one window for all frames). See :func:`to_display_uint8`.
        """
        return to_display_uint8(self.frames, self.window)

    def tracking_frames(self) -> np.ndarray:
        """Frames mapped to ``uint8`` with one scale for the sequence (for OpenCV LK)."""
        return to_tracking_uint8(self.frames)

    def timestamps_ms(self) -> np.ndarray | None:
        """Time of each frame in ms relative to frame 0, shape (T,), or None if unknown."""
        return frame_timestamps_ms(self.frame_time_ms, self.n_frames)

    def __repr__(self) -> str:
        extra = ""
        if self.reference is not None:
            extra = f", reference={self.reference}, contrast_frames={self.contrast_frames}"
        if isinstance(self.frame_time_ms, np.ndarray):
            ft = f"array({self.frame_time_ms.shape[0]})"
        else:
            ft = repr(self.frame_time_ms)
        return (
            f"Sequence(name={self.name!r}, frames={self.frames.shape} {self.frames.dtype}, "
            f"bits_stored={self.bits_stored}, pixel_spacing_mm={self.pixel_spacing_mm!r}, "
            f"spacing_source={self.spacing_source!r}, frame_time_ms={ft}, "
            f"window={self.window!r}{extra})"
        )


def frame_timestamps_ms(
    frame_time_ms: float | np.ndarray | None, n_frames: int
) -> np.ndarray | None:
    """Per-frame timestamps from a :attr:`Sequence.frame_time_ms` value.

    Parameters
    ----------
    frame_time_ms : float, ndarray of shape (T,), or None
        A constant interval in ms, or timestamps already.
    n_frames : int
        ``T``.

    Returns
    -------
    ndarray, shape (T,), float64, or None
        ``t[i]`` in ms relative to frame 0.

    Examples
    --------
    >>> frame_timestamps_ms(33.0, 3).tolist()
    [0.0, 33.0, 66.0]
    """
    if frame_time_ms is None:
        return None
    if isinstance(frame_time_ms, np.ndarray):
        return frame_time_ms.astype(np.float64, copy=True)
    return np.arange(n_frames, dtype=np.float64) * float(frame_time_ms)


def _check_stack(frames: np.ndarray) -> np.ndarray:
    return check_shape(frames, "frames", (None, None, None), layout="(T, H, W)")


def sample_percentiles(
    frames: np.ndarray, pct: tuple[float, float], fov_mask: np.ndarray | None = None
) -> tuple[float, float]:
    """Two percentiles of a sequence's grey levels, on a regular subsample of its pixels.

    Parameters
    ----------
    frames : ndarray, shape (T, H, W) or (H, W)
        Never modified; NaN and infinities are left out.
    pct : tuple of (float, float)
        Low and high percentiles.
    fov_mask : ndarray, shape (H, W), bool, optional
        Only pixels inside it (when the subsample has any).

    Returns
    -------
    lo, hi : float
        The data range where the percentiles coincide; ``(0, 1)`` without finite pixels.
    """
    step = max(1, int(np.ceil(np.sqrt(frames.size / _MAX_WINDOW_SAMPLES))))
    sample = frames[..., ::step, ::step]
    if fov_mask is not None and fov_mask[::step, ::step].any():
        sample = sample[..., fov_mask[::step, ::step]]
    finite = sample[np.isfinite(sample)] if sample.dtype.kind == "f" else sample.ravel()
    if finite.size == 0:
        return 0.0, 1.0
    lo, hi = np.percentile(finite.astype(np.float64), pct)
    if hi <= lo:
        lo, hi = float(finite.min()), float(finite.max())
    return float(lo), float(hi)


def _robust_window(frames: np.ndarray) -> tuple[float, float]:
    """Low and high percentiles over the whole sequence (one window for all frames)."""
    return sample_percentiles(frames, DISPLAY_PERCENTILES)


def to_display_uint8(frames: np.ndarray, window: tuple[float, float] | None = None) -> np.ndarray:
    """Window a sequence for display, one window for the whole sequence.

    Parameters
    ----------
    frames : ndarray, shape (T, H, W)
        Any numeric dtype.
    window : tuple of (float, float) or None
        ``(center, width)`` as DICOM WindowCenter/WindowWidth (linear VOI function of
        PS3.3 C.11.2.1.2). None: the 0.5 and 99.5 percentiles of the whole sequence.

    Returns
    -------
    ndarray, shape (T, H, W), uint8

    Examples
    --------
    >>> import numpy as np
    >>> to_display_uint8(np.array([[[0, 50, 100]]]), (50.5, 101.0)).tolist()
    [[[0, 128, 255]]]
    """
    frames = _check_stack(frames)
    if window is not None:
        center, width = float(window[0]), float(window[1])
        width = max(width, 1.0)
        lo = center - 0.5 - (width - 1.0) / 2.0
        span = width - 1.0 if width > 1.0 else 1.0
    else:
        lo, hi = _robust_window(frames)
        span = hi - lo if hi > lo else 1.0
    out = np.empty(frames.shape, np.uint8)
    scale = 255.0 / span
    for i, frame in enumerate(frames):
        # float32 per frame keeps memory bounded on long cines; the window is shared.
        val = (frame.astype(np.float32) - np.float32(lo)) * np.float32(scale)
        np.clip(np.nan_to_num(val, nan=0.0), 0.0, 255.0, out=val)
        out[i] = np.rint(val).astype(np.uint8)
    return out


def to_tracking_uint8(frames: np.ndarray) -> np.ndarray:
    """Map a sequence linearly to ``uint8`` with ONE scale for all frames.

    This is :class:`~mrc.engine.window.IntensityWindow` (the window every method tracks
    with) spanning the sequence: ``uint8`` input is returned unchanged (no copy); any other
    dtype maps the sequence's finite minimum to 0 and its maximum to 255, rounding half
    up (a constant sequence maps to 0, NaN to 0), so that the brightness constancy assumed
    by Lucas-Kanade holds across frames.

    Parameters
    ----------
    frames : ndarray, shape (T, H, W)

    Returns
    -------
    ndarray, shape (T, H, W), uint8

    Examples
    --------
    >>> import numpy as np
    >>> to_tracking_uint8(np.array([[[100, 4195]]], np.uint16)).tolist()
    [[[0, 255]]]
    """
    frames = _check_stack(frames)
    return IntensityWindow.from_frames(frames).apply(frames)
