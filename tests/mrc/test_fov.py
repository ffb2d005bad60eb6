"""Tests of mrc.fov: collimator / field-of-view detection."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage as ndi

from mrc.errors import InputError
from mrc.fov import detect_field_of_view
from mrc.io import load_sequence

REAL_XA = Path("/work/shared/data/xa/XA-MONO2-8-12x-catheter.dcm")


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


def _textured(shape: tuple[int, int, int], seed: int, lo: int = 40, hi: int = 220) -> np.ndarray:
    """Moving smooth texture plus noise: what an exposed detector region looks like."""
    rng = np.random.default_rng(seed)
    t, h, w = shape
    base = ndi.gaussian_filter(rng.normal(0, 1, (h + 2 * t, w)), 3)
    base = (base - base.min()) / (base.max() - base.min())
    frames = np.stack([base[i * 2 : i * 2 + h] for i in range(t)])
    frames = lo + (hi - lo) * frames + rng.normal(0, 3, frames.shape)
    return np.clip(frames, 0, 65535)


def _circle(h: int, w: int, cy: float, cx: float, r: float) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    return (yy - cy) ** 2 + (xx - cx) ** 2 <= r**2


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_circular_collimator(dtype: type) -> None:
    truth = _circle(200, 240, 100, 118, 90)
    frames = _textured((8, 200, 240), seed=1)
    frames[:, ~truth] = 3.0
    frames = frames.astype(dtype)
    fov = detect_field_of_view(frames, margin_px=0)
    assert fov.dtype == bool and fov.shape == truth.shape
    assert _iou(fov, truth) > 0.95


def test_rectangular_collimator_flat_bright_outside_with_text() -> None:
    truth = np.zeros((180, 220), bool)
    truth[20:150, 35:200] = True
    frames = _textured((6, 180, 220), seed=2).astype(np.float32)
    frames[:, ~truth] = 230.0  # flat, not dark
    frames[:, 160:170, 40:120] = 0.0  # burnt-in text in the border
    fov = detect_field_of_view(frames, margin_px=0)
    assert _iou(fov, truth) > 0.95
    assert not fov[165, 80]


def test_margin_erodes_from_the_collimator_edge() -> None:
    truth = _circle(160, 160, 80, 80, 60)
    frames = _textured((5, 160, 160), seed=3)
    frames[:, ~truth] = 0.0
    fov = detect_field_of_view(frames, margin_px=10)
    assert _iou(fov, _circle(160, 160, 80, 80, 50)) > 0.9
    assert not (fov & ~truth).any()


def test_no_collimator_gives_all_true() -> None:
    frames = _textured((4, 64, 80), seed=4)
    assert detect_field_of_view(frames).all()
    assert detect_field_of_view(np.zeros((3, 16, 16), np.uint8)).all()
    assert detect_field_of_view(frames[0]).shape == (64, 80)


def test_bad_arguments() -> None:
    with pytest.raises(InputError, match=r"\(T, H, W\) or \(H, W\)"):
        detect_field_of_view(np.zeros((2, 2, 2, 2)))
    with pytest.raises(InputError, match="frames: expected a non-empty stack"):
        detect_field_of_view(np.zeros((0, 8, 8)))
    with pytest.raises(InputError, match="margin_px must be >= 0"):
        detect_field_of_view(np.zeros((2, 8, 8)), margin_px=-1)


def test_real_xa_circular_collimator() -> None:
    if not REAL_XA.is_file():
        pytest.skip(f"real XA sample absent ({REAL_XA}); /work/shared/data not mounted")
    frames = load_sequence(REAL_XA).frames
    fov = detect_field_of_view(frames)
    _, n = ndi.label(fov)
    assert n == 1
    assert 0.40 <= fov.mean() <= 0.95
    for r, c in [(0, 0), (0, -1), (-1, 0), (-1, -1), (20, 20), (-20, -20)]:
        assert not fov[r, c]
    # Roughly circular: area close to that of the circle through its extent.
    rows, cols = np.nonzero(fov)
    radius = ((rows.max() - rows.min()) + (cols.max() - cols.min())) / 4.0
    assert fov.sum() / (np.pi * radius**2) == pytest.approx(1.0, abs=0.1)
