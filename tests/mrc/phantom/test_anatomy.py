"""The rasterisation helpers of mrc.phantom._anatomy shared by render_tree and
render_tree_profile."""

from __future__ import annotations

import numpy as np

from mrc.phantom._anatomy import _SHIFT, _SS, VesselTree, _fixed_point, _thin_first


def test_fixed_point_maps_a_pixel_centre_to_its_block_centre():
    # canvas pixel (x, y) = (2, 5) covers supersampled pixels 8-11 and 20-23: centre 9.5, 21.5
    p = _fixed_point(np.array([[2.0, 5.0], [0.0, 0.0]]))
    assert p.dtype == np.int64
    one = 1 << _SHIFT
    assert p.tolist() == [
        [round(9.5 * one), round(21.5 * one)],
        [round((_SS - 1) / 2 * one), round((_SS - 1) / 2 * one)],
    ]


def test_thin_first_orders_segments_by_mean_radius():
    pts = np.zeros((2, 2))
    tree = VesselTree(
        segments=[
            (pts, np.array([3.0, 3.0])),
            (pts, np.array([1.0, 2.0])),
            (pts, np.array([2.0, 2.0])),
        ],
        catheter=np.zeros((2, 2)),
    )
    assert _thin_first(tree) == [1, 2, 0]
