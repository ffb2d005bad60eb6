"""The expected error and the low-confidence alarm everywhere a user looks (issue 10, item 3).

``OUT.npz`` (round trip, older files), ``mrc compensate``'s counts and refresh advice, and
the recording of ``mrc-viewer run`` read back from the ``.rrd``. The failure is injected
with :func:`mrc.phantom.stress.stress` (a bulk shift of the whole patient in the second
half of the live frames, severity 3: 15 x 36 px), so the flagged frames are known.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from mrc.cli import main as mrc_main
from mrc.confidence import ConfidencePolicy
from mrc.config import MRCConfig
from mrc.engine.compensator import Prediction, StageTimings
from mrc.errors import InputError
from mrc.io.runs import load_run, save_run
from mrc.metrics import confidence_counts
from mrc.run import FrameVerdict, confidence_policy, run_sequence
from mrc_viewer.cli import main as viewer_main
from mrc_viewer.record.entities import SUMMARY, ClassId, MethodPaths, confidence_threshold
from mrc_viewer.record.logger import RecordingLogger
from mrc_viewer.record.sinks import file_recording

SEVERITY = 3.0
NEW_KEYS = ("expected_error_px", "expected_error_mm", "confidence_reason",
            "confidence_threshold_mm", "confidence_threshold_px", "refresh_advice",
            "error_probability", "confidence_probability", "confidence_hold_frames",
            "alarm_causes", "reinjection_frame", "reinjection_onset", "reinjection_cause")


@pytest.fixture(scope="module")
def shifted(small_phantom):
    """The small phantom with a bulk shift in the second half of its live frames."""
    from mrc.phantom.stress import stress

    ph = small_phantom
    live = [i for i in range(ph.frames.shape[0]) if i not in ph.contrast_frames]
    frames, masks, stressed = stress("shift", ph.frames, ph.true_masks, ph.true_displacement,
                                     live, severity=SEVERITY)
    return dataclasses.replace(ph, frames=frames, true_masks=masks), stressed


@pytest.fixture(scope="module")
def shifted_dir(shifted, tmp_path_factory) -> Path:
    from mrc.phantom import write_phantom

    out = tmp_path_factory.mktemp("shifted") / "shift"
    write_phantom(shifted[0], out)
    return out


@pytest.fixture(scope="module")
def shifted_run(shifted):
    ph, _ = shifted  # as the phantom folder gives it to the command lines
    # The paper preset: the shift gives it errors over 1 mm that the alarm must catch; the
    # robust preset (the default) follows the shift (expected 0.5-0.75 mm, not flagged).
    return run_sequence(ph.frames, reference=ph.reference, contrast_frames=ph.contrast_frames,
                        mask=ph.reference_mask, fov_mask=ph.fov_mask,
                        pixel_spacing_mm=ph.pixel_spacing_mm, config=MRCConfig.paper())


def _cli(main, argv, capsys):
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


# --------------------------------------------------------------------------- the library


def test_the_shift_is_flagged_by_the_expected_error(shifted, shifted_run):
    _, stressed = shifted
    run = shifted_run
    live = np.zeros(len(stressed), bool)
    live[run.live_frames] = True
    assert run.low_confidence[stressed].all()  # every shifted frame passes 1 mm
    assert set(run.fallback.tolist()) == {""} and not run.lost.any()
    n_low, n_expected, n_fallback = confidence_counts(run)
    flagged = int(run.low_confidence[live].sum())
    assert (n_low, n_expected, n_fallback) == (flagged, flagged, 0)
    assert flagged >= stressed.sum()
    reasons = run.confidence_reason[run.low_confidence]
    own = r"expected error \d\.\d\d mm > 1 mm \(P\(error > 1 mm\) = \d+%\): "
    held = r"held: low-confidence at frame \d+, \d+ frames? ago"
    assert all(re.match(f"{own}|{held}", r) for r in reasons), reasons
    assert any(re.match(own, r) for r in reasons)
    assert not any(run.confidence_reason[~run.low_confidence])
    # Every frame's alarm says how likely an error over X is (the paper preset's estimate).
    assert np.isfinite(run.error_probability[live]).all()
    assert (run.error_probability[run.low_confidence & live] > 0.0).all()
    assert run.confidence_probability == 0.2 and run.confidence_hold_frames == 8
    assert re.fullmatch(r"\d+ low-confidence live frames in a row from frame \d+: the roadmap "
                        r"should be refreshed \(a new contrast injection\); why: .+, which "
                        r"began \d+ frames ago \(frame \d+\)", run.refresh_advice())


def test_flags_round_trip_through_out_npz(shifted, shifted_run, tmp_path: Path):
    ph, _ = shifted
    run = shifted_run
    spacing = ph.pixel_spacing_mm
    out = save_run(tmp_path / "OUT.npz", run, pixel_spacing_mm=spacing,
                   confidence=ConfidencePolicy(threshold_mm=1.0))
    t = len(run.lost)
    with np.load(out, allow_pickle=False) as z:
        assert z["expected_error_mm"].dtype == np.float64 and z["expected_error_mm"].shape == (t,)
        np.testing.assert_allclose(z["expected_error_mm"], run.expected_error_px * spacing)
        np.testing.assert_array_equal(z["expected_error_px"], run.expected_error_px)
        assert z["low_confidence"].dtype == bool
        np.testing.assert_array_equal(z["low_confidence"], run.low_confidence)
        assert z["confidence_reason"].dtype.kind == "U"
        assert z["confidence_reason"].tolist() == run.confidence_reason.tolist()
        assert float(z["confidence_threshold_mm"]) == 1.0
        assert float(z["confidence_threshold_px"]) == pytest.approx(1.0 / spacing)
        assert str(z["refresh_advice"]) == run.refresh_advice() != ""
        # The alarm's rule and the advice, for the app: X mm, p, the hold, why and when.
        np.testing.assert_array_equal(z["error_probability"], run.error_probability)
        assert float(z["confidence_probability"]) == 0.2
        assert int(z["confidence_hold_frames"]) == 8
        assert z["alarm_causes"].tolist() == run.alarm_causes.tolist()
        advice = run.reinjection()
        assert (int(z["reinjection_frame"]), int(z["reinjection_onset"]),
                str(z["reinjection_cause"])) == (advice.frame, advice.onset, advice.cause)
        # The shift, by name: motion beyond the trained range (the small phantom has too
        # few still corners for a bulk shift to show as one, test_confidence.py has one).
        assert str(z["reinjection_cause"]) in ("bulk_shift", "beyond_range")
    back, back_spacing = load_run(out)
    np.testing.assert_array_equal(back.error_probability, run.error_probability)
    assert back.alarm_causes.tolist() == run.alarm_causes.tolist()
    assert back.refresh_advice() == run.refresh_advice()
    assert (back.confidence_probability, back.confidence_hold_frames) == (0.2, 8)
    assert back_spacing == spacing
    np.testing.assert_array_equal(back.expected_error_px, run.expected_error_px)
    np.testing.assert_array_equal(back.low_confidence, run.low_confidence)
    assert back.confidence_reason.tolist() == run.confidence_reason.tolist()
    assert back.refresh_advice() == run.refresh_advice()


def test_a_run_without_spacing_writes_px_and_nan_mm(small_phantom, tmp_path: Path):
    ph = small_phantom
    run = run_sequence(ph.frames[:20], reference=ph.reference, contrast_frames=ph.contrast_frames,
                       mask=ph.reference_mask)
    assert np.isfinite(run.expected_error_px).all()
    out = save_run(tmp_path / "px.npz", run, confidence=ConfidencePolicy())
    with np.load(out, allow_pickle=False) as z:
        assert np.isnan(z["expected_error_mm"]).all() and np.isnan(z["confidence_threshold_mm"])
        np.testing.assert_array_equal(z["expected_error_px"], run.expected_error_px)
        assert float(z["confidence_threshold_px"]) == 3.0


def test_confidence_off_gives_nan_and_only_fallback_flags(small_phantom, tmp_path: Path):
    ph = small_phantom
    run = run_sequence(ph.frames[:20], reference=ph.reference, contrast_frames=ph.contrast_frames,
                       mask=ph.reference_mask, pixel_spacing_mm=ph.pixel_spacing_mm,
                       confidence=False)
    assert np.isnan(run.expected_error_px).all() and not run.low_confidence.any()
    out = save_run(tmp_path / "off.npz", run, pixel_spacing_mm=ph.pixel_spacing_mm)
    with np.load(out, allow_pickle=False) as z:
        assert np.isnan(z["confidence_threshold_mm"]) and np.isnan(z["confidence_threshold_px"])
        assert str(z["refresh_advice"]) == ""


def test_older_run_files_load_without_the_expected_error(shifted_run, tmp_path: Path):
    path = save_run(tmp_path / "new.npz", shifted_run, pixel_spacing_mm=0.3)
    with np.load(path, allow_pickle=False) as z:
        old = {k: z[k] for k in z.files if k not in NEW_KEYS}
    np.savez_compressed(tmp_path / "old.npz", **old)
    back, _ = load_run(tmp_path / "old.npz")
    t = len(shifted_run.lost)
    assert back.expected_error_px.shape == (t,) and np.isnan(back.expected_error_px).all()
    assert back.confidence_reason.tolist() == [""] * t
    np.testing.assert_array_equal(back.low_confidence, shifted_run.low_confidence)
    assert np.isnan(back.error_probability).all() and back.alarm_causes.tolist() == [""] * t
    assert np.isnan(back.confidence_probability) and back.confidence_hold_frames == 0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"confidence": False, "threshold_mm": 1.0}, "confidence_threshold_mm: given"),
        ({"threshold_mm": 0.0}, "confidence_threshold_mm: expected a positive number"),
        ({"threshold_mm": float("nan")}, "confidence_threshold_mm: expected a positive"),
        ({"threshold_mm": 1.0, "has_spacing": False}, "no pixel spacing"),
        ({"confidence": "yes"}, "confidence: expected True, False or a ConfidencePolicy"),
    ],
)
def test_confidence_policy_refuses_bad_values(kwargs, match):
    with pytest.raises(InputError, match=match):
        confidence_policy(**kwargs)


def test_confidence_policy_from_plain_values():
    assert confidence_policy() == ConfidencePolicy()
    assert confidence_policy(None) is None
    custom = ConfidencePolicy(refresh_after_frames=2)
    assert confidence_policy(custom, threshold_mm=0.7) == dataclasses.replace(custom,
                                                                               threshold_mm=0.7)


# --------------------------------------------------------------------------- mrc compensate


def test_compensate_flags_the_injected_shift_end_to_end(shifted, shifted_dir, tmp_path,
                                                        capsys):
    _, stressed = shifted
    out = tmp_path / "r.npz"
    code, text, err = _cli(
        mrc_main, ["compensate", shifted_dir, "--preset", "paper", "--out", out], capsys)
    assert code == 0, err
    run, _ = load_run(out)
    low = run.low_confidence & ~run.lost
    n, n_live = int(low.sum()), int(low[run.live_frames].sum())
    assert n_live >= stressed.sum() and run.low_confidence[stressed].all()
    assert (f", {n} low-confidence ({n_live} live, {n - n_live} contrasted; {n} by the "
            "expected error only, 0 fallback)") in text
    assert f"shift: warning: {run.refresh_advice()}\n" in text
    assert "the roadmap should be refreshed" in text
    with np.load(out, allow_pickle=False) as z:
        assert (z["expected_error_mm"][stressed] > 1.0).all()

    code, text, err = _cli(mrc_main, ["evaluate", out, shifted_dir, "--csv", tmp_path / "s.csv"],
                           capsys)
    assert code == 0, err
    header = (tmp_path / "s.csv").read_text().splitlines()[0].split(",")
    assert {"expected_error_mm", "confidence_reason"} <= set(header)


def test_compensate_threshold_and_no_confidence_flags(shifted_dir, tmp_path, capsys):
    out = tmp_path / "high.npz"
    code, text, err = _cli(mrc_main, ["compensate", shifted_dir, "--preset", "paper", "--out", out,
                                      "--confidence-threshold-mm", "50"], capsys)
    assert code == 0, err
    assert "low-confidence" not in text and "refreshed" not in text
    with np.load(out, allow_pickle=False) as z:
        assert float(z["confidence_threshold_mm"]) == 50.0 and not z["low_confidence"].any()
        assert np.isfinite(z["expected_error_mm"]).all()

    out = tmp_path / "off.npz"
    code, text, err = _cli(mrc_main, ["compensate", shifted_dir, "--preset", "paper", "--out", out,
                                      "--no-confidence"], capsys)
    assert code == 0, err
    assert "low-confidence" not in text
    with np.load(out, allow_pickle=False) as z:
        assert np.isnan(z["expected_error_mm"]).all() and not z["low_confidence"].any()


def test_compensate_a_npy_without_spacing_flags_in_pixels(shifted, tmp_path, capsys):
    ph, stressed = shifted
    npy = tmp_path / "shift.npy"
    np.save(npy, ph.frames)
    mask = tmp_path / "mask.png"
    import cv2

    cv2.imwrite(str(mask), ph.reference_mask.astype(np.uint8) * 255)
    cf = f"{ph.contrast_frames[0]}-{ph.contrast_frames[-1]}"
    base = ["compensate", npy, "--preset", "paper", "--mask", mask, "--reference", ph.reference,
            "--contrast-frames", cf, "--fov", "none"]
    code, _, err = _cli(mrc_main, [*base, "--confidence-threshold-mm", "1",
                                   "--out", tmp_path / "x.npz"], capsys)
    assert code == 1 and err.count("\n") == 1
    assert err.startswith("mrc: error: --confidence-threshold-mm: the sequence has no pixel "
                          "spacing") and "--pixel-mm" in err
    assert not (tmp_path / "x.npz").exists()
    code, _, err = _cli(mrc_main, [*base, "--no-confidence", "--confidence-threshold-mm",
                                   "1"], capsys)
    assert code == 1 and "cannot be used with --no-confidence" in err

    out = tmp_path / "px.npz"
    code, text, err = _cli(mrc_main, [*base, "--out", out], capsys)
    assert code == 0, err
    run, spacing = load_run(out)
    assert spacing is None
    with np.load(out, allow_pickle=False) as z:
        assert np.isnan(z["expected_error_mm"]).all()
        assert float(z["confidence_threshold_px"]) == 3.0
    flagged = run.low_confidence & ~run.lost
    assert flagged[stressed].all() and "low-confidence" in text
    assert all(re.search(r" px > 3 px( \(P\(error > 3 px\) = \d+%\))?: |^held: ", r)
               for r in run.confidence_reason[stressed])
    assert any(" px > 3 px (P(error > 3 px) = " in r for r in run.confidence_reason[stressed])


# --------------------------------------------------------------------------- recordings


def _rows(rrd_path: Path) -> dict[str, list]:
    by_entity: dict[str, list] = {}
    for c in rr.chunk.RrdReader(rrd_path).stream():
        by_entity.setdefault(c.entity_path, []).append(c)
    return by_entity


def _per_frame(chunks, component: str) -> dict[int, object]:
    out = {}
    for c in chunks:
        if c.is_static or "frame" not in c.timeline_names:
            continue
        batch = c.to_record_batch()
        col = next((n for n in batch.schema.names if n.endswith(component)), None)
        if col is None:
            continue
        for f, v in zip(batch.column("frame").to_pylist(), batch.column(col).to_pylist(),
                        strict=True):
            out[int(f)] = v
    return out


def _classes(chunks) -> dict[int, set[int]]:
    return {f: set(np.unique(np.asarray(v[0] if isinstance(v[0], list) else v, np.uint8))
                   .tolist())
            for f, v in _per_frame(chunks, "SegmentationImage:buffer").items()}


def _text(chunks) -> str:
    return repr([c.to_record_batch().to_pylist() for c in chunks])


@pytest.mark.usefixtures("rerun_strict_mode")
def test_recording_holds_the_expected_error_and_the_low_confidence_style(
    shifted, shifted_dir, shifted_run, tmp_path, capsys
):
    ph, _ = shifted
    low = shifted_run.low_confidence
    n = int((low & ~shifted_run.lost).sum())  # every frame, contrasted ones included
    out = tmp_path / "shift.rrd"
    code, text, err = _cli(
        viewer_main, ["run", shifted_dir, "--preset", "paper", "--save", out], capsys)
    assert code == 0, err
    assert f"{n} low-confidence (expected error > 1 mm)" in text
    assert "warning: mrc: " in text and "the roadmap should be refreshed" in text
    rows = _rows(out)
    p = MethodPaths("mrc")
    t = ph.frames.shape[0]
    series = _per_frame(rows[p.expected_error("mm")], "Scalars:scalars")
    assert sorted(series) == list(range(t))
    np.testing.assert_allclose([np.ravel(series[i])[0] for i in range(t)],
                               shifted_run.expected_error_px * ph.pixel_spacing_mm, rtol=1e-6)
    threshold = _per_frame(rows[confidence_threshold("mm")], "Scalars:scalars")
    assert sorted(threshold) == list(range(t))
    assert {float(np.ravel(v)[0]) for v in threshold.values()} == {1.0}
    assert sorted(_per_frame(rows[p.md("mm")], "Scalars:scalars")) == list(range(t))  # beside MD
    flag = _per_frame(rows[p.low_confidence_flag], "Scalars:scalars")
    assert [i for i in range(t) if np.ravel(flag[i])[0] == 1.0] == np.flatnonzero(low).tolist()

    classes = _classes(rows[p.roadmap])
    for i in range(t):
        want = ClassId.LOW_CONFIDENCE_ROADMAP if low[i] else ClassId.ROADMAP
        assert classes[i] == {0, want}, i
    badge = _per_frame(rows[p.low_confidence], "Boxes2D:labels")
    assert sorted(badge) == np.flatnonzero(low).tolist()
    first = int(np.flatnonzero(low)[0])
    assert badge[first] == [f"low confidence: {shifted_run.confidence_reason[first]}"]
    assert re.fullmatch(r"low confidence: expected error \d\.\d\d mm > 1 mm \(P\(error > 1 mm\) = "
                        r"\d+%\): .+", badge[first][0])
    events = _text(rows[p.events])
    assert f"frame {first}: low confidence: expected error" in events
    assert "the roadmap should be refreshed" in events
    summary = _text(rows[SUMMARY])
    assert f"| {n} (0 / {n}) |" in summary and "passes 1 mm" in summary
    assert "should be refreshed" in summary

    reader = rr.chunk.RrdReader(out)
    bp = _text([c for s in reader.blueprints() for c in reader.stream(store=s)])
    assert "MD (mm) and expected error" in bp
    assert p.expected_error("mm") in bp and confidence_threshold("mm") in bp


@pytest.mark.usefixtures("rerun_strict_mode")
def test_viewer_run_without_confidence_logs_no_expected_error(phantom_dir, tmp_path, capsys):
    out = tmp_path / "off.rrd"
    code, _, err = _cli(viewer_main, ["run", phantom_dir, "--save", out, "--no-confidence"],
                        capsys)
    assert code == 0, err
    rows = _rows(out)
    p = MethodPaths("mrc")
    assert not rows.get(p.expected_error("mm")) and not rows.get(confidence_threshold("mm"))
    assert rows[p.roadmap]
    assert "Expected error: off" in _text(rows[SUMMARY])


def _prediction(shape: tuple[int, int], **kw) -> Prediction:
    mask = np.zeros(shape, bool)
    mask[10:20, 10:20] = True
    e2 = np.empty((0, 2), np.float32)
    return Prediction(
        mask=mask, vascular_points=np.ones((3, 2), np.float32),
        vascular_flow=np.zeros((3, 2), np.float32), vascular_valid=np.ones(3, bool),
        nonvascular_points=np.ones((2, 2), np.float32),
        nonvascular_flow=np.zeros((2, 2), np.float32), nonvascular_tracked=np.ones(2, bool),
        failed_points=e2, gof_rejected_pairs=np.empty((0, 2), np.int32),
        gof_rejected_points=e2, n_inlier_pairs=4, gof_rejection_rate=0.0,
        mean_displacement=0.0, timings=StageTimings(1.0, 1.0, 0.0, 0.0, 2.0), **kw)


@pytest.mark.usefixtures("rerun_strict_mode")
@pytest.mark.parametrize("spacing", [0.5, None])
def test_logger_draws_alarm_and_fallback_frames_and_converts_the_error(tmp_path, spacing):
    unit = "px" if spacing is None else "mm"
    out = tmp_path / "unit.rrd"
    frames = [
        (_prediction((32, 32)), FrameVerdict(2.0, False)),
        (_prediction((32, 32)), FrameVerdict(4.0, True, "expected error 2.00 mm > 1 mm: x",
                                             "extrapolation_px")),
        (_prediction((32, 32), low_confidence=True, fallback="floor",
                     confidence_reason="fallback floor: why"), FrameVerdict(float("nan"), False)),
        (_prediction((32, 32)), FrameVerdict(1.0, False)),
    ]
    with file_recording(out) as rec:
        logger = RecordingLogger(rec, methods=["mrc"], shape=(32, 32),
                                 confidence=ConfidencePolicy(), pixel_spacing_mm=spacing)
        logger.log_setup()
        logger.log_confidence_threshold(len(frames))
        for i, (pred, verdict) in enumerate(frames):
            logger.log_frame(i, np.zeros((32, 32), np.uint8))
            logger.log_prediction("mrc", i, pred, verdict)
    rows = _rows(out)
    p = MethodPaths("mrc")
    scale = 1.0 if spacing is None else spacing
    series = _per_frame(rows[p.expected_error(unit)], "Scalars:scalars")
    got = [np.ravel(series[i])[0] for i in range(4)]
    np.testing.assert_allclose(got, [2.0 * scale, 4.0 * scale, np.nan, 1.0 * scale])
    threshold = _per_frame(rows[confidence_threshold(unit)], "Scalars:scalars")
    assert {float(np.ravel(v)[0]) for v in threshold.values()} == {3.0 if spacing is None
                                                                   else 1.0}
    classes = _classes(rows[p.roadmap])
    low, ok = ClassId.LOW_CONFIDENCE_ROADMAP, ClassId.ROADMAP
    assert [classes[i] for i in range(4)] == [{0, ok}, {0, low}, {0, low}, {0, ok}]
    badge = _per_frame(rows[p.low_confidence], "Boxes2D:labels")
    assert badge == {1: ["low confidence: expected error 2.00 mm > 1 mm: x"],
                     2: ["low confidence: fallback floor: why"]}
    assert sorted(_per_frame(rows[p.low_confidence], "Clear:is_recursive")) == [3]
    tier = _per_frame(rows[p.fallback_tier], "Scalars:scalars")
    assert [np.ravel(tier[i])[0] for i in range(4)] == [0.0, 0.0, 1.0, 0.0]


@pytest.mark.usefixtures("rerun_strict_mode")
def test_viewer_run_threshold_flag_reaches_the_recording(phantom_dir, tmp_path, capsys):
    out = tmp_path / "low.rrd"
    code, text, err = _cli(viewer_main, ["run", phantom_dir, "--save", out,
                                         "--confidence-threshold-mm", "0.05"], capsys)
    assert code == 0, err
    rows = _rows(out)
    threshold = _per_frame(rows[confidence_threshold("mm")], "Scalars:scalars")
    assert {float(np.ravel(v)[0]) for v in threshold.values()} == {0.05}
    p = MethodPaths("mrc")
    flag = _per_frame(rows[p.low_confidence_flag], "Scalars:scalars")
    n = sum(np.ravel(v)[0] == 1.0 for v in flag.values())  # every frame, contrasted too
    assert n > 0 and f"{n} low-confidence (expected error > 0.05 mm)" in text
    assert "> 0.05 mm (P(error > 0.05 mm) = " in _text(rows[p.events])


def test_viewer_run_refuses_a_mm_threshold_without_spacing(small_phantom, tmp_path, capsys):
    npy = tmp_path / "seq.npy"
    np.save(npy, small_phantom.frames[:20])
    out = tmp_path / "x.rrd"
    code, _, err = _cli(viewer_main, ["run", npy, "--mask", "auto", "--save", out,
                                      "--confidence-threshold-mm", "1"], capsys)
    assert code == 1 and err.count("\n") == 1
    assert err.startswith("mrc-viewer: error: --confidence-threshold-mm: the sequence has no "
                          "pixel spacing")
    assert list(tmp_path.iterdir()) == [npy]
