import numpy as np
import pytest
from scipy import ndimage

from mrc.engine.warp import MaskMapper, SparseField, dense_displacement, map_mask
from mrc.errors import InputError
from tests.conftest import line_mask

SIZE = 200
METHODS = pytest.mark.parametrize("method", ["remap", "contour"])


def _tree():
    m = line_mask(SIZE, (20, 60), (180, 90), 6) | line_mask(SIZE, (100, 75), (120, 180), 4)
    return m


@METHODS
@pytest.mark.parametrize("shift", [(3, 5), (-4, 2), (0, -7)])
def test_known_shift_moves_mask_by_that_shift(shift, method):
    m = _tree()
    rng = np.random.default_rng(0)
    pts = rng.uniform(20, 180, (50, 2))
    out = map_mask(m, pts, np.tile(np.asarray(shift, float), (50, 1)), method=method)
    expected = ndimage.shift(m.astype(float), (shift[1], shift[0]), order=0) > 0.5
    assert (out == expected).all()


@METHODS
def test_zero_flow_is_identity(method):
    m = _tree()
    pts = np.array([[50.0, 70.0], [150.0, 120.0]])
    assert (map_mask(m, pts, np.zeros((2, 2)), method=method) == m).all()


@METHODS
def test_smooth_field_no_holes_no_speckle(method):
    m = _tree()
    rng = np.random.default_rng(1)
    pts = rng.uniform(10, 190, (80, 2))
    flows = np.column_stack([2 + 0.03 * pts[:, 0], -1 + 0.04 * pts[:, 1]]) + rng.normal(
        0, 0.3, (80, 2)
    )
    out = map_mask(m, pts, flows, method=method)
    assert ndimage.label(m)[1] == 1  # the two branches of the tree touch
    assert ndimage.label(out)[1] == 1  # no speckle: the mapped tree stays one component
    assert not (ndimage.binary_fill_holes(out) & ~out).any()  # no holes
    assert abs(out.sum() - m.sum()) / m.sum() < 0.1


@METHODS
def test_non_uniform_field_maps_mask_points_where_the_field_sends_them(method):
    rng = np.random.default_rng(2)
    pts = rng.uniform(0, SIZE, (80, 2))

    def field(p):
        return np.column_stack([3 + 0.02 * p[:, 1], -2 + 0.015 * p[:, 0]])  # smooth, affine

    mask = np.zeros((SIZE, SIZE), bool)
    mask[90:96, 30:170] = True
    out = map_mask(mask, pts, field(pts), method=method)
    rows, cols = np.nonzero(mask)
    src = np.column_stack([cols, rows]).astype(float)
    dst = np.round(src + field(src)).astype(int)  # forward-mapped mask pixels
    hit = out[dst[:, 1], dst[:, 0]].mean()
    assert hit > 0.95
    assert abs(int(out.sum()) - int(mask.sum())) / mask.sum() < 0.05
    centroid = np.array(np.nonzero(out)).mean(axis=1)[::-1]
    np.testing.assert_allclose(centroid, (src + field(src)).mean(axis=0), atol=0.3)


@METHODS
def test_nan_flows_are_ignored_and_all_nan_gives_empty(method):
    m = _tree()
    pts = np.array([[50.0, 70.0], [150.0, 120.0]])
    flows = np.array([[2.0, 1.0], [np.nan, np.nan]])
    dense = dense_displacement(pts, flows, (SIZE, SIZE))
    np.testing.assert_allclose(dense, np.broadcast_to([2.0, 1.0], dense.shape), atol=1e-4)
    assert not MaskMapper(m, method=method)(pts, np.full((2, 2), np.nan)).any()
    assert not MaskMapper(np.zeros_like(m), method=method)(pts, flows).any()
    with pytest.raises(InputError):
        SparseField.from_points(pts[:1], np.array([[np.nan, 0]]), (SIZE, SIZE))


def _ring_line_blob() -> np.ndarray:
    """A ring (a mask with a hole), a one-pixel line and a blob."""
    yy, xx = np.mgrid[:SIZE, :SIZE]
    r = np.hypot(xx - 60, yy - 60)
    m = (r >= 12) & (r <= 16)
    m[150, 20:140] = True
    m[140:170, 160:185] = True
    return m


@pytest.mark.parametrize("shift", [(0, 0), (3, -2), (-5, 7)])
def test_contour_mapping_keeps_holes_and_thin_lines_exactly(shift):
    m = _ring_line_blob()
    assert ndimage.label(~m)[1] == 2  # the ring's hole is a hole
    pts = np.array([[60.0, 60.0], [100.0, 150.0]])
    out = map_mask(m, pts, np.tile(np.asarray(shift, float), (2, 1)), method="contour")
    expected = np.roll(np.roll(m, shift[1], axis=0), shift[0], axis=1)
    assert (out == expected).all()


@pytest.mark.parametrize("shift", [(2.4, -1.6), (0.3, 0.3), (-0.2, 0.7), (5.9, 3.1)])
def test_contour_mapping_of_a_sub_pixel_shift_is_the_remap_one(shift):
    # A uniform field: both methods draw the same boundary, the level one half of the
    # bilinear mask, so they differ only by OpenCV's 1/32 px sampling grid in the remap.
    m = _tree() | _ring_line_blob()
    pts = np.array([[50.0, 70.0], [150.0, 120.0]])
    flows = np.tile(shift, (2, 1))
    a = map_mask(m, pts, flows, method="remap")
    b = map_mask(m, pts, flows, method="contour")
    # Where they differ, the bilinear mask at the pixel's source is within 1/16 of one
    # half: marching squares joins the level's crossings of a cell's edges by a straight
    # chord, which the level's hyperbola in a corner cell leaves by at most that much.
    rows, cols = np.nonzero(a != b)
    at_source = ndimage.map_coordinates(
        m.astype(float), [rows - shift[1], cols - shift[0]], order=1
    )
    assert np.all(np.abs(at_source - 0.5) <= 0.0625 + 1e-6)
    assert rows.size <= 0.005 * m.sum()
    # and it moves the mask by the sub-pixel shift (session 10's contour fill rounded the
    # rows and left a (0.3, 0.3) shift in place)
    moved = np.array(ndimage.center_of_mass(b)) - np.array(ndimage.center_of_mass(m))
    np.testing.assert_allclose(moved[::-1], shift, atol=0.5)


def test_contour_mapping_moves_the_mask_by_a_shift_under_half_a_pixel():
    # Session 10's contour fill rounded the moved rows and left this mask in place; the
    # boundary pixels of its oblique lines move, as in the remap.
    m = _tree()
    pts = np.array([[50.0, 70.0], [150.0, 120.0]])
    flows = np.tile([0.3, 0.3], (2, 1))
    moved = {}
    for method in ("remap", "contour"):
        out = map_mask(m, pts, flows, method=method)
        moved[method] = np.array(ndimage.center_of_mass(out)) - np.array(ndimage.center_of_mass(m))
    assert (moved["contour"] > 0.1).all()
    np.testing.assert_allclose(moved["contour"], moved["remap"], atol=0.02)


def test_contour_mapping_follows_a_smooth_field_as_remap_does():
    m = _tree()
    rng = np.random.default_rng(5)
    pts = rng.uniform(10, 190, (80, 2))
    flows = np.column_stack([2 + 0.03 * pts[:, 0], -1 + 0.04 * pts[:, 1]])
    a = map_mask(m, pts, flows, method="remap")
    b = map_mask(m, pts, flows, method="contour")
    # the forward and the backward interpolation of the flows differ by hundredths of a
    # pixel: a few boundary pixels, not a band
    assert (a != b).sum() <= 0.02 * m.sum()


def test_contour_mapping_of_a_mask_on_the_image_border():
    m = np.zeros((40, 50), bool)
    m[0:12, 0:9] = True  # touches the top and left edges
    m[30:40, 45:50] = True  # the bottom-right corner
    pts = np.array([[5.0, 5.0], [47.0, 35.0]])
    for shift in [(0, 0), (2, 1), (-3, -2)]:
        out = map_mask(m, pts, np.tile(np.asarray(shift, float), (2, 1)), method="contour")
        assert (out == map_mask(m, pts, np.tile(np.asarray(shift, float), (2, 1)))).all()


def test_contour_mapping_fills_the_union_where_two_parts_meet():
    # Two blobs pushed into each other by a sharp field: the overlap stays filled (one
    # fillPoly call over both polygons would cancel it by the even-odd rule).
    m = np.zeros((SIZE, SIZE), bool)
    m[90:110, 60:90] = True
    m[90:110, 110:140] = True
    pts = np.array([[75.0, 100.0], [125.0, 100.0]])
    flows = np.array([[12.0, 0.0], [-12.0, 0.0]])
    out = MaskMapper(m, sigma_px=10.0, step=1, method="contour")(pts, flows)
    assert out[100, 95:105].all()
    assert ndimage.label(out)[1] == 1


def test_unknown_mapping_is_an_input_error():
    with pytest.raises(InputError, match="MaskMapper method"):
        MaskMapper(_tree(), method="nearest")


def test_contour_mapping_of_an_outline_longer_than_opencvs_remap_row():
    # 65 536 one-pixel blobs: 262 144 outline vertices, more than the 32 767 columns
    # cv2.remap takes in one row (session 8's contour mapping stopped with an OpenCV error).
    m = np.zeros((1024, 1024), bool)
    m[::4, ::4] = True
    pts = np.array([[100.0, 100.0], [900.0, 900.0]])
    flows = np.tile([3.0, -2.0], (2, 1))
    out = MaskMapper(m, method="contour")(pts, flows)
    assert (out == MaskMapper(m)(pts, flows)).all()
    assert out.sum() == 255 * 256  # the blobs of row 0 leave the image


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_contour_outlines_close_and_fill_the_mask_itself(seed):
    # Random masks with holes, saddles (diagonal neighbours) and pixels on the border:
    # every outline vertex starts one segment and ends another, and the unmoved outlines
    # fill exactly the mask.
    from mrc.engine.warp import _Outlines

    m = np.random.default_rng(seed).random((60, 70)) < 0.45
    outlines = _Outlines.of(m)
    np.testing.assert_array_equal(np.sort(outlines.nxt), np.arange(outlines.n))
    pts = np.array([[10.0, 10.0], [50.0, 40.0]])
    assert (MaskMapper(m, method="contour")(pts, np.zeros((2, 2))) == m).all()
