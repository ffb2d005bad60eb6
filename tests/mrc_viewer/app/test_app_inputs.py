"""One input, one clean state (mrc_viewer.app.loading): a load takes every automatic choice
from mrc.inputs.resolve_run_inputs, replaces everything of the previous input, and a load
that fails leaves the previous input whole; the page says so in words."""

from __future__ import annotations

import re
import shutil
from types import SimpleNamespace

import numpy as np
import pytest
import rerun.blueprint as rrb
from scipy import ndimage

import mrc_viewer.app.loading as loading
from mrc.errors import InputError, MRCError, OutputError
from mrc.inputs import build_config, resolve_run_inputs
from mrc.io import load_sequence
from mrc.summary import frame_counts
from mrc_viewer.app.controller import NEXT_RUN_NOTE, AppController, viewer_mask_edit
from mrc_viewer.app.cursor import set_cursor, toggle_flag
from mrc_viewer.app.editing import set_reference, suggest_mask, toggle_component
from mrc_viewer.app.live import run_live
from mrc_viewer.app.loading import load_input, load_uploads
from mrc_viewer.app.registry import RunQueue, SessionRegistry
from mrc_viewer.app.session import INPUT_FIELDS, ViewSettings, new_session
from mrc_viewer.app.summary import count_line, lost_lines, run_summary
from mrc_viewer.app.updates import LOADED
from mrc_viewer.app.view import set_layers, set_window
from mrc_viewer.record.entities import MethodPaths

REQUEST = SimpleNamespace(session_hash=None)


@pytest.fixture(scope="module")
def cines(tmp_path_factory, small_phantom):
    """Three plain cines (no stored reference or mask): the phantom, the phantom mirrored
    (same size, other vessels) and the phantom cropped to another frame size."""
    folder = tmp_path_factory.mktemp("cines")
    frames = small_phantom.frames
    paths = {"a": folder / "cine-a.npy", "mirrored": folder / "cine-mirrored.npy",
             "small": folder / "cine-small.npy"}
    np.save(paths["a"], frames)
    np.save(paths["mirrored"], np.ascontiguousarray(frames[:, :, ::-1]))
    np.save(paths["small"], np.ascontiguousarray(frames[:, 40:440, 20:468]))
    return paths


def _worked_on(s) -> None:
    """Everything a user does to an input: a mask edit, another reference, a flag, the
    cursor, a custom window and a layer."""
    labels, _ = ndimage.label(s.mask)
    rows, cols = np.nonzero(labels == 1)
    toggle_component(s, cols[0], rows[0])
    set_reference(s, next(f for f in s.contrast_frames if f != s.reference))
    toggle_flag(s, 3)
    set_cursor(s, 5)
    set_window(s, "custom", 100.0, 50.0)
    set_layers(s, corners=True)


def test_second_input_never_gets_the_first_inputs_mask(tmp_path, cines):
    s = new_session(tmp_path)
    load_input(s, cines["a"])
    first_mask = s.mask.copy()
    _worked_on(s)
    assert s.mask_undo and s.flags and s.view.preset == "custom"
    load_input(s, cines["mirrored"])
    expected = resolve_run_inputs(load_sequence(cines["mirrored"]), score_contrast=True)
    # the vessel response, the mask and every note are those of the new input
    np.testing.assert_array_equal(s.response.image, expected.response.image)
    np.testing.assert_array_equal(s.mask, expected.mask)
    assert not np.array_equal(s.mask, first_mask)
    assert s.mask_source.startswith("automatic, ")
    assert s.notes == list(expected.notes)
    assert any("vessel mask segmented automatically" in n for n in s.notes)
    assert s.reference == expected.reference
    assert s.contrast_frames == expected.contrast_frames
    # nothing of the first input is left: undo steps, flags, cursor, run, view
    assert s.mask_undo == [] and s.flags == set() and s.cursor is None and s.run is None
    assert s.view == ViewSettings.for_input(has_truth=False)
    suggest_mask(s)  # "suggest the mask again" gives the new input's mask too
    np.testing.assert_array_equal(s.mask, expected.mask)
    assert "chosen: vessel mask segmented automatically" in s.status()


def test_a_different_frame_size_loads_and_runs(tmp_path, phantom_dir, cines):
    s = new_session(tmp_path)
    load_input(s, phantom_dir)
    load_input(s, cines["small"])
    assert s.seq.frames.shape[1:] == (400, 448)
    assert s.mask.shape == s.response.image.shape == s.display.shape[1:] == (400, 448)
    list(run_live(s, "mrc", build_config()))
    assert s.run.masks.shape[1:] == (400, 448)


def test_failed_load_leaves_the_previous_input_whole(tmp_path, phantom_dir, monkeypatch):
    s = new_session(tmp_path)
    load_input(s, phantom_dir)
    toggle_flag(s, 2)
    before = s.input_state()
    saved = s.mask_path.read_bytes()
    bad = tmp_path / "broken.dcm"
    bad.write_bytes(b"not a dicom")
    with pytest.raises(MRCError, match=r"broken\.dcm"):
        load_input(s, bad)
    assert all(getattr(s, k) is before[k] for k in INPUT_FIELDS)
    assert s.mask_path.read_bytes() == saved
    # a failure after the choices were made (the mask cannot be saved) puts it all back

    def full_disk(*args, **kwargs):
        raise OutputError("mask file: no space left on the device")

    monkeypatch.setattr(loading, "set_mask", full_disk)
    with pytest.raises(OutputError, match="no space"):
        load_input(s, phantom_dir)
    assert all(getattr(s, k) is before[k] for k in INPUT_FIELDS)


def test_failed_upload_keeps_the_loaded_uploads_files(tmp_path, cines):
    s = new_session(tmp_path / "root")
    src = tmp_path / "up.npy"
    src.write_bytes(cines["a"].read_bytes())
    load_uploads(s, [src])
    loaded = s.source
    bad = tmp_path / "bad.npy"
    bad.write_bytes(b"no array")
    with pytest.raises(MRCError):
        load_uploads(s, [bad])
    assert s.source == loaded and (tmp_path / "root").joinpath(loaded).is_file()
    assert len(list(s.workdir.glob("upload-*"))) == 1  # the refused one went
    again = tmp_path / "again.npy"
    again.write_bytes(cines["mirrored"].read_bytes())
    load_uploads(s, [again])
    assert s.source != loaded and len(list(s.workdir.glob("upload-*"))) == 1


def test_no_load_while_a_run_is_in_progress(tmp_path, phantom_dir, cines):
    s = new_session(tmp_path)
    load_input(s, phantom_dir)
    s.running = True
    with pytest.raises(InputError, match="a run is in progress on seq0"):
        load_input(s, cines["a"])
    assert s.seq.name == "seq0"


def test_the_page_says_which_input_is_still_loaded(tmp_path, phantom_dir):
    ctl = AppController(root=tmp_path, registry=SessionRegistry(tmp_path), runs=RunQueue())
    s = ctl.registry.new(None)
    shutil.copytree(phantom_dir, tmp_path / "seq0")
    out = ctl.on_path(s, "seq0", REQUEST, progress=None)
    assert "**seq0**: 40 frames" in out[1] and s.preview_due
    assert list(ctl.stream_preview(s, REQUEST))  # the new input's preview, once
    assert not list(ctl.stream_preview(s, REQUEST))
    (tmp_path / "broken.dcm").write_bytes(b"not a dicom")
    with pytest.warns(UserWarning, match=r"broken\.dcm"):
        out = ctl.on_path(s, "broken.dcm", REQUEST, progress=None)
    assert out[1].startswith("**Error:** ") and "still loaded, unchanged: **seq0**" in out[1]
    assert not s.preview_due and not list(ctl.stream_preview(s, REQUEST))  # viewer as is
    assert all(update is not None and update.get("__type__") == "update" and len(update) == 1
               for update in out[2:])  # every control skipped: the page keeps the input


def test_summary_counts_add_up_and_match_the_cli(tmp_path, small_phantom):
    """The phantom with its last 6 live frames blank (the shutter closed), on the paper
    preset (no fallback): frames without a roadmap, their reason and advice; and a frame
    rate the file does not give."""
    import dataclasses

    from mrc.phantom import write_phantom

    frames = small_phantom.frames.copy()
    frames[-6:] = 128
    write_phantom(dataclasses.replace(small_phantom, frames=frames), tmp_path / "blank")
    s = new_session(tmp_path)
    load_input(s, tmp_path / "blank")
    list(run_live(s, "mrc", build_config("paper")))
    s.seq = dataclasses.replace(s.seq, frame_time_ms=None)  # e.g. a folder of frames
    text = run_summary(s)
    c = frame_counts(s.run.results["mrc"])  # what the command line counts
    assert c.n_lost_live == 6
    assert count_line(c) in text
    got = re.search(r"frames: \*\*(\d+)\*\* = (\d+) contrasted \(training\) \+ (\d+) live; "
                    r"(\d+) of \d+ frames lost \((\d+) live, (\d+) contrasted\); (\d+) with a "
                    r"roadmap: (\d+) confident, (\d+) low-confidence", text)
    n, n_c, n_l, n_lost, lost_l, lost_c, n_r, n_ok, n_low = map(int, got.groups())
    assert (n, n_c, n_l, n_lost, lost_l, lost_c, n_low) == (
        c.n_frames, c.n_contrast, c.n_live, c.n_lost, c.n_lost_live, c.n_lost_contrast,
        c.n_low_confidence)
    assert n == n_c + n_l == n_ok + n_low + n_lost and n_r == n_ok + n_low
    assert "acquisition frame rate unknown" in text and "nan" not in text
    why = [line for line in lost_lines(s.run) if "no roadmap on" in line]
    assert sum(int(re.search(r"no roadmap on (\d+) frame", w)[1]) for w in why) == c.n_lost
    assert all("; try: " in w for w in why)
    lost_frame = int(np.flatnonzero(s.run.lost)[0])
    assert s.run.lost_reason[lost_frame]  # the engine's reason, kept per frame
    assert str(s.run.lost_reason[lost_frame]) in text


def test_lost_lines_group_reasons_and_advise():
    run = SimpleNamespace(
        lost=np.array([0, 1, 1, 1, 0], bool), live=np.array([0, 1, 1, 1, 1], bool),
        lost_reason=np.array(["", "only 12% non-vascular corners tracked (minimum 30%)",
                              "only 9% non-vascular corners tracked (minimum 30%)",
                              "only 20% of the vascular corners predicted (minimum 50%)", ""],
                             dtype=object))
    lines = lost_lines(run)
    assert len(lines) == 2
    assert lines[0].startswith("**no roadmap on 2 frame(s)** (1-2): only 12% non-vascular")
    assert "could not be followed" in lines[0] and "lower rho_th" in lines[1]
    run.lost = np.zeros(5, bool)
    assert lost_lines(run) == []


def test_mask_clicks_say_what_happened(tmp_path, phantom_dir):
    s = new_session(tmp_path)
    load_input(s, phantom_dir)
    suggest_mask(s)  # the automatic mask: a click beside a vessel finds that vessel
    labels, _ = ndimage.label(s.mask)
    ring = ndimage.binary_dilation(labels == 1, iterations=2) & ~s.mask
    row, col = np.argwhere(ring)[0]
    edits, undo, mask = s.mask_edits, len(s.mask_undo), s.mask.copy()
    text = toggle_component(s, col, row)
    assert text.startswith("mask unchanged: ") and "already in the mask" in text
    assert s.mask_edits == edits and len(s.mask_undo) == undo  # no undo step
    np.testing.assert_array_equal(s.mask, mask)
    rows, cols = np.nonzero(labels == 1)
    text = toggle_component(s, cols[0], rows[0])
    assert text.startswith(f"mask: dropped the component at ({cols[0]}, {rows[0]}), "
                           f"-{int((labels == 1).sum())} pixels")
    assert not viewer_mask_edit(s, cols[0], rows[0]).startswith(NEXT_RUN_NOTE)  # no run
    list(run_live(s, "static", build_config()))
    text = viewer_mask_edit(s, cols[0], rows[0])
    assert text.startswith(NEXT_RUN_NOTE)  # after a run: the edit is the next run's


def test_reattach_restores_the_view_and_the_review_form(tmp_path, phantom_dir):
    ctl = AppController(root=tmp_path, registry=SessionRegistry(tmp_path), runs=RunQueue())
    s = ctl.registry.new(None)
    load_input(s, phantom_dir)
    list(run_live(s, "static", build_config()))
    set_window(s, "custom", 120.0, 60.0, invert=True)
    set_layers(s, corners=True, style="outline", opacity=0.3)
    assert "review saved" in ctl.on_save(s, "dr-a", 1.5, "too far off", REQUEST)[1]
    out = ctl.on_attach(s.session_id, REQUEST)
    values = dict(zip(LOADED, out[3:], strict=True))
    assert values["layers"]["value"] == ["corners", "true vessels (phantom)"]
    assert (values["style"]["value"], values["opacity"]["value"]) == ("outline", 0.3)
    assert (values["window"]["value"], values["center"]["value"],
            values["width"]["value"], values["invert"]["value"]) == ("custom", 120.0, 60.0, True)
    assert (values["reviewer"]["value"], values["grade"]["value"],
            values["comment"]["value"]) == ("dr-a", 1.5, "too far off")
    assert "static" in values["summary"]


def test_a_zip_or_a_folder_of_frames_is_named_after_itself(tmp_path, small_phantom):
    import zipfile

    import cv2

    run = tmp_path / "run7"
    run.mkdir()
    for i, frame in enumerate(small_phantom.frames[:20]):
        cv2.imwrite(str(run / f"run7_{i:03d}.png"), frame)
    archive = tmp_path / "LCA run 7.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        for f in sorted(run.glob("*.png")):
            zf.write(f, f"run7/{f.name}")  # a folder inside the archive
        zf.writestr("__MACOSX/run7/._run7_000.png", b"resource fork")
    s = new_session(tmp_path / "root")
    (tmp_path / "root" / "data").mkdir()
    shutil.copy(archive, tmp_path / "root" / "data" / "run.zip")
    load_uploads(s, [archive])  # moved into the session, then unpacked there
    assert s.seq.name == "LCA_run_7" and s.n_frames == 20 and not archive.exists()
    names = [f.name for f in sorted(run.glob("*.png"))]
    copies = []
    for f in sorted(run.glob("*.png")):
        copies.append(tmp_path / "picked" / f.name)
        copies[-1].parent.mkdir(exist_ok=True)
        shutil.copy(f, copies[-1])
    load_uploads(s, copies, names=names)  # several files picked: one folder
    assert s.seq.name == "run7" and len(list(s.workdir.glob("upload-*"))) == 1
    load_input(s, tmp_path / "root" / "data" / "run.zip")  # the path box takes a zip too
    assert s.seq.name == "run" and (tmp_path / "root" / "data" / "run.zip").is_file()
    bad = tmp_path / "evil.zip"
    with zipfile.ZipFile(bad, "w") as zf:
        zf.writestr("../../outside.png", b"x")
    with pytest.raises(InputError, match="outside the archive"):
        load_uploads(s, [bad])
    assert s.seq.name == "run" and not (tmp_path / "outside.png").exists()
    bomb = tmp_path / "big.zip"
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("a.png", b"\0" * 2_000_000)
    with pytest.raises(InputError, match="over the limit"):
        load_uploads(s, [bomb], max_bytes=1_000_000)


def test_dicom_export_is_offered_for_a_dicom_input_only(tmp_path, phantom_dir):
    from mrc_viewer.app.outputs import export_dicom_objects
    from mrc_viewer.app.updates import loaded_updates

    s = new_session(tmp_path)
    load_input(s, phantom_dir)
    values = dict(zip(LOADED, loaded_updates(s), strict=True))
    assert values["dicom_btn"]["visible"] is False and values["stow_box"]["visible"] is False
    list(run_live(s, "static", build_config()))
    with pytest.raises(InputError, match="not loaded from DICOM"):
        export_dicom_objects(s)
    s.seq.metadata["SOPClassName"] = "X-Ray Angiographic Image Storage"
    assert dict(zip(LOADED, loaded_updates(s), strict=True))["dicom_btn"]["visible"] is True


def test_reading_layout_gives_the_live_views_most_of_the_viewer(tmp_path, phantom_dir):
    from mrc_viewer.app.live import run_blueprint

    s = new_session(tmp_path)
    load_input(s, phantom_dir)
    assert s.view.layout == "reading"  # the default
    for methods in (["mrc"], ["mrc", "static"]):
        root = run_blueprint(s, methods).root_container
        shares = root.column_shares
        assert type(root).__name__ == "Horizontal" and len(shares) == len(methods) + 1
        assert sum(shares[:-1]) / sum(shares) >= 2 / 3  # the whole height, >= 2/3 width
        live = [v.name for v in root.contents[:-1]]
        assert live == [f"live · {m}" for m in methods]
        # beside them: the reference, the expected error and the frames marked on the time
        # axis without a roadmap or with a low-confidence one
        flags = root.contents[-1].contents[-1]
        assert isinstance(flags, rrb.TimeSeriesView) and flags.contents == [
            e for m in methods for e in (MethodPaths(m).lost_flag,
                                         MethodPaths(m).low_confidence_flag)]
    set_layers(s, layout="debugging")
    root = run_blueprint(s, ["mrc"]).root_container
    assert type(root).__name__ == "Vertical"  # the recordings' layout, every series
    with pytest.raises(InputError, match="layout: expected one of reading, debugging"):
        set_layers(s, layout="poster")


def test_true_vessels_are_offered_for_a_phantom_only(tmp_path, phantom_dir, cines):
    from mrc_viewer.app.updates import loaded_updates

    s = new_session(tmp_path)
    load_input(s, cines["a"])  # a plain cine: no truth
    values = dict(zip(LOADED, loaded_updates(s), strict=True))
    assert "true vessels (phantom)" not in values["layers"]["choices"]
    assert values["layers"]["value"] == [] and not s.view.layers.truth
    list(run_live(s, "static", build_config()))
    live = run_blueprint_views(s)
    assert all("/live/truth" not in str(v.contents) for v in live)
    load_input(s, phantom_dir)
    values = dict(zip(LOADED, loaded_updates(s), strict=True))
    assert "true vessels (phantom)" in values["layers"]["choices"]
    assert values["layers"]["value"] == ["true vessels (phantom)"]


def run_blueprint_views(s):
    """The live views of the session's run blueprint."""
    from mrc_viewer.app.live import run_blueprint

    return run_blueprint(s).root_container.contents[:len(s.run.methods)]


def test_the_empty_viewer_says_what_to_load(tmp_path, phantom_dir):
    import rerun as rr

    ctl = AppController(root=tmp_path, registry=SessionRegistry(tmp_path), runs=RunQueue())
    s = ctl.registry.new(None)
    chunks = list(ctl.stream_attached(s, REQUEST))  # a page opened before any load
    assert chunks and s.view.kind == "welcome"
    path = tmp_path / "welcome.rrd"
    path.write_bytes(b"".join(chunks))
    reader = rr.chunk.RrdReader(path)
    texts = [r["TextDocument:text"][0] for c in reader.stream() if c.entity_path == "/welcome"
             for r in c.to_record_batch().to_pylist()]
    assert texts and texts[0].startswith("## No sequence loaded") and "Load a sequence" in texts[0]
    assert reader.blueprints()  # its own layout: the text, not the viewer's start page
    load_input(s, phantom_dir)
    assert s.view.kind == "" and list(ctl.stream_preview(s, REQUEST)) == []  # not due yet
    s.preview_due = True
    assert list(ctl.stream_preview(s, REQUEST)) and s.view.kind == "preview"
