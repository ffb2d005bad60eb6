"""The one sequence-wide map of grey levels to the 8 bits Lucas-Kanade needs.

Every method windows its frames with :class:`IntensityWindow`, and
:func:`mrc.io.sequence.to_tracking_uint8` is this window applied to a whole sequence, so a
frame gets the same 8-bit image wherever it is converted.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["IntensityWindow", "local_contrast", "local_contrast_frames"]

# Grey-level variance (8-bit units squared) added under the local standard deviation, so
# flat regions are not amplified into noise; and the output's mid grey and scale.
_LOCAL_CONTRAST_FLOOR = 4.0
_LOCAL_CONTRAST_MID = 128.0
_LOCAL_CONTRAST_SCALE = 40.0


def local_contrast(frame8: np.ndarray, sigma_px: float) -> np.ndarray:
    """A frame with its local mean removed and its local contrast equalised, uint8.

    ``128 + 40 (I - G*I) / sqrt(G*(I - G*I)^2 + 4)``, ``G`` a Gaussian of ``sigma_px``,
    clipped to [0, 255] and truncated. The vessel's edges then look alike in the
    contrasted frames while the contrast fills and washes out, which brightness-constant
    Lucas-Kanade needs (``MRCConfig.vascular_track_contrast_px``, docs/ENGINE.md).
    :func:`local_contrast_frames` does the same to a stack, on several threads.

    Parameters
    ----------
    frame8 : ndarray, shape (H, W), uint8
    sigma_px : float
        Scale of the local mean and contrast, pixels (> 0).

    Returns
    -------
    ndarray, shape (H, W), uint8

    Examples
    --------
    >>> f = np.full((32, 32), 90, np.uint8); f[:, 16:] = 150
    >>> g = local_contrast(f, 4.0)            # an edge: dark side, bright side
    >>> int(g[0, 15]), int(g[0, 16])
    (65, 190)
    """
    frame8 = np.asarray(frame8)
    out = np.empty(frame8.shape, np.uint8)
    _local_contrast_into(frame8, float(sigma_px), out, _scratch(frame8.shape))
    return out


def local_contrast_frames(
    frames8: np.ndarray, sigma_px: float, *, workers: int | None = None
) -> np.ndarray:
    """:func:`local_contrast` of every frame of a stack, bit for bit, on several threads.

    OpenCV runs a float Gaussian blur on one core, so the frames are split between
    ``workers`` threads (OpenCV and NumPy release the GIL), each with its own scratch
    buffers, reused from frame to frame.

    Parameters
    ----------
    frames8 : ndarray, shape (k, H, W), uint8
    sigma_px : float
        Scale of the local mean and contrast, pixels (> 0).
    workers : int, optional
        Threads; by default ``cv2.getNumThreads()`` (1 where a batch worker limits
        OpenCV to one thread), never more than ``k``.

    Returns
    -------
    ndarray, shape (k, H, W), uint8

    Examples
    --------
    >>> f = np.full((2, 32, 32), 90, np.uint8); f[:, :, 16:] = 150
    >>> bool((local_contrast_frames(f, 4.0) == local_contrast(f[0], 4.0)).all())
    True
    """
    frames8 = np.asarray(frames8)
    k = frames8.shape[0]
    out = np.empty(frames8.shape, np.uint8)
    n = max(1, min(k, cv2.getNumThreads() if workers is None else int(workers)))
    sigma = float(sigma_px)

    def run(chunk: range) -> None:
        scratch = _scratch(frames8.shape[1:])
        for m in chunk:
            _local_contrast_into(frames8[m], sigma, out[m], scratch)

    chunks = [range(i, k, n) for i in range(n)]
    if n == 1:
        run(chunks[0])
        return out
    with ThreadPoolExecutor(max_workers=n, thread_name_prefix="mrc-local-contrast") as pool:
        for done in [pool.submit(run, chunk) for chunk in chunks]:
            done.result()
    return out


def _scratch(shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Three float32 buffers of ``shape`` for :func:`_local_contrast_into`."""
    return tuple(np.empty(shape, np.float32) for _ in range(3))


def _local_contrast_into(
    frame8: np.ndarray,
    sigma_px: float,
    out: np.ndarray,
    scratch: tuple[np.ndarray, np.ndarray, np.ndarray],
) -> None:
    """:func:`local_contrast` of ``frame8`` written to ``out`` (uint8, same shape)."""
    f, blur, d = scratch
    np.copyto(f, frame8, casting="unsafe")
    cv2.GaussianBlur(f, (0, 0), sigma_px, dst=blur)
    np.subtract(f, blur, out=d)
    np.multiply(d, d, out=f)
    cv2.GaussianBlur(f, (0, 0), sigma_px, dst=blur)
    np.add(blur, np.float32(_LOCAL_CONTRAST_FLOOR), out=blur)
    np.sqrt(blur, out=blur)  # the local standard deviation
    np.multiply(d, np.float32(_LOCAL_CONTRAST_SCALE), out=d)
    np.divide(d, blur, out=d)
    np.add(d, np.float32(_LOCAL_CONTRAST_MID), out=d)
    np.clip(d, 0, 255, out=d)
    np.copyto(out, d, casting="unsafe")  # truncates, as astype(np.uint8)


@dataclass(frozen=True)
class IntensityWindow:
    """One linear map of a sequence's grey levels to the 8 bits Lucas-Kanade needs.

    The same window is applied to every frame, so brightness is never renormalised per
    frame. For uint8 input it is the identity.

    Attributes
    ----------
    low, high : float
        Grey levels mapped to 0 and 255 (``high > low``).
    identity : bool
        uint8 frames pass through unchanged (no copy).

    Examples
    --------
    >>> w = IntensityWindow.from_frames(np.array([[[100, 4195]]], np.uint16))
    >>> w.apply(np.array([[100, 2148, 4195]], np.uint16)).tolist()
    [[0, 128, 255]]
    """

    low: float
    high: float
    identity: bool = False

    @classmethod
    def from_frames(cls, frames: np.ndarray) -> IntensityWindow:
        """Window spanning the finite range of ``frames`` (identity for uint8).

        A constant sequence gets a window one grey level wide (it maps to 0); one without
        any finite value the window ``[0, 1]``.
        """
        if frames.dtype == np.uint8:
            return cls(0.0, 255.0, identity=True)
        values = frames
        if frames.dtype.kind == "f":
            values = frames[np.isfinite(frames)]
            if values.size == 0:
                return cls(0.0, 1.0)
        lo, hi = float(np.min(values)), float(np.max(values))
        return cls(lo, hi if hi > lo else lo + 1.0)

    def apply(self, frame: np.ndarray) -> np.ndarray:
        """Map one frame ``(H, W)`` or a stack ``(T, H, W)`` to uint8 with this window.

        Rounds half up (``floor(x + 0.5)``) in float32; NaN maps to 0. A stack is mapped a
        frame at a time, so long cines never hold a float copy of the whole sequence.
        """
        if self.identity and frame.dtype == np.uint8:
            return frame
        if frame.ndim == 3:
            out = np.empty(frame.shape, np.uint8)
            for i, plane in enumerate(frame):
                out[i] = self._apply_2d(plane)
            return out
        return self._apply_2d(frame)

    def _apply_2d(self, frame: np.ndarray) -> np.ndarray:
        scaled = (frame.astype(np.float32) - self.low) * (255.0 / (self.high - self.low))
        scaled = np.nan_to_num(scaled + 0.5, nan=0.0)
        return np.clip(scaled, 0, 255).astype(np.uint8)
