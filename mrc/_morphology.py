"""Small morphology helpers shared by the engine's modules (private)."""

from __future__ import annotations

import cv2
import numpy as np


def disk(radius: int) -> np.ndarray:
    """Elliptic structuring element of the given radius, shape (2r+1, 2r+1), uint8."""
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
