import numpy as np
import pytest
from conftest import line_mask
from scipy import ndimage

from mrc.errors import InputError
from mrc.warp import MaskMapper, SparseField, dense_displacement, map_mask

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
    n_in, _ = ndimage.label(m)[1], None
    assert ndimage.label(out)[1] == ndimage.label(m)[1] == n_in  # no speckle
    assert not (ndimage.binary_fill_holes(out) & ~out).any()  # no holes
    assert abs(out.sum() - m.sum()) / m.sum() < 0.1


def test_inverse_round_trip_is_identity():
    rng = np.random.default_rng(2)
    pts = rng.uniform(0, SIZE, (60, 2))
    flows = np.column_stack([4 * np.sin(pts[:, 1] / 40), 3 * np.cos(pts[:, 0] / 50)])
    f = SparseField.from_points(pts, flows, (SIZE, SIZE))
    inv = f.inverse()
    # At the nodes only OpenCV's fixed-point interpolation weights (1/32 of a cell) limit
    # the residual; between nodes bilinear interpolation of the inverse adds to it.
    for grid_step, tol in ((f.step, 0.05), (5, 0.15)):
        yy, xx = np.mgrid[0:SIZE:grid_step, 0:SIZE:grid_step].astype(np.float32)
        vx, vy = inv.sample(xx, yy)
        ux, uy = f.sample(xx + vx, yy + vy)
        assert np.abs(vx + ux).max() < tol and np.abs(vy + uy).max() < tol


def test_nan_flows_are_ignored_and_all_nan_gives_empty():
    m = _tree()
    pts = np.array([[50.0, 70.0], [150.0, 120.0]])
    flows = np.array([[2.0, 1.0], [np.nan, np.nan]])
    dense = dense_displacement(pts, flows, (SIZE, SIZE))
    np.testing.assert_allclose(dense, np.broadcast_to([2.0, 1.0], dense.shape), atol=1e-4)
    assert not MaskMapper(m)(pts, np.full((2, 2), np.nan)).any()
    with pytest.raises(InputError):
        SparseField.from_points(pts[:1], np.array([[np.nan, 0]]), (SIZE, SIZE))
