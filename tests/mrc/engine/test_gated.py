"""The cardiac-gated method (mrc.engine.gated), the automatic method choice and their plumbing.

The beating phantom is the oracle: its R waves give the exact cardiac phase and its truth
the exact vessels of every frame.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from mrc.cardiac import CardiacPhase, cycle_note
from mrc.config import MRCConfig
from mrc.engine.gated import GatedCompensator, GatingConfig, RoadmapLibrary
from mrc.engine.library import vessel_flows
from mrc.errors import InputError, UnsupportedMethodError
from mrc.methods import METHODS, resolve_method
from mrc.metrics import score_frame
from mrc.phantom import make_phantom, write_phantom
from mrc.run import RunLoop


@pytest.fixture(scope="module")
def beating():
    """A phantom beating at 72 bpm on top of its breathing (seed 1, 40 frames)."""
    return make_phantom(seed=1, heart_rate_bpm=72.0, n_frames=40)


def _run(ph, methods, phase):
    loop = RunLoop(
        ph.frames, reference=ph.reference, contrast_frames=ph.contrast_frames,
        mask=ph.reference_mask, methods=methods, config=MRCConfig.robust(),
        fov_mask=ph.fov_mask, pixel_spacing_mm=ph.pixel_spacing_mm, confidence=None,
        cardiac_phase=phase,
    )
    list(loop.fit())
    preds = {i: p for i, p in loop.predict()}
    return loop, preds


def _md(ph, result) -> float:
    live = result.live_frames
    return float(np.nanmean([
        score_frame(ph.true_masks[i], result.masks[i], pixel_spacing_mm=ph.pixel_spacing_mm).md
        for i in live
    ]))


@pytest.fixture(scope="module")
def beating_run(beating):
    return _run(beating, ["gated", "mrc", "static"], beating.cardiac_phase)


def test_registered():
    assert METHODS["gated"] is GatedCompensator
    assert GatedCompensator.uses_cardiac_phase


def test_gated_follows_the_beat_better_than_mrc(beating, beating_run):
    loop, _ = beating_run
    gated, mrc, static = (_md(beating, loop.result(m)) for m in ("gated", "mrc", "static"))
    assert gated < 0.3, gated  # mm, the target on the beating phantom
    assert gated < mrc, (gated, mrc)
    assert gated < 0.25 * static, (gated, static)
    assert not loop.result("gated").lost.any()


def test_dense_correction_moves_the_library_closer_than_mrcs_difference(beating, beating_run):
    """The default correction (DIS flow from the library frame, of the same phase, to the
    live frame) against MRC's difference and the non-vascular median shift."""
    assert GatingConfig().correction == "dis"
    loop, _ = beating_run
    dis = _md(beating, loop.result("gated"))
    per = {}
    for corr in ("mrc", "shift"):
        cf = list(beating.contrast_frames)
        g = GatedCompensator.fit(
            beating.frames[cf], cf.index(beating.reference), beating.reference_mask,
            MRCConfig.robust(), fov_mask=beating.fov_mask,
            frame_phase=beating.cardiac_phase[cf], gating=GatingConfig(correction=corr),
        )
        assert g.library.frames8 is None  # only the dense correction keeps the frames
        live = [i for i in range(len(beating.frames)) if i not in cf]
        per[corr] = float(np.mean([
            score_frame(beating.true_masks[i],
                        g.predict(beating.frames[i], phase=float(beating.cardiac_phase[i])).mask,
                        pixel_spacing_mm=beating.pixel_spacing_mm).md
            for i in live
        ]))
    assert dis < 0.95 * per["mrc"] < per["shift"], (dis, per)


def test_library_frame_is_of_the_live_phase(beating, beating_run):
    """With the phase given, every live frame gets a library frame of its phase."""
    _, preds = beating_run
    cf = list(beating.contrast_frames)
    lib_phase = beating.cardiac_phase[cf]
    window = GatingConfig().phase_window
    for i in np.flatnonzero(~np.isin(np.arange(len(beating.frames)), cf)):
        j = preds[int(i)]["gated"].library_frame
        assert 0 <= j < len(cf)
        d = abs(lib_phase[j] - beating.cardiac_phase[i]) % 1.0
        nearest = np.min(np.minimum(np.abs(lib_phase - beating.cardiac_phase[i]) % 1.0,
                                    1 - np.abs(lib_phase - beating.cardiac_phase[i]) % 1.0))
        assert min(d, 1 - d) <= max(window, nearest) + 1e-9
    assert preds[0]["mrc"].library_frame == -1


def test_candidates_are_circular_and_prefer_well_tracked_frames():
    lib = RoadmapLibrary(
        tree=np.zeros((4, 4), bool), reference=0,
        vascular_flows=np.zeros((5, 1, 2)), nonvascular_flows=np.zeros((5, 1, 2)),
        mrc_flows=np.zeros((5, 1, 2)), phase=np.array([0.0, 0.2, 0.4, 0.6, 0.97]),
        quality=np.array([1.0, 1.0, 1.0, 1.0, 0.5]),
        thumbnails=np.zeros((5, 2, 2), np.float32), keep=np.ones((2, 2), bool),
    )
    # 0.05 is near 0.0 and, across the R wave, near 0.97: the worse-tracked one is dropped.
    assert lib.candidates(0.05, 0.1).tolist() == [0]
    assert lib.candidates(0.3, 0.1).tolist() == [1, 2]
    assert lib.candidates(0.52, 0.05).tolist() == [3]  # none within: the nearest
    assert lib.candidates(None, 0.1).tolist() == [0, 1, 2, 3, 4]


@pytest.mark.parametrize("n_candidates", [1, 2, 4])
def test_match_tracks_takes_medians_over_the_shared_corners_only(n_candidates):
    rng = np.random.default_rng(n_candidates)
    k, nn = 5, 40
    nflows = rng.normal(size=(k, nn, 2))
    nflows[rng.random((k, nn)) < 0.25] = np.nan  # corners lost in some library frames
    nflows[3] += 5.0  # frame 3: the non-vascular corners lie far from the live frame's
    lib = RoadmapLibrary(
        tree=np.zeros((4, 4), bool), reference=0,
        vascular_flows=np.zeros((k, 1, 2)), nonvascular_flows=nflows,
        mrc_flows=np.zeros((k, 1, 2)), phase=np.full(k, np.nan), quality=np.ones(k),
        thumbnails=np.zeros((k, 2, 2), np.float32), keep=np.ones((2, 2), bool),
    )
    flow = np.nan_to_num(nflows[1]) + rng.normal(scale=0.01, size=(nn, 2)) + [0.5, -0.25]
    tracked = rng.random(nn) < 0.8
    cand = np.array([1, 3, 0, 2][:n_candidates])
    j, shift, n = lib.match_tracks(flow, tracked, cand, 8)
    shared = tracked & np.isfinite(nflows[1]).all(axis=1)
    assert j == 1  # the frame the live corners lie as in, up to a common shift
    assert n == int(shared.sum())
    np.testing.assert_array_equal(shift, np.median(flow[shared] - nflows[1][shared], axis=0))
    assert lib.match_tracks(flow, np.zeros(nn, bool), cand, 8) is None  # nothing shared


def test_a_frame_mrc_cannot_predict_gets_a_low_confidence_roadmap(beating):
    """A blank live frame: no corner is tracked, yet a roadmap of its phase is drawn."""
    cf = list(beating.contrast_frames)
    g = GatedCompensator.fit(
        beating.frames[cf], cf.index(beating.reference), beating.reference_mask,
        MRCConfig.robust(), fov_mask=beating.fov_mask,
        frame_phase=beating.cardiac_phase[cf],
    )
    blank = np.full_like(beating.frames[30], 128)
    with_phase = g.predict(blank, phase=float(beating.cardiac_phase[30]))
    assert not with_phase.lost and with_phase.mask.any()
    assert with_phase.low_confidence and with_phase.fallback == "phase"
    assert "cardiac phase" in with_phase.confidence_reason
    without = g.predict(blank)
    assert not without.lost and without.mask.any()
    assert without.low_confidence and without.fallback == "image"
    # A good frame is confident and drawn near the truth.
    good = g.predict(beating.frames[30], phase=float(beating.cardiac_phase[30]))
    assert not good.low_confidence and good.fallback == ""
    md = score_frame(beating.true_masks[30], good.mask,
                     pixel_spacing_mm=beating.pixel_spacing_mm).md
    assert md < 0.5


def test_a_library_frame_followed_badly_gives_way_to_mrc(beating):
    """With min_quality, a library roadmap whose tracks slipped (quality below it) is not
    drawn: the live frame gets MRC's own prediction, named as library frame -1."""
    cf = list(beating.contrast_frames)
    g = GatedCompensator.fit(
        beating.frames[cf], cf.index(beating.reference), beating.reference_mask,
        MRCConfig.robust(), fov_mask=beating.fov_mask,
        frame_phase=beating.cardiac_phase[cf], gating=GatingConfig(min_quality=0.8),
    )
    frame, phase = beating.frames[30], float(beating.cardiac_phase[30])
    kept = g.predict(frame, phase=phase)
    assert kept.library_frame >= 0
    g.reset_live_tracking()
    g.library = dataclasses.replace(g.library, quality=np.full(len(cf), 0.5))
    own = g.predict(frame, phase=phase)
    assert own.library_frame == -1 and own.fallback == "" and not own.lost
    g.reset_live_tracking()
    mrc = g.mrc.predict(frame)
    assert np.array_equal(own.mask, mrc.mask)
    assert np.isfinite(own.pair_spread_px).any()  # MRC's pairs' spread comes with it
    np.testing.assert_array_equal(own.pair_spread_px, mrc.pair_spread_px)
    # min_quality 0 (the default) keeps the library roadmap however it was followed.
    g.gating = GatingConfig()
    g.reset_live_tracking()
    assert g.predict(frame, phase=phase).library_frame >= 0


def test_where_mrcs_model_holds_mrc_draws_and_the_library_takes_what_it_loses(beating):
    cf = list(beating.contrast_frames)
    g = GatedCompensator.fit(
        beating.frames[cf], cf.index(beating.reference), beating.reference_mask,
        MRCConfig.robust(), fov_mask=beating.fov_mask,
        frame_phase=beating.cardiac_phase[cf], gating=GatingConfig(mrc_share=0.0),
    )
    assert g.follows_mrc and "own prediction follows the beat" in g.model_note
    frame, phase = beating.frames[30], float(beating.cardiac_phase[30])
    got = g.predict(frame, phase=phase)
    g.reset_live_tracking()
    want = g.mrc.predict(frame)
    assert got.library_frame == -1 and got.fallback == "" and np.array_equal(got.mask, want.mask)
    # A frame MRC cannot predict: the library's phase tier, not MRC's own fallback.
    blank = g.predict(np.full_like(frame, 128), phase=phase)
    assert not blank.lost and blank.fallback == "phase" and blank.library_frame >= 0
    # This synthetic phantom's tree is mostly unexplained by MRC's model: by default the
    # library draws it.
    assert g.mrc_share < GatingConfig().mrc_share
    g.gating = GatingConfig()
    g.reset_live_tracking()
    assert not g.follows_mrc and "library over the heart cycle" in g.choice_note
    assert g.predict(frame, phase=phase).library_frame >= 0


def test_gating_config_is_checked():
    with pytest.raises(InputError, match="phase_window"):
        GatingConfig(phase_window=0.8)
    with pytest.raises(InputError, match="mrc_share"):
        GatingConfig(mrc_share=1.5)
    with pytest.raises(InputError, match="correction"):
        GatingConfig(correction="affine")
    with pytest.raises(InputError, match="min_tracked"):
        GatingConfig(min_tracked=0)
    with pytest.raises(InputError, match="min_quality"):
        GatingConfig(min_quality=1.5)
    with pytest.raises(InputError, match="flow_margin"):
        GatingConfig(flow_margin=-1)
    with pytest.raises(InputError, match="library_flow: expected one of tracks, vessel-dis"):
        GatingConfig(library_flow="lk")


def test_vessel_flows_follow_vessels_moving_over_a_still_background():
    """Dark loops of vessel (no aperture problem) move; the textured background stays."""
    rng = np.random.default_rng(0)
    background = cv2.GaussianBlur(rng.uniform(60, 200, (256, 256)).astype(np.float32), (0, 0), 3)
    points = np.array([[70.0, 80.0], [180.0, 70.0], [90.0, 180.0], [170.0, 170.0]])
    frames = []
    for dx, dy in ((0, 0), (3, -2), (-4, 1)):
        f = background.copy()
        for x, y in points:
            cv2.circle(f, (int(x) + dx, int(y) + dy), 7, 20.0, 3)
        frames.append(np.clip(f, 0, 255).astype(np.uint8))
    flows = vessel_flows(np.stack(frames), 0, points)
    assert flows.shape == (3, 4, 2) and not flows[0].any()
    np.testing.assert_allclose(flows[1], np.broadcast_to([3, -2], (4, 2)), atol=0.6)
    np.testing.assert_allclose(flows[2], np.broadcast_to([-4, 1], (4, 2)), atol=0.6)


def test_vessel_dis_library_follows_vessels_that_beat_under_a_still_texture():
    ph = make_phantom(seed=0, heart_rate_bpm=72.0, n_frames=20, beating_tissue=False)
    cf = list(ph.contrast_frames)

    def library_error(flow):
        g = GatedCompensator.fit(
            ph.frames[cf], cf.index(ph.reference), ph.reference_mask, MRCConfig.robust(),
            fov_mask=ph.fov_mask, frame_phase=ph.cardiac_phase[cf],
            gating=GatingConfig(library_flow=flow),
        )
        v = g.vascular_corners
        xi, yi = np.rint(v[:, 0]).astype(int), np.rint(v[:, 1]).astype(int)
        return np.mean([
            np.nanmedian(np.linalg.norm(g.library.vascular_flows[j]
                                     - ph.true_displacement[f][yi, xi], axis=1))
            for j, f in enumerate(cf)
        ])

    tracks, vessels = library_error("tracks"), library_error("vessel-dis")
    assert vessels < 0.7 * tracks, (vessels, tracks)


def _gated_md(ph, gating):
    cf = list(ph.contrast_frames)
    g = GatedCompensator.fit(
        ph.frames[cf], cf.index(ph.reference), ph.reference_mask, MRCConfig.robust(),
        fov_mask=ph.fov_mask, frame_phase=ph.cardiac_phase[cf], gating=gating,
    )
    live = [i for i in range(len(ph.frames)) if i not in cf]
    preds = [g.predict(ph.frames[i], phase=float(ph.cardiac_phase[i])) for i in live]
    md = float(np.mean([
        score_frame(ph.true_masks[i], p.mask, pixel_spacing_mm=ph.pixel_spacing_mm).md
        for i, p in zip(live, preds, strict=True)
    ]))
    return g, md


def test_the_dense_correction_in_the_tree_box_moves_the_roadmap_as_the_whole_frame(beating):
    """The default flow_margin computes the dense flow in the box around the tree only
    (the library keeps its frames cropped) and measures the same breathing as the whole
    frame's flow; reading the cropped flow at uncropped positions would be far off."""
    assert GatingConfig().flow_margin == 48
    boxed, md_boxed = _gated_md(beating, GatingConfig(flow_scale=1))
    whole, md_whole = _gated_md(beating, GatingConfig(flow_margin=None, flow_scale=1))
    h, w = beating.frames.shape[1:]
    x0, y0, x1, y1 = boxed.library.flow_box
    assert boxed.library.frames8.shape[1:] == (y1 - y0, x1 - x0)
    assert (x1 - x0) * (y1 - y0) < 0.6 * h * w  # the phantom's tree is compact
    ys, xs = np.nonzero(beating.reference_mask)  # the tree and its margin are inside
    assert x0 <= max(0, xs.min() - 48) and x1 >= min(w, xs.max() + 49)
    assert y0 <= max(0, ys.min() - 48) and y1 >= min(h, ys.max() + 49)
    assert whole.library.flow_box == (0, 0, w, h)
    assert whole.library.frames8.shape[1:] == (h, w)
    assert md_boxed < 0.3 and md_boxed <= 1.05 * md_whole + 0.005, (md_boxed, md_whole)
    _, md_shift = _gated_md(beating, GatingConfig(correction="shift"))
    assert md_boxed < md_shift, (md_boxed, md_shift)


def test_the_dense_flow_on_shrunk_frames_measures_the_full_resolution_motion(beating):
    """The default flow_scale computes the flow on frames shrunk by 2 (the library keeps
    them shrunk) and reads it, doubled, where each corner lies: the same breathing as at
    full resolution. An unscaled flow, or one read at unshrunk positions, is far off."""
    assert GatingConfig().flow_scale == 2
    half, md_half = _gated_md(beating, GatingConfig())
    fine, md_fine = _gated_md(beating, GatingConfig(flow_scale=1))
    assert half.library.flow_box == fine.library.flow_box
    h, w = fine.library.frames8.shape[1:]
    assert half.library.frames8.shape[1:] == (h // 2, w // 2)
    assert md_half < 0.3 and md_half <= 1.05 * md_fine + 0.005, (md_half, md_fine)
    with pytest.raises(InputError, match="flow_scale"):
        GatingConfig(flow_scale=3)


def test_frame_phase_shape_is_checked(beating):
    cf = list(beating.contrast_frames)
    with pytest.raises(InputError, match="frame_phase"):
        GatedCompensator.fit(beating.frames[cf], 0, beating.reference_mask,
                             frame_phase=np.zeros(3))
    with pytest.raises(InputError, match="cardiac_phase"):
        RunLoop(beating.frames, reference=beating.reference,
                contrast_frames=beating.contrast_frames, mask=beating.reference_mask,
                methods=["gated"], cardiac_phase=np.zeros(3))


def _heart(has: bool) -> CardiacPhase:
    if has:
        return CardiacPhase(np.arange(30) / 10 % 1, (0.0, 10.0, 20.0), 10.0, "dicom-r-wave",
                            "cardiac phase from (0028,6040) R Wave Pointer")
    return CardiacPhase(np.full(30, np.nan), (), np.nan, "none", "no heartbeat found")


def test_auto_picks_gated_with_a_heartbeat_and_mrc_without():
    method, why = resolve_method("auto", _heart(True))
    assert method == "gated" and "R Wave Pointer" in why
    method, why = resolve_method("auto", _heart(False))
    assert method == "mrc" and "no heartbeat" in why
    assert resolve_method("auto", None)[0] == "mrc"
    estimated = dataclasses.replace(_heart(True), source="image",
                                    note="cardiac phase estimated from the images")
    method, why = resolve_method("auto", estimated)
    assert method == "gated" and "estimated from the images" in why
    unknown = dataclasses.replace(_heart(True), source="elsewhere", note="from elsewhere")
    method, why = resolve_method("auto", unknown)
    assert method == "mrc" and "--method gated uses it anyway" in why
    assert resolve_method("static", _heart(True))[0] == "static"
    with pytest.raises(UnsupportedMethodError, match="'auto' or one of"):
        resolve_method("nope")


def test_cycle_note_warns_when_learning_misses_part_of_the_cycle():
    heart = _heart(True)
    assert cycle_note(heart, range(0, 10)) == ""
    assert "cover" in cycle_note(heart, range(0, 5))
    assert cycle_note(_heart(False), range(0, 5)) == ""


@pytest.mark.slow
def test_cli_prints_the_automatic_choice(tmp_path, beating, capsys):
    from mrc.cli import main

    beat = write_phantom(beating, tmp_path / "beating")
    assert main(["compensate", str(beat), "--out", str(tmp_path / "b.npz")]) == 0
    out = capsys.readouterr().out
    assert "method auto: gated (the run beats with the heart" in out
    assert "cardiac phase from the phantom's meta.json" in out
    assert "gated on " in out
    still = write_phantom(make_phantom(seed=2, n_frames=20, n_contrast=8), tmp_path / "still")
    assert main(["compensate", str(still), "--out", str(tmp_path / "s.npz")]) == 0
    out = capsys.readouterr().out
    assert "method auto: mrc (no heartbeat" in out
    # An explicit method is used as asked and reads no cardiac phase.
    assert main(["compensate", str(beat), "--method", "mrc", "--out",
                 str(tmp_path / "m.npz")]) == 0
    out = capsys.readouterr().out
    assert "method mrc (as asked)" in out and "cardiac phase" not in out
    assert "own prediction follows the beat" not in out


def test_cli_says_when_mrc_follows_the_beat(tmp_path, capsys):
    """The real hepatic tree beating on real backgrounds: MRC's model predicts most of the
    tree, so the gated method draws MRC's own prediction, and says so."""
    from mrc.cli import main

    ph = make_phantom(seed=1, heart_rate_bpm=72.0, n_frames=40, realistic=True)
    beat = write_phantom(ph, tmp_path / "liver")
    assert main(["compensate", str(beat), "--out", str(tmp_path / "g.npz")]) == 0
    out = capsys.readouterr().out
    assert "method auto: gated" in out
    assert "gated: MRC's model predicts 9" in out and "own prediction follows the beat" in out


@pytest.mark.slow
def test_recording_has_the_phase_timeline_and_library_frames(tmp_path, beating):
    rr = pytest.importorskip("rerun")
    from mrc_viewer.cli import main

    beat = write_phantom(beating, tmp_path / "beating")
    out = tmp_path / "rec.rrd"
    assert main(["run", str(beat), "--save", str(out)]) == 0
    rows: dict[str, int] = {}
    texts = []
    for chunk in rr.chunk.RrdReader(out).stream():
        if not chunk.is_static:
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
        if chunk.entity_path.endswith("/events"):
            texts.append(repr(chunk.to_record_batch().to_pylist()))
    # Which of the library and MRC draws, and why, is in the method's events.
    assert any("the library over the heart cycle draws the live frames" in t for t in texts)
    assert rows.get("/sequence/cardiac_phase") == len(beating.frames)
    assert rows.get("/methods/gated/tracking/library_frame") == len(beating.frames)
