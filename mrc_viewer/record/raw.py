"""The raw frame of a recording (:data:`~mrc_viewer.record.entities.LIVE_RAW`): the frame as
stored, at full bit depth, and how it is stored."""

from __future__ import annotations

import cv2
import numpy as np
import rerun as rr

from mrc_viewer.record.entities import LIVE_RAW

__all__ = ["raw_codec", "raw_image"]


def raw_image(raw: np.ndarray) -> rr.EncodedImage | rr.Image:
    """``raw`` (H, W) as a Rerun image that reads back exactly.

    ``uint8`` and ``uint16`` frames (8- to 16-bit data) as lossless PNG; other dtypes
    (``int16``, ``float32`` after a rescale) as an uncompressed image.
    """
    if raw.dtype in (np.uint8, np.uint16):
        # run-length strategy at level 1: as fast as the display frame's PNG and 15-25%
        # smaller on X-ray frames (levels 6-9 gain 2-5% at 5-30x the time)
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(raw), [
            cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY,
            cv2.IMWRITE_PNG_STRATEGY_RLE])
        if ok:
            return rr.EncodedImage(contents=buf.tobytes(), media_type="image/png")
    return rr.Image(raw)


def raw_codec(dtype: np.dtype, bits_stored: int | None = None) -> str:
    """How :func:`raw_image` stores frames of ``dtype``, for the run's document."""
    dtype = np.dtype(dtype)
    bits = f", {bits_stored}-bit" if bits_stored else ""
    how = "lossless (PNG)" if dtype in (np.uint8, np.uint16) else "lossless (uncompressed)"
    return f"{LIVE_RAW}: {dtype}{bits} as stored, {how}; hidden view"
