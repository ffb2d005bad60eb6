import numpy as np
import pytest

from mrc import Compensator, MRCConfig
from mrc.errors import InputError, NotEnoughCornersError
from mrc.metrics import score_frame, score_run, summarize
from tests.conftest import line_mask, live_frames, run_phantom, shifted, textured_image

SIZE = 256


def _translation_sequence(k=12, amp=(2.0, 5.0)):
    """Texture + dark vessel translating rigidly along a breathing signal."""
    tex = textured_image(SIZE, seed=5)
    vessel = line_mask(SIZE + 128, (40, 180), (330, 200), 7) | line_mask(
        SIZE + 128, (180, 190), (200, 320), 5
    )
    tex = np.where(vessel, tex // 3, tex).astype(np.uint8)
    s = np.sin(np.linspace(0, 2 * np.pi, k))
    frames = np.stack([shifted(tex, amp[0] * v, amp[1] * v, SIZE) for v in s])
    mask = shifted(vessel.astype(np.uint8) * 255, 0, 0, SIZE) > 127
    return tex, vessel, frames, mask, s


def test_pure_translation_is_recovered():
    tex, _, frames, mask, _ = _translation_sequence()
    comp = Compensator.fit(frames, 0, mask)
    pred = comp.predict(shifted(tex, 1.3, 3.1, SIZE))
    assert not pred.lost
    med = np.nanmedian(pred.vascular_flow[pred.vascular_valid], axis=0)
    np.testing.assert_allclose(med, [1.3, 3.1], atol=0.1)
    expected = shifted(mask.astype(np.uint8) * 255, 1.3, 3.1, SIZE) > 127
    iou = (pred.mask & expected).sum() / (pred.mask | expected).sum()
    assert iou > 0.9


def test_reference_frame_predicts_no_motion(small_phantom):
    ph = small_phantom
    cf = list(ph.contrast_frames)
    comp = Compensator.fit(ph.frames[cf], cf.index(ph.reference), ph.reference_mask)
    pred = comp.predict(ph.frames[ph.reference])
    # The lines are fitted, not forced through the origin: a small intercept remains.
    norms = np.linalg.norm(pred.vascular_flow[pred.vascular_valid], axis=1)
    assert np.median(norms) < 0.2 and norms.max() < 1.0
    iou = (pred.mask & ph.reference_mask).sum() / (pred.mask | ph.reference_mask).sum()
    assert iou > 0.9


def test_prediction_fields_and_model_exposed(small_phantom):
    ph = small_phantom
    cf = list(ph.contrast_frames)
    comp = Compensator.fit(ph.frames[cf], cf.index(ph.reference), ph.reference_mask)
    nv, nn = len(comp.vascular_corners), len(comp.nonvascular_corners)
    w, la, lb = comp.model.to_dense()
    assert w.shape == (nv, nn) and la.shape == lb.shape == (nv, nn, 2)
    assert comp.learning_time_s > 0 and comp.training.vascular_flows.shape == (len(cf), nv, 2)
    pred = comp.predict(ph.frames[-1])
    assert pred.mask.shape == ph.frames.shape[1:] and pred.mask.dtype == bool
    for name, n in (("vascular_points", nv), ("vascular_flow", nv), ("nonvascular_points", nn)):
        arr = getattr(pred, name)
        assert arr.shape == (n, 2) and arr.dtype == np.float32, name
    assert pred.gof_rejected_pairs.shape[1] == 2 and len(pred.gof_rejected_points) == len(
        pred.gof_rejected_pairs
    )
    t = pred.timings
    assert t.total_ms >= t.track_ms > 0
    assert np.isnan(pred.vascular_flow[~pred.vascular_valid]).all()


def test_gof_drops_an_injected_outlier(small_phantom):
    """The paper's GOF, against the paper's model without it (same preset, GOF off)."""
    ph = small_phantom
    cf = list(ph.contrast_frames)
    comp = Compensator.fit(
        ph.frames[cf], cf.index(ph.reference), ph.reference_mask, MRCConfig.paper()
    )
    clean = comp.predict(ph.frames[-1])
    flow = clean.nonvascular_flow.copy()
    # the most-paired corner among those tracked in this frame (an untracked one is unused)
    pairs = np.bincount(comp.model.pair_nonvascular, minlength=len(flow))
    used = np.where(clean.nonvascular_tracked, pairs, -1).argmax()
    flow[used] += 60.0  # one wildly wrong non-vascular track
    bad = comp.predict_from_flow(flow, clean.nonvascular_tracked)
    rejected_n = set(bad.gof_rejected_pairs[:, 1].tolist())
    assert used in rejected_n
    both = clean.vascular_valid & bad.vascular_valid
    err = np.abs(bad.vascular_flow[both] - clean.vascular_flow[both]).max()
    no_gof = Compensator.fit(
        ph.frames[cf],
        cf.index(ph.reference),
        ph.reference_mask,
        MRCConfig.paper().replace(gof=False),
    )
    raw = no_gof.predict_from_flow(flow, clean.nonvascular_tracked)
    raw_err = np.nanmax(
        np.abs(raw.vascular_flow - no_gof.predict_from_flow(clean.nonvascular_flow).vascular_flow)
    )
    assert err < 0.2 * raw_err


def test_pair_spread_is_the_weighted_std_of_the_pairs_the_prediction_used(small_phantom):
    ph = small_phantom
    cf = list(ph.contrast_frames)
    comp = Compensator.fit(ph.frames[cf], cf.index(ph.reference), ph.reference_mask)
    clean = comp.predict(ph.frames[-1])
    flow = clean.nonvascular_flow.astype(np.float64)
    m = comp.model
    used = np.bincount(m.pair_nonvascular, minlength=len(flow)).argmax()
    flow[used] += 60.0  # an outlier GOF drops: its pairs must not count
    tracked = clean.nonvascular_tracked.copy()
    tracked[np.flatnonzero(tracked)[:5]] = False  # untracked corners: their pairs neither
    pred = comp.predict_from_flow(flow, tracked)
    assert pred.pair_spread_px.shape == (len(comp.vascular_corners),)
    assert pred.pair_spread_px.dtype == np.float32
    rejected = {tuple(p) for p in pred.gof_rejected_pairs.tolist()}
    expected = np.full(len(comp.vascular_corners), np.nan)
    for v in range(len(comp.vascular_corners)):
        rows = [
            i
            for i in np.flatnonzero(m.pair_vascular == v)
            if tracked[m.pair_nonvascular[i]] and (v, m.pair_nonvascular[i]) not in rejected
        ]
        if not rows:
            continue
        p = m.slope[rows] * flow[m.pair_nonvascular[rows]] + m.intercept[rows]
        w = m.weight[rows] / m.weight[rows].sum()
        mean = w @ p
        expected[v] = np.sqrt(w @ ((p - mean) ** 2).sum(axis=1))
    got = pred.pair_spread_px
    assert np.array_equal(np.isnan(got), np.isnan(expected))
    assert np.isfinite(got).sum() > 10 and (got[np.isfinite(got)] > 0).any()
    np.testing.assert_allclose(got[np.isfinite(got)], expected[np.isfinite(expected)], atol=1e-4)
    assert np.isnan(got[~pred.vascular_valid]).all()


def test_pair_spread_of_the_fallback_tiers():
    from mrc.engine.predict import predict_vascular_flow
    from mrc.phantom import make_phantom

    ph = make_phantom(seed=0, n_frames=30, n_contrast=12)
    cf = list(ph.contrast_frames)
    comp = Compensator.fit(
        ph.frames[cf],
        cf.index(ph.reference),
        ph.reference_mask,
        MRCConfig.paper().replace(rho_th=0.995),
        fov_mask=ph.fov_mask,
    )
    pred = comp.predict(ph.frames[-5])
    nn = len(comp.nonvascular_corners)
    floor = comp.model.floor
    paired = np.isin(np.arange(nn), comp.model.pair_nonvascular)
    # Every paper pair loses its corner: the floor tier fills the corners, with its spread.
    tracked = pred.nonvascular_tracked & ~paired
    out = comp.predict_from_flow(pred.nonvascular_flow, tracked)
    assert out.fallback == "floor"
    expected = predict_vascular_flow(floor, out.nonvascular_flow, tracked).spread
    filled = np.isfinite(expected)
    assert filled.any()
    np.testing.assert_allclose(out.pair_spread_px[filled], expected[filled], rtol=1e-5, atol=1e-6)
    # The affine tier has no pairs: its corners have no spread.
    tracked &= ~np.isin(np.arange(nn), floor.pair_nonvascular)
    affine = comp.predict_from_flow(pred.nonvascular_flow, tracked)
    assert affine.fallback == "affine" and affine.vascular_valid.all()
    assert np.isnan(affine.pair_spread_px).all()


def test_baselines_have_no_pair_spread(small_phantom):
    from mrc.run import fit_method

    ph = small_phantom
    for name in ("static", "wssd"):
        method = fit_method(
            name,
            ph.frames,
            reference=ph.reference,
            contrast_frames=ph.contrast_frames,
            mask=ph.reference_mask,
        )
        spread = method.predict(ph.frames[-1]).pair_spread_px
        assert spread.shape == (len(method.vascular_corners),) and np.isnan(spread).all()


def test_live_warm_start_keeps_the_previous_tracks_and_starts_cold_after_a_loss(small_phantom):
    ph = small_phantom
    cf = list(ph.contrast_frames)
    live = [i for i in range(len(ph.frames)) if i not in cf]
    args = (ph.frames[cf], cf.index(ph.reference), ph.reference_mask)
    for preset in ("paper", "robust"):
        cold = Compensator.fit(*args, MRCConfig.preset(preset).replace(lk_live_warm_start=False))
        warm = Compensator.fit(*args, MRCConfig.preset(preset).replace(lk_live_warm_start=True))
        calls = []
        track = warm._tracker.track

        def spy(frame, points, *, track=track, calls=calls, **kw):
            calls.append(kw.get("initial") is not None)
            return track(frame, points, **kw)

        warm._tracker.track = spy
        diffs, first_calls, md = [], [], {"cold": 0.0, "warm": 0.0}
        for i in live:
            calls.clear()
            a, b = cold.predict(ph.frames[i]), warm.predict(ph.frames[i])
            for key, pred in (("cold", a), ("warm", b)):
                md[key] += score_frame(ph.true_masks[i], pred.mask, pixel_spacing_mm=None).md
            first_calls.append(calls[0])  # later calls are the cold retries of failed points
            both = a.vascular_valid & b.vascular_valid
            diffs.append(np.median(np.abs(a.vascular_flow[both] - b.vascular_flow[both])))
        assert first_calls == [False] + [True] * (len(live) - 1), preset  # cold, then warm
        assert cold._live_previous is None  # without the option: no state
        if preset == "robust":
            # The paper's preset lets badly tracked points in, which a warm start may
            # settle elsewhere; the forward-backward check removes them.
            # per frame, median over the corners
            # The warm start settles a few hard frames' marginal tracks differently, with
            # about the same accuracy (on this short phantom, measured: MD 6 % higher;
            # on the suites of docs/ENGINE.md it is lower).
            assert np.median(diffs) < 0.05 and max(diffs) < 1.0, diffs
            assert abs(md["warm"] - md["cold"]) < 0.1 * md["cold"], md
        if preset == "paper":
            # Without the forward-backward check LK's status passes even a blank frame
            # (its gradients come from the reference); the loss is checked with robust.
            continue
        lost = warm.predict(np.zeros_like(ph.frames[0]))
        assert lost.lost and warm._live_previous is None
        calls.clear()
        warm.predict(ph.frames[live[-1]])
        assert calls[0] is False  # after a lost frame: cold
        warm.reset_live_tracking()
        calls.clear()
        warm.predict(ph.frames[live[-1]])
        assert calls[0] is False


@pytest.mark.parametrize("preset", ["paper", "robust-without-global"])
def test_lost_tracking_is_reported_not_drawn(small_phantom, preset):
    """Without the global tier (the paper; MRCConfig.fallback_global off) too few tracked
    corners is a lost frame: reported, never drawn. With it, see
    tests/mrc/engine/test_fallback.py."""
    ph = small_phantom
    cf = list(ph.contrast_frames)
    config = (MRCConfig.paper() if preset == "paper"
              else MRCConfig.robust().replace(fallback_global=False))
    comp = Compensator.fit(ph.frames[cf], cf.index(ph.reference), ph.reference_mask, config)
    nn = len(comp.nonvascular_corners)
    tracked = np.zeros(nn, bool)
    tracked[: nn // 10] = True
    pred = comp.predict_from_flow(np.zeros((nn, 2)), tracked)
    assert pred.lost and "non-vascular corners were tracked" in pred.lost_reason
    assert not pred.mask.any()
    black = comp.predict(np.zeros_like(ph.frames[0]))
    assert black.lost and not black.mask.any()


@pytest.fixture(scope="module")
def phantom_runs():
    """MRC (paper, with and without GOF; robust) and the static roadmap on seeds 0-2."""
    from mrc.phantom import make_phantom

    configs = {
        "paper": MRCConfig.paper(),
        "nogof": MRCConfig.paper().replace(gof=False),
        "robust": MRCConfig.robust(),
    }
    out = {name: [] for name in (*configs, "static")}
    for seed in (0, 1, 2):
        ph = make_phantom(seed=seed)  # the default 60 frames: 14 contrasted, 46 live
        live = live_frames(ph)
        score = dict(pixel_spacing_mm=ph.pixel_spacing_mm)
        static = np.repeat(ph.reference_mask[None], ph.frames.shape[0], axis=0)
        out["static"].append(summarize(score_run(static, ph.true_masks, live, **score)))
        for name, cfg in configs.items():
            run = run_phantom(ph, cfg)
            out[name].append(
                summarize(score_run(run.masks, ph.true_masks, live, lost=run.lost, **score))
            )
    return out


def _mean_md(summaries):
    return float(np.mean([s.md_mean for s in summaries]))


def test_mrc_mean_md_is_at_most_a_third_of_static(phantom_runs):
    assert all(s.n_lost == 0 for s in phantom_runs["paper"])
    assert _mean_md(phantom_runs["paper"]) <= _mean_md(phantom_runs["static"]) / 3


def test_gof_is_no_worse_than_without(phantom_runs):
    assert _mean_md(phantom_runs["paper"]) <= _mean_md(phantom_runs["nogof"]) * 1.02


def test_robust_preset_improves_on_paper(phantom_runs):
    assert _mean_md(phantom_runs["robust"]) < _mean_md(phantom_runs["paper"])
    r_robust = np.mean([s.r_mean for s in phantom_runs["robust"]])
    assert r_robust >= np.mean([s.r_mean for s in phantom_runs["paper"]])


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        ({"reference": 20}, InputError, "out of range"),
        ({"reference": -1}, InputError, "out of range"),
        ({"mask": np.zeros((SIZE, SIZE), bool)}, InputError, "empty"),
        ({"mask": np.ones((10, 10), bool)}, InputError, "expected shape"),
        ({"mask": np.full((SIZE, SIZE), 7, np.uint8)}, InputError, "binary mask"),
        ({"frames": np.zeros((SIZE, SIZE), np.uint8)}, InputError, r"\(k, H, W\)"),
        ({"frames": "frames"}, InputError, "numpy array"),
        ({"frames": np.zeros((2, SIZE, SIZE), np.uint8), "reference": 0}, InputError, "at least 3"),
        ({"frames": np.full((5, SIZE, SIZE), np.nan)}, InputError, "NaN"),
        ({"frames": np.full((5, SIZE, SIZE), 90, np.uint8)}, NotEnoughCornersError, "corners"),
    ],
)
def test_fit_errors(kwargs, exc, match):
    _, _, frames, mask, _ = _translation_sequence()
    args = {"frames": frames, "reference": 0, "mask": mask} | kwargs
    with pytest.raises(exc, match=match):
        Compensator.fit(args["frames"], args["reference"], args["mask"])


def test_predict_shape_error():
    _, _, frames, mask, _ = _translation_sequence()
    comp = Compensator.fit(frames, 0, mask)
    with pytest.raises(InputError, match="expected shape"):
        comp.predict(frames[0, :100])


def test_uint16_input_uses_one_window():
    _, _, frames, mask, _ = _translation_sequence()
    deep = frames.astype(np.uint16) * 16 + 100  # 12-bit-like data
    comp8 = Compensator.fit(frames, 0, mask)
    comp16 = Compensator.fit(deep, 0, mask)
    assert comp16.window.low == float(deep.min()) and not comp16.window.identity
    p8, p16 = comp8.predict(frames[5]), comp16.predict(deep[5])
    np.testing.assert_allclose(
        np.nanmedian(p8.vascular_flow, axis=0), np.nanmedian(p16.vascular_flow, axis=0), atol=0.1
    )


def test_one_window_for_the_engine_and_the_sequence():
    from mrc.engine.window import IntensityWindow
    from mrc.io.sequence import to_tracking_uint8

    # 0..510 onto 0..255: every odd value lands on a half, where rounding rules differ.
    deep = np.arange(511, dtype=np.uint16).reshape(1, 7, 73)
    window = IntensityWindow.from_frames(deep)
    engine = window.apply(deep)
    np.testing.assert_array_equal(to_tracking_uint8(deep), engine)
    np.testing.assert_array_equal(engine[0, 0, :4], [0, 1, 1, 2])  # half up, not to even
    np.testing.assert_array_equal(window.apply(deep[0]), engine[0])  # a frame as in the stack
    floats = np.array([[[np.nan, 0.0, 2.0]]])
    assert to_tracking_uint8(floats).tolist() == [[[0, 0, 255]]]  # NaN maps to 0


def test_loss_policy_thresholds():
    from mrc.engine.predict import too_few_predicted, too_few_tracked

    cfg = MRCConfig.paper().replace(
        min_tracked_nonvascular_fraction=0.5, min_valid_vascular_fraction=0.5
    )
    assert too_few_tracked(cfg, np.array([True, False])) == ""  # at the minimum: kept
    assert too_few_tracked(cfg, np.array([True, False, False])).startswith("only 33% ")
    assert too_few_tracked(cfg, np.zeros(0, bool)).startswith("only 0% ")
    assert too_few_predicted(cfg, np.array([True, True, False])) == ""
    assert "modelled vascular corners" in too_few_predicted(cfg, np.array([False, True, False]))


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda c: c.predict_from_flow(np.zeros((3, 2))), r"nonvascular_flow: expected shape \("),
        (
            lambda c: c.predict_from_flow(
                np.zeros((len(c.nonvascular_corners), 2)), np.ones(2, bool)
            ),
            r"nonvascular_tracked: expected shape \(",
        ),
        (lambda c: c.predict(np.zeros((3, SIZE, SIZE))), r"frame: expected shape \(256, 256\)"),
    ],
)
def test_predict_input_errors_name_the_parameter(call, match):
    _, _, frames, mask, _ = _translation_sequence()
    comp = Compensator.fit(frames, 0, mask)
    with pytest.raises(InputError, match=match):
        call(comp)


def test_max_beyond_range_loses_a_frame_that_moved_far_beyond_the_contrasted_ones(small_phantom):
    """MRCConfig.max_beyond_range: the compensator reports such a frame lost, with the reason."""
    ph = small_phantom
    contrast = ph.frames[list(ph.contrast_frames)]
    ref = ph.contrast_frames.index(ph.reference)
    config = MRCConfig.paper().replace(max_beyond_range=2.0)
    comp = Compensator.fit(contrast, ref, ph.reference_mask, config)
    flows = comp.training.nonvascular_flows  # (k, N_n, 2)
    deepest = int(np.argmax(np.linalg.norm(flows, axis=2).sum(axis=1)))
    within = comp.predict_from_flow(flows[deepest])  # a contrasted frame's own motion
    assert not within.lost and within.mask.any()
    far = comp.predict_from_flow(3.0 * flows[deepest])  # three times as far
    assert far.lost and "times as far as in any contrasted frame" in far.lost_reason
    assert not far.mask.any()
    # Without the option (both presets) the same frame is extrapolated, not lost.
    plain = Compensator.fit(contrast, ref, ph.reference_mask, MRCConfig.paper())
    assert not plain.predict_from_flow(3.0 * flows[deepest]).lost


def test_the_pair_model_fields_reach_the_model(small_phantom):
    """pair_model_2d / _ridge / _prior of the config change the compensator's prediction."""
    ph = small_phantom
    cf = list(ph.contrast_frames)
    args = (ph.frames[cf], cf.index(ph.reference), ph.reference_mask)
    live = ph.frames[len(ph.frames) - 1]
    base = MRCConfig.paper().replace(pair_model_2d=True, pair_model_ridge=3.0)
    flows = {
        key: Compensator.fit(*args, cfg).predict(live).vascular_flow
        for key, cfg in {
            "paper": MRCConfig.paper(),
            "2d": base,
            "ridge": base.replace(pair_model_ridge=0.01),
            "identity": base.replace(pair_model_prior="identity"),
        }.items()
    }
    for a, b in (("paper", "2d"), ("2d", "ridge"), ("2d", "identity")):
        assert not np.allclose(flows[a], flows[b], equal_nan=True), (a, b)


@pytest.mark.parametrize("noise", [0.0, 24.0], ids=["clean", "noisy"])
def test_reusing_the_probe_tracks_leaves_the_fit_bit_for_bit_the_same(
    small_phantom, monkeypatch, noise
):
    """The robust preset's learning reuses the forward-backward probe's tracks of the
    reference's neighbours (tracking them once, not twice): the training tracks and the
    roadmaps are exactly those of the learning that tracks them again, also when the run's
    threshold is above the preset's (the noisy copy)."""
    from mrc.engine.fb_threshold import FbProbe

    ph = small_phantom
    cf = list(ph.contrast_frames)
    frames = ph.frames[cf].astype(np.float64)
    frames += np.random.default_rng(0).normal(0.0, noise, frames.shape)
    args = (np.clip(frames, 0, 255).astype(np.uint8), cf.index(ph.reference), ph.reference_mask)
    reused = Compensator.fit(*args, MRCConfig.robust())
    assert (reused.fb_threshold_px > 1.0) == (noise > 0)
    monkeypatch.setattr(FbProbe, "first_pass", lambda self, fb_max_error: {})
    again = Compensator.fit(*args, MRCConfig.robust())
    for name in ("vascular_flows", "nonvascular_flows", "vascular_tracked", "nonvascular_tracked"):
        a, b = getattr(reused.training, name), getattr(again.training, name)
        assert a.tobytes() == b.tobytes(), name
    for i in live_frames(ph)[::5]:
        a, b = reused.predict(ph.frames[i]), again.predict(ph.frames[i])
        assert a.mask.tobytes() == b.mask.tobytes()
        assert a.vascular_flow.tobytes() == b.vascular_flow.tobytes()


def test_the_paper_presets_fit_learns_from_the_papers_own_tracks(small_phantom):
    """The paper preset's training tracks are bare cold LK of every corner into every
    contrasted frame (no probe, no warm start, no reuse), bit for bit."""
    from mrc.engine.tracking import ReferenceTracker, track_contrasted

    ph = small_phantom
    cf = list(ph.contrast_frames)
    r = cf.index(ph.reference)
    comp = Compensator.fit(ph.frames[cf], r, ph.reference_mask, MRCConfig.paper())
    frames8 = comp.window.apply(ph.frames[cf])
    points = np.concatenate([comp.vascular_corners, comp.nonvascular_corners])
    flows, tracked = track_contrasted(
        ReferenceTracker(frames8[r], MRCConfig.paper()), frames8, r, points
    )
    nv = len(comp.vascular_corners)
    assert comp.training.vascular_flows.tobytes() == flows[:, :nv].tobytes()
    assert comp.training.nonvascular_flows.tobytes() == flows[:, nv:].tobytes()
    assert comp.training.nonvascular_tracked.tobytes() == tracked[:, nv:].tobytes()
