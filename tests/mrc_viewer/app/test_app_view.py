"""The app's display settings (mrc_viewer.app.view): layers and window/level change what the
viewer shows, never the run's inputs or results; their bytes go into the shown recording,
through the one streaming loop of the app (mrc_viewer.app.live.LiveRecording.stream)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import rerun as rr

from mrc.errors import InputError
from mrc.inputs import build_config
from mrc_viewer.app.editing import set_reference, suggest_mask, undo_mask
from mrc_viewer.app.live import LiveRecording, preview_recording, run_live
from mrc_viewer.app.loading import load_input
from mrc_viewer.app.outputs import export_media
from mrc_viewer.app.session import ROADMAP_OPACITY, ViewSettings, new_session
from mrc_viewer.app.summary import run_summary
from mrc_viewer.app.view import mask_stream, set_layers, set_window, view_stream
from mrc_viewer.record.entities import LIVE_IMAGE, Layers, MethodPaths, make_blueprint


@pytest.fixture(scope="module")
def ran(tmp_path_factory, phantom_dir):
    s = new_session(tmp_path_factory.mktemp("appview"))
    load_input(s, phantom_dir)
    list(run_live(s, "mrc", build_config()))
    return s


def _read(tmp_path, chunks: list[bytes]):
    """Recording ids, data chunks and blueprint chunks of streamed bytes.

    Each piece a stream yields is a complete RRD stream of its own (the viewer takes them
    one by one); rerun's file reader does not take them concatenated, so each is read.
    """
    ids, data, blueprint = set(), [], []
    for k, piece in enumerate(chunks):
        path = tmp_path / f"piece{k}.rrd"
        path.write_bytes(piece)
        reader = rr.chunk.RrdReader(path)
        ids |= {r.recording_id for r in reader.recordings()}
        data += list(reader.stream())
        blueprint += [c for store in reader.blueprints() for c in reader.stream(store=store)]
    return ids, data, blueprint


def test_layers_default_hide_corners_flows_and_gof():
    p = MethodPaths("mrc")
    vis = Layers().visibility(p)
    assert vis[p.roadmap] and not vis[p.roadmap_outline]
    assert not any(vis[e] for e in (p.vascular, p.nonvascular, p.gof_rejected,
                                    p.vascular_flow, p.nonvascular_flow, p.training_vascular))
    out = Layers(style="outline", corners=True).visibility(p)
    assert out[p.roadmap_outline] and not out[p.roadmap] and out[p.vascular]
    with pytest.raises(ValueError, match="style"):
        Layers(style="dots")
    with pytest.raises(ValueError, match="opacity"):
        make_blueprint(["mrc"], has_truth=False, opacity=1.5)


def test_window_changes_the_display_not_the_data(ran):
    s = ran
    frames = s.seq.frames.copy()
    before = s.display.copy()
    masks = s.run.masks.copy()
    text = set_window(s, "contrast")
    assert "contrast" in text and "unchanged" in text
    assert not np.array_equal(s.display, before)
    np.testing.assert_array_equal(s.seq.frames, frames)  # full bit depth kept
    np.testing.assert_array_equal(s.run.masks, masks)
    set_window(s, "custom", 120.0, 60.0, invert=True)
    inverted = s.display.copy()
    set_window(s, "custom", 120.0, 60.0)
    np.testing.assert_array_equal(inverted.astype(int), 255 - s.display.astype(int))
    with pytest.raises(InputError, match="width of at least 1"):
        set_window(s, "custom", 120.0, 0.0)
    with pytest.raises(InputError, match="unknown preset"):
        set_window(s, "bone")
    assert s.view.preset == "custom" and s.view.width == 60.0  # a refused change left it
    set_window(s, "default")
    np.testing.assert_array_equal(s.display, before)


def test_view_stream_goes_into_the_shown_recording(ran, tmp_path):
    s = ran
    assert s.view.kind == "run" and s.view.recording_id == s.run.recording_id
    set_layers(s, corners=True, style="outline", opacity=0.8)
    ids, data, blueprint = _read(tmp_path, list(view_stream(s, images=False)))
    assert ids == {s.run.recording_id}
    assert blueprint and not [c for c in data if c.entity_path == LIVE_IMAGE]
    text = repr([c.to_record_batch().to_pylist() for c in blueprint])
    assert "roadmap_outline" in text
    ids, data, _ = _read(tmp_path, list(view_stream(s, images=True)))
    assert ids == {s.run.recording_id}
    frames = sorted(f for c in data if c.entity_path == LIVE_IMAGE and not c.is_static
                    for f in c.to_record_batch().column("frame").to_pylist())
    assert frames == list(range(s.n_frames))
    with pytest.raises(InputError, match="layers"):
        set_layers(s, opacity=3.0)
    assert s.view.layers.opacity == 0.8


def test_one_streaming_loop_for_new_and_shown_recordings(ran, tmp_path):
    s = ran
    gate = dataclasses.replace(s.gate)
    generation = s.gate.generation

    def steps(rec, n):
        for i in range(n):
            rec.set_time("frame", sequence=i)
            rec.log("/probe", rr.Scalars(float(i)))
            yield i % 2 == 1  # bytes go to the viewer every second step
        return "done"

    def drive(live, n):
        chunks = []
        gen = live.stream(steps(live.rec, n))
        while True:
            try:
                chunks.append(next(gen))
            except StopIteration as stop:
                live.release()
                return chunks, stop.value

    merged = LiveRecording(s, into=s.view.recording_id)  # into the shown one
    assert merged.recording_id == s.run.recording_id and s.gate.generation == generation
    reads, read = [], merged.read
    merged.read = lambda: reads.append(1) or read()
    chunks, value = drive(merged, 4)
    assert value == "done" and chunks and len(reads) == 3  # steps 1 and 3, then the end
    ids, data, _ = _read(tmp_path, chunks)
    assert ids == {s.run.recording_id}
    assert sorted(f for c in data if c.entity_path == "/probe"
                  for f in c.to_record_batch().column("frame").to_pylist()) == [0, 1, 2, 3]
    assert s.gate.generation == generation  # a merge opens no new generation of the gate
    new = LiveRecording(s, "probe", dest=tmp_path / "probe.rrd")
    assert new.recording_id != s.run.recording_id and s.gate.generation == generation + 1
    chunks, _ = drive(new, 2)
    assert chunks and (tmp_path / "probe.rrd").is_file()  # written, renamed into place
    assert not s.gate.streaming
    s.gate = gate


def test_outline_without_labels_and_a_fill_that_shows_the_vessel(ran, tmp_path):
    s = ran
    assert new_session(tmp_path).view.layers.opacity == ROADMAP_OPACITY < 0.5
    assert ViewSettings.for_input(has_truth=True).layers.opacity == ROADMAP_OPACITY  # a load
    old = s.view.layers
    try:
        set_layers(s, style="outline", opacity=ROADMAP_OPACITY)
        _, _, blueprint = _read(tmp_path, list(view_stream(s, images=False)))
    finally:
        s.view.layers = old
    rows = [r for c in blueprint for r in c.to_record_batch().to_pylist()]
    # each live view draws line strips (the roadmap's outline) without their class label
    quiet = [r for r in rows if r.get("LineStrips2D:show_labels") == [False]]
    assert len(quiet) == len(s.run.methods)
    opacities = [r["SegmentationImage:opacity"] for r in rows if "SegmentationImage:opacity" in r]
    assert [pytest.approx(ROADMAP_OPACITY)] in opacities


def test_run_recording_has_the_roadmap_outline(ran):
    s = ran
    p = MethodPaths("mrc")
    reader = rr.chunk.RrdReader(s.run.recording)
    outline = [c for c in reader.stream() if c.entity_path == p.roadmap_outline
               and not c.is_static]
    assert outline
    rows = [r for c in outline for r in c.to_record_batch().to_pylist()]
    assert any(any(k.endswith("strips") and v for k, v in r.items()) for r in rows)
    # the recording's own outline has no labels either (opened without the app's blueprint)
    labelled = [r.get("LineStrips2D:show_labels") for r in rows
                if any(k.endswith("strips") and v for k, v in r.items())]
    assert labelled and all(v == [False] for v in labelled), labelled


def test_nothing_streams_without_a_shown_recording(tmp_path, phantom_dir):
    s = new_session(tmp_path)
    load_input(s, phantom_dir)
    assert list(view_stream(s, images=True)) == []


def test_side_by_side_run_and_media_export(tmp_path, phantom_dir):
    import cv2

    s = new_session(tmp_path)
    load_input(s, phantom_dir)
    list(run_live(s, "mrc", build_config(), compare=("static", "mrc")))
    assert s.run.methods == ("mrc", "static") and set(s.run.results) == {"mrc", "static"}
    assert "side by side: **static**" in run_summary(s)
    entities = {c.entity_path for c in rr.chunk.RrdReader(s.run.recording).stream()}
    assert {MethodPaths(m).roadmap for m in ("mrc", "static")} <= entities
    set_layers(s, style="outline")
    files = export_media(s, out_dir=tmp_path / "recordings")
    mp4 = [f for f in files if f.suffix == ".mp4"]
    pngs = [f for f in files if f.suffix == ".png"]
    assert len(mp4) == 1 and len(pngs) == s.n_frames
    h, w = s.seq.frames.shape[1:]
    first = cv2.imread(str(pngs[0]))
    assert first.shape[0] == h and first.shape[1] > 2 * w  # two methods, tiled
    cap = cv2.VideoCapture(str(mp4[0]))
    try:
        assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == s.n_frames
    finally:
        cap.release()
    with pytest.raises(InputError, match="PNG frames, an MP4 cine or both"):
        export_media(s, png=False, mp4=False)


def test_undo_restores_even_a_phantoms_own_mask_and_the_preview_shows_edits(
        tmp_path, phantom_dir):
    s = new_session(tmp_path)
    load_input(s, phantom_dir)
    own = s.mask.copy()
    assert s.mask_source == "from the phantom folder"
    with pytest.raises(InputError, match="nothing to undo"):
        undo_mask(s)
    suggest_mask(s)  # "suggest again" replaces the phantom's own mask ...
    assert not np.array_equal(s.mask, own)
    assert "undone" in undo_mask(s)  # ... and one undo brings it back
    np.testing.assert_array_equal(s.mask, own)
    assert s.mask_source == "from the phantom folder"
    from mrc.io import load_mask

    np.testing.assert_array_equal(load_mask(s.mask_path, own.shape), own)  # saved too
    list(preview_recording(s))
    ids, data, _ = _read(tmp_path, list(mask_stream(s)))
    from mrc_viewer.record.entities import REFERENCE_MASK

    assert ids == {s.view.recording_id}
    assert [c.entity_path for c in data if not c.entity_path.startswith("/__")] == [
        REFERENCE_MASK]
    load_input(s, phantom_dir)  # a new load: the last sequence's masks are not undoable
    assert s.mask_undo == []


def test_threshold_slider_follows_a_new_reference(tmp_path, phantom_dir):
    from mrc_viewer.app.controller import AppController

    s = new_session(tmp_path)
    load_input(s, phantom_dir)
    suggest_mask(s)
    first = AppController.sync_threshold(s)[0]
    other = next(f for f in s.contrast_frames if f != s.reference)
    set_reference(s, other)
    thr, size = AppController.sync_threshold(s)
    expected = s.threshold if s.threshold is not None else s.response.threshold
    assert thr["value"] == expected and size["value"] == s.min_size
    assert thr["maximum"] == pytest.approx(float(s.response.image.max()))
    assert first["value"] != thr["value"] or first["maximum"] != thr["maximum"]
