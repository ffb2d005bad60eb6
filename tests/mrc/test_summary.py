"""One count of every frame's roadmap state (mrc/summary.py), the same on every surface.

The shared 12-frame XA run, one of its frames blanked and run without the
fallback tiers (``--no-fallback``), has every frame contrasted and loses tracking on some
of them: those frames are counted by the command
line, ``OUT.npz``, the recording's summary, the app's summary, the batch table and the
DICOM, PNG and MP4 exports alike.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from mrc.cli import main as mrc_main
from mrc.errors import InputError
from mrc.io.runs import load_run
from mrc.summary import LOST_TEXT, count_frames, frame_counts
from tests.conftest import require_shared_data

XA = ("xa", "XA-MONO2-8-12x-catheter.dcm")


# --------------------------------------------------------------------------- unit


def test_counts_add_up_over_every_frame() -> None:
    lost = np.array([1, 0, 0, 1, 0, 0, 1, 0], bool)
    low = np.array([1, 1, 0, 0, 1, 0, 0, 1], bool)  # frame 0 is lost: counted as lost
    tiers = np.array(["floor", "floor", "", "", "", "", "global", "phase"])
    c = count_frames(lost, contrast_frames=(0, 1, 2, 3), low_confidence=low, fallback=tiers)
    assert (c.n_frames, c.n_live, c.n_contrast) == (8, 4, 4)
    assert (c.n_lost, c.n_lost_live, c.n_lost_contrast) == (3, 1, 2)
    assert (c.n_low_confidence, c.n_low_confidence_live, c.n_low_confidence_contrast) == (3, 2, 1)
    assert c.n_fallback == 2 and c.n_expected_error == 1  # floor on 1, phase on 7; 4 by error
    assert dict(c.tiers) == {"floor": 1, "phase": 1}  # 'global' is on a lost frame
    assert c.n_confident + c.n_low_confidence + c.n_lost == c.n_frames
    assert c.lost_frames == (0, 3, 6)
    assert c.lost_text() == "3 of 8 frames lost (1 live, 2 contrasted)"
    assert c.low_confidence_text() == ("3 low-confidence (2 live, 1 contrasted; 1 by the "
                                       "expected error only, 2 fallback: 1 floor, 1 phase)")
    doc = c.to_dict()
    assert doc["n_lost"] == 3 and doc["tiers"] == {"floor": 1, "phase": 1}
    json.dumps(doc)


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"low_confidence": np.zeros(3, bool)}, r"shape \(4,\) like lost"),
    ({"fallback": np.array(["", ""])}, r"shape \(4,\) like lost"),
    ({"contrast_frames": (0, 4)}, r"contrast_frames: \[4\] fall outside 0..3"),
])
def test_bad_arrays_are_refused(kwargs, match) -> None:
    with pytest.raises(InputError, match=match):
        count_frames(np.zeros(4, bool), **kwargs)


# --------------------------------------------------------------------------- surfaces


@pytest.fixture(scope="module")
def xa_run(tmp_path_factory) -> tuple[Path, Path, str]:
    """``mrc compensate`` of the shared XA file: (source, OUT.npz, what it printed)."""
    import contextlib
    import io
    import warnings

    import pydicom
    from pydicom.uid import ExplicitVRLittleEndian

    folder = tmp_path_factory.mktemp("xa")
    ds = pydicom.dcmread(require_shared_data(*XA))
    frames = ds.pixel_array.copy()
    # One blank frame (the detector's output lost): nothing can be tracked in it, and the
    # contrast phase is still every frame.
    frames[10] = 128
    ds.PixelData = frames.tobytes()
    ds.file_meta.TransferSyntaxUID = ExplicitVRLittleEndian
    src = folder / "xa-noisy.dcm"
    with warnings.catch_warnings():  # the 1994 file's own UIDs are not conformant
        warnings.simplefilter("ignore", UserWarning)
        ds.save_as(src, enforce_file_format=True)
    out = folder / "out.npz"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert mrc_main(["compensate", str(src), "--method", "mrc", "--no-fallback",
                         "--out", str(out)]) == 0
    return src, out, buf.getvalue()


def _expected(out: Path):
    run, _ = load_run(out)
    lost = run.lost
    contrast = np.zeros(len(lost), bool)
    contrast[list(run.contrast_frames)] = True
    return run, int(lost.sum()), int((lost & ~contrast).sum()), int((lost & contrast).sum())


def test_the_fixture_loses_contrasted_frames(xa_run) -> None:
    _, out, _ = xa_run
    _, n_lost, _, n_contrast = _expected(out)
    assert n_lost > 0 and n_contrast > 0, "the test needs lost contrast-phase frames"


def test_cli_line_and_out_npz(xa_run) -> None:
    _, out, printed = xa_run
    run, n, n_live, n_contrast = _expected(out)
    t = len(run.lost)
    assert f"{n} of {t} frames lost ({n_live} live, {n_contrast} contrasted)" in printed
    with np.load(out, allow_pickle=False) as z:
        assert (int(z["n_frames"]), int(z["n_lost"]), int(z["n_lost_live"]),
                int(z["n_lost_contrast"])) == (t, n, n_live, n_contrast)
        low = run.low_confidence & ~run.lost
        assert int(z["n_low_confidence"]) == int(low.sum())
    assert frame_counts(run).n_lost == n


def _summary_text(path: Path) -> str:
    import rerun as rr

    from mrc_viewer.record.entities import SUMMARY

    texts = []
    for chunk in rr.chunk.RrdReader(path).stream():
        if chunk.entity_path == SUMMARY:
            batch = chunk.to_record_batch()
            for name, col in zip(batch.schema.names, batch.columns, strict=True):
                if name.endswith("text"):
                    texts += [str(v) for v in col.to_pylist()]
    return "\n".join(texts)


@pytest.mark.usefixtures("rerun_strict_mode")
def test_recording_summary(xa_run, tmp_path: Path, capsys) -> None:
    from mrc_viewer.cli import main as viewer_main

    src, out, _ = xa_run
    run, n, n_live, n_contrast = _expected(out)
    rrd = tmp_path / "xa.rrd"
    assert viewer_main(["run", str(src), "--method", "mrc", "--no-fallback",
                                "--save", str(rrd)]) == 0
    printed = capsys.readouterr().out
    t = len(run.lost)
    assert f"| {n} of {t} ({n_live} / {n_contrast}) |" in _summary_text(rrd)
    assert f"{n} of {t} frames lost ({n_live} live, {n_contrast} contrasted)" in printed


def test_app_summary(xa_run, tmp_path: Path) -> None:
    from mrc.inputs import build_config
    from mrc_viewer.app.live import run_live
    from mrc_viewer.app.loading import load_input
    from mrc_viewer.app.session import new_session
    from mrc_viewer.app.summary import run_summary


    src, out, _ = xa_run
    run, n, n_live, n_contrast = _expected(out)
    s = new_session(tmp_path / "app")
    load_input(s, src)
    list(run_live(s, "mrc", build_config("robust", fallback=False)))
    t = len(run.lost)
    assert np.array_equal(s.run.lost, run.lost)
    text = run_summary(s)
    assert f"{n} of {t} frames lost ({n_live} live, {n_contrast} contrasted)" in text


def test_batch_table(xa_run, tmp_path: Path) -> None:
    pytest.importorskip("pyarrow")
    from mrc.batch import discover_runs, read_table
    from mrc.batch.runner import make_tasks
    from mrc.batch.table import write_table
    from mrc.batch.task import run_task
    from mrc.config import MRCConfig

    src, out, _ = xa_run
    _, n, n_live, n_contrast = _expected(out)
    (task,) = make_tasks(discover_runs([src]), ["mrc"],
                         MRCConfig.robust().replace(fallback=False), tmp_path, preset="custom")
    row = run_task(task)
    assert row["status"] == "ok", row["error"]
    write_table([row], tmp_path)
    table = read_table(tmp_path).to_pylist()[0]
    assert (table["n_lost"], table["n_lost_live"], table["n_lost_contrast"]) == (
        n, n_live, n_contrast)
    meta = read_table(tmp_path).schema.field("n_lost").metadata
    assert b"every phase" in meta[b"description"]


def test_dicom_exports_mark_the_lost_frames(xa_run, tmp_path: Path) -> None:
    pytest.importorskip("highdicom")
    from mrc.pacs.dicom_out import export_dicom, read_segmentation_masks

    src, out, _ = xa_run
    run, n, n_live, n_contrast = _expected(out)
    review = {"reviewer": "Grey^Jane", "grade": 3, "comment": "", "flagged_frames": [],
              "method": "mrc"}
    res = export_dicom(out, src, tmp_path / "dcm", secondary_capture=True, review=review)
    t = len(run.lost)
    line = f"{n} of {t} frames lost ({n_live} live, {n_contrast} contrasted)"
    assert any(note.startswith(line) and "SEG frames are empty" in note and LOST_TEXT in note
               and "SR lists them" in note for note in res.notes), res.notes
    seg, sc, sr = res.datasets
    masks = read_segmentation_masks(seg)
    assert not masks[run.lost].any()
    np.testing.assert_array_equal(masks[~run.lost], run.masks[~run.lost])
    rgb = sc.pixel_array  # (T, H, W, 3)
    red = (rgb[..., 0] == 255) & (rgb[..., 1] == 40) & (rgb[..., 2] == 40)
    border = red[:, 0, :].mean(axis=1)  # the red frame drawn around a lost frame
    assert (border[run.lost] > 0.9).all() and (border[~run.lost] < 0.5).all()
    lost_1based = [int(i) + 1 for i in np.flatnonzero(run.lost)]
    value = next(str(item.TextValue) for item in sr.ContentSequence
                 if item.ConceptNameCodeSequence[0].CodeValue == "MRC-LOST")
    assert f"({n} of {t} frames: {n_live} live, {n_contrast} contrasted)" in value
    assert value.startswith(str(lost_1based[0]))


def test_png_and_mp4_frames_mark_the_lost_frames(xa_run, monkeypatch) -> None:
    """The PNG and MP4 exports draw ExportFrames.render: red frame and LOST_TEXT."""
    from mrc.io import load_sequence
    from mrc_viewer import display
    from mrc_viewer.exports import prepare_export

    src, out, _ = xa_run
    run, _, _, _ = _expected(out)
    badges: list[str] = []
    real_badge = display._badge
    monkeypatch.setattr(display, "_badge",
                        lambda img, text, *a: (badges.append(text), real_badge(img, text, *a)))
    plan = prepare_export(out, load_sequence(src))
    for i in range(len(run.lost)):
        badges.clear()
        img = plan.render(i)
        red = tuple(img[0, img.shape[1] // 2]) == display.LOST_COLOR
        assert red == bool(run.lost[i]), i
        assert (LOST_TEXT in badges) == bool(run.lost[i]), (i, badges)
    assert re.fullmatch(r"NO ROADMAP \(tracking lost\)", LOST_TEXT)
