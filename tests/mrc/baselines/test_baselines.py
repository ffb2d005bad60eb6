"""Tests of mrc/baselines: each baseline recovers the motion it models and fails honestly."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from mrc.baselines import (
    BASELINES,
    CRDCompensator,
    DenseFlowCompensator,
    GPRCompensator,
    StaticRoadmap,
    WSSDCompensator,
)
from mrc.baselines.crd import find_diaphragm
from mrc.baselines.gpr import combine_gpr_predictions, fit_gpr_model
from mrc.config import MRCConfig
from mrc.engine.compensator import Compensator, Prediction
from mrc.errors import InputError, UnsupportedMethodError
from mrc.methods import METHODS
from mrc.metrics import score_frame, score_run, summarize
from mrc.run import run_sequence
from tests.conftest import line_mask, textured_image

SIZE = 256
N_FRAMES = 24
N_CONTRAST = 12


def _breathing(n: int) -> np.ndarray:
    """Breathing signal in [0, 1], 0 at the reference (frame 0); period 9 frames."""
    return 0.5 * (1.0 - np.cos(2 * np.pi * np.arange(n) / 9.0))


def _vessel() -> np.ndarray:
    return line_mask(SIZE, (60, 150), (200, 185), width=7)


def _render(tex: np.ndarray, maps: list[tuple[np.ndarray, np.ndarray]], vessel: np.ndarray,
            static: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Frames and true masks from backward maps (frame pixel -> reference pixel)."""
    pad = (tex.shape[0] - SIZE) // 2
    frames, masks = [], []
    v8 = vessel.astype(np.float32)
    for t, (mx, my) in enumerate(maps):
        mx, my = mx.astype(np.float32), my.astype(np.float32)
        img = cv2.remap(tex.astype(np.float32), mx + pad, my + pad, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REFLECT)
        vm = cv2.remap(v8, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        if t < N_CONTRAST:  # contrast agent darkens the vessels
            img -= 60.0 * vm
        if static is not None:  # an opaque static structure hides the tissue behind it
            img = np.where(np.isnan(static), img, static)
        frames.append(np.clip(img, 0, 255).astype(np.uint8))
        masks.append(vm >= 0.5)
    return np.stack(frames), np.stack(masks)


def affine_sequence(*, diaphragm: bool = False, static_band: bool = False, seed: int = 3):
    """Texture + vessel moved by affines driven by a 1-D breathing signal.

    Returns frames (T, H, W) uint8, true masks (T, H, W) bool, affines (T, 2, 3), the
    reference mask and the static-band mask.
    """
    tex = textured_image(SIZE, seed=seed).astype(np.float32)
    pad = (tex.shape[0] - SIZE) // 2
    if diaphragm:  # bright lung above a horizontal edge at reference row 60
        tex[: pad + 60] += 80.0
        tex = np.clip(tex, 0, 255)
    static = None
    band = np.zeros((SIZE, SIZE), bool)
    if static_band:  # opaque vertical bars that never move (a table-edge/ruler stand-in)
        band[215:245, 20:236] = True
        bars = (np.arange(SIZE) // 6) % 2 == 0
        static = np.where(band, np.where(bars[None, :], 60.0, 200.0), np.nan)
        static = static.astype(np.float32)
    yy, xx = np.mgrid[0:SIZE, 0:SIZE].astype(np.float64)
    affines, maps = [], []
    for b in _breathing(N_FRAMES):
        a = np.array([[1.0 + 0.01 * b, 0.02 * b, 3.0 * b], [0.01 * b, 1.0 + 0.04 * b, 10.0 * b]])
        c = np.array([SIZE / 2, SIZE / 2])
        a[:, 2] += c - a[:, :2] @ c  # about the centre
        inv = cv2.invertAffineTransform(a)
        maps.append(((inv[0, 0] * xx + inv[0, 1] * yy + inv[0, 2]).astype(np.float32),
                     (inv[1, 0] * xx + inv[1, 1] * yy + inv[1, 2]).astype(np.float32)))
        affines.append(a)
    vessel = _vessel()
    frames, masks = _render(tex, maps, vessel, static)
    return frames, masks, np.stack(affines), vessel, band


def nonrigid_sequence(seed: int = 3):
    """Vessels move 10 px with breathing, the tissue far from them about 3 px."""
    tex = textured_image(SIZE, seed=seed)
    yy, xx = np.mgrid[0:SIZE, 0:SIZE].astype(np.float32)
    bump = 0.3 + 0.7 * np.exp(-((xx - 130) ** 2 + (yy - 168) ** 2) / (2 * 45.0**2))
    maps = [(xx - 2.0 * b * bump, yy - 10.0 * b * bump) for b in _breathing(N_FRAMES)]
    vessel = _vessel()
    frames, masks = _render(tex, maps, vessel, None)
    return frames, masks, vessel


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum()) / float((a | b).sum())


def _live() -> range:
    return range(N_CONTRAST, N_FRAMES)


@pytest.fixture(scope="module")
def affine_seq():
    return affine_sequence(diaphragm=True, static_band=True)


# --- interface -------------------------------------------------------------------------


def test_registry_has_every_baseline():
    assert set(BASELINES) == {"static", "wssd", "crd", "gpr", "dense"}
    assert set(METHODS) == {"mrc", "gated", *BASELINES}
    assert METHODS["mrc"] is Compensator
    for name, cls in BASELINES.items():
        assert cls.method_name == name
        assert METHODS[name] is cls


@pytest.mark.parametrize("name", ["static", "wssd", "crd", "gpr", "dense"])
def test_every_baseline_returns_a_prediction(affine_seq, name):
    frames, masks, _, vessel, _ = affine_seq
    t = N_FRAMES - 3
    model = BASELINES[name].fit(frames[:N_CONTRAST], 0, vessel)
    pred = model.predict(frames[t])
    assert isinstance(pred, Prediction)
    assert pred.mask.shape == vessel.shape and pred.mask.dtype == bool
    assert pred.vascular_points.shape == pred.vascular_flow.shape
    assert pred.vascular_valid.shape == (len(pred.vascular_flow),)
    assert pred.nonvascular_points.shape[1] == 2 and pred.failed_points.shape[1] == 2
    tm = pred.timings
    stages = np.array([tm.track_ms, tm.predict_ms, tm.gof_ms, tm.warp_ms])
    assert np.isfinite(stages).all() and (stages >= 0.0).all()
    assert np.isfinite(tm.total_ms) and 0.0 < tm.total_ms and stages.sum() <= tm.total_ms + 1e-6
    np.testing.assert_array_equal(model.reference_mask, vessel)
    assert np.isfinite(model.learning_time_s)
    assert not pred.lost and pred.lost_reason == ""
    if name == "static":  # nothing to learn: the reference roadmap, however far it is off
        assert model.learning_time_s == 0.0
        np.testing.assert_array_equal(pred.mask, vessel)
        assert _iou(pred.mask, masks[t]) < 0.2
    else:  # a fitted model follows the breathing (the vessel moved off its reference mask)
        assert model.learning_time_s > 0.0
        assert _iou(pred.mask, masks[t]) > 0.9


@pytest.mark.parametrize("cls", list(BASELINES.values()))
def test_bad_inputs_raise(affine_seq, cls):
    frames, _, _, vessel, _ = affine_seq
    with pytest.raises(InputError, match="reference: index 40 is out of range"):
        cls.fit(frames[:N_CONTRAST], 40, vessel)
    with pytest.raises(InputError, match=r"mask: expected shape \(256, 256\)"):
        cls.fit(frames[:N_CONTRAST], 0, vessel[:100])
    model = cls.fit(frames[:N_CONTRAST], 0, vessel)
    with pytest.raises(InputError, match=r"frame: expected shape \(256, 256\)"):
        model.predict(frames[0, :64])


def test_baseline_parameter_errors(affine_seq):
    frames, _, _, vessel, _ = affine_seq
    with pytest.raises(InputError, match="static_scale_px: expected > 0"):
        WSSDCompensator.fit(frames[:N_CONTRAST], 0, vessel, static_scale_px=0.0)
    with pytest.raises(InputError, match="min_ncc: expected 0 < min_ncc < 1"):
        CRDCompensator.fit(frames[:N_CONTRAST], 0, vessel, min_ncc=1.5)
    with pytest.raises(InputError, match="variance_threshold_px2: expected > 0"):
        GPRCompensator.fit(frames[:N_CONTRAST], 0, vessel, variance_threshold_px2=0.0)
    with pytest.raises(InputError, match="n_partners: expected None or >= 1"):
        fit_gpr_model(np.zeros((5, 2, 2)), np.ones((5, 3, 2)), n_partners=0)
    with pytest.raises(InputError, match="need at least 3 contrasted frames"):
        fit_gpr_model(np.zeros((2, 2, 2)), np.ones((2, 3, 2)))


# --- static ------------------------------------------------------------------------------


def test_static_keeps_the_reference_mask_and_misses_breathing(small_phantom):
    ph = small_phantom
    live = [i for i in range(ph.n_frames) if i not in ph.contrast_frames]
    summaries = {}
    for method in ("static", "mrc"):
        run = run_sequence(ph.frames, reference=ph.reference, contrast_frames=ph.contrast_frames,
                           mask=ph.reference_mask, method=method, fov_mask=ph.fov_mask)
        summaries[method] = summarize(score_run(run.masks, ph.true_masks, live,
                                                pixel_spacing_mm=ph.pixel_spacing_mm))
        if method == "static":
            assert (run.masks == ph.reference_mask).all()
    assert summaries["static"].md_mean > 0.8  # mm
    assert summaries["static"].md_mean > 2.5 * summaries["mrc"].md_mean


# --- WSSD --------------------------------------------------------------------------------


def test_wssd_recovers_an_affine_motion_despite_a_static_band(affine_seq):
    frames, masks, affines, vessel, band = affine_seq
    model = WSSDCompensator.fit(frames[:N_CONTRAST], 0, vessel)
    tissue = (model.weights > 0) & ~band
    assert model.weights[band].mean() < 0.5 * model.weights[tissue].mean()
    for t in _live():
        fit = model.estimate(frames[t])
        np.testing.assert_allclose(fit.affine[:, :2], affines[t][:, :2], atol=0.01)
        np.testing.assert_allclose(fit.affine[:, 2], affines[t][:, 2], atol=0.5)
        assert _iou(model.predict(frames[t]).mask, masks[t]) > 0.9


def test_wssd_is_worse_than_mrc_on_non_rigid_motion():
    frames, masks, vessel = nonrigid_sequence()
    md = {}
    for cls in (WSSDCompensator, Compensator):
        model = cls.fit(frames[:N_CONTRAST], 0, vessel)
        scores = [score_frame(masks[t], model.predict(frames[t]).mask, pixel_spacing_mm=None)
                  for t in _live()]
        md[cls.method_name] = summarize(scores).md_mean
    assert md["wssd"] > 2.0 * md["mrc"]


# --- CRD ---------------------------------------------------------------------------------


def test_crd_predicts_the_affine_from_the_diaphragm(affine_seq):
    frames, masks, _, vessel, _ = affine_seq
    model = CRDCompensator.fit(frames[:N_CONTRAST], 0, vessel)
    assert abs(model.tracker.edge.y - 60) <= 3
    # The edge row moves by the affine's y at row 60: the state tracks the breathing.
    b = _breathing(N_CONTRAST)
    assert np.corrcoef(model.states, b)[0, 1] > 0.99
    for t in _live():
        pred = model.predict(frames[t])
        assert not pred.lost
        assert _iou(pred.mask, masks[t]) > 0.9


def test_crd_refuses_without_a_diaphragm(affine_seq, small_phantom):
    frames, _, _, vessel, _ = affine_seq
    with pytest.raises(UnsupportedMethodError, match="CRD needs the diaphragm in the field"):
        CRDCompensator.fit(frames[:N_CONTRAST, 100:], 0, vessel[100:])
    ph = small_phantom
    assert ph.diaphragm_visible
    edge, _ = find_diaphragm(ph.frames[ph.reference], ph.fov_mask)
    crop = slice(230, None)  # below the dome
    assert edge is not None and edge.y < crop.start - 50
    cf = list(ph.contrast_frames)
    with pytest.raises(UnsupportedMethodError, match="none found in the reference frame"):
        CRDCompensator.fit(ph.frames[cf, crop], ph.reference, ph.reference_mask[crop],
                           fov_mask=ph.fov_mask[crop])


def test_crd_refuses_a_diaphragm_that_does_not_move(affine_seq):
    frames, _, _, vessel, _ = affine_seq
    still = np.repeat(frames[:1], N_CONTRAST, axis=0)
    with pytest.raises(UnsupportedMethodError, match="CRD needs a moving diaphragm"):
        CRDCompensator.fit(still, 0, vessel)


# --- GPR ---------------------------------------------------------------------------------


def test_gpr_learns_a_nonlinear_relation_better_than_a_line():
    rng = np.random.default_rng(0)
    s = np.linspace(-2.0, 2.0, 14)
    rng.shuffle(s)
    gains = np.array([1.0, 1.5, 2.0])
    x = s[:, None, None] * gains[None, :, None] * np.ones((1, 1, 2))  # (k, 3, 2)
    y = 3.0 * np.sin(s)[:, None, None] * np.ones((1, 1, 2))  # (k, 1, 2)
    model = fit_gpr_model(y, x)
    s_test = rng.uniform(-1.9, 1.9, 25)
    err_gpr, err_lin = [], []
    slope, icpt = np.polyfit(s, 3.0 * np.sin(s), 1)
    for st in s_test:
        mean, var = model.predict_pairs(st * gains[:, None] * np.ones((1, 2)))
        flow, _ = combine_gpr_predictions(mean, var)
        err_gpr.append(abs(flow[0, 0] - 3.0 * np.sin(st)))
        err_lin.append(abs(slope * st + icpt - 3.0 * np.sin(st)))
    assert np.mean(err_gpr) < 0.1 * np.mean(err_lin)
    assert np.mean(err_gpr) < 0.05  # px


def test_gpr_combination_is_inverse_variance():
    mean = np.array([[[1.0, 0.0], [3.0, 0.0]]])  # (1, 2, 2)
    var = np.array([[[1.0, 1.0], [3.0, 1.0]]])
    flow, combined = combine_gpr_predictions(mean, var)
    np.testing.assert_allclose(flow[0, 0], (1.0 + 3.0 / 3.0) / (1.0 + 1.0 / 3.0))
    np.testing.assert_allclose(combined[0, 0], 2.0 / (1.0 + 1.0 / 3.0))  # harmonic mean


def test_gpr_deletes_predictions_far_outside_the_training_range(affine_seq):
    frames, masks, _, vessel, _ = affine_seq
    model = GPRCompensator.fit(frames[:N_CONTRAST], 0, vessel)
    inside = model.predict(frames[4])
    assert inside.vascular_valid.mean() > 0.8 and _iou(inside.mask, masks[4]) > 0.8
    far = np.full((len(model.nonvascular_corners), 2), 80.0)
    pred = model.predict_from_flow(far)
    assert not pred.vascular_valid.any()
    assert np.isnan(pred.vascular_flow).all()
    assert pred.lost and "variance below v_th" in pred.lost_reason
    assert not pred.mask.any()


# --- dense -------------------------------------------------------------------------------


@pytest.mark.parametrize("gof", [True, False])
def test_dense_recovers_a_translation(texture256, gof):
    tex = textured_image(SIZE, seed=5)
    pad = (tex.shape[0] - SIZE) // 2
    shifts = np.stack([3.0 * _breathing(N_FRAMES), -2.0 * _breathing(N_FRAMES)], axis=1)
    frames = np.stack([
        cv2.warpAffine(tex, np.float32([[1, 0, dx - pad], [0, 1, dy - pad]]), (SIZE, SIZE),
                       flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        for dx, dy in shifts
    ])
    vessel = _vessel()
    model = DenseFlowCompensator.fit(frames[:N_CONTRAST], 0, vessel, MRCConfig(gof=gof))
    for t in (14, 16, 18):
        pred = model.predict(frames[t])
        assert pred.vascular_valid.all()
        np.testing.assert_allclose(np.median(pred.vascular_flow, axis=0), shifts[t], atol=0.3)
        assert (pred.gof_rejection_rate == 0.0) if not gof else pred.gof_rejection_rate < 0.3


def test_static_roadmap_has_no_points(affine_seq):
    frames, _, _, vessel, _ = affine_seq
    pred = StaticRoadmap.fit(frames[:N_CONTRAST], 0, vessel).predict(frames[-1])
    assert pred.vascular_points.shape == (0, 2) and pred.nonvascular_points.shape == (0, 2)
    assert (pred.mask == vessel).all()


# --- the drift fixes: each baseline uses what MRC uses ------------------------------------


def test_gpr_leaves_failed_tracks_out_of_its_fit():
    k = 12
    s = np.linspace(-1.0, 1.0, k)[:, None, None] * np.ones((1, 1, 2))
    x = s * np.array([1.0, 2.0, 3.0])[None, :, None]  # (k, 3, 2)
    y = 4.0 * s * np.ones((1, 2, 1))  # (k, 2, 2)
    bad_x, bad_y = x.copy(), y.copy()
    bad_x[5, 0], bad_y[7, 1] = 90.0, -90.0  # two failed tracks with garbage flows
    tracked_n = np.ones((k, 3), bool)
    tracked_v = np.ones((k, 2), bool)
    tracked_n[5, 0] = tracked_v[7, 1] = False
    model = fit_gpr_model(bad_y, bad_x, vascular_tracked=tracked_v, nonvascular_tracked=tracked_n)
    assert 0 not in model.partners  # a failed non-vascular corner is never a partner
    np.testing.assert_array_equal(model.modelled, [True, False])
    live = 0.5 * np.array([1.0, 2.0, 3.0])[:, None] * np.ones((1, 2))
    flow, _ = combine_gpr_predictions(*model.predict_pairs(live))
    np.testing.assert_allclose(flow[0], [2.0, 2.0], atol=0.05)  # the garbage did not enter
    assert np.isnan(flow[1]).all()  # the failed vascular corner is not predicted


def test_gpr_fit_passes_the_tracking_flags(affine_seq):
    from mrc.engine.tracking import ReferenceTracker, track_contrasted

    frames, _, _, vessel, _ = affine_seq
    frames = frames[:N_CONTRAST].copy()
    frames[5, :, :50] = 128  # flat: Lucas-Kanade fails there in this frame
    model = GPRCompensator.fit(frames, 0, vessel, n_partners=None)
    _, tracked = track_contrasted(
        ReferenceTracker(frames[0]), frames, 0, model.nonvascular_corners
    )
    failed = ~tracked.all(axis=0)
    assert failed.sum() >= 5
    for row in model.model.partners:  # every corner tracked throughout, and only those
        np.testing.assert_array_equal(row, np.flatnonzero(~failed))


def test_dense_honours_locality_sigma(affine_seq):
    from mrc.engine.model import fit_motion_model

    frames, _, _, vessel, _ = affine_seq
    local = DenseFlowCompensator.fit(
        frames[:N_CONTRAST], 0, vessel, MRCConfig(locality_sigma_px=40.0)
    ).compensator
    plain = DenseFlowCompensator.fit(frames[:N_CONTRAST], 0, vessel, MRCConfig.paper()).compensator
    tr = local.training
    expected = fit_motion_model(
        tr.vascular_flows,
        tr.nonvascular_flows,
        rho_th=local.config.rho_th,
        locality_sigma_px=40.0,
        vascular_points=local.vascular_corners,
        nonvascular_points=local.nonvascular_corners,
    )
    np.testing.assert_allclose(local.model.weight, expected.weight)
    assert not np.allclose(local.model.weight, plain.model.weight)


def test_wssd_samples_the_vessel_every_warp_grid_step(affine_seq):
    from mrc.baselines._common import mask_grid_points

    frames, _, _, vessel, _ = affine_seq
    fine = WSSDCompensator.fit(frames[:N_CONTRAST], 0, vessel, MRCConfig(warp_grid_step=4))
    coarse = WSSDCompensator.fit(frames[:N_CONTRAST], 0, vessel)
    np.testing.assert_array_equal(fine.vascular_corners, mask_grid_points(vessel, 4))
    np.testing.assert_array_equal(coarse.vascular_corners, mask_grid_points(vessel, 8))
    assert len(fine.vascular_corners) > 3 * len(coarse.vascular_corners)
