"""Failure cases the contrasted frames never saw, injected into a phantom's live frames.

Used to test and calibrate the expected error (:mod:`mrc.confidence`): each injection
changes the frames and, where the anatomy moves, the true masks the same way, so the
ground truth stays exact up to the stated approximation.

``bulk_shift``
    The whole patient moves on the table from frame ``start`` on (a rigid translation of
    everything inside the image; the image border is replicated).
``noise_burst``
    A dose drop: strong Gaussian noise on a few frames; the anatomy does not move.
``deeper_breath``
    A breath deeper than any contrasted one: the live frames' own displacement from the
    reference is amplified by ``1 + gain`` (image and true masks warped by
    ``gain * true_displacement[t]``). Approximation: the extra displacement is applied to
    the whole image, static structures included, and is evaluated at the reference
    position (exact to first order in the field's gradient).

All functions return new arrays and never modify their inputs. Conventions: frames
``(T, H, W)``, masks ``(T, H, W)`` bool, displacement ``(T, H, W, 2)`` holding ``(dx, dy)``.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from mrc.errors import InputError

__all__ = ["STRESS_KINDS", "bulk_shift", "deeper_breath", "noise_burst", "stress"]

STRESS_KINDS: tuple[str, ...] = ("shift", "noise", "deeper")


def _check(frames: np.ndarray, masks: np.ndarray, idx: Sequence[int]) -> list[int]:
    if frames.ndim != 3 or masks.shape != frames.shape:
        raise InputError(
            f"frames and true masks: expected the same (T, H, W) shape, got {frames.shape} "
            f"and {masks.shape}"
        )
    idx = [int(i) for i in idx]
    if any(not 0 <= i < frames.shape[0] for i in idx):
        raise InputError(f"frames to stress: {idx} fall outside 0..{frames.shape[0] - 1}")
    return idx


def _remap(img: np.ndarray, dx: np.ndarray, dy: np.ndarray, nearest: bool) -> np.ndarray:
    """``out(x) = img(x - d(x))``: content moves by ``d``."""
    h, w = img.shape
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    src = img.astype(np.uint8) if nearest else img
    out = cv2.remap(src, gx - dx, gy - dy, interp, borderMode=cv2.BORDER_REPLICATE)
    return out.astype(bool) if nearest else out


def bulk_shift(
    frames: np.ndarray, masks: np.ndarray, frames_idx: Sequence[int], shift_px: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray]:
    """Translate frames ``frames_idx`` (and their true masks) by ``shift_px = (dx, dy)``."""
    idx = _check(frames, masks, frames_idx)
    out_f, out_m = frames.copy(), masks.copy()
    h, w = frames.shape[1:]
    dx = np.full((h, w), shift_px[0], np.float32)
    dy = np.full((h, w), shift_px[1], np.float32)
    for i in idx:
        out_f[i] = _remap(frames[i], dx, dy, nearest=False)
        out_m[i] = _remap(masks[i], dx, dy, nearest=True)
    return out_f, out_m


def noise_burst(
    frames: np.ndarray, frames_idx: Sequence[int], sigma: float, *, seed: int = 0
) -> np.ndarray:
    """Add Gaussian noise of ``sigma`` grey levels to frames ``frames_idx`` (clipped)."""
    if frames.ndim != 3:
        raise InputError(f"frames: expected (T, H, W), got shape {frames.shape}", param="frames")
    rng = np.random.default_rng(seed)
    out = frames.copy()
    info = np.iinfo(frames.dtype) if frames.dtype.kind in "ui" else None
    for i in frames_idx:
        noisy = frames[int(i)].astype(np.float64) + rng.normal(0.0, sigma, frames.shape[1:])
        if info is not None:
            noisy = np.clip(np.rint(noisy), info.min, info.max)
        out[int(i)] = noisy.astype(frames.dtype)
    return out


def deeper_breath(
    frames: np.ndarray,
    masks: np.ndarray,
    displacement: np.ndarray,
    frames_idx: Sequence[int],
    gain: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Amplify the motion of frames ``frames_idx`` by ``1 + gain`` (see the module doc)."""
    idx = _check(frames, masks, frames_idx)
    if displacement.shape != (*frames.shape, 2):
        raise InputError(
            f"true displacement: expected shape {(*frames.shape, 2)}, got {displacement.shape}"
        )
    out_f, out_m = frames.copy(), masks.copy()
    for i in idx:
        dx = (gain * displacement[i, ..., 0]).astype(np.float32)
        dy = (gain * displacement[i, ..., 1]).astype(np.float32)
        out_f[i] = _remap(frames[i], dx, dy, nearest=False)
        out_m[i] = _remap(masks[i], dx, dy, nearest=True)
    return out_f, out_m


def stress(
    kind: str,
    frames: np.ndarray,
    masks: np.ndarray,
    displacement: np.ndarray,
    live: Sequence[int],
    *,
    seed: int = 0,
    severity: float = 1.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inject one failure ``kind`` into the second half of the live frames.

    Parameters
    ----------
    kind : {"shift", "noise", "deeper"}
        At ``severity=1``: ``shift``, a bulk shift of 12 px (4-6 mm) down and 5 px right;
        ``noise``, Gaussian noise of 60 grey levels; ``deeper``, 2.2x the motion. The
        shift, the noise's standard deviation and the extra motion scale with
        ``severity``.
    frames, masks, displacement : ndarray
        The phantom's frames (T, H, W), true masks (T, H, W) and true displacement
        (T, H, W, 2).
    live : sequence of int
        Live frame indices; the second half of them is stressed.
    seed : int
    severity : float
        Scale of the failure (> 0).

    Returns
    -------
    frames, masks : ndarray
        The stressed copies.
    stressed : ndarray, shape (T,), bool
        Which frames were changed.
    """
    if not severity > 0:
        raise InputError(f"severity: expected > 0, got {severity!r}", param="severity")
    live = [int(i) for i in live]
    idx = live[len(live) // 2 :]
    stressed = np.zeros(frames.shape[0], bool)
    stressed[idx] = True
    if kind == "shift":
        f, m = bulk_shift(frames, masks, idx, (5.0 * severity, 12.0 * severity))
    elif kind == "noise":
        f, m = noise_burst(frames, idx, 60.0 * severity, seed=seed), masks.copy()
    elif kind == "deeper":
        f, m = deeper_breath(frames, masks, displacement, idx, 1.2 * severity)
    else:
        raise InputError(f"stress kind: expected one of {STRESS_KINDS}, got {kind!r}")
    return f, m, stressed
