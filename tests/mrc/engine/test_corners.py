import numpy as np
import pytest

from mrc.config import MRCConfig
from mrc.engine.corners import corner_regions, detect_corners
from mrc.errors import InputError, NotEnoughCornersError
from tests.conftest import line_mask, shifted, textured_image

SIZE = 256


def _setup():
    img = shifted(textured_image(SIZE, seed=4), 0, 0, SIZE)
    mask = line_mask(SIZE, (20, 128), (236, 100), width=7)
    return img, mask


def test_split_by_mask_and_margin():
    img, mask = _setup()
    cfg = MRCConfig.paper()
    cs = detect_corners(img, mask, cfg)
    vreg, nreg = corner_regions(mask, cfg)
    for pts, region in ((cs.vascular, vreg), (cs.nonvascular, nreg)):
        rows = np.round(pts[:, 1]).astype(int)
        cols = np.round(pts[:, 0]).astype(int)
        assert (region[rows, cols] > 0).all()
    assert len(cs.nonvascular) <= cfg.max_nonvascular_corners
    assert cs.vascular.dtype == np.float32 and cs.vascular.shape[1] == 2


def test_fov_mask_excludes_border():
    img, mask = _setup()
    fov = np.zeros_like(mask)
    fov[:, : SIZE // 2] = True
    cs = detect_corners(img, mask, fov_mask=fov)
    margin = MRCConfig.paper().fov_margin_px
    assert (cs.nonvascular[:, 0] < SIZE // 2 - margin + 1).all()


def test_flat_image_is_a_clear_error():
    _, mask = _setup()
    flat = np.full((SIZE, SIZE), 100, np.uint8)
    with pytest.raises(NotEnoughCornersError, match="vascular corners"):
        detect_corners(flat, mask)


def test_shape_errors():
    img, mask = _setup()
    with pytest.raises(InputError, match="mask: expected shape"):
        detect_corners(img, mask[:10])
    with pytest.raises(InputError, match="uint8"):
        detect_corners(img.astype(float), mask)
