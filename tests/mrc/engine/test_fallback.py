"""Tests of the fallback ("degrade, don't give up"): the floor and affine tiers.

The fallback is not in the paper. It must act only where the paper's method gives no
answer (a ModelError at learning, or a frame lost for lack of predicted vascular corners),
mark every frame it produces as low-confidence, and leave the paper's own roadmaps
bit-for-bit unchanged.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from mrc import Compensator, MRCConfig
from mrc.engine.model import fit_motion_model
from mrc.errors import ModelError
from mrc.io.runs import load_run, save_run
from mrc.metrics import score_run, summarize
from mrc.phantom import make_phantom
from mrc_viewer.record.entities import ClassId, MethodPaths
from mrc_viewer.record.logger import RecordingLogger
from mrc_viewer.record.recorder import record_run
from mrc_viewer.record.sinks import file_recording
from tests.conftest import live_frames, run_phantom

OLD_MESSAGE = r"no \(vascular, non-vascular\) corner pair has a Pearson coefficient above rho_th"


pytestmark = pytest.mark.usefixtures("rerun_strict_mode")


@pytest.fixture(scope="module")
def phantom():
    """30 frames, 12 contrasted: the best pair has rho ~0.998, so rho_th=0.9999 fails."""
    return make_phantom(seed=0, n_frames=30, n_contrast=12)


def _fit(ph, config):
    cf = list(ph.contrast_frames)
    return Compensator.fit(
        ph.frames[cf], cf.index(ph.reference), ph.reference_mask, config, fov_mask=ph.fov_mask
    )


def _md(ph, masks, lost=None):
    scores = score_run(
        masks, ph.true_masks, live_frames(ph), pixel_spacing_mm=ph.pixel_spacing_mm, lost=lost
    )
    return summarize(scores)


# --------------------------------------------------------------------------- the model


def _moderate_signals(n_nonvascular=30, seed=0):
    """Vascular flows correlated with every non-vascular corner at rho ~0.3..0.8 only."""
    rng = np.random.default_rng(seed)
    k = 16
    t = np.linspace(0, 2 * np.pi, k)
    base = np.stack([np.sin(t), 0.6 * np.sin(t + 0.4)], axis=-1)  # (k, 2)
    noise = np.linspace(0.3, 1.5, n_nonvascular)[None, :, None]
    d_n = base[:, None, :] + noise * rng.normal(size=(k, n_nonvascular, 2))
    d_v = 2.0 * base[:, None, :] + 1.0 + 0.05 * rng.normal(size=(k, 2, 2))
    return d_v, d_n


def test_strict_model_raises_the_old_error():
    d_v, d_n = _moderate_signals()
    with pytest.raises(ModelError, match=OLD_MESSAGE):
        fit_motion_model(d_v, d_n, rho_th=0.95)


def test_floor_model_when_no_pair_passes_rho_th():
    d_v, d_n = _moderate_signals()
    m = fit_motion_model(d_v, d_n, rho_th=0.95, fallback_rho_floor=0.2, fallback_max_pairs=5)
    assert m.fallback == "floor" and "rho_th=0.95" in m.note and m.floor is None
    assert np.all(m.pairs_per_vascular == 5)
    assert np.all((m.rho > 0.2) & (m.rho <= 0.95))
    # The cap keeps the best pairs of each vascular corner.
    from mrc.engine.model import pearson_matrix

    rho = pearson_matrix(d_v, d_n)
    for i in range(2):
        best = np.sort(rho[i])[-5:]
        np.testing.assert_allclose(np.sort(m.rho[m.pair_vascular == i]), best)
    # The same per-axis least squares as the paper: a pair fitted alone gives the same line.
    i, j = int(m.pair_vascular[0]), int(m.pair_nonvascular[0])
    alone = fit_motion_model(d_v[:, i : i + 1], d_n[:, j : j + 1], rho_th=-1.0)
    np.testing.assert_allclose(m.slope[0], alone.slope[0])
    np.testing.assert_allclose(m.intercept[0], alone.intercept[0])
    np.testing.assert_allclose(np.bincount(m.pair_vascular, weights=m.weight), [1.0, 1.0])


def test_floor_above_every_pair_still_raises():
    d_v, d_n = _moderate_signals()
    with pytest.raises(ModelError, match=r"fallback_rho_floor=0\.99"):
        fit_motion_model(d_v, d_n, rho_th=0.995, fallback_rho_floor=0.99)


def test_paper_model_is_unchanged_by_the_floor():
    d_v, d_n = _moderate_signals()
    strict = fit_motion_model(d_v, d_n, rho_th=0.5)
    with_floor = fit_motion_model(d_v, d_n, rho_th=0.5, fallback_rho_floor=0.2)
    assert with_floor.fallback == "" and strict.floor is None
    for name in ("pair_vascular", "pair_nonvascular", "rho", "weight", "slope", "intercept"):
        np.testing.assert_array_equal(getattr(with_floor, name), getattr(strict, name))
    floor = with_floor.floor
    assert floor is not None and floor.fallback == "floor"
    assert np.all(floor.rho > 0.2) and np.all(floor.pairs_per_vascular <= 20)


# --------------------------------------------------------------------------- the compensator


def test_no_pair_above_rho_th_gives_low_confidence_floor_roadmaps(phantom):
    cfg = MRCConfig.paper().replace(rho_th=0.9999)
    comp = _fit(phantom, cfg)
    assert comp.model_fallback == "floor" and comp.model.n_pairs > 0
    run = run_phantom(phantom, cfg)
    assert run.model_fallback == "floor" and "rho_th=0.9999" in run.model_note
    assert not run.lost.any()
    assert run.low_confidence.all() and set(run.fallback.tolist()) == {"floor"}
    pred = comp.predict(phantom.frames[-5])
    assert pred.low_confidence and pred.fallback == "floor" and not pred.lost
    assert pred.confidence_reason.startswith("fallback floor: no pair has rho > rho_th=0.9999")
    assert pred.mask.any()
    # Degraded, not useless: far better than no compensation at all.
    static = np.repeat(phantom.reference_mask[None], phantom.frames.shape[0], axis=0)
    assert _md(phantom, run.masks).md_mean < _md(phantom, static).md_mean / 2


def test_strict_switch_keeps_the_model_error(phantom):
    with pytest.raises(ModelError, match=OLD_MESSAGE):
        _fit(phantom, MRCConfig.paper().replace(rho_th=0.9999, fallback=False))


@pytest.mark.parametrize("floor", [None, 0.99995])
def test_affine_tier_when_the_floor_gives_nothing(phantom, floor):
    cfg = MRCConfig.paper().replace(rho_th=0.9999, fallback_rho_floor=floor)
    comp = _fit(phantom, cfg)
    assert comp.model_fallback == "affine" and comp.model.n_pairs == 0
    pred = comp.predict(phantom.frames[-5])
    assert pred.low_confidence and pred.fallback == "affine" and not pred.lost
    assert "affine fit" in pred.confidence_reason and pred.vascular_valid.all()
    run = run_phantom(phantom, cfg)
    assert run.low_confidence.all() and set(run.fallback.tolist()) == {"affine"}
    static = np.repeat(phantom.reference_mask[None], phantom.frames.shape[0], axis=0)
    assert _md(phantom, run.masks).md_mean < _md(phantom, static).md_mean / 2


@pytest.fixture(scope="module")
def sparse_comp(phantom):
    """A usable paper model with few pairs (rho_th=0.995) and the live flows of a frame."""
    comp = _fit(phantom, MRCConfig.paper().replace(rho_th=0.995))
    assert comp.model_fallback == "" and comp.model.floor is not None
    pred = comp.predict(phantom.frames[-5])
    assert not pred.low_confidence and not pred.lost
    nn = len(comp.nonvascular_corners)
    paired = np.isin(np.arange(nn), comp.model.pair_nonvascular)
    floor_paired = np.isin(np.arange(nn), comp.model.floor.pair_nonvascular)
    return comp, pred, paired, floor_paired


def test_frame_the_paper_model_cannot_predict_goes_to_the_floor(sparse_comp, phantom):
    comp, pred, paired, _ = sparse_comp
    tracked = pred.nonvascular_tracked & ~paired  # every paper pair loses its corner
    out = comp.predict_from_flow(pred.nonvascular_flow, tracked)
    assert out.low_confidence and out.fallback == "floor" and not out.lost
    assert out.confidence_reason.startswith(
        "fallback floor: only 0% of the modelled vascular corners could be predicted"
    )
    assert out.n_inlier_pairs > 0 and out.mask.any()
    iou = (out.mask & pred.mask).sum() / (out.mask | pred.mask).sum()
    assert iou > 0.7
    strict = dataclasses.replace(comp.config, fallback=False)
    comp_strict = _fit(phantom, strict)
    lost = comp_strict.predict_from_flow(pred.nonvascular_flow, tracked)
    assert lost.lost and not lost.mask.any() and not lost.low_confidence
    assert lost.lost_reason == (
        "only 0% of the modelled vascular corners could be predicted (minimum 30%)"
    )


def test_frame_the_floor_cannot_predict_goes_to_the_affine_tier(sparse_comp):
    comp, pred, paired, floor_paired = sparse_comp
    tracked = pred.nonvascular_tracked & ~paired & ~floor_paired
    assert tracked.mean() >= comp.config.min_tracked_nonvascular_fraction
    out = comp.predict_from_flow(pred.nonvascular_flow, tracked)
    assert out.low_confidence and out.fallback == "affine" and not out.lost
    assert "affine fit" in out.confidence_reason and out.vascular_valid.all()
    iou = (out.mask & pred.mask).sum() / (out.mask | pred.mask).sum()
    assert iou > 0.7


def test_failed_tracking_is_still_lost(sparse_comp):
    comp, pred, _, _ = sparse_comp
    out = comp.predict_from_flow(pred.nonvascular_flow, np.zeros_like(pred.nonvascular_tracked))
    assert out.lost and not out.mask.any()
    assert not out.low_confidence and out.fallback == "" and out.confidence_reason == ""
    assert "non-vascular corners were tracked" in out.lost_reason


# --------------------------------------------------------------------------- tier 3, global


@pytest.fixture(scope="module")
def robust_comp(phantom):
    """The robust preset (``fallback_global`` on) and its roadmap of a live frame."""
    comp = _fit(phantom, MRCConfig.robust())
    assert comp.config.fallback_global
    pred = comp.predict(phantom.frames[-5])
    comp.reset_live_tracking()
    assert not pred.low_confidence and not pred.lost
    return comp, pred


def _iou(a, b):
    return (a & b).sum() / (a | b).sum()


def test_frame_with_two_tracked_corners_gets_a_global_roadmap(robust_comp, phantom):
    comp, pred = robust_comp
    tracked = np.zeros_like(pred.nonvascular_tracked)
    tracked[np.flatnonzero(pred.nonvascular_tracked)[:2]] = True  # all but two fail
    out = comp.predict_from_flow(pred.nonvascular_flow, tracked)
    assert not out.lost and out.low_confidence and out.fallback == "global"
    assert out.confidence_reason.startswith(
        "fallback global: only 0% of the non-vascular corners were tracked (minimum 25%)"
    )
    assert "median flow of 2 tracked non-vascular corners" in out.confidence_reason
    assert out.vascular_valid.all() and _iou(out.mask, pred.mask) > 0.5
    # The paper preset's loss policy: the same frame is lost.
    strict = _fit(phantom, comp.config.replace(fallback_global=False))
    lost = strict.predict_from_flow(pred.nonvascular_flow, tracked)
    assert lost.lost and not lost.mask.any() and lost.fallback == ""


def test_frame_with_nothing_tracked_is_registered_by_phase_correlation(robust_comp, phantom):
    comp, pred = robust_comp
    frame = phantom.frames[-5]
    shifted = np.roll(frame, (4, -6), axis=(0, 1))  # 6 px left, 4 px down
    untracked = np.zeros_like(pred.nonvascular_tracked)
    out = comp.predict_from_flow(
        pred.nonvascular_flow, untracked, frame8=comp.window.apply(shifted)
    )
    assert not out.lost and out.fallback == "global" and out.low_confidence
    assert "phase correlation of the frame with the reference" in out.confidence_reason
    moved = np.roll(phantom.reference_mask, (4, -6), axis=(0, 1))
    true_shift = _iou(out.mask, moved)
    assert true_shift > 0.6 and true_shift > _iou(out.mask, phantom.reference_mask) + 0.2
    # Without the image there is nothing to register: lost.
    assert comp.predict_from_flow(pred.nonvascular_flow, untracked).lost


def test_mostly_blank_live_frame_is_not_lost(robust_comp, phantom):
    comp, _ = robust_comp
    frame = phantom.frames[-5]
    blanked = np.full_like(frame, int(frame.mean()))
    blanked[200:260, 200:260] = frame[200:260, 200:260]
    out = comp.predict(blanked)
    comp.reset_live_tracking()
    assert out.nonvascular_tracked.mean() < comp.config.min_tracked_nonvascular_fraction
    assert not out.lost and out.low_confidence and out.fallback == "global"


@pytest.mark.parametrize("kind", ["blank", "noise"])
def test_blank_or_noise_frame_stays_lost(robust_comp, kind):
    comp, pred = robust_comp
    shape, dtype = pred.mask.shape, np.uint8
    rng = np.random.default_rng(3)
    frame = (
        np.full(shape, 120, dtype) if kind == "blank" else rng.integers(0, 256, shape).astype(dtype)
    )
    out = comp.predict(frame)
    comp.reset_live_tracking()
    assert out.lost or out.low_confidence
    assert out.lost and not out.mask.any(), out.confidence_reason
    assert "phase correlation with the reference found no peak" in out.lost_reason


@pytest.mark.parametrize("preset", ["paper", "robust"])
def test_presets_on_a_normal_phantom_are_untouched(phantom, preset):
    cfg = MRCConfig.preset(preset)
    assert cfg.fallback
    run = run_phantom(phantom, cfg)
    assert run.n_low_confidence == 0 and run.model_fallback == ""
    assert set(run.fallback.tolist()) == {""} and not run.lost.any()
    strict = run_phantom(phantom, cfg.replace(fallback=False))
    np.testing.assert_array_equal(run.masks, strict.masks)
    np.testing.assert_array_equal(run.vascular_flows, strict.vascular_flows)


# --------------------------------------------------------------------------- run files


def test_flags_reach_the_run_file(phantom, tmp_path: Path):
    run = run_phantom(phantom, MRCConfig.paper().replace(rho_th=0.9999))
    out = save_run(tmp_path / "OUT.npz", run, pixel_spacing_mm=phantom.pixel_spacing_mm)
    with np.load(out, allow_pickle=False) as z:
        assert z["low_confidence"].dtype == bool and z["low_confidence"].shape == (30,)
        assert z["fallback"].tolist() == ["floor"] * 30
        assert str(z["model_fallback"]) == "floor"
    back, _ = load_run(out)
    np.testing.assert_array_equal(back.low_confidence, run.low_confidence)
    np.testing.assert_array_equal(back.fallback, run.fallback)
    assert back.model_fallback == "floor" and back.model_note == run.model_note
    assert back.n_low_confidence == 30


def test_old_run_files_load_without_the_flags(phantom, tmp_path: Path):
    run = run_phantom(phantom, MRCConfig.paper())
    path = save_run(tmp_path / "new.npz", run)
    with np.load(path, allow_pickle=False) as z:
        old = {
            k: z[k]
            for k in z.files
            if k not in ("low_confidence", "fallback", "model_fallback", "model_note")
        }
    np.savez_compressed(tmp_path / "old.npz", **old)
    back, _ = load_run(tmp_path / "old.npz")
    assert back.low_confidence.shape == (30,) and not back.low_confidence.any()
    assert back.fallback.tolist() == [""] * 30 and back.model_fallback == ""


# --------------------------------------------------------------------------- recordings


def _series(chunks, component: str) -> dict[int, float]:
    out: dict[int, float] = {}
    for c in chunks:
        if c.is_static or "frame" not in c.timeline_names:
            continue
        batch = c.to_record_batch()
        names = batch.schema.names
        col = next((n for n in names if n.endswith(component)), None)
        if col is None:
            continue
        for f, v in zip(
            batch.column("frame").to_pylist(), batch.column(col).to_pylist(), strict=True
        ):
            out[int(f)] = float(np.ravel(v)[0])
    return out


def _chunks(path: Path):
    reader = rr.chunk.RrdReader(path)
    by_entity: dict[str, list] = {}
    for c in reader.stream():
        by_entity.setdefault(c.entity_path, []).append(c)
    return by_entity


def test_recording_draws_low_confidence_distinctly(sparse_comp, tmp_path: Path):
    comp, pred, paired, _ = sparse_comp
    low = comp.predict_from_flow(pred.nonvascular_flow, pred.nonvascular_tracked & ~paired)
    assert low.low_confidence
    out = tmp_path / "low.rrd"
    h, w = pred.mask.shape
    with file_recording(out) as rec:
        logger = RecordingLogger(rec, methods=["mrc"], shape=(h, w))
        logger.log_setup()
        for frame, p in enumerate((pred, low, pred)):
            logger.log_frame(frame, np.zeros((h, w), np.uint8))
            logger.log_prediction("mrc", frame, p)
    by_entity = _chunks(out)
    p = MethodPaths("mrc")
    assert _series(by_entity[p.low_confidence_flag], "scalars") == {0: 0.0, 1: 1.0, 2: 0.0}
    assert _series(by_entity[p.fallback_tier], "scalars") == {0: 0.0, 1: 1.0, 2: 0.0}
    badge = by_entity[p.low_confidence]
    assert [
        f
        for c in badge
        if any(n.endswith("Boxes2D:labels") for n in c.to_record_batch().schema.names)
        for f in c.to_record_batch().column("frame").to_pylist()
    ] == [1]
    assert [
        f
        for c in badge
        if any(n.endswith("Clear:is_recursive") for n in c.to_record_batch().schema.names)
        for f in c.to_record_batch().column("frame").to_pylist()
    ] == [2]
    classes = {}
    for c in by_entity[p.roadmap]:
        batch = c.to_record_batch()
        col = next(n for n in batch.schema.names if n.endswith("SegmentationImage:buffer"))
        for f, buf in zip(
            batch.column("frame").to_pylist(), batch.column(col).to_pylist(), strict=True
        ):
            classes[f] = set(
                np.unique(
                    np.asarray(buf[0] if isinstance(buf[0], list) else buf, np.uint8)
                ).tolist()
            )
    assert classes[0] == {0, ClassId.ROADMAP} == classes[2]
    assert classes[1] == {0, ClassId.LOW_CONFIDENCE_ROADMAP}
    events = repr([c.to_record_batch().to_pylist() for c in by_entity[p.events]])
    assert "frame 1: low confidence: fallback floor: only 0% of the modelled" in events


def test_record_run_logs_the_low_confidence_series(phantom_dir: Path, tmp_path: Path):
    from mrc.io import load_sequence

    seq = load_sequence(phantom_dir)
    seq = dataclasses.replace(seq, frames=seq.frames[:20])
    out = tmp_path / "run.rrd"
    with file_recording(out) as rec:
        summary = record_run(
            seq,
            reference=seq.reference,
            contrast_frames=seq.contrast_frames,
            mask=seq.mask,
            fov_mask=seq.fov_mask,
            method="mrc",
            config=MRCConfig.paper().replace(rho_th=0.9999),
            recording=rec,
        )
    (ms,) = summary.methods
    assert ms.n_low_confidence == 20 and ms.n_lost == 0  # every frame, contrasted too
    assert "low-confidence (fallback)" in ms.line()
    by_entity = _chunks(out)
    p = MethodPaths("mrc")
    assert _series(by_entity[p.low_confidence_flag], "scalars") == dict.fromkeys(range(20), 1.0)
    assert _series(by_entity[p.fallback_tier], "scalars") == dict.fromkeys(range(20), 1.0)
    events = repr([c.to_record_batch().to_pylist() for c in by_entity[p.events]])
    assert "model fallback 'floor'" in events


# --------------------------------------------------------------------------- noise-adapted check


def test_forward_backward_threshold_grows_with_the_noise_of_the_run(phantom):
    from mrc.engine.corners import detect_corners
    from mrc.engine.fb_threshold import fb_threshold_of_run

    cf = list(phantom.contrast_frames)
    ref = cf.index(phantom.reference)
    clean = phantom.frames[cf].astype(np.float64)
    cfg = MRCConfig.robust()
    assert cfg.fb_noise_scale is not None and cfg.fb_max_error is not None
    corners = detect_corners(
        clean[ref].astype(np.uint8), phantom.reference_mask, cfg, fov_mask=phantom.fov_mask
    )
    rng = np.random.default_rng(0)
    noises, thresholds = [], []
    for sigma in (0.0, 6.0, 12.0, 24.0):
        frames8 = np.clip(clean + rng.normal(0, sigma, clean.shape), 0, 255).astype(np.uint8)
        thr, noise = fb_threshold_of_run(frames8[ref], frames8, ref, corners.nonvascular, cfg)
        noises.append(noise)
        thresholds.append(thr)
    assert np.all(np.diff(noises) > 0), noises
    # The clean phantom keeps the preset's fixed threshold; noisy runs get more, up to the cap.
    assert thresholds[0] == cfg.fb_max_error
    assert np.all(np.diff(thresholds) >= 0) and thresholds[-1] > cfg.fb_max_error, thresholds
    assert max(thresholds) <= max(cfg.fb_noise_max_px, cfg.fb_max_error)
    # The compensator's tracker uses it; the paper preset has no check to adapt.
    noisy = phantom.frames[cf].astype(np.float64) + rng.normal(0, 24.0, clean.shape)
    comp = Compensator.fit(
        np.clip(noisy, 0, 255).astype(np.uint8),
        ref,
        phantom.reference_mask,
        cfg,
        fov_mask=phantom.fov_mask,
    )
    assert comp.fb_threshold_px > cfg.fb_max_error and comp.config == cfg
    paper = fb_threshold_of_run(frames8[ref], frames8, ref, corners.nonvascular, MRCConfig.paper())
    assert paper[0] is None and np.isnan(paper[1])
