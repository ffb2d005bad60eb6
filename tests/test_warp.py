import numpy as np
import pytest
from conftest import line_mask
from scipy import ndimage

from mrc.engine.warp import MaskMapper, SparseField, dense_displacement, map_mask
from mrc.errors import InputError

SIZE = 200


def _tree():
    m = line_mask(SIZE, (20, 60), (180, 90), 6) | line_mask(SIZE, (100, 75), (120, 180), 4)
    return m


@pytest.mark.parametrize("shift", [(3, 5), (-4, 2), (0, -7)])
def test_known_shift_moves_mask_by_that_shift(shift):
    m = _tree()
    rng = np.random.default_rng(0)
    pts = rng.uniform(20, 180, (50, 2))
    out = map_mask(m, pts, np.tile(np.asarray(shift, float), (50, 1)))
    expected = ndimage.shift(m.astype(float), (shift[1], shift[0]), order=0) > 0.5
    assert (out == expected).all()


def test_zero_flow_is_identity():
    m = _tree()
    pts = np.array([[50.0, 70.0], [150.0, 120.0]])
    assert (map_mask(m, pts, np.zeros((2, 2))) == m).all()


def test_smooth_field_no_holes_no_speckle():
    m = _tree()
    rng = np.random.default_rng(1)
    pts = rng.uniform(10, 190, (80, 2))
    flows = np.column_stack([2 + 0.03 * pts[:, 0], -1 + 0.04 * pts[:, 1]]) + rng.normal(
        0, 0.3, (80, 2)
    )
    out = map_mask(m, pts, flows)
    assert ndimage.label(m)[1] == 1  # the two branches of the tree touch
    assert ndimage.label(out)[1] == 1  # no speckle: the mapped tree stays one component
    assert not (ndimage.binary_fill_holes(out) & ~out).any()  # no holes
    assert abs(out.sum() - m.sum()) / m.sum() < 0.1


def test_non_uniform_field_maps_mask_points_where_the_field_sends_them():
    rng = np.random.default_rng(2)
    pts = rng.uniform(0, SIZE, (80, 2))

    def field(p):
        return np.column_stack([3 + 0.02 * p[:, 1], -2 + 0.015 * p[:, 0]])  # smooth, affine

    mask = np.zeros((SIZE, SIZE), bool)
    mask[90:96, 30:170] = True
    out = map_mask(mask, pts, field(pts))
    rows, cols = np.nonzero(mask)
    src = np.column_stack([cols, rows]).astype(float)
    dst = np.round(src + field(src)).astype(int)  # forward-mapped mask pixels
    hit = out[dst[:, 1], dst[:, 0]].mean()
    assert hit > 0.95
    assert abs(int(out.sum()) - int(mask.sum())) / mask.sum() < 0.05
    centroid = np.array(np.nonzero(out)).mean(axis=1)[::-1]
    np.testing.assert_allclose(centroid, (src + field(src)).mean(axis=0), atol=0.3)


def test_nan_flows_are_ignored_and_all_nan_gives_empty():
    m = _tree()
    pts = np.array([[50.0, 70.0], [150.0, 120.0]])
    flows = np.array([[2.0, 1.0], [np.nan, np.nan]])
    dense = dense_displacement(pts, flows, (SIZE, SIZE))
    np.testing.assert_allclose(dense, np.broadcast_to([2.0, 1.0], dense.shape), atol=1e-4)
    assert not MaskMapper(m)(pts, np.full((2, 2), np.nan)).any()
    with pytest.raises(InputError):
        SparseField.from_points(pts[:1], np.array([[np.nan, 0]]), (SIZE, SIZE))
