"""A phantom whose contrast fills the tree from the catheter tip outward (filling_frames)."""

from __future__ import annotations

import numpy as np
import pytest

from mrc.errors import InputError
from mrc.phantom import make_phantom
from mrc.phantom._phantom import _arrival_map, _filled_share

KW = {"seed": 1, "n_frames": 8, "n_contrast": 6}


@pytest.fixture(scope="module")
def pair():
    return make_phantom(**KW), make_phantom(**KW, filling_frames=5)


def test_truth_and_live_frames_unchanged(pair):
    base, fill = pair
    assert fill.filling_frames == 5.0 and base.filling_frames == 0.0
    assert np.array_equal(base.true_masks, fill.true_masks)
    assert np.array_equal(base.true_displacement, fill.true_displacement)
    assert np.array_equal(base.reference_mask, fill.reference_mask)
    # The live frames hold no contrast: they are the same images.
    live = ~base.contrast
    assert np.array_equal(base.frames[live], fill.frames[live])


def _vessel_darkening(ph, t: int, where: np.ndarray) -> float:
    """How much darker than the live frames the vessels are in frame t (grey levels)."""
    return float(ph.frames[-1][where].mean()) - float(ph.frames[t][where].mean())


def test_the_tree_fills_from_the_tip(pair):
    base, fill = pair
    ref = fill.reference
    mask = fill.reference_mask
    # The farthest part of the tree from the tip (by the arrival map on the frame) is not
    # filled at the first contrasted frame, and the part near the tip is.
    tip = np.asarray(np.nonzero(fill.catheter_mask)).mean(axis=1)  # rough: on the catheter
    rows, cols = np.nonzero(mask)
    d = np.hypot(rows - tip[0], cols - tip[1])
    far = np.zeros_like(mask)
    far[rows[d > np.quantile(d, 0.8)], cols[d > np.quantile(d, 0.8)]] = True
    assert _vessel_darkening(base, 0, far) > 3.0
    assert _vessel_darkening(fill, 0, far) < 0.5 * _vessel_darkening(base, 0, far)
    # By the last contrasted frame the whole tree holds contrast, as without filling.
    last = max(fill.contrast_frames)
    assert _vessel_darkening(fill, last, far) == pytest.approx(
        _vessel_darkening(base, last, far), abs=1.0)
    # The reference shows less of the tree than the same frame filled at once.
    assert _vessel_darkening(fill, ref, mask) < _vessel_darkening(base, ref, mask)


def test_arrival_map_runs_from_the_tip_to_the_farthest_branch():
    cov = np.zeros((20, 40), np.float32)
    cov[10, 2:38] = 1.0          # one vessel, left to right
    cov[3:10, 20] = 1.0          # a side branch
    a = _arrival_map(cov, np.array([2.0, 10.0]))
    assert a[10, 2] == 0.0 and a[10, 37] == pytest.approx(1.0)
    assert np.all(np.diff(a[10, 2:38]) > 0)
    assert a[3, 20] < a[10, 37]                       # the branch is nearer than the end
    assert a[0, 0] == a[10, 2]                        # outside: the nearest vessel pixel's
    share = _filled_share(a, 0, 10.0)
    assert share[10, 2] == 1.0 and share[10, 37] == 0.0


@pytest.mark.parametrize("bad", [-1, 6, True, "3"])
def test_bad_filling_frames_named(bad):
    with pytest.raises(InputError, match=r"filling_frames must be a number in \[0, 5\]"):
        make_phantom(**KW, filling_frames=bad)
