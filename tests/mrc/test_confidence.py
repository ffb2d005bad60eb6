"""Tests of mrc.confidence: the per-frame expected error, the alarm and the refresh advice."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mrc.confidence import (
    SIGNALS,
    Calibration,
    ConfidenceAssessor,
    ConfidencePolicy,
    calibration_key,
    global_shift,
    load_calibration,
    refresh_advice,
)
from mrc.config import MRCConfig
from mrc.errors import InputError
from mrc.phantom import make_phantom
from mrc.phantom.stress import STRESS_KINDS, bulk_shift, noise_burst, stress
from mrc.run import RunLoop, fit_method


@pytest.fixture(scope="module")
def case():
    ph = make_phantom(seed=3, n_frames=34, n_contrast=14)
    comp = fit_method(
        "mrc",
        ph.frames,
        reference=ph.reference,
        contrast_frames=ph.contrast_frames,
        mask=ph.reference_mask,
        config=MRCConfig.robust(),
        fov_mask=ph.fov_mask,
    )
    live = [i for i in range(ph.frames.shape[0]) if i not in ph.contrast_frames]
    return ph, comp, live


def _expected(comp, frames, idx) -> np.ndarray:
    assessor = ConfidenceAssessor(comp, "mrc")
    return np.array([assessor.assess(comp.predict(frames[i])).expected_error_px for i in idx])


def test_shipped_calibration_is_valid_and_scored_on_held_out_sequences():
    cals = load_calibration()
    tiers = {"mrc/robust/fallback", "gated/fallback"}  # the frames of their fallback tiers
    assert (
        set(cals)
        == {"mrc/paper", "mrc/robust", "static", "wssd", "crd", "gpr", "dense", "gated"} | tiers
    )
    for key in tiers:
        assert "--tracks-lost" in cals[key].source and cals[key].heldout["frames"] >= 50
    for key, cal in cals.items():
        if key in tiers:
            continue
        assert set(cal.coefficients) == set(SIGNALS)
        assert cal.intercept_px >= 0 and (cal.vector() >= 0).all()
        assert cal.heldout["frames"] > 300 and "held-out" in cal.source
        # The report reads the training seeds here; the gated method's are beating phantoms.
        seeds = "--train-seeds 0-3" if key == "gated" else "--train-seeds 0-5"
        assert seeds in cal.source
    assert "--heart-rate-bpm 70" in cals["gated"].source
    # The targets, robust preset, on the held-out sequences with failure cases.
    held = cals["mrc/robust"].heldout
    assert held["auroc_md_gt_0.5mm"] >= 0.9 and held["spearman"] >= 0.7
    assert held["flagged_share_md_gt_1mm"] >= 0.9
    assert held["flagged_share_md_lt_0.3mm"] <= 0.05


def test_calibration_key_follows_the_preset():
    assert calibration_key("mrc", MRCConfig.paper()) == "mrc/paper"
    assert calibration_key("mrc", MRCConfig.robust()) == "mrc/robust"
    assert calibration_key("mrc", MRCConfig.paper().replace(fb_max_error=2.0)) == "mrc/robust"
    assert calibration_key("gpr", MRCConfig.robust()) == "gpr"


@pytest.mark.parametrize("kind", STRESS_KINDS)
def test_expected_error_rises_on_each_injected_failure(case, kind):
    ph, comp, live = case
    frames, _masks, stressed = stress(kind, ph.frames, ph.true_masks, ph.true_displacement, live)
    idx = np.flatnonzero(stressed)
    clean = _expected(comp, ph.frames, idx)
    hit = _expected(comp, frames, idx)
    assert np.isfinite(clean).all() and np.isfinite(hit).all()
    assert np.median(hit) > 1.3 * np.median(clean), (kind, np.median(clean), np.median(hit))


def test_clean_frames_stay_below_the_alarm(case):
    ph, comp, live = case
    err_mm = _expected(comp, ph.frames, live) * ph.pixel_spacing_mm
    assert np.mean(err_mm > ConfidencePolicy().threshold_mm) <= 0.05, err_mm


def test_signals_are_deterministic(case):
    ph, comp, live = case
    a = ConfidenceAssessor(comp, "mrc")
    comp.reset_live_tracking()  # the same frame from the same state (warm start)
    s1 = a.signals(comp.predict(ph.frames[live[-1]]))
    comp.reset_live_tracking()
    s2 = a.signals(comp.predict(ph.frames[live[-1]]))
    assert s1 == s2 and set(s1) == set(SIGNALS)


def test_extrapolation_signal_sees_a_bulk_shift(case):
    ph, comp, live = case
    a = ConfidenceAssessor(comp, "mrc")
    frames, _ = bulk_shift(ph.frames, ph.true_masks, [live[0]], (0.0, 12.0))
    before = a.signals(comp.predict(ph.frames[live[0]]))["extrapolation_px"]
    after = a.signals(comp.predict(frames[live[0]]))["extrapolation_px"]
    assert after > before + 5.0, (before, after)


def test_noise_burst_changes_only_the_named_frames():
    frames = np.full((4, 8, 8), 100, np.uint8)
    out = noise_burst(frames, [2], 30.0, seed=1)
    assert (out[[0, 1, 3]] == 100).all() and (out[2] != 100).any()
    assert (frames == 100).all()  # input untouched


def test_run_loop_flags_frames_over_the_threshold_with_a_reason(case):
    ph, _comp, live = case
    frames, _m, stressed = stress("shift", ph.frames, ph.true_masks, ph.true_displacement, live)
    loop = RunLoop(
        frames,
        reference=ph.reference,
        contrast_frames=ph.contrast_frames,
        mask=ph.reference_mask,
        config=MRCConfig.robust(),
        fov_mask=ph.fov_mask,
        pixel_spacing_mm=ph.pixel_spacing_mm,
        confidence=ConfidencePolicy(threshold_mm=0.05, refresh_after_frames=3),
    )
    list(loop.fit())
    verdicts = []
    for _i, _preds in loop.predict():
        verdicts.append(loop.verdict("mrc"))
    run = loop.result("mrc")
    assert run.expected_error_px.shape == (frames.shape[0],)
    finite = np.isfinite(run.expected_error_px)
    assert finite[~run.lost].all()
    # A 0.05 mm threshold flags (almost) everything, each with a reason naming the unit.
    assert run.low_confidence[finite].mean() > 0.9
    flagged = np.flatnonzero(run.low_confidence & finite)
    assert all("expected error" in r and " mm" in r for r in run.confidence_reason[flagged])
    assert verdicts[flagged[0]].low and verdicts[flagged[0]].signal in SIGNALS
    assert "refreshed" in run.refresh_advice(3)
    calm = np.zeros_like(stressed)
    calm[live] = True
    calm &= ~stressed
    assert np.median(run.expected_error_px[stressed]) > np.median(run.expected_error_px[calm])


def _fitted_loop(ph, frames=None, **options) -> RunLoop:
    """A RunLoop on the phantom's ``frames`` (default: all of them), fitted."""
    loop = RunLoop(
        ph.frames if frames is None else frames,
        reference=ph.reference,
        contrast_frames=ph.contrast_frames,
        mask=ph.reference_mask,
        **options,
    )
    list(loop.fit())
    return loop


def test_run_loop_without_confidence_keeps_nan_and_fallback_flags_only(case):
    ph, _comp, _live = case
    loop = _fitted_loop(ph, ph.frames[:20], confidence=None)
    list(loop.predict())
    run = loop.result("mrc")
    assert np.isnan(run.expected_error_px).all()
    assert run.refresh_advice() == ""


def test_a_method_without_calibration_gets_nan(case):
    ph, comp, _live = case
    conf = ConfidenceAssessor(comp, "mrc", calibrations={}).assess(comp.predict(ph.frames[-1]))
    assert np.isnan(conf.expected_error_px) and conf.reason == ""
    assert all(np.isnan(v) for v in conf.signals.values())


def test_global_shift_recovers_a_known_translation_and_is_zero_without_motion(case):
    ph, _comp, _live = case
    ref = ph.frames[ph.reference]
    assert global_shift(ref, ref) < 0.1
    moved = np.roll(ref, (12, -5), axis=(0, 1))  # 5 px left, 12 px down: 13 px
    assert global_shift(ref, moved) == pytest.approx(13.0, abs=1.0)
    with pytest.raises(InputError, match="global_shift"):
        global_shift(ref, ref[:-1])


def _fit(name, frames, ph):
    return fit_method(
        name,
        frames,
        reference=ph.reference,
        contrast_frames=ph.contrast_frames,
        mask=ph.reference_mask,
        fov_mask=ph.fov_mask,
        config=MRCConfig.paper(),
    )


@pytest.mark.parametrize("name", ["static", "wssd", "crd", "gpr", "dense"])
def test_every_baseline_gets_an_expected_error_that_sees_a_bulk_shift(case, name):
    ph, _comp, live = case
    moved = live[len(live) // 2 :]
    frames, _masks = bulk_shift(ph.frames, ph.true_masks, moved, shift_px=(10.0, 24.0))
    method = _fit(name, frames, ph)
    assessor = ConfidenceAssessor(method, name, reference_frame=frames[ph.reference])
    confs, errs, lost = [], [], []
    for i in live:
        pred = method.predict(frames[i])
        mask, flow = pred.mask.copy(), pred.vascular_flow.copy()
        conf = assessor.assess(pred, frames[i])
        # read-only: the assessment leaves the prediction as it was
        np.testing.assert_array_equal(pred.mask, mask)
        np.testing.assert_array_equal(pred.vascular_flow, flow)
        confs.append(conf)
        errs.append(conf.expected_error_px)
        lost.append(pred.lost)
    err = np.array(errs)
    ok = np.isfinite(err)
    assert ok.sum() >= 3 and (err[ok] > 0).all()
    np.testing.assert_array_equal(ok, ~np.array(lost))  # an expected error unless lost
    hit = np.isin(live, moved)
    if (ok & hit).any():
        assert np.median(err[ok & hit]) > np.median(err[ok & ~hit])
    assert {c.reason for c in confs} <= set(SIGNALS) | {""}


def test_static_roadmap_without_its_frames_has_no_estimate(case):
    ph, _comp, live = case
    static = _fit("static", ph.frames, ph)
    conf = ConfidenceAssessor(static, "static").assess(static.predict(ph.frames[live[0]]))
    assert np.isnan(conf.expected_error_px) and conf.reason == ""
    assert np.isnan(conf.signals["motion_px"])


def test_run_loop_gives_every_method_an_expected_error(case):
    ph, _comp, _live = case
    loop = _fitted_loop(
        ph,
        ph.frames[:20],
        methods=["mrc", "static", "wssd"],
        config=MRCConfig.paper(),
        pixel_spacing_mm=ph.pixel_spacing_mm,
    )
    list(loop.predict())
    for name in ("mrc", "static", "wssd"):
        run = loop.result(name)
        live = run.live_frames
        assert np.isfinite(run.expected_error_px[live]).all(), name


def test_refresh_advice_counts_live_frames_only():
    # Contrasted frames between two low live frames do not break the run.
    assert refresh_advice([1, 1, 0, 1], [1, 1, 0, 1], 3) == (0, 3)
    assert refresh_advice([1, 1, 1], [0, 0, 0], 1) is None
    with pytest.raises(InputError, match="run_length"):
        refresh_advice([1], [1], 0)


def test_bad_calibrations_and_policies_name_the_field(tmp_path):
    with pytest.raises(InputError, match="unknown signal"):
        Calibration("mrc", 0.1, {"nope": 1.0})
    with pytest.raises(InputError, match=">= 0"):
        Calibration("mrc", 0.1, {"spread_px": -1.0})
    bad = tmp_path / "c.json"
    bad.write_text(json.dumps({"calibrations": [{"method": "mrc"}]}))
    with pytest.raises(InputError, match="intercept_px"):
        load_calibration(str(bad))
    bad.write_text("not json")
    with pytest.raises(InputError, match=r"c\.json"):
        load_calibration(str(bad))
    with pytest.raises(InputError, match="threshold_mm"):
        ConfidencePolicy(threshold_mm=0)
    with pytest.raises(InputError, match="refresh_after_frames"):
        ConfidencePolicy(refresh_after_frames=0)


def test_run_loop_predicts_only_the_frames_asked_for(case):
    ph, _comp, live = case
    loop = _fitted_loop(ph, pixel_spacing_mm=ph.pixel_spacing_mm)
    assert [i for i, _ in loop.predict([live[2], live[0]])] == [live[2], live[0]]
    run = loop.result("mrc")
    done = np.zeros(ph.frames.shape[0], bool)
    done[[live[0], live[2]]] = True
    assert run.masks[done].any(axis=(1, 2)).all() and not run.masks[~done].any()
    assert np.isfinite(run.expected_error_px[done]).all()
    assert np.isnan(run.expected_error_px[~done]).all()
    with pytest.raises(InputError, match="frames"):
        next(loop.predict([ph.frames.shape[0]]))


def test_signals_beyond_the_calibrated_range_are_named_and_flagged(case):
    ph, comp, live = case
    pred = comp.predict(ph.frames[live[0]])
    base = load_calibration()["mrc/robust"]
    sig = ConfidenceAssessor(comp, "mrc", {"mrc/robust": base}).signals(pred)
    low = {s: 0.5 * v for s, v in sig.items() if np.isfinite(v) and v > 0}
    narrow = Calibration("mrc/robust", base.intercept_px, base.coefficients, signal_max=low)
    conf = ConfidenceAssessor(comp, "mrc", {"mrc/robust": narrow}).assess(pred)
    assert set(conf.beyond) == set(low) and conf.beyond
    assert Calibration.from_dict(narrow.to_dict()).signal_max == pytest.approx(low)
    from mrc.run import judge

    verdict = judge(
        ConfidenceAssessor(comp, "mrc", {"mrc/robust": narrow}),
        pred,
        ConfidencePolicy(threshold_px=1e6),
        None,
    )
    assert verdict.low and "uncalibrated, beyond the phantoms" in verdict.reason
    assert verdict.signal == conf.beyond[0]
    quiet = judge(
        ConfidenceAssessor(comp, "mrc", {"mrc/robust": narrow}),
        pred,
        ConfidencePolicy(threshold_px=1e6, flag_beyond_range=False),
        None,
    )
    assert not quiet.low and quiet.reason == ""


def test_tissue_gap_and_outlier_tracks_rise_under_a_bulk_shift_and_noise(case):
    ph, _comp, live = case
    paper = _fit("mrc", ph.frames, ph)
    moved = live[len(live) // 2 :]
    shifted, _ = bulk_shift(ph.frames, ph.true_masks, moved, shift_px=(10.0, 24.0))
    noisy = noise_burst(ph.frames, moved, 120.0, seed=0)
    assessor = ConfidenceAssessor(paper, "mrc", calibrations={})

    def median(frames, name):
        return np.median([assessor.signals(paper.predict(frames[i]))[name] for i in moved])

    assert median(shifted, "tissue_gap_px") > median(ph.frames, "tissue_gap_px") + 1.0
    assert median(noisy, "outlier_track_share") > median(ph.frames, "outlier_track_share")


def test_run_loop_starts_a_warm_started_method_cold_after_a_jump(case, monkeypatch):
    """With lk_live_warm_start, frames that do not follow the last one start cold."""
    ph, _comp, _live = case
    loop = _fitted_loop(
        ph, config=MRCConfig.robust().replace(lk_live_warm_start=True), confidence=None
    )
    comp = loop.fitted["mrc"]
    resets: list[int] = []
    predict = comp.predict

    def logged(frame):
        resets.append(comp._live_previous is None)
        return predict(frame)

    monkeypatch.setattr(comp, "predict", logged)
    list(loop.predict([20, 21, 22, 30, 31]))
    # Cold: the first frame of the call and the jump to 30; warm: 21, 22 and 31.
    assert resets == [True, False, False, True, False]
    list(loop.predict([31]))  # a new call starts cold too
    assert resets[-1] is True


@pytest.fixture(scope="module")
def noisy_frame_loop_inputs(tmp_path_factory):
    """One noise-burst frame (20) in a clean run, and a calibration that sees only it: the
    expected error is 10 px per share of lost tracks (about 9.5 px on frame 20, under 1 px
    elsewhere; the alarm's threshold without spacing is 3 px)."""
    ph = make_phantom(seed=3, n_frames=34, n_contrast=14)
    frames = noise_burst(ph.frames, [20], 150.0, seed=0)
    path = tmp_path_factory.mktemp("cal") / "confidence.json"
    cal = Calibration("mrc/robust", 0.0, {"untracked_share": 10.0})
    path.write_text(json.dumps({"calibrations": [cal.to_dict()]}))
    return ph, frames, str(path)


def _alarm_run(inputs, **policy):
    ph, frames, path = inputs
    loop = _fitted_loop(
        ph,
        frames,
        config=MRCConfig.robust(),
        confidence=ConfidencePolicy(calibration_path=path, **policy),
    )
    list(loop.predict())
    return loop.result("mrc")


def test_the_alarm_is_sticky_for_hold_frames_and_says_so(noisy_frame_loop_inputs):
    alone = _alarm_run(noisy_frame_loop_inputs, hold_frames=0)
    live = alone.live_frames
    assert np.flatnonzero(alone.low_confidence[live]).tolist() == [20 - 14]  # frame 20 only
    held = _alarm_run(noisy_frame_loop_inputs, hold_frames=3, release_fraction=0.0)
    assert np.flatnonzero(held.low_confidence).tolist() == [20, 21, 22, 23]
    assert held.confidence_reason[21] == (
        "held: low-confidence at frame 20, 1 frame ago (the alarm holds 3 frames)"
    )
    assert held.confidence_reason[23].startswith("held: low-confidence at frame 20, 3 frames")
    assert held.confidence_hold_frames == 3
    # The frames after the burst are clearly good (under half of X): they release it.
    released = _alarm_run(noisy_frame_loop_inputs, hold_frames=3, release_fraction=0.5)
    assert np.flatnonzero(released.low_confidence).tolist() == [20]


def test_the_run_loop_scales_the_fitted_error_by_the_conformal_quantile(case):
    from mrc.run import judge

    ph, comp, live = case
    assessor = ConfidenceAssessor(comp, "mrc")
    scale = assessor.calibration.conformal
    assert scale is not None
    pred = comp.predict(ph.frames[live[-1]])
    raw = assessor.assess(pred).expected_error_px
    for p in (0.1, 0.2, 0.4):
        verdict = judge(assessor, pred, ConfidencePolicy(probability=p), ph.pixel_spacing_mm)
        assert verdict.expected_error_px == pytest.approx(raw * scale.quantile(1 - p))
        x_px = 1.0 / ph.pixel_spacing_mm
        assert verdict.probability == pytest.approx(scale.probability_above(raw, x_px))
    # A lower p asks for more certainty that the error is small: a larger expected error.
    low_p = judge(assessor, pred, ConfidencePolicy(probability=0.05), ph.pixel_spacing_mm)
    high_p = judge(assessor, pred, ConfidencePolicy(probability=0.5), ph.pixel_spacing_mm)
    assert low_p.expected_error_px > high_p.expected_error_px


def test_gated_has_an_expected_error_and_a_probability():
    ph = make_phantom(seed=1, n_frames=26, n_contrast=12, heart_rate_bpm=70.0)
    loop = RunLoop(
        ph.frames,
        reference=ph.reference,
        contrast_frames=ph.contrast_frames,
        mask=ph.reference_mask,
        methods=["gated"],
        fov_mask=ph.fov_mask,
        pixel_spacing_mm=ph.pixel_spacing_mm,
        cardiac_phase=ph.cardiac_phase,
    )
    list(loop.fit())
    assert loop._assessors["gated"].key == "gated"
    list(loop.predict())
    res = loop.result("gated")
    live = res.live_frames
    assert np.isfinite(res.expected_error_px[live]).all()
    assert (res.expected_error_px[live] > 0).all()
    assert np.isfinite(res.error_probability[live]).all()
    # Its own signals: MRC's tracks and how far the library roadmap was moved.
    conf = loop._assessors["gated"].assess(
        loop.fitted["gated"].predict(ph.frames[live[-1]], phase=float(ph.cardiac_phase[live[-1]]))
    )
    assert np.isfinite(conf.signals["tissue_gap_px"])
    assert np.isfinite(conf.signals["library_correction_px"])
    assert conf.calibration == "gated"  # a library roadmap: the gated calibration's


def test_a_gated_frame_that_mrc_drew_is_judged_as_mrcs_roadmap():
    import dataclasses

    from mrc.alarm import LEVELS, ConformalScale
    from mrc.run import judge

    ph = make_phantom(seed=0, n_frames=24, n_contrast=10)
    gated = fit_method(
        "gated",
        ph.frames,
        reference=ph.reference,
        contrast_frames=ph.contrast_frames,
        mask=ph.reference_mask,
        fov_mask=ph.fov_mask,
    )
    assert gated.follows_mrc  # MRC's model predicts most of the tree: MRC draws the frames
    cals = load_calibration()
    # Scales that tell the calibrations apart: the gated one's x1, MRC's x3.
    cals = {
        **cals,
        "gated": dataclasses.replace(
            cals["gated"], conformal=ConformalScale((1.0,) * len(LEVELS), 9)
        ),
        "mrc/robust": dataclasses.replace(
            cals["mrc/robust"], conformal=ConformalScale((3.0,) * len(LEVELS), 9)
        ),
    }
    assessor = ConfidenceAssessor(gated, "gated", cals, reference_frame=ph.frames[ph.reference])
    own = ConfidenceAssessor(gated.mrc, "mrc", cals)
    frame = ph.frames[20]
    pred = gated.predict(frame)
    assert pred.library_frame == -1 and not pred.fallback
    assert assessor.drawn_by_mrc(pred) and assessor.assessor_of(pred) is assessor.mrc_assessor
    conf = assessor.assess(pred, frame)
    mrc_conf = own.assess(pred, frame)
    assert conf.calibration == "mrc/robust"
    assert conf.expected_error_px == pytest.approx(mrc_conf.expected_error_px)
    # The gated calibration on the same signals gives another error: MRC's is the one used.
    gated_cal = cals["gated"]
    x = np.nan_to_num([conf.signals[k] for k in SIGNALS], nan=0.0)
    assert gated_cal.intercept_px + gated_cal.vector() @ x != pytest.approx(conf.expected_error_px)
    verdict = judge(assessor, pred, ConfidencePolicy(), ph.pixel_spacing_mm, frame)
    assert verdict.expected_error_px == pytest.approx(3.0 * mrc_conf.expected_error_px)
    # A library roadmap (library_frame >= 0) keeps the gated calibration and its scale.
    library = dataclasses.replace(pred, library_frame=0)
    assert not assessor.drawn_by_mrc(library)
    assert assessor.assess(library, frame).calibration == "gated"
    raw = assessor.assess(library, frame).expected_error_px
    assert judge(
        assessor, library, ConfidencePolicy(), ph.pixel_spacing_mm, frame
    ).expected_error_px == pytest.approx(raw)
    # A fallback tier's frame keeps the gated method's fallback calibration.
    tier = dataclasses.replace(pred, fallback="image", low_confidence=True)
    assert assessor.assess(tier, frame).calibration == "gated/fallback"
    # Without MRC's calibration the gated one judges every frame.
    alone = ConfidenceAssessor(gated, "gated", {"gated": cals["gated"]})
    assert alone.mrc_assessor is None and alone.assess(pred, frame).calibration == "gated"
    # MRC itself has no library: nothing to delegate.
    assert own.mrc_assessor is None and not own.drawn_by_mrc(pred)


def test_reinjection_advice_names_a_bulk_shift_and_when_it_began():
    ph = make_phantom(seed=20, n_frames=34, n_contrast=14, realistic=True)
    live = [i for i in range(ph.frames.shape[0]) if i not in ph.contrast_frames]
    start = live[len(live) // 2]
    frames, _ = bulk_shift(ph.frames, ph.true_masks, live[len(live) // 2 :], (-20.0, 26.0))
    loop = _fitted_loop(
        ph,
        frames,
        config=MRCConfig.paper(),
        fov_mask=ph.fov_mask,
        pixel_spacing_mm=ph.pixel_spacing_mm,
    )
    list(loop.predict())
    res = loop.result("mrc")
    advice = res.reinjection(5)
    assert advice.cause == "bulk_shift"
    assert advice.onset == start and advice.first >= start
    assert advice.frames_ago == advice.frame - start >= 4
    assert "bulk shift" in res.refresh_advice(5)
    assert f"began {advice.frames_ago} frames ago (frame {start})" in res.refresh_advice(5)
    # Before the shift no frame names it.
    assert not any("bulk_shift" in c for c in res.alarm_causes[live[0] : start])


def test_a_fallback_frame_takes_the_fallback_tiers_scale(case):
    import dataclasses

    from mrc.alarm import LEVELS, ConformalScale
    from mrc.run import judge

    ph, comp, live = case
    assessor = ConfidenceAssessor(comp, "mrc")
    assessor.calibration = dataclasses.replace(
        assessor.calibration,
        conformal=ConformalScale((1.0,) * len(LEVELS), 100),
        conformal_fallback=ConformalScale((3.0,) * len(LEVELS), 100),
    )
    pred = comp.predict(ph.frames[live[0]])
    raw = assessor.assess(pred).expected_error_px
    policy = ConfidencePolicy()
    own = judge(assessor, pred, policy, ph.pixel_spacing_mm)
    floor = dataclasses.replace(pred, fallback="floor", low_confidence=True)
    tier = judge(assessor, floor, policy, ph.pixel_spacing_mm)
    raw_tier = assessor.assess(floor).expected_error_px  # the fallback calibration's
    assert own.expected_error_px == pytest.approx(raw)
    assert tier.expected_error_px == pytest.approx(3.0 * raw_tier)
    assert raw_tier != pytest.approx(raw)
    shipped = load_calibration()
    assert shipped["mrc/robust"].conformal_fallback is not None  # its dose drops lose tracks


def _tracks_lost(comp, frame):
    """The robust preset's prediction of ``frame`` had every live track been lost."""
    from mrc.engine.checks import check_live_frame

    n = len(comp.nonvascular_corners)
    frame8 = check_live_frame(frame, comp.reference_mask.shape, comp.window)
    return comp.predict_from_flow(np.zeros((n, 2), np.float32), np.zeros(n, bool), frame8=frame8)


def test_a_fallback_frame_has_an_expected_error_of_its_own(case):
    ph, comp, live = case
    assessor = ConfidenceAssessor(comp, "mrc", reference_frame=ph.frames[ph.reference])
    assert assessor.judges_fallback and assessor.fallback_calibration.method == (
        "mrc/robust/fallback"
    )
    own = assessor.signals(comp.predict(ph.frames[live[0]]), ph.frames[live[0]])
    assert np.isnan(own["fallback_residual_px"]) and np.isnan(own["fallback_state_gap_px"])
    errors, truth = [], []
    for i in live:
        pred = _tracks_lost(comp, ph.frames[i])
        assert pred.fallback == "global"
        conf = assessor.assess(pred, ph.frames[i])
        assert np.isfinite(conf.signals["fallback_residual_px"])
        assert conf.signals["fallback_state_gap_px"] >= 0.0
        errors.append(conf.expected_error_px)
        mask = ph.true_masks[i]
        truth.append(np.count_nonzero(mask ^ pred.mask) / max(1, np.count_nonzero(mask)))
    # Its own error, not one typical value: it follows how far the roadmap is off.
    assert np.ptp(errors) > 0.5
    assert np.corrcoef(errors, truth)[0, 1] > 0.5


def test_a_roadmap_on_a_contrasted_frame_has_no_fallback_residual():
    import dataclasses

    from mrc.confidence import _FallbackStates

    rng = np.random.default_rng(0)
    flows = rng.normal(0.0, 2.0, (5, 30, 2)) + np.arange(5)[:, None, None] * [3.0, 1.0]
    states = _FallbackStates(flows)
    pred = dataclasses.replace(
        _tracks_lost_template(30),
        vascular_flow=flows[3].astype(np.float32),
        vascular_valid=np.ones(30, bool),
    )
    res, gap = states.residuals(pred, None)
    assert res == pytest.approx(0.0, abs=1e-5) and gap == pytest.approx(0.0, abs=1e-5)
    centre = np.median(flows[3], axis=0)
    live = centre + np.array([3.0, -4.0])  # 5 px from frame 3's motion
    _res, gap = states.residuals(pred, live)
    nearest = np.hypot(*(np.median(flows, axis=1) - live).T).min()
    assert gap == pytest.approx(nearest) and gap <= 5.0 + 1e-9


def _tracks_lost_template(n):
    from mrc.engine.prediction import Prediction, StageTimings

    z = np.zeros((n, 2), np.float32)
    return Prediction(
        mask=np.zeros((4, 4), bool),
        vascular_points=z,
        vascular_flow=z,
        vascular_valid=np.ones(n, bool),
        nonvascular_points=z[:0],
        nonvascular_flow=z[:0],
        nonvascular_tracked=np.zeros(0, bool),
        failed_points=z[:0],
        gof_rejected_pairs=np.zeros((0, 2), np.int32),
        gof_rejected_points=z[:0],
        n_inlier_pairs=0,
        gof_rejection_rate=0.0,
        mean_displacement=0.0,
        timings=StageTimings(0, 0, 0, 0, 0),
        low_confidence=True,
        fallback="global",
    )


@pytest.mark.parametrize("flag_fallback", [False, True])
def test_the_run_loop_judges_a_fallback_frame_on_its_own_error(case, monkeypatch, flag_fallback):
    ph, _comp, live = case
    policy = ConfidencePolicy(flag_fallback=flag_fallback, hold_frames=0)
    loop = _fitted_loop(
        ph,
        ph.frames,
        confidence=policy,
        config=MRCConfig.robust(),
        pixel_spacing_mm=ph.pixel_spacing_mm,
    )
    comp = loop.fitted["mrc"]
    lost = {ph.frames[i].__array_interface__["data"][0] for i in live[len(live) // 2 :]}
    real = comp.predict
    monkeypatch.setattr(
        comp,
        "predict",
        lambda f: _tracks_lost(comp, f) if (f.__array_interface__["data"][0] in lost) else real(f),
    )
    list(loop.predict())
    run = loop.result("mrc")
    tier = run.fallback == "global"
    assert tier.sum() == len(lost) and np.isfinite(run.expected_error_px[tier]).all()
    limit = 1.0 / ph.pixel_spacing_mm
    if flag_fallback:
        assert run.low_confidence[tier].all()
    else:  # flagged exactly where its own expected error passes X
        np.testing.assert_array_equal(run.low_confidence[tier], run.expected_error_px[tier] > limit)
        quiet = tier & ~run.low_confidence
        assert quiet.any() and all(r == "" for r in run.confidence_reason[quiet])


def test_the_calibration_env_variable_replaces_the_shipped_file(tmp_path, monkeypatch):
    from importlib import resources

    from mrc.confidence import CALIBRATION_ENV

    shipped = load_calibration()
    own = json.loads(resources.files("mrc").joinpath("data/confidence.json").read_text("utf-8"))
    own["calibrations"] = [e for e in own["calibrations"] if e["method"] == "gated"]
    path = tmp_path / "own.json"
    path.write_text(json.dumps(own))
    monkeypatch.setenv(CALIBRATION_ENV, str(path))
    assert set(load_calibration()) == {"gated"}
    monkeypatch.setenv(CALIBRATION_ENV, str(tmp_path / "missing.json"))
    with pytest.raises(InputError, match=f"{CALIBRATION_ENV}=.*missing.json: cannot read"):
        load_calibration()
    monkeypatch.setenv(CALIBRATION_ENV, "")
    assert set(load_calibration()) == set(shipped)
