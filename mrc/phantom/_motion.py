"""Respiratory motion of the phantom: breathing signals, spatial modes, field inversion.

The soft tissue (and the vessels in it) moves with a forward displacement field from the
reference frame, ``D_t(p) = a1(t) M1(p) + a2(t) M2(p)``: two spatial modes with their own,
correlated, time courses. Frames are rendered by inverting ``D_t`` (fixed-point iteration of
the backward map), so the stored truth is exactly the field that produced the images.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["BreathingPattern", "invert_displacement", "make_breathing"]


@dataclass(frozen=True)
class BreathingPattern:
    """Irregular breathing as a sequence of breaths of their own period and depth.

    Attributes
    ----------
    starts : ndarray, shape (K + 1,), float64
        Start time of each breath (end-expiration), seconds; breath k spans
        ``[starts[k], starts[k + 1])``.
    depths : ndarray, shape (K,), float64
        Inspiration depth of each breath (1 = a typical breath).
    inhale_fraction : float
        Fraction of a breath spent inhaling (inhalation is quicker than exhalation).
    """

    starts: np.ndarray
    depths: np.ndarray
    inhale_fraction: float = 0.4

    def evaluate(self, times: np.ndarray, gains: np.ndarray | None = None) -> np.ndarray:
        """Breathing signal at ``times`` (seconds); 0 at end-expiration.

        Parameters
        ----------
        times : ndarray, shape (T,)
            Times in seconds; must lie inside ``[starts[0], starts[-1])``.
        gains : ndarray, shape (K,), optional
            Per-breath factors replacing ``depths`` (a second, correlated signal).

        Returns
        -------
        ndarray, shape (T,), float64
            ``depth_k * sin(pi * phase)**4`` with the phase warped so that the inhale takes
            ``inhale_fraction`` of the breath (after Lujan et al., Med. Phys. 26 (1999)).
        """
        times = np.asarray(times, dtype=np.float64)
        k = np.clip(np.searchsorted(self.starts, times, side="right") - 1,
                    0, len(self.depths) - 1)
        phase = (times - self.starts[k]) / (self.starts[k + 1] - self.starts[k])
        phase = np.clip(phase, 0.0, 1.0)
        f = self.inhale_fraction
        warped = np.where(phase < f, 0.5 * phase / f, 0.5 + 0.5 * (phase - f) / (1.0 - f))
        depth = self.depths if gains is None else gains
        return depth[k] * np.sin(np.pi * warped) ** 4


def make_breathing(rng: np.random.Generator, *, t_start: float, t_end: float,
                   t_anchor: float) -> BreathingPattern:
    """Draw an irregular breathing pattern with an end-expiration at ``t_anchor``.

    Parameters
    ----------
    rng : numpy.random.Generator
        The only source of randomness.
    t_start, t_end : float
        Time span (seconds) the pattern must cover.
    t_anchor : float
        A breath starts (end-expiration) exactly here: the reference frame.

    Returns
    -------
    BreathingPattern
        Periods uniform in 3-5 s, depths uniform in 0.75-1.2.
    """
    starts = [t_anchor]
    while starts[0] > t_start:
        starts.insert(0, starts[0] - rng.uniform(3.0, 5.0))
    while starts[-1] <= t_end:
        starts.append(starts[-1] + rng.uniform(3.0, 5.0))
    depths = rng.uniform(0.75, 1.2, size=len(starts) - 1)
    return BreathingPattern(np.array(starts), depths)


@functools.lru_cache(maxsize=4)
def _pixel_grid(h: int, w: int, offset: float) -> np.ndarray:
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    grid = np.stack([xs + np.float32(offset), ys + np.float32(offset)], axis=-1)
    grid.setflags(write=False)
    return grid


def invert_displacement(field: np.ndarray, *, offset: float = 0.0,
                        shape: tuple[int, int] | None = None,
                        n_iter: int = 12, tol: float = 2e-3,
                        initial: np.ndarray | None = None) -> np.ndarray:
    """Backward map of a forward displacement field, by fixed-point iteration.

    Solves ``q + field(q) = p`` for every pixel ``p`` of the output grid, iterating
    ``q <- p - field(q)`` with bilinear sampling of ``field`` (a contraction while the
    field's spatial gradient is below 1).

    Parameters
    ----------
    field : ndarray, shape (Hf, Wf, 2), float32
        Forward displacement ``(dx, dy)`` stored at the source pixel ``[row, col]``.
    offset : float
        Output pixel ``(x, y)`` is ``(x + offset, y + offset)`` in field coordinates (a
        field computed on a canvas padded by ``offset`` pixels on every side).
    shape : (int, int), optional
        Output ``(H, W)``; default the field's own shape.
    n_iter : int
        Maximum number of iterations.
    tol : float
        Stop when the largest update is below ``tol`` pixels.
    initial : ndarray, shape (H, W, 2), optional
        Starting guess of the map (e.g. the previous frame's), default the identity.

    Returns
    -------
    ndarray, shape (H, W, 2), float32
        ``q``: source position ``(x, y)``, in field coordinates, of each output pixel; usable
        directly as a ``cv2.remap`` map.

    Notes
    -----
    Convention: points are (x, y) in pixels, origin at the top-left pixel centre; the field
    goes source -> target (reference -> frame), the returned map target -> source.

    Examples
    --------
    >>> import numpy as np
    >>> f = np.zeros((8, 8, 2), np.float32); f[..., 0] = 1.5
    >>> q = invert_displacement(f)
    >>> float(q[4, 4, 0]), float(q[4, 4, 1])
    (2.5, 4.0)
    """
    field = np.ascontiguousarray(field, dtype=np.float32)
    h, w = shape if shape is not None else field.shape[:2]
    p = _pixel_grid(int(h), int(w), float(offset))
    q = p.copy() if initial is None else np.array(initial, dtype=np.float32)
    for _ in range(n_iter):
        d = cv2.remap(field, q, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        q_new = p - d
        step = float(np.abs(q_new - q).max())
        q = q_new
        if step < tol:
            break
    return q
