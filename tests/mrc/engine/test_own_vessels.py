"""The library frames' own vessels (mrc.engine.own_vessels) and their use by the gated method."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy import ndimage as ndi

from mrc.engine.gated import GatedCompensator, GatingConfig
from mrc.engine.own_vessels import own_vessels, splat_mask
from mrc.phantom import make_phantom

H = W = 128


def _stack(k: int = 5, *, branch_from: int = 1, blob_in: tuple[int, ...] = (), seed: int = 0):
    """Frames with a trunk (in every frame) and a branch filling from ``branch_from``;
    optionally a dark blob off the tree in the frames ``blob_in``. Returns frames8, trees,
    the branch mask and the blob mask."""
    rng = np.random.default_rng(seed)
    trunk = np.zeros((H, W), bool)
    trunk[60:64, 10:118] = True
    branch = np.zeros((H, W), bool)
    branch[20:62, 70:73] = True
    branch &= ~trunk
    blob = np.zeros((H, W), bool)
    blob[100:112, 20:32] = True
    frames = []
    for j in range(k):
        f = np.full((H, W), 170.0) + rng.normal(0, 2.0, (H, W))
        f[trunk] -= 60
        if j >= branch_from:
            f[branch] -= 50
        if j in blob_in:
            f[blob] -= 50
        frames.append(np.clip(f, 0, 255).astype(np.uint8))
    return np.stack(frames), np.stack([trunk] * k), branch, blob


def test_a_branch_that_fills_later_is_added_and_the_tree_is_not():
    frames8, trees, branch, _ = _stack()
    own = own_vessels(frames8, trees)
    assert not own[0].any()  # the first frame is the subtraction's base
    for j in range(1, len(own)):
        found = own[j] & branch
        assert found.sum() > 0.6 * branch.sum(), j
        assert not (own[j] & trees[j]).any()
        # The subtraction is blurred by a pixel: its edge lies within 3 px of the branch.
        assert not (own[j] & (ndi.distance_transform_edt(~branch) > 3)).any()


def test_a_dark_part_off_the_tree_or_in_one_frame_only_is_not_added():
    # The blob is darker (contrast) in two frames but touches no branch of the tree.
    frames8, trees, _, blob = _stack(branch_from=99, blob_in=(2, 3))
    own = own_vessels(frames8, trees)
    assert not (own & blob).any()
    # A branch in a single frame, near the tree, is noise (not seen in its neighbour).
    frames8, trees, branch, _ = _stack(branch_from=99)
    frames8[2][branch] -= 50
    assert not own_vessels(frames8, trees)[2].any()


def test_nothing_is_added_when_every_frame_was_filled_from_the_start():
    frames8, trees, _, _ = _stack(branch_from=0)
    assert not own_vessels(frames8, trees).any()


def test_splat_mask_moves_a_mask_by_its_flow():
    m = np.zeros((H, W), bool)
    m[40:50, 30:60] = True
    flow = np.zeros((H, W, 2), np.float32)
    flow[..., 0], flow[..., 1] = 5.0, -3.0
    out = splat_mask(m, flow)
    assert np.array_equal(out, np.roll(np.roll(m, 5, axis=1), -3, axis=0))
    assert not splat_mask(m, flow + 500).any()  # moved outside: dropped


@pytest.fixture(scope="module")
def beating():
    ph = make_phantom(seed=1, n_frames=36, n_contrast=16, heart_rate_bpm=80)
    cf = list(ph.contrast_frames)
    fit = GatedCompensator.fit(
        ph.frames[cf], cf.index(ph.reference), ph.reference_mask,
        fov_mask=ph.fov_mask, frame_phase=ph.cardiac_phase[cf],
    )
    return ph, fit


def test_the_gated_roadmap_holds_its_library_frames_own_vessels(beating):
    ph, fit = beating
    fit.library = dataclasses.replace(fit.library, own=None)
    live = next(i for i in range(len(ph.frames)) if i not in ph.contrast_frames)
    before = fit.predict(ph.frames[live], phase=float(ph.cardiac_phase[live]))
    j = before.library_frame
    assert j >= 0
    extra = np.zeros((fit.library.size, H0 := ph.frames.shape[1], ph.frames.shape[2]), bool)
    extra[j, H0 // 2 - 2:H0 // 2 + 2, 5:40] = True  # a branch the carried tree lacks
    fit.library = dataclasses.replace(fit.library, own=extra)
    fit.reset_live_tracking()
    after = fit.predict(ph.frames[live], phase=float(ph.cardiac_phase[live]))
    assert after.library_frame == j
    moved = splat_mask(extra[j], fit._full_flow(extra[j].shape))
    assert moved.any() and (after.mask & moved).sum() == moved.sum()
    assert (after.mask & ~moved).sum() == before.mask.sum()


def test_own_vessels_are_kept_only_when_asked_for():
    ph = make_phantom(seed=0, n_frames=24, n_contrast=10)
    cf = list(ph.contrast_frames)
    args = (ph.frames[cf], cf.index(ph.reference), ph.reference_mask)
    assert GatedCompensator.fit(*args).library.own is None  # the default: off
    # A branch the reference lacks (87 x 4 px), darkening from the second contrasted frame.
    frames = ph.frames[cf].copy()
    ys, xs = np.nonzero(ph.reference_mask)
    y0, x0 = ys[len(ys) // 2], xs[len(ys) // 2]
    branch = (slice(1, None), slice(y0 - 90, y0 - 3), slice(x0, x0 + 4))
    frames[branch] = (frames[branch] * 0.5).astype(frames.dtype)
    fit = GatedCompensator.fit(frames, cf.index(ph.reference), ph.reference_mask,
                               gating=GatingConfig(own_vessels=True))
    assert fit.library.own is not None and fit.library.own[1:].sum(axis=(1, 2)).min() > 200
