"""The app's callbacks without a browser (mrc_viewer.app_session, mrc_viewer.review)."""

from __future__ import annotations

import csv
import dataclasses
import json

import cv2
import numpy as np
import pytest
import rerun as rr

import mrc_viewer.app.loading as loading
from mrc.config import MRCConfig
from mrc.errors import InputError, MRCError, SequenceError
from mrc.inputs import build_config, resolve_run_inputs
from mrc.io import load_mask
from mrc.summary import frame_counts
from mrc_viewer.app.cursor import frame_of_time, set_cursor, toggle_flag, toggle_flag_at_cursor
from mrc_viewer.app.editing import (
    apply_painting,
    editor_value,
    set_contrast_range,
    set_reference,
    suggest_mask,
    toggle_component,
    upload_mask,
)
from mrc_viewer.app.live import (
    AUTO_LABEL,
    available_methods,
    method_choices,
    preview_recording,
    run_blueprint,
    run_live,
)
from mrc_viewer.app.loading import load_demo, load_input, load_uploads
from mrc_viewer.app.outputs import export_session, save_session_review
from mrc_viewer.app.session import describe_error, new_session
from mrc_viewer.app.summary import confidence_line, run_summary
from mrc_viewer.app.uploads import (
    MASK_SUFFIXES,
    check_upload_name,
    discard_uploads,
    resolve_user_path,
)
from mrc_viewer.record.sinks import partial_path
from mrc_viewer.review import main as review_main
from mrc_viewer.review import merge_reviews


def _rows_per_entity(rrd) -> dict[str, int]:
    """Rows logged on the timelines (static rows left out) to each entity path of a recording."""
    rows: dict[str, int] = {}
    for chunk in rr.chunk.RrdReader(str(rrd)).store().stream():
        if chunk.is_static:  # e.g. a series' style, logged once
            continue
        path = str(chunk.entity_path)
        rows[path] = rows.get(path, 0) + chunk.num_rows
    return rows


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """One loaded demo session (the built-in phantom), shared by the read-only tests."""
    s = new_session(tmp_path_factory.mktemp("app"))
    load_demo(s)
    return s


@pytest.fixture(scope="module")
def ran(tmp_path_factory, phantom_dir):
    """A session that loaded the phantom folder (breathing only) and ran the default
    method: the automatic choice, which is MRC on this phantom."""
    root = tmp_path_factory.mktemp("apprun")
    s = new_session(root)
    load_input(s, phantom_dir)
    chunks = list(run_live(s, config=build_config()))
    return s, chunks


@pytest.fixture(scope="module")
def beating_dir(tmp_path_factory):
    """A phantom beating at 72 bpm on top of its breathing (seed 1, 30 frames), as a folder
    whose meta.json holds its R waves."""
    from mrc.phantom import make_phantom, write_phantom

    out = tmp_path_factory.mktemp("beating") / "beat"
    write_phantom(make_phantom(seed=1, heart_rate_bpm=72, n_frames=30), out)
    return out


def test_load_demo_suggests_reference_contrast_and_mask(demo):
    assert demo.seq.frames.shape == (40, 512, 512)
    assert demo.reference in demo.contrast_frames
    assert demo.phase.energy.shape == (40,)
    assert demo.mask.any() and demo.mask_path.is_file()
    assert demo.truth.masks.shape == demo.seq.frames.shape  # the phantom's ground truth
    assert "reference frame 6" in demo.status()


def test_load_phantom_folder_and_auto_reference(tmp_path, phantom_dir, small_phantom):
    s = new_session(tmp_path)
    text = load_input(s, phantom_dir)
    assert s.contrast_frames == tuple(small_phantom.contrast_frames)
    assert f"reference frame {small_phantom.reference}" in text
    # a plain array has no stored reference: detected phase and pick_reference
    np.save(tmp_path / "cine.npy", small_phantom.frames)
    s2 = new_session(tmp_path)
    load_input(s2, tmp_path / "cine.npy")
    assert s2.contrast_frames == s2.phase.frames
    assert s2.reference in s2.contrast_frames
    # the notes are those of the command line's policy (mrc.inputs.resolve_run_inputs)
    expected = resolve_run_inputs(s2.seq, score_contrast=True)
    assert s2.notes == list(expected.notes) and s2.reference == expected.reference
    assert any(f"reference frame {s2.reference} picked automatically" in n for n in s2.notes)


def test_bad_file_gives_the_loader_message(tmp_path):
    bad = tmp_path / "broken.dcm"
    bad.write_bytes(b"not a dicom at all")
    s = new_session(tmp_path)
    with pytest.raises(SequenceError) as info:
        load_input(s, bad)
    text = describe_error(info.value)
    assert "broken.dcm" in text and "\n" not in text and "Traceback" not in text
    assert not s.loaded


def test_describe_error_of_unexpected_exception():
    assert describe_error(RuntimeError("boom")).startswith("unexpected error (RuntimeError")


def test_describe_error_shows_no_server_path():
    text = describe_error(InputError(
        "/srv/app/mrc-sessions/0123abcd/input/run.dcm: folder holds 2 DICOM files; 1/2 ok"))
    assert text == "run.dcm: folder holds 2 DICOM files; 1/2 ok"


def test_path_traversal_rejected(tmp_path, phantom_dir):
    root = tmp_path / "work"
    root.mkdir()
    (root / "inside.npy").write_bytes(b"")
    with pytest.raises(InputError, match="outside the app's working folder"):
        resolve_user_path(root, "../")
    with pytest.raises(InputError, match="outside the app's working folder"):
        resolve_user_path(root, str(phantom_dir))
    (root / "link").symlink_to(phantom_dir)
    with pytest.raises(InputError, match="outside"):
        resolve_user_path(root, "link")
    assert resolve_user_path(root, "inside.npy") == (root / "inside.npy").resolve()
    with pytest.raises(SequenceError, match="no such file"):
        resolve_user_path(root, "missing.dcm")
    with pytest.raises(InputError, match="NUL byte or a control character"):
        resolve_user_path(root, "inside.npy\x00.png")
    with pytest.raises(InputError, match="control character"):
        resolve_user_path(root, "in\tside.npy")
    other = new_session(root)  # another session's files cannot be opened by path
    (other.workdir / "input").mkdir()
    (other.workdir / "input" / "cine.npy").write_bytes(b"")
    for text in ("mrc-sessions", f"mrc-sessions/{other.session_id}/input/cine.npy"):
        with pytest.raises(InputError, match="sessions' own folders"):
            resolve_user_path(root, text)


def test_upload_moves_into_session_and_limits_size(tmp_path, small_phantom):
    src = tmp_path / "up" / "..x y.npy"
    src.parent.mkdir()
    np.save(src, small_phantom.frames[:20])
    s = new_session(tmp_path / "root")
    load_uploads(s, [src])
    stored = next(s.workdir.glob("upload-*")) / "x_y.npy"
    assert stored.is_file() and s.source == str(stored)
    assert not src.exists()  # moved, not copied: a large cine is not stored twice
    assert s.seq.frames.shape[0] == 20
    np.save(src, small_phantom.frames[:20])
    with pytest.raises(InputError, match="over the limit"):
        load_uploads(s, [src], max_bytes=10)
    assert src.is_file() and stored.is_file()  # nothing moved
    with pytest.raises(InputError, match="same name"):
        load_uploads(s, [src, src], names=["a b.npy", "a_b.npy"])


@pytest.mark.parametrize(("name", "match"), [
    ("", "no name"),
    ("run\x00.dcm", "NUL byte or a control character"),
    ("run\x1b[31m.dcm", "control character"),
    ("line\nbreak.png", "control character"),
    ("../../etc/passwd.png", "is a path"),
    ("..\\boot.ini.png", "is a path"),
    ("..", "is a path"),
    ("notes.txt", "not a type the app reads"),
    ("page.html", "not a type the app reads"),
])
def test_upload_names_refused(name, match):
    with pytest.raises(InputError, match=match):
        check_upload_name(name)


@pytest.mark.parametrize("name", ["IM0001", "run1.DCM", "cine.mp4", "f.npz", "frame_01.tif",
                                  "..x y.npy"])
def test_upload_names_accepted(name):
    assert check_upload_name(name) == name


def test_mask_upload_names_are_images_only():
    assert check_upload_name("m.png", suffixes=MASK_SUFFIXES) == "m.png"
    with pytest.raises(InputError, match="not a type"):
        check_upload_name("m.npy", suffixes=MASK_SUFFIXES)


def test_discard_uploads_only_inside_gradio_folder(tmp_path):
    gradio = tmp_path / "mrc-sessions" / ".gradio" / "abc123"
    gradio.mkdir(parents=True)
    inside, outside = gradio / "x.dcm", tmp_path / "keep.dcm"
    inside.write_bytes(b"x")
    outside.write_bytes(b"x")
    assert discard_uploads(tmp_path, [inside, outside]) == 1
    assert not inside.exists() and not gradio.exists() and outside.is_file()


def test_reference_and_contrast_range(tmp_path, phantom_dir):
    s = new_session(tmp_path)
    load_input(s, phantom_dir)
    suggest_mask(s)  # automatic mask: it follows the reference
    set_reference(s, 9)
    assert s.reference == 9 and s.mask_source.startswith("automatic")
    with pytest.raises(InputError, match="not one of the contrasted frames"):
        set_reference(s, 30)
    set_contrast_range(s, 2, 5)
    assert s.contrast_frames == (2, 3, 4, 5) and s.reference == 5
    with pytest.raises(InputError, match="at least 3"):
        set_contrast_range(s, 4, 5)
    with pytest.raises(InputError, match=r"first contrasted frame \(9\) is after the last"):
        set_contrast_range(s, 9, 3)  # never swapped silently
    assert s.contrast_frames == (2, 3, 4, 5)


def test_mask_threshold_component_toggle_and_autosave(tmp_path, phantom_dir):
    s = new_session(tmp_path)
    load_input(s, phantom_dir)
    suggest_mask(s)
    base = s.mask.copy()
    suggest_mask(s, threshold=s.response.threshold * 2)
    assert s.mask.sum() < base.sum()
    suggest_mask(s, threshold=s.response.threshold, min_size=s.min_size)
    np.testing.assert_array_equal(s.mask, base)
    # drop the component under a click, then add it back by clicking it again
    from scipy import ndimage

    labels, _ = ndimage.label(s.mask)
    rows, cols = np.nonzero(labels == 1)
    x, y = cols[len(cols) // 2], rows[len(rows) // 2]
    toggle_component(s, x, y)
    assert not s.mask[y, x] and s.mask.sum() == base.sum() - (labels == 1).sum()
    saved = load_mask(s.mask_path, s.seq.frames.shape)
    np.testing.assert_array_equal(saved, s.mask)  # autosaved, complete
    assert len(list((s.workdir / "mask-history").glob("mask-*.png"))) >= 1
    toggle_component(s, x, y)
    assert s.mask[y, x]
    np.testing.assert_array_equal(s.mask, base)  # the component comes back whole
    sizes = np.bincount(labels.ravel())[1:]
    rows, cols = np.nonzero(labels == np.argmin(sizes) + 1)  # also a small, grown one
    x, y = cols[len(cols) // 2], rows[len(rows) // 2]
    toggle_component(s, x, y)
    toggle_component(s, x, y)
    np.testing.assert_array_equal(s.mask, base)
    with pytest.raises(InputError, match="outside"):
        toggle_component(s, 9999, 3)


def test_painting_merges_layers(tmp_path, phantom_dir):
    s = new_session(tmp_path)
    load_input(s, phantom_dir)
    value = editor_value(s)
    layer = value["layers"][0]
    assert layer.shape == (512, 512, 4)
    np.testing.assert_array_equal(layer[..., 3] > 0, s.mask)
    painted = layer.copy()
    cv2.rectangle(painted, (10, 10), (30, 30), (255, 60, 40, 255), -1)  # brush
    painted[s.mask & (np.arange(512)[:, None] < 256)] = 0  # eraser on the top half
    extra = np.zeros_like(layer)
    extra[100:105, 400:405] = (0, 0, 255, 200)
    apply_painting(s, {"background": value["background"], "layers": [painted, extra],
                       "composite": None})
    assert s.mask[20, 20] and s.mask[102, 402]
    assert not s.mask[:256][value["layers"][0][:256, :, 3] > 0].any()
    np.testing.assert_array_equal(load_mask(s.mask_path, (512, 512)), s.mask)
    with pytest.raises(InputError, match="nothing to apply"):
        apply_painting(s, {"background": None, "layers": [], "composite": None})


def test_upload_mask_and_wrong_size(tmp_path, phantom_dir):
    s = new_session(tmp_path)
    load_input(s, phantom_dir)
    good = tmp_path / "m.png"
    m = np.zeros((512, 512), np.uint8)
    m[200:220, 100:300] = 255
    cv2.imwrite(str(good), m)
    upload_mask(s, good)
    assert s.mask.sum() == 20 * 200 and s.mask_source.startswith("uploaded")
    bad = tmp_path / "small.png"
    cv2.imwrite(str(bad), np.zeros((64, 64), np.uint8))
    with pytest.raises(SequenceError, match=r"differs from the frames' \(512, 512\)"):
        upload_mask(s, bad)


def test_preview_recording_streams_bytes_every_flush_s(demo, tmp_path):
    """Every ``flush_s`` seconds (0: after every frame; the end then adds nothing) and at
    the end."""
    chunks = list(preview_recording(demo, flush_s=0.0))
    assert len(chunks) == demo.n_frames and all(isinstance(c, bytes) for c in chunks)
    assert len(list(preview_recording(demo, flush_s=3600.0))) == 1


def test_run_produces_recording_and_predictions(ran):
    s, chunks = ran
    assert len(chunks) >= 3 and all(isinstance(c, bytes) for c in chunks)
    run = s.run
    assert run.recording.is_file() and not partial_path(run.recording).exists()
    assert run.masks.shape == s.seq.frames.shape and run.masks[-1].any()
    assert run.accuracy is not None and np.isfinite(run.accuracy.md_mean)
    assert "MD" in run_summary(s) and " R " in run_summary(s)
    rows = _rows_per_entity(run.recording)
    # one live image, true mask, roadmap and accuracy value per frame
    assert rows["/live/image"] == rows["/live/truth"] == s.n_frames
    assert rows["/methods/mrc/roadmap"] == rows["/methods/mrc/accuracy/r"] == s.n_frames


@pytest.mark.parametrize(("flush_s", "extra"), [(3600.0, 0), (0.0, None)])
def test_run_streams_at_set_up_first_frame_and_every_flush_s(tmp_path, phantom_dir, flush_s,
                                                             extra):
    """The bytes reach the viewer once set up (before learning), once the first frame is
    logged, then every ``flush_s`` seconds (0: after every frame) and at the end; never
    once fitted alone (the training goes with the first frame)."""
    s = new_session(tmp_path)
    load_input(s, phantom_dir)
    chunks = list(run_live(s, "mrc", build_config(), flush_s=flush_s))
    n_after_first = s.n_frames - 1 if extra is None else extra
    assert len(chunks) == 1 + 1 + n_after_first + 1
    assert all(chunks)


def test_run_plays_at_the_acquisition_rate(ran):
    """The run's blueprint plays the ``frame`` timeline at the acquisition rate, and every
    live frame also sits on the ``time`` timeline at its acquisition time (frame / rate)."""
    s, _ = ran
    assert s.fps and s.fps > 0
    panel = run_blueprint(s).time_panel
    assert panel.timeline == "frame" and panel.fps == pytest.approx(s.fps)
    times = {}
    for chunk in rr.chunk.RrdReader(str(s.run.recording)).store().stream():
        if chunk.entity_path == "/live/image" and not chunk.is_static:
            batch = chunk.to_record_batch()
            for f, t in zip(batch.column("frame").to_pylist(),
                            batch.column("time").to_pylist(), strict=True):
                times[f] = t.total_seconds()
    assert sorted(times) == list(range(s.n_frames))
    assert [times[i] for i in range(s.n_frames)] == pytest.approx(
        [i / s.fps for i in range(s.n_frames)], abs=1e-6)


def test_run_logs_its_live_frames_uncompressed_and_lossless(ran):
    """The run's live image is the display frame as it is (no PNG to encode per frame on
    the server, nor to decode in the viewer when it plays the run): every frame reads back
    pixel for pixel."""
    s, _ = ran
    frames = {}
    for chunk in rr.chunk.RrdReader(str(s.run.recording)).store().stream():
        if chunk.entity_path != "/live/image" or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        assert "Image:buffer" in batch.schema.names, batch.schema.names  # not an EncodedImage
        for f, buf in zip(batch.column("frame").to_pylist(),
                          batch.column("Image:buffer").to_pylist(), strict=True):
            frames[f] = np.asarray(buf[0], np.uint8).reshape(s.display.shape[1:])
    assert sorted(frames) == list(range(s.n_frames))
    assert all(np.array_equal(frames[i], s.display[i]) for i in frames)


def test_run_outcome_holds_the_run_result(ran):
    s, _ = ran
    run = s.run
    res = run.result
    assert res is run.results["mrc"] and res.method == "mrc"
    # the graded method's arrays are its result's, not copies
    assert run.masks is res.masks and run.lost is res.lost
    assert run.low_confidence is res.low_confidence
    assert run.confidence_reason is res.confidence_reason
    assert np.array_equal(run.expected_error, res.expected_error_px * s.seq.pixel_spacing_mm,
                          equal_nan=True)
    assert np.array_equal(np.flatnonzero(run.live), res.live_frames)
    # what the result does not keep: why a frame has no roadmap, one entry per frame
    assert run.lost_reason.shape == run.lost.shape
    assert all(bool(why) == lost for why, lost in zip(run.lost_reason, run.lost, strict=True))


def test_default_method_on_a_breathing_run_is_mrc_without_a_cardiac_phase(ran):
    s, _ = ran
    assert s.cardiac is not None and not s.cardiac.has_heartbeat
    assert "no heartbeat" in s.status()
    assert s.run.method == "mrc" and s.run.recording.name.endswith("-mrc.rrd")
    assert s.run.method_note.startswith("method auto: mrc (no heartbeat")
    assert s.run.method_note in run_summary(s).split("  \n")
    assert "/sequence/cardiac_phase" not in _rows_per_entity(s.run.recording)


def test_default_method_on_a_beating_run_is_gated_with_the_cardiac_phase(
        tmp_path, beating_dir, monkeypatch):
    from mrc.engine.gated import GatedCompensator

    phases: list = []  # the phase each of the gated method's predictions was given
    predict = GatedCompensator.predict

    def spy(self, frame, *args, **kwargs):
        phases.append(kwargs.get("phase"))
        return predict(self, frame, *args, **kwargs)

    monkeypatch.setattr(GatedCompensator, "predict", spy)
    s = new_session(tmp_path)
    status = load_input(s, beating_dir)
    assert "cardiac phase from the phantom's meta.json" in status
    assert s.cardiac.has_heartbeat
    list(run_live(s, config=build_config()))
    run = s.run
    assert run.method == "gated" and run.recording.name.endswith("-gated.rrd")
    assert run.method_note.startswith("method auto: gated (the run beats with the heart")
    assert run.method_note in run_summary(s).split("  \n")
    rows = _rows_per_entity(run.recording)
    assert rows["/sequence/cardiac_phase"] == s.n_frames
    assert rows["/methods/gated/roadmap"] == s.n_frames
    np.testing.assert_allclose(np.array(phases, float), s.cardiac.phase)  # every frame
    # The same sequence with MRC chosen by name: no cardiac phase, no method line.
    phases.clear()
    list(run_live(s, "mrc", build_config()))
    assert s.run.method == "mrc" and s.run.method_note == ""
    assert "method " not in run_summary(s)
    assert "/sequence/cardiac_phase" not in _rows_per_entity(s.run.recording)
    assert not phases


def test_gated_tiers_count_as_low_confidence_in_the_summary(ran):
    s, _ = ran
    res = s.run.results["mrc"]
    tiers = np.array(["shift", "phase", "image", *[""] * (len(res.lost) - 3)])
    low = res.low_confidence.copy()
    low[:3] = True
    res = dataclasses.replace(res, fallback=tiers, low_confidence=low)
    summary = dataclasses.replace(s.run.summary.methods[0], counts=frame_counts(res))
    text = confidence_line(dataclasses.replace(
        s.run, summary=dataclasses.replace(s.run.summary, methods=[summary])))
    assert "by tier: 1 image, 1 phase, 1 shift" in text


def test_method_choices_offer_automatic_first():
    choices = method_choices()
    assert choices[0] == (AUTO_LABEL, "auto") and "gated" in AUTO_LABEL
    assert [v for _, v in choices[1:]] == available_methods()
    assert "gated" in available_methods()


def test_a_run_needing_the_cardiac_phase_is_refused_when_it_failed(tmp_path, phantom_dir,
                                                                   monkeypatch):
    def fail(*args, **kwargs):
        raise InputError("frame_time_ms: expected a positive interval")

    monkeypatch.setattr(loading, "cardiac_phase", fail)
    s = new_session(tmp_path)
    status = load_input(s, phantom_dir)  # the sequence still loads
    assert "cardiac phase not estimated: frame_time_ms" in status and s.cardiac is None
    for method, compare in (("auto", ()), ("gated", ()), ("mrc", ("gated",))):
        with pytest.raises(InputError, match="need it: choose another method"):
            next(run_live(s, method, compare=compare))


def test_run_needs_a_mask_and_a_known_method(tmp_path, phantom_dir):
    s = new_session(tmp_path)
    with pytest.raises(InputError, match="no sequence loaded"):
        next(run_live(s))
    load_input(s, phantom_dir)
    with pytest.raises(InputError, match="unknown"):
        next(run_live(s, "nope"))
    s.mask = np.zeros_like(s.mask)
    with pytest.raises(InputError, match="empty"):
        next(run_live(s))


def test_build_config_default_is_the_robust_preset():
    assert build_config() == MRCConfig.robust() == MRCConfig.default()
    assert build_config("paper") == MRCConfig.paper()
    cfg = build_config("robust", rho_th=0.8, gof=False, vascular_corners=10)
    assert (cfg.rho_th, cfg.gof, cfg.max_vascular_corners, cfg.fb_max_error) == (
        0.8, False, 10, 1.0)
    with pytest.raises(MRCError, match="unknown preset"):
        build_config("fast")


def test_summary_shows_frames_and_engine_warnings(ran):
    s, _ = ran
    text = run_summary(s)
    live = np.flatnonzero(s.run.live)
    assert f"live frames {live[0]}-{live[-1]}" in text and "no roadmap (lost): " in text
    s.run = dataclasses.replace(s.run, warnings=("139 of 142 vascular corners will not be "
                                                 "predicted",))
    assert "**engine warning:** 139 of 142" in run_summary(s)


def test_flag_at_cursor(ran):
    s, _ = ran
    s.flags = set()
    set_cursor(s, 21.4)
    assert toggle_flag_at_cursor(s) == [21]
    set_cursor(s, 10_000)  # clamped to the last frame
    assert s.cursor == s.n_frames - 1
    s.flags = set()


def test_score_flags_export_and_merge(ran, tmp_path, capsys):
    s, _ = ran
    assert toggle_flag(s, 20) == [20]
    assert toggle_flag(s, 22) == [20, 22]
    assert toggle_flag(s, 22) == [20]
    with pytest.raises(InputError, match=r"steps of 0\.5"):
        save_session_review(s, "dr a", 4.2)
    with pytest.raises(InputError, match="reviewer"):
        save_session_review(s, " ", 4)
    js, cs = save_session_review(s, "dr a", 4.5, "good")
    assert js.parent == s.run.recording.parent
    doc = json.loads(js.read_text())
    assert doc["grade"] == 4.5 and doc["flagged_frames"] == [20] and doc["method"] == "mrc"
    with cs.open(newline="", encoding="utf-8") as fh:
        row = next(csv.DictReader(fh))
    assert row["reviewer"] == "dr a" and row["flagged_frames"] == "20"
    assert not list(js.parent.glob(".*.tmp"))  # atomic: no temporary left behind
    js2, _ = save_session_review(s, "dr b", 3.5)
    rows = merge_reviews([js, cs, js2])
    assert len(rows) == 1
    assert rows[0]["n_reviewers"] == 2 and rows[0]["mean_grade"] == pytest.approx(4.0)
    capsys.readouterr()
    table = tmp_path / "t.csv"
    assert review_main([str(js), str(js2), "--csv", str(table)]) == 0
    name = s.seq.name
    assert f"| {name} | 4.00 (2) |" in capsys.readouterr().out  # mean grade (reviewers)
    assert table.is_file()
    with table.open(newline="", encoding="utf-8") as fh:
        assert list(csv.DictReader(fh)) == [
            {"sequence": name, "method": "mrc", "n_reviewers": "2", "mean_grade": "4.000",
             "grades": "dr a=4.5;dr b=3.5"}]

    files = export_session(s, "dr a", out_dir=tmp_path / "recordings")
    names = [f.name for f in files]
    assert any(n.endswith(".rrd") for n in names) and any(n.endswith("-mask.png") for n in names)
    assert any(".review-dr_a.json" in n for n in names)
    rrd = next(f for f in files if f.suffix == ".rrd")
    assert rrd.read_bytes() == s.run.recording.read_bytes()  # a copy of the recording
    assert _rows_per_entity(rrd)["/methods/mrc/roadmap"] == s.n_frames
    assert np.array_equal(load_mask(next(f for f in files if f.name.endswith("-mask.png")),
                                    (512, 512)), s.mask)


def test_export_and_review_need_a_run(tmp_path, phantom_dir):
    s = new_session(tmp_path)
    load_input(s, phantom_dir)
    with pytest.raises(InputError, match="run"):
        save_session_review(s, "dr a", 3)
    with pytest.raises(InputError, match="run"):
        export_session(s)


def test_two_sessions_are_independent(tmp_path, phantom_dir, small_phantom):
    a, b = new_session(tmp_path), new_session(tmp_path)
    assert a.workdir != b.workdir and a.workdir.parent == b.workdir.parent
    load_input(a, phantom_dir)
    np.save(tmp_path / "other.npy", small_phantom.frames[:12])
    load_input(b, tmp_path / "other.npy")
    assert a.seq.frames.shape[0] == 40 and b.seq.frames.shape[0] == 12
    toggle_component(a, *np.argwhere(a.mask)[0][::-1])
    np.testing.assert_array_equal(cv2.imread(str(a.mask_path), 0) > 0, a.mask)
    np.testing.assert_array_equal(cv2.imread(str(b.mask_path), 0) > 0, b.mask)
    assert not np.array_equal(a.mask, b.mask)


def test_frame_of_time(demo):
    assert frame_of_time(demo, 7.4) == 7
    demo.timeline = "time"
    try:
        assert frame_of_time(demo, 3 * demo.seq.frame_time_ms / 1e3) == 3
    finally:
        demo.timeline = "frame"


def test_build_app_and_cli_arguments(tmp_path):
    import subprocess
    import sys

    from mrc_viewer.app import cli as app

    # build_app sets GRADIO_TEMP_DIR for its process: build the Blocks in a child process.
    # Outside a running event loop gradio.utils.safe_get_lock/safe_get_stop_event (gradio
    # 6.33) open a new asyncio event loop per lock and never close them (ResourceWarning:
    # unclosed event loop), so the child builds inside asyncio.run, whose loop gradio reuses
    # and which closes it. Every warning is an error in the child; a leak found at garbage
    # collection is only printed ("Exception ignored"), hence the check of stderr.
    code = ("import asyncio, sys\n"
            "from mrc_viewer.app import build_app\n"
            "async def build():\n"
            "    return build_app(sys.argv[1], initial_input='demo', max_runs=3)\n"
            "b = asyncio.run(build())\n"
            "print('root', b.mrc_root)\n"
            "m = next(c for c in b.blocks.values() if getattr(c, 'elem_id', '') == 'method')\n"
            "print('method', m.value, m.choices[0][1])\n")
    out = subprocess.run([sys.executable, "-W", "error", "-c", code, str(tmp_path)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "Warning" not in out.stderr and "Exception ignored" not in out.stderr, out.stderr
    assert f"root {tmp_path.resolve()}" in out.stdout
    assert "method auto auto" in out.stdout  # the automatic choice, first and the default
    assert (tmp_path / "mrc-sessions" / ".gradio").is_dir()
    args = app.build_parser().parse_args([])
    assert (args.host, args.port, args.no_browser) == ("127.0.0.1", 7860, False)
    assert app.main(["--workdir", str(tmp_path / "nope")]) == 1
    assert app.main(["../outside.dcm", "--workdir", str(tmp_path)]) == 1
    for bad in (["--max-runs", "0"], ["--session-ttl-min", "0"], ["--max-upload-mb", "-1"]):
        assert app.main([*bad, "--workdir", str(tmp_path)]) == 2
