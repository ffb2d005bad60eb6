import csv
import re

import numpy as np
import pytest

from mrc.cli import main
from mrc.io.runs import load_run


def _run(argv, capsys):
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_phantom_compensate_evaluate_round_trip(tmp_path, capsys):
    seq = tmp_path / "seq"
    code, out, _ = _run(
        ["phantom", seq, "--seed", "3", "--frames", "24", "--contrast", "10"], capsys
    )
    assert code == 0 and "wrote 24 frames" in out
    assert sorted(p.name for p in seq.iterdir())[:2] == ["fov.png", "frame_0000.png"]
    run_path = tmp_path / "run.npz"
    code, out, _ = _run(["compensate", seq, "--out", run_path], capsys)
    assert code == 0 and "MD" in out and "R " in out and "ms/frame" in out
    run, spacing = load_run(run_path)
    assert run.masks.shape == (24, 512, 512) and run.ms_per_frame.shape == (24,)
    assert spacing == pytest.approx(0.35, rel=0.5)
    with np.load(run_path) as z:
        assert z["masks"].dtype == np.uint8 and z["vascular_flows"].shape[0] == 24
    code, out, _ = _run(["evaluate", run_path, seq, "--csv", tmp_path / "scores.csv"], capsys)
    assert code == 0 and "MD" in out
    with open(tmp_path / "scores.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 14 and {"frame", "phase", "md_mm", "r"} <= set(rows[0])
    assert all(r["phase"] == "live" for r in rows)
    # The bytes: CRLF line ends (the csv module's), as the file has always had them.
    raw = (tmp_path / "scores.csv").read_bytes()
    assert raw.startswith(b"frame,phase,lost,low_confidence,md_mm,r,expected_error_mm,"
                          b"confidence_reason\r\n10,live,False,False,")
    assert raw.endswith(b"\r\n") and raw.count(b"\r\n") == 15 == raw.count(b"\n")


def test_flags_override_phantom_defaults_and_no_gof(tmp_path, capsys, phantom_dir):
    out_path = tmp_path / "r.npz"
    code, _, _ = _run(
        [
            "compensate",
            phantom_dir,
            "--contrast-frames",
            "0-11",
            "--reference",
            "5",
            "--no-gof",
            "--out",
            out_path,
        ],
        capsys,
    )
    assert code == 0
    run, _ = load_run(out_path)
    assert run.contrast_frames == tuple(range(12)) and run.reference == 5
    assert run.config["gof"] is False


def test_auto_mask_is_saved_next_to_the_run(tmp_path, capsys, phantom_dir):
    out_path = tmp_path / "auto.npz"
    code, out, _ = _run(["compensate", phantom_dir, "--mask", "auto", "--out", out_path], capsys)
    assert code == 0 and "segmented automatically" in out
    assert (tmp_path / "auto-mask.png").is_file()


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["compensate", "{tmp}/missing"], "no such file"),
        (["compensate", "{seq}", "--reference", "99"], "out of range"),
        (["compensate", "{seq}", "--reference", "30"], "not one of the contrasted frames"),
        (["compensate", "{seq}", "--reference", "x"], "expected a frame index"),
        (["compensate", "{seq}", "--contrast-frames", "9-3"], "ends before it starts"),
        (["compensate", "{seq}", "--contrast-frames", "0-1"], "at least 3"),
        (["compensate", "{seq}", "--mask", "{tmp}/small.png"], "mask"),
        (["compensate", "{seq}", "--mask", "{tmp}/empty.png"], "empty"),
        (["compensate", "{seq}", "--method", "nosuch"], "unknown method"),
        (["compensate", "{seq}", "--rho-th", "2"], "rho_th"),
        (["evaluate", "{tmp}/nope.npz", "{seq}"], "run file not found"),
        (["compensate", "{tmp}/ragged.npy"], r"\(T, H, W\)"),
        (["compensate", "{seq}", "--confidence-threshold-mm", "0"],
         "--confidence-threshold-mm: expected a positive number of mm"),
        (["compensate", "{seq}", "--confidence-threshold-mm", "nan"],
         "--confidence-threshold-mm: expected a positive number of mm"),
        (["compensate", "{seq}", "--no-confidence", "--confidence-threshold-mm", "1"],
         "--confidence-threshold-mm: cannot be used with --no-confidence"),
        (["compensate", "{seq}", "--confidence-probability", "1"],
         r"--confidence-probability: expected a probability p in \(0, 1\) .*got 1\.0$"),
        (["compensate", "{seq}", "--confidence-probability", "0"],
         r"--confidence-probability: expected a probability p in \(0, 1\)"),
        (["compensate", "{seq}", "--confidence-probability", "nan"],
         r"--confidence-probability: expected a probability p in \(0, 1\)"),
        (["compensate", "{seq}", "--confidence-hold", "-1"],
         "--confidence-hold: expected an int >= 0, got -1$"),
        (["compensate", "{seq}", "--no-confidence", "--confidence-probability", "0.1"],
         "--confidence-probability: cannot be used with --no-confidence"),
        (["compensate", "{seq}", "--no-confidence", "--confidence-hold", "2"],
         "--confidence-hold: cannot be used with --no-confidence"),
    ],
)
def test_bad_inputs_are_one_line_errors(argv, match, tmp_path, capsys, phantom_dir):
    import cv2

    cv2.imwrite(str(tmp_path / "small.png"), np.full((10, 10), 255, np.uint8))
    cv2.imwrite(str(tmp_path / "empty.png"), np.zeros((512, 512), np.uint8))
    np.save(tmp_path / "ragged.npy", np.zeros((64, 64), np.uint8))
    argv = [a.format(tmp=tmp_path, seq=phantom_dir) for a in argv]
    code, _, err = _run(argv, capsys)
    assert code == 1
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mrc: error:")
    assert re.search(match, lines[0]), lines[0]
    assert "Traceback" not in err


def test_phantom_on_a_real_background_and_fallback_counts(tmp_path, capsys):
    from tests.conftest import textured_image

    # A background with the texture statistics of nothing in particular (no shared data).
    bg = np.stack([textured_image(512, seed=s, sigma=4.0)[64:576, 64:576] for s in range(3)])
    np.save(tmp_path / "bg.npy", bg)
    seq = tmp_path / "seq"
    code, out, _ = _run(
        ["phantom", seq, "--frames", "24", "--contrast", "10", "--background",
         tmp_path / "bg.npy", "--background-frames", "0-2"],
        capsys,
    )
    assert code == 0 and "wrote 24 frames of 512x512" in out
    import json

    assert json.loads((seq / "meta.json").read_text())["real_background"] is True
    # The paper preset: on this smooth synthetic texture the robust preset's
    # forward-backward check drops nearly every track and the frames are lost instead.
    code, out, err = _run(
        ["compensate", seq, "--preset", "paper", "--rho-th", "0.99999", "--out",
         tmp_path / "r.npz"], capsys
    )
    assert code == 0, err
    assert "the model fell back (floor)" in out
    # every frame is counted (mrc.summary.frame_counts): 14 live and 10 contrasted
    m = re.search(r"(\d+) low-confidence \(14 live, (\d+) contrasted; 0 by the expected error "
                  r"only, (\d+) fallback: ([^)]*)\)", out)
    assert m, out
    tiers = dict(t.split(" ")[::-1] for t in m[4].split(", "))
    assert int(m[1]) == 14 + int(m[2]) == int(m[3]) == sum(map(int, tiers.values())), out
    assert set(tiers) <= {"floor", "affine"}, out
    run, _ = load_run(tmp_path / "r.npz")
    assert run.low_confidence[run.live_frames].all()
    code, _, err = _run(
        ["compensate", seq, "--preset", "paper", "--rho-th", "0.99999", "--no-fallback", "--out",
         tmp_path / "s.npz"],
        capsys,
    )
    assert code == 1 and "no (vascular, non-vascular) corner pair" in err
    code, _, err = _run(["phantom", tmp_path / "x", "--background", tmp_path / "bg.npy",
                         "--background-frames", "0-9"], capsys)
    assert code == 1 and "--background-frames" in err


def test_auto_choices_are_explained(tmp_path, capsys):
    from tests.conftest import require_shared_data

    dcm = require_shared_data("xa", "XA-MONO2-8-12x-catheter.dcm")
    code, out, err = _run(
        ["compensate", dcm, "--reference", "auto", "--mask", "auto", "--contrast-frames",
         "auto", "--out", tmp_path / "xa.npz"],
        capsys,
    )
    assert code == 0, err
    assert "no contrast injection found" in out  # why every frame was taken
    assert "of the image)" in out and (tmp_path / "xa-mask.png").is_file()


def test_a_damaged_truth_fails_before_the_run(tmp_path, capsys, phantom_dir, monkeypatch):
    import shutil

    import mrc.cli

    seq = tmp_path / "ph"
    shutil.copytree(phantom_dir, seq)
    (seq / "truth.npz").write_bytes(b"garbage")

    def no_run(*_a, **_k):
        raise AssertionError("the run started before the truth was read")

    monkeypatch.setattr(mrc.cli, "run_sequence", no_run)
    code, _, err = _run(["compensate", seq, "--out", tmp_path / "r.npz"], capsys)
    assert code == 1 and "truth.npz" in err and err.count("\n") == 1
    assert not (tmp_path / "r.npz").exists()


def test_phantom_refuses_a_foreign_folder_before_any_work(tmp_path, capsys, monkeypatch):
    import mrc.phantom

    def no_work(*_a, **_k):
        raise AssertionError("the phantom was made before OUT_DIR was checked")

    monkeypatch.setattr(mrc.phantom, "make_phantom", no_work)
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "notes.txt").write_text("keep me")
    code, _, err = _run(["phantom", folder], capsys)
    assert code == 1 and "neither empty nor a phantom folder" in err
    assert (folder / "notes.txt").read_text() == "keep me"


def test_the_alarm_flags_reach_the_run_and_its_summary(tmp_path, capsys, phantom_dir):
    """--confidence-probability (p) and --confidence-hold go to the run loop, OUT.npz and
    the printed rule; a smaller p gives a larger expected error (a higher quantile)."""
    runs = {}
    for p, hold in ((0.05, 3), (0.5, 0)):
        out_path = tmp_path / f"p{p}.npz"
        code, out, err = _run(
            ["compensate", phantom_dir, "--confidence-threshold-mm", "0.5",
             "--confidence-probability", p, "--confidence-hold", hold, "--out", out_path],
            capsys,
        )
        assert code == 0, err
        rule = ("alarm: a roadmap is flagged when its error is above 0.5 mm with probability "
                f"{p:.0%}")
        assert rule in out, out
        assert (f"a flag holds {hold} frames unless the expected error falls to 0.25 mm"
                if hold else "; no hold") in out, out
        with np.load(out_path) as z:
            assert float(z["confidence_probability"]) == p
            assert int(z["confidence_hold_frames"]) == hold
            assert float(z["confidence_threshold_mm"]) == 0.5
        runs[p], _ = load_run(out_path)
    live = runs[0.05].live_frames
    high, low = runs[0.05].expected_error_px[live], runs[0.5].expected_error_px[live]
    ok = np.isfinite(high) & np.isfinite(low)
    assert ok.sum() >= len(live) // 2
    assert (high[ok] > low[ok]).all()


def test_the_default_alarm_is_printed(tmp_path, capsys, phantom_dir):
    code, out, err = _run(["compensate", phantom_dir, "--method", "static", "--out",
                           tmp_path / "s.npz"], capsys)
    assert code == 0, err
    assert ("alarm: a roadmap is flagged when its error is above 1 mm with probability 20% or "
            "more (also a fallback tier without an expected error of its own, or a signal "
            "beyond the calibrated range); a flag holds "
            "8 frames unless the expected error falls to 0.5 mm") in out, out
    code, out, err = _run(["compensate", phantom_dir, "--method", "static", "--no-confidence",
                           "--out", tmp_path / "n.npz"], capsys)
    assert code == 0, err
    assert "alarm: off: no expected error, only fallback frames are flagged" in out


def test_mrc_viewer_run_takes_the_alarm_flags(tmp_path, capsys, phantom_dir, monkeypatch):
    """The run flags are shared (mrc/cli/_run_args.py): the recorder gets p and the hold,
    the rule is printed, a bad value is one line naming the flag."""
    pytest.importorskip("rerun")
    import mrc_viewer.record.recorder as recorder
    from mrc_viewer.cli import main as viewer_main

    policies = []
    real = recorder.record_run

    def spy(*args, **kwargs):
        policies.append(kwargs["confidence"])
        return real(*args, **kwargs)

    monkeypatch.setattr(recorder, "record_run", spy)
    code = viewer_main(["run", str(phantom_dir), "--method", "static", "--save",
                        str(tmp_path / "r.rrd"), "--confidence-probability", "0.1",
                        "--confidence-hold", "2"])
    out = capsys.readouterr().out
    assert code == 0
    (policy,) = policies
    assert (policy.probability, policy.hold_frames, policy.threshold_mm) == (0.1, 2, 1.0)
    assert ("alarm: a roadmap is flagged when its error is above 1 mm with probability 10% or "
            "more" in out), out
    assert "a flag holds 2 frames" in out
    code = viewer_main(["run", str(phantom_dir), "--method", "static", "--save",
                        str(tmp_path / "s.rrd"), "--confidence-hold", "-3"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and err == ["mrc-viewer: error: --confidence-hold: expected an int >= 0, "
                                 "got -3"]
    assert len(policies) == 1
