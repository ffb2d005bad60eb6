"""Evaluation on real runs without ground truth (``mrc evaluate-real``)."""

from __future__ import annotations

import argparse
import csv
import math
from functools import partial

import numpy as np
import pytest

from mrc.cli.evaluate_real import add_evaluate_real_parser
from mrc.errors import InputError, MRCError
from mrc.experiments.real import (
    default_split,
    evaluate_real,
    save_overlay,
    write_csv,
)
from mrc.methods import parse_labels
from tests.conftest import require_shared_data

RCA = ("xa-rca-fodicom", "HasFragmentSequence.dcm")
# The first 46 frames of the RCA run: 18 before the contrast, 28 contrasted (fast enough).
RCA_FRAMES = 46


@pytest.fixture(scope="module")
def rca_frames() -> np.ndarray:
    from mrc.io import load_sequence

    seq = load_sequence(require_shared_data(*RCA))
    assert seq.pixel_spacing_mm is None
    return seq.frames[:RCA_FRAMES]


@pytest.fixture(scope="module")
def rca_eval(rca_frames):
    return evaluate_real(rca_frames, keep_masks=True)


def _rows(path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="mrc")
    add_evaluate_real_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return int(args.func(args))


def test_default_split_takes_the_first_part_of_the_phase():
    train, test = default_split(range(10, 20))
    assert train == (10, 11, 12, 13) and test == tuple(range(14, 20))
    assert default_split(range(4)) == ((0, 1, 2), (3,))
    with pytest.raises(InputError, match=r"^train: .*only 3 frames"):
        default_split(range(3))


def test_method_labels():
    labels = partial(parse_labels, expand_all=True)
    assert labels("all") == ("mrc", "gated", "static", "wssd", "crd", "gpr", "dense")
    assert labels("mrc,mrc-robust,mrc") == ("mrc", "mrc-robust")
    with pytest.raises(InputError, match=r"^methods: unknown method 'nope'; expected 'all' or"):
        labels("mrc,nope")
    with pytest.raises(InputError, match=r"^methods: expected 'all' or one or more of .*none"):
        labels(" ,")


def test_rca_defaults_train_in_phase_test_after(rca_eval):
    ev = rca_eval
    phase = set(ev.phase)
    assert ev.phase_kind == "rise" and 14 <= min(phase) <= 22
    assert set(ev.train) <= phase and len(ev.train) >= 3
    assert ev.reference in ev.train
    assert min(ev.test) > max(ev.train) and set(ev.test) <= phase
    assert ev.unit == "px" and ev.pixel_spacing_mm is None
    assert "not a ground truth" in ev.segmentation
    assert ev.reference_mask.any() and ev.truth_masks.shape[0] == len(ev.scored)
    for label in ("mrc", "static"):
        res = ev.get(label)
        assert res is not None and res.ok, res
        assert [s.frame for s in res.scores] == list(ev.test)
        assert all(s.unit == "px" for s in res.scores)
    mrc = ev.get("mrc").summary
    assert math.isfinite(mrc.md_mean) and 0 <= mrc.r_mean <= 1
    assert ev.ratio_to_static("static") == pytest.approx(1.0)
    assert math.isfinite(ev.ratio_to_static("mrc"))
    assert any("MD in pixels" in n for n in ev.notes)
    text = "\n".join(ev.lines())
    assert "mrc" in text and "MD/static" in text


def test_rca_choices_are_those_of_a_run(rca_frames, rca_eval):
    """evaluate-real's field of view, contrast phase, reference (among its training frames)
    and masks are mrc.inputs' steps, as mrc compensate and the app choose them."""
    from mrc.inputs import (
        resolve_contrast_frames,
        resolve_field_of_view,
        resolve_reference,
        segment_frame,
    )

    ev = rca_eval
    fov, note = resolve_field_of_view(rca_frames, "auto")
    assert note in ev.notes
    phase_frames, phase, _ = resolve_contrast_frames(rca_frames, "auto", fov_mask=fov)
    assert ev.phase == tuple(phase_frames) and ev.phase_kind == phase.kind
    reference, _ = resolve_reference(rca_frames, "auto", ev.train, energy=phase.energy,
                                     fov_mask=fov)
    assert ev.reference == reference
    assert f"reference frame {reference} picked automatically among the training frames" \
        in ev.notes
    contrasted = sorted(set(ev.phase) | set(ev.train) | set(ev.test))
    np.testing.assert_array_equal(
        ev.reference_mask, segment_frame(rca_frames, reference, contrasted, fov_mask=fov)[0])
    k = ev.scored[-1]
    np.testing.assert_array_equal(
        ev.truth_masks[-1], segment_frame(rca_frames, k, contrasted, fov_mask=fov)[0])


def test_rca_overlay_image(tmp_path, rca_frames, rca_eval):
    import cv2

    out = save_overlay(tmp_path / "o.png", rca_frames, rca_eval)
    img = cv2.imread(str(out))
    h, w = rca_frames.shape[1:]
    assert img.shape[1:] == (4 * w, 3) and img.shape[0] > h


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"train": "0-7", "test": "7-13"}, r"^test: frame\(s\) 7 are also training frames"),
        ({"train": "0-1", "test": "8-13"}, r"^train: need at least 3 training frames, got 2"),
        ({"train": "0-7", "test": "8-99"}, r"^test: frame 40 is out of range for 40 frames"),
        ({"train": [-1, 0, 1], "test": [5]}, r"^train: frame -1 is out of range"),
        ({"train": "0-7", "test": []}, r"^test: no test frame"),
        ({"train": "0-7", "test": "8-13", "reference": 9}, r"^reference: frame 9 is not one of"),
        ({"train": "0-7", "test": "8-13", "methods": "nope"}, r"^methods: unknown method"),
    ],
)
def test_bad_ranges_raise_input_error(small_phantom, kwargs, match):
    with pytest.raises(InputError, match=match):
        evaluate_real(small_phantom, **kwargs)


def test_no_frame_left_to_test(small_phantom):
    # The phantom's phase is 0-13: nothing contrasted comes after a training set 8-13.
    with pytest.raises(InputError, match=r"^test: no contrasted frame after the training"):
        evaluate_real(small_phantom.frames, train="8-13", contrast_frames="0-13")


def test_phantom_explicit_split_and_csv(tmp_path, small_phantom):
    ev = evaluate_real(
        small_phantom, train="0-7", test=range(8, 14), methods=("mrc", "crd"), reference=5
    )
    assert ev.train == tuple(range(8)) and ev.test == tuple(range(8, 14))
    assert ev.reference == 5 and ev.unit == "mm"
    assert [r.label for r in ev.results] == ["mrc", "crd", "static"]  # static: the yardstick
    crd = ev.get("crd")
    assert crd.status in ("ok", "not applicable") and (crd.ok or crd.reason)
    for label in ("mrc", "static"):
        res = ev.get(label)
        assert res.ok and len(res.scores) == len(ev.scored) >= 5
        assert math.isfinite(res.summary.md_mean)
    # The automatic "truth" roughly agrees with the phantom's exact masks.
    for j, k in enumerate(ev.scored):
        truth, exact = ev.truth_masks[j], small_phantom.true_masks[k]
        assert (truth & exact).sum() > 0.5 * truth.sum()

    out = write_csv(tmp_path / "rows.csv", ev)
    rows = _rows(out)
    assert {r["method"] for r in rows} == {"mrc", "crd", "static"}
    mrc_rows = [r for r in rows if r["method"] == "mrc"]
    assert [int(r["frame"]) for r in mrc_rows] == list(ev.scored)
    assert "md_mm" in rows[0] and "static_md_mm" in rows[0]
    assert not list(tmp_path.glob(".*.tmp"))
    # The bytes: CRLF line ends, a method that did not run on a row of its own.
    raw = out.read_bytes()
    assert raw.startswith(b"method,status,frame,lost,low_confidence,expected_error_mm,md_mm,r,"
                          b"md_back_mm,static_md_mm,ms,reason\r\nmrc,ok,8,")
    assert raw.count(b"\r\n") == len(rows) + 1 == raw.count(b"\n")
    if not crd.ok:
        assert f"\r\ncrd,{crd.status},,,,,,,,,,".encode() in raw


def test_roadmaps_are_those_of_the_run_loop(small_phantom):
    # evaluate-real has no predict loop of its own: its roadmaps are mrc compensate's.
    from mrc.run import run_sequence

    ev = evaluate_real(small_phantom, train="0-7", test="8-13", methods="mrc", reference=5,
                       keep_masks=True)
    spacing = small_phantom.pixel_spacing_mm
    run = run_sequence(small_phantom.frames, reference=5, contrast_frames=range(8),
                       mask=ev.reference_mask, method="mrc", fov_mask=small_phantom.fov_mask,
                       pixel_spacing_mm=spacing)
    mrc = ev.get("mrc")
    assert mrc.ok and len(ev.scored) >= 5
    for j, k in enumerate(ev.scored):
        assert np.array_equal(mrc.masks[j], run.masks[k]), k
    # ... and so is the expected error of each scored frame (mm with the phantom's spacing)
    np.testing.assert_allclose(mrc.expected_error,
                               run.expected_error_px[list(ev.scored)] * spacing)
    assert mrc.over_threshold == tuple(
        k for k in ev.scored if run.expected_error_px[k] * spacing > 1.0)
    assert mrc.low_confidence == tuple(k for k in ev.scored if run.fallback[k])


def test_expected_error_of_the_test_frames(tmp_path, small_phantom):
    ev = evaluate_real(small_phantom, train="0-7", test="8-13", methods="mrc", reference=5)
    mrc, static = ev.get("mrc"), ev.get("static")
    assert len(mrc.expected_error) == len(ev.scored)
    ok = [k not in mrc.lost for k in ev.scored]
    assert np.all(np.isfinite(np.asarray(mrc.expected_error)[ok]))
    assert 0 < mrc.expected_error_mean < 5  # mm: a phantom's small motion
    # the static roadmap's estimate: its shift around the vessels (mrc.confidence)
    assert np.isfinite(static.expected_error).all() and static.expected_error_mean >= 0
    text = "\n".join(ev.lines())
    mrc_line = next(line for line in ev.lines() if " mrc " in line)
    assert f"expected error {mrc.expected_error_mean:.2f} mm (" in mrc_line
    assert "over 1 mm)" in mrc_line and "expected error" in text.split(" static ")[1]
    rows = _rows(write_csv(tmp_path / "rows.csv", ev))
    got = [float(r["expected_error_mm"]) for r in rows if r["method"] == "mrc"]
    np.testing.assert_allclose(got, mrc.expected_error, atol=1e-4)
    got = [float(r["expected_error_mm"]) for r in rows if r["method"] == "static"]
    np.testing.assert_allclose(got, static.expected_error, atol=1e-4)


def test_cli_end_to_end(tmp_path, small_phantom, capsys):
    # A half-size copy of the phantom keeps the command quick.
    path = tmp_path / "half.npy"
    np.save(path, np.ascontiguousarray(small_phantom.frames[:, ::2, ::2]))
    out = tmp_path / "real.csv"
    rc = _cli(
        [
            "evaluate-real",
            str(path),
            "--train",
            "0-7",
            "--test",
            "8-11",
            "--method",
            "mrc,static",
            "--pixel-mm",
            "0.7",
            "--csv",
            str(out),
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "train 0-7" in text and "MD/static" in text and f"wrote {out}" in text
    rows = _rows(out)
    assert len(rows) == 2 * 4 and "md_mm" in rows[0]


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["--train", "0-9", "--test", "3"], r"^--train: frame 4 is out of range for 4 frames"),
        (["--train", "0-2", "--test", "3", "--method", "nope"], r"^--method: unknown method"),
        (["--train", "0-2", "--test", "2-3"], r"^--test: frame\(s\) 2 are also training"),
        (["--train", "0-2", "--test", "3", "--reference", "3"], r"^--reference: frame 3 is not"),
    ],
)
def test_cli_errors_name_the_flags(tmp_path, small_phantom, argv, match):
    path = tmp_path / "half.npy"
    np.save(path, np.ascontiguousarray(small_phantom.frames[:4, ::2, ::2]))
    with pytest.raises(MRCError, match=match):
        _cli(["evaluate-real", str(path), *argv])


def test_xa_run_without_injection_reports_crd_not_applicable():
    from mrc.io import load_sequence

    seq = load_sequence(require_shared_data("xa", "XA-MONO2-8-12x-catheter.dcm"))
    ev = evaluate_real(seq, methods=("crd",))
    assert ev.phase_kind == "uniform" and ev.phase == tuple(range(12))
    assert ev.train == (0, 1, 2, 3, 4) and ev.test == tuple(range(5, 12))
    assert "vesselness" in ev.segmentation
    assert any("vesselness alone" in n for n in ev.notes)
    crd = ev.get("crd")
    assert crd.status == "not applicable" and "diaphragm" in crd.reason
    assert ev.get("static").ok and math.isnan(ev.ratio_to_static("crd"))
    assert any("not applicable" in line for line in ev.lines())


@pytest.mark.parametrize(
    ("outputs", "match"),
    [
        (lambda src, d: ["--csv", str(src)], r"--csv is the input"),
        (lambda src, d: ["--csv", str(d / "a"), "--image", str(d / "a")],
         r"--image and --csv are the same file"),
        (lambda src, d: ["--image", str(d)], r"--image is an existing folder"),
        (lambda src, d: ["--csv", str(d / "missing" / "a.csv")], r"--csv"),
    ],
)
def test_cli_checks_the_outputs_before_any_work(tmp_path, outputs, match):
    from mrc.io.paths import OutputError

    # Not a sequence at all: reading it would fail, so the output check must come first.
    src = tmp_path / "not-a-sequence.npy"
    src.write_bytes(b"junk")
    with pytest.raises(OutputError, match=match):
        _cli(["evaluate-real", str(src), *outputs(src, tmp_path)])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["not-a-sequence.npy"]


def test_the_gated_method_on_an_in_memory_beating_phantom():
    """evaluate_real with a Phantom object reads its R waves for the gated method."""
    from mrc.phantom import make_phantom

    ph = make_phantom(seed=0, n_frames=24, n_contrast=10, heart_rate_bpm=72.0)
    ev = evaluate_real(ph, train="0-5", test="6-9", methods="gated,static")
    gated = ev.get("gated")
    assert gated is not None and gated.ok, gated
    assert any("cardiac phase from the phantom" in n for n in ev.notes), ev.notes


def test_mask_fusion_over_the_training_frames_only(small_phantom):
    """``mask_fusion`` fuses the reference mask over the training frames (never a test
    frame), and every method starts from it: the static roadmap is that mask."""
    base = evaluate_real(small_phantom, train="0-9", test="10-13", methods="static",
                         reference=5, keep_masks=True)
    ev = evaluate_real(small_phantom, train="0-9", test="10-13", methods="static",
                       reference=5, keep_masks=True, mask_fusion=4)
    note = [n for n in ev.notes if n.startswith("vessel mask fused over 4 filled frames")]
    assert len(note) == 1 and note[0].endswith("(training frames only)")
    assert not any("fused" in n for n in base.notes)
    assert not (base.reference_mask & ~ev.reference_mask).any()
    static = ev.get("static")
    assert np.array_equal(static.masks[0], ev.reference_mask)
