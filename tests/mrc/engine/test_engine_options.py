"""The engine options of issue 13 (not in the paper, off in both presets).

``nonvascular_subspace_rank`` (:class:`mrc.engine.subspace.MotionSubspace`),
``vascular_prior_neighbours`` (:class:`mrc.engine.subspace.VascularNeighbours`),
``vascular_training_neighbours`` (:func:`mrc.engine.subspace.clean_vascular_training`),
``vascular_track_contrast_px`` (:func:`mrc.engine.window.local_contrast`) and
``model_through_origin`` (:func:`mrc.engine.model.fit_motion_model`).
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from mrc.config import MRCConfig
from mrc.engine.compensator import Compensator
from mrc.engine.model import fit_motion_model
from mrc.engine.subspace import MotionSubspace, VascularNeighbours, clean_vascular_training
from mrc.engine.tracking import ReferenceTracker, track_contrasted
from mrc.engine.window import local_contrast
from mrc.errors import InputError
from mrc.phantom import make_phantom

OPTIONS = ("model_through_origin", "nonvascular_subspace_rank", "vascular_prior_neighbours")


@pytest.fixture(scope="module")
def ph():
    return make_phantom(seed=2, n_frames=22, n_contrast=10)


def test_options_are_off_in_the_paper_preset_and_two_in_robust() -> None:
    for cfg in (MRCConfig.paper(), MRCConfig.robust()):
        assert cfg.model_through_origin is False
        assert cfg.nonvascular_subspace_rank is None
        assert cfg.vascular_training_neighbours is None
    assert MRCConfig.paper().vascular_prior_neighbours is None
    assert MRCConfig.paper().vascular_track_contrast_px is None
    assert MRCConfig.robust().vascular_prior_neighbours == 16
    assert MRCConfig.robust().vascular_track_contrast_px == 4.0


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"nonvascular_subspace_rank": 0}, r"nonvascular_subspace_rank: expected None or a pos"),
        ({"nonvascular_subspace_rank": True}, r"nonvascular_subspace_rank"),
        ({"nonvascular_subspace_rank": 2.0}, r"nonvascular_subspace_rank"),
        ({"nonvascular_subspace_px": 0.0}, r"nonvascular_subspace_px: expected a number > 0"),
        ({"nonvascular_subspace_rel": -0.1}, r"nonvascular_subspace_rel: expected a number >= 0"),
        ({"vascular_prior_neighbours": -1}, r"vascular_prior_neighbours"),
        ({"vascular_prior_px": "2"}, r"vascular_prior_px: expected a number > 0"),
        ({"vascular_prior_rel": float("nan")}, r"vascular_prior_rel"),
        ({"model_through_origin": 1}, r"model_through_origin: expected True or False"),
        ({"vascular_training_neighbours": 0}, r"vascular_training_neighbours: expected None"),
        ({"vascular_training_px": 0.0}, r"vascular_training_px: expected a number > 0"),
        ({"vascular_track_contrast_px": 0.0}, r"vascular_track_contrast_px: expected None"),
        ({"vascular_track_contrast_px": True}, r"vascular_track_contrast_px"),
        ({"vascular_track_contrast_px": float("inf")}, r"vascular_track_contrast_px"),
    ],
)
def test_bad_values_are_refused(changes: dict, match: str) -> None:
    with pytest.raises(InputError, match=match):
        MRCConfig.robust().replace(**changes)


def test_subspace_drops_a_track_stuck_on_a_static_edge() -> None:
    rng = np.random.default_rng(0)
    f1, f2 = rng.normal(size=(2, 40, 2))
    a1 = np.linspace(0.0, 1.0, 8)
    a2 = a1**2
    train = a1[:, None, None] * f1 + a2[:, None, None] * f2
    sub = MotionSubspace.fit(train, np.ones((8, 40), bool), rank=2)
    live = 3.0 * f1 + 5.0 * f2  # beyond the trained amplitude, another mix of the fields
    live[[4, 9]] = 0.0  # stuck on static structures
    tracked = np.ones(40, bool)
    tracked[11] = False  # untracked: not judged
    live[11] = 50.0
    ok = sub.consistent(live, tracked)
    assert not ok[4] and not ok[9]
    assert ok[11] and int(ok.sum()) == 38


def test_subspace_leaves_unchecked_corners_alone() -> None:
    train = np.ones((5, 10, 2)) * np.arange(5.0)[:, None, None]
    tracked = np.ones((5, 10), bool)
    tracked[2, 3] = False  # corner 3 failed once in training: no field for it
    sub = MotionSubspace.fit(train, tracked, rank=1)
    assert 3 not in sub.checked.tolist()
    live = np.full((10, 2), 7.0)
    live[3] = -40.0
    assert sub.consistent(live, np.ones(10, bool)).all()


def test_vascular_prior_replaces_an_isolated_outlier_only() -> None:
    pts = np.stack(np.meshgrid(np.arange(5.0), np.arange(5.0)), -1).reshape(-1, 2) * 10
    flow = np.column_stack([0.1 * pts[:, 0], np.full(25, 3.0)])  # smooth
    flow[12] = [30.0, -20.0]
    valid = np.ones(25, bool)
    valid[0] = False
    out = VascularNeighbours.of(pts, k=8).apply(flow, valid)
    np.testing.assert_array_equal(np.delete(out, 12, 0), np.delete(flow, 12, 0))
    assert np.linalg.norm(out[12] - [2.0, 3.0]) < 1.0


def test_vascular_prior_min_valid_reaches_a_corner_with_few_predicted_neighbours() -> None:
    # The end of a branch: of its 8 nearest corners only 3 are predicted, and its own pairs
    # predict a wild flow (docs/ENGINE.md, "Session 11", real-2).
    pts = np.column_stack([np.arange(10.0) * 8, np.zeros(10)])
    flow = np.tile([1.0, 13.0], (10, 1))
    flow[9] = [0.5, 192.0]
    valid = np.zeros(10, bool)
    valid[[6, 7, 8, 9]] = True
    default = VascularNeighbours.of(pts, k=8).apply(flow, valid)  # needs 4 of 8
    np.testing.assert_array_equal(default, flow)
    out = VascularNeighbours.of(pts, k=8, min_valid=3).apply(flow, valid)
    np.testing.assert_array_equal(out[9], [1.0, 13.0])
    np.testing.assert_array_equal(np.delete(out, 9, 0), np.delete(flow, 9, 0))
    assert MRCConfig.robust().vascular_prior_min_valid == 3


def test_training_prior_replaces_the_track_that_left_its_vessel_only() -> None:
    pts = np.column_stack([np.arange(12.0) * 4, np.zeros(12)])  # corners along one vessel
    t = np.linspace(0.0, 1.0, 6)[:, None, None]
    flows = (t * np.array([2.0, 6.0]) * (1 + 0.01 * pts[None, :, :1])).astype(np.float32)
    flows[3, 5] += [0.0, -2.5]  # slid along the vessel in one contrasted frame
    flows[4, 9] += [50.0, 0.0]  # a wild track that LK flagged as lost
    tracked = np.ones((6, 12), bool)
    tracked[4, 9] = False
    out, replaced = clean_vascular_training(pts, flows, tracked, k=5, px=1.0)
    assert replaced.sum() == 1 and replaced[3, 5]
    assert np.linalg.norm(out[3, 5] - (flows[3, 4] + flows[3, 6]) / 2) < 0.2
    np.testing.assert_array_equal(out[4, 9], flows[4, 9])  # untracked: left alone
    np.testing.assert_array_equal(np.delete(out[3], 5, 0), np.delete(flows[3], 5, 0))


def test_training_prior_reaches_the_model(ph) -> None:
    """The compensator learns from the replaced tracks (fails if it drops the option)."""
    base = MRCConfig.robust()
    a = Compensator.fit(ph.frames[:10], ph.reference, ph.reference_mask, base)
    cfg = base.replace(vascular_training_neighbours=9, vascular_training_px=0.05)
    b = Compensator.fit(ph.frames[:10], ph.reference, ph.reference_mask, cfg)
    want, replaced = clean_vascular_training(
        a.vascular_corners,
        a.training.vascular_flows,
        a.training.vascular_tracked,
        k=9,
        px=0.05,
    )
    assert replaced.any()
    np.testing.assert_array_equal(b.training.vascular_flows, want)
    np.testing.assert_array_equal(b.training.nonvascular_flows, a.training.nonvascular_flows)
    assert not np.array_equal(b.model.slope, a.model.slope)


def test_local_contrast_is_blind_to_brightness_and_contrast() -> None:
    rng = np.random.default_rng(1)
    tex = cv2.GaussianBlur(rng.normal(0, 1, (64, 64)).astype(np.float32), (0, 0), 2.0)
    tex = tex / tex.std()
    dim = np.clip(100 + 8 * tex, 0, 255).astype(np.uint8)  # the vessel before the contrast
    bright = np.clip(60 + 24 * tex, 0, 255).astype(np.uint8)  # darker and 3x the contrast
    a, b = local_contrast(dim, 4.0), local_contrast(bright, 4.0)
    assert a.dtype == np.uint8 and a.shape == dim.shape
    inner = (slice(8, -8), slice(8, -8))
    assert np.abs(a[inner].astype(int) - b[inner]).mean() < 3.0
    assert np.abs(dim[inner].astype(int) - bright[inner]).mean() > 20.0


def test_contrast_tracking_reaches_the_vascular_training_tracks_only(ph) -> None:
    base = MRCConfig.robust().replace(vascular_track_contrast_px=None)
    a = Compensator.fit(ph.frames[:10], ph.reference, ph.reference_mask, base)
    cfg = base.replace(vascular_track_contrast_px=4.0)
    b = Compensator.fit(ph.frames[:10], ph.reference, ph.reference_mask, cfg)
    np.testing.assert_array_equal(b.training.nonvascular_flows, a.training.nonvascular_flows)
    np.testing.assert_array_equal(b.training.nonvascular_tracked, a.training.nonvascular_tracked)
    frames8 = b.window.apply(ph.frames[:10])
    contrast8 = np.stack([local_contrast(f, 4.0) for f in frames8])
    want, ok = track_contrasted(
        ReferenceTracker(contrast8[ph.reference], cfg), contrast8, ph.reference,
        b.vascular_corners,
    )
    np.testing.assert_array_equal(b.training.vascular_flows, want)
    np.testing.assert_array_equal(b.training.vascular_tracked, ok)
    assert not np.array_equal(b.training.vascular_flows, a.training.vascular_flows)


def test_model_through_origin_has_no_intercept() -> None:
    d_n = np.linspace(0.0, 4.0, 6)[:, None, None] * np.ones((1, 1, 2))
    d_v = 2.0 * d_n + 0.5
    free = fit_motion_model(d_v, d_n)
    origin = fit_motion_model(d_v, d_n, through_origin=True)
    np.testing.assert_allclose(free.slope, 2.0)
    np.testing.assert_allclose(origin.intercept, 0.0)
    n = d_n[:, 0, 0]
    np.testing.assert_allclose(origin.slope, (n @ (2 * n + 0.5)) / (n @ n))


@pytest.mark.parametrize(
    "changes",
    [
        {"nonvascular_subspace_rank": 4},
        {"vascular_prior_neighbours": 8},
        {"model_through_origin": True},
        {"vascular_training_neighbours": 9},
        {"vascular_track_contrast_px": 4.0},
    ],
)
def test_each_option_runs_end_to_end(ph, changes) -> None:
    base = MRCConfig.robust().replace(vascular_track_contrast_px=None)
    a = Compensator.fit(ph.frames[:10], ph.reference, ph.reference_mask, base)
    b = Compensator.fit(ph.frames[:10], ph.reference, ph.reference_mask, base.replace(**changes))
    pa, pb = a.predict(ph.frames[18]), b.predict(ph.frames[18])
    assert not pb.lost and pb.mask.any()
    # Corners and training tracks are shared; the option only acts where documented.
    np.testing.assert_array_equal(a.vascular_corners, b.vascular_corners)
    np.testing.assert_array_equal(pa.nonvascular_flow, pb.nonvascular_flow)
    assert (pb.nonvascular_tracked <= pa.nonvascular_tracked).all()
