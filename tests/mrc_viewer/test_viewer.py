"""Tests of mrc_viewer: recordings written with strict mode on and read back from the .rrd.

The read-back uses ``rr.chunk.RrdReader`` (rerun-sdk 0.39 has no ``rerun.dataframe``; its
DataFusion reader needs the optional ``datafusion`` package): every chunk names its
entity, whether it is static, its timelines and its rows.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import textwrap
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pydicom
import pytest
import rerun as rr
from pydicom.uid import generate_uid

from mrc.engine.compensator import Prediction, StageTimings
from mrc.errors import InputError
from mrc.io import load_sequence
from mrc.phantom import load_truth
from mrc_viewer.cli import main
from mrc_viewer.record.entities import (
    LIVE_IMAGE,
    LIVE_RAW,
    LIVE_TRUTH,
    LOGS,
    LOOP_MS,
    REFERENCE_IMAGE,
    REFERENCE_MASK,
    RUN_INFO,
    SUMMARY,
    MethodPaths,
    make_blueprint,
)
from mrc_viewer.record.logger import RecordingLogger
from mrc_viewer.record.recorder import record_run
from mrc_viewer.record.sinks import default_recording_path, file_recording, partial_path
from tests.bad_inputs import dicom_dataset, save_dicom

SECRETS = ("Doe^Jane", "12345", "General Hospital")


# --------------------------------------------------------------------------- helpers


pytestmark = pytest.mark.usefixtures("rerun_strict_mode")


class Rrd:
    """The chunks of a recording file, by entity, plus its blueprint store."""

    def __init__(self, path: Path) -> None:
        reader = rr.chunk.RrdReader(path)
        self.recordings = reader.recordings()
        self.blueprints = reader.blueprints()
        self.chunks = list(reader.stream())
        self.blueprint_chunks = [c for s in self.blueprints for c in reader.stream(store=s)]
        self.by_entity: dict[str, list] = defaultdict(list)
        for c in self.chunks:
            self.by_entity[c.entity_path].append(c)

    def is_static(self, entity: str) -> bool:
        chunks = self.by_entity[entity]
        return bool(chunks) and all(c.is_static for c in chunks)

    def frames(self, entity: str, component: str | None = None) -> list[int]:
        """Frame of every temporal row of ``entity`` (with ``component`` if given)."""
        out: list[int] = []
        for c in self.by_entity[entity]:
            if c.is_static or "frame" not in c.timeline_names:
                continue
            batch = c.to_record_batch()
            names = batch.schema.names
            if component is not None and not any(n.endswith(component) for n in names):
                continue
            out.extend(batch.column("frame").to_pylist())
        return sorted(out)

    def text(self, *, strings_only: bool = False) -> str:
        """Every value of every chunk (recording and blueprint), as text."""
        return "\n".join(
            _values(c, strings_only=strings_only) for c in self.chunks + self.blueprint_chunks
        )

    def entity_text(self, entity: str) -> str:
        return "\n".join(_values(c) for c in self.by_entity[entity])


def _values(chunk, *, strings_only: bool = False) -> str:
    """The values of a chunk as text (time columns left out)."""
    batch = chunk.to_record_batch()
    return repr({
        name: col.to_pylist()
        for name, col in zip(batch.schema.names, batch.columns, strict=True)
        if not (pa.types.is_timestamp(col.type) or pa.types.is_duration(col.type))
        and (not strings_only or "string" in str(col.type) or "utf8" in str(col.type))
    })


@pytest.fixture(scope="module")
def phantom_run(phantom_dir: Path, tmp_path_factory) -> tuple[Path, int, Rrd]:
    """The small phantom recorded by ``mrc-viewer run DIR --save x.rrd``."""
    rr.set_strict_mode(True)
    out = tmp_path_factory.mktemp("rec") / "x.rrd"
    assert main(["run", str(phantom_dir), "--save", str(out), "--opacity", "0.4"]) == 0
    n = load_sequence(phantom_dir).n_frames
    return out, n, Rrd(out)


def _xa_dicom(path: Path, frames: np.ndarray) -> Path:
    """A multi-frame XA DICOM carrying patient and institution identifiers."""
    ds = dicom_dataset(
        frames,
        bits_stored=8,
        SeriesInstanceUID=generate_uid(),
        FrameTime=66.7,
        ImagerPixelSpacing=[0.3, 0.3],
        PatientName="Doe^Jane",
        PatientID="12345",
        InstitutionName="General Hospital",
    )
    save_dicom(ds, path)
    assert pydicom.dcmread(path).PatientName == "Doe^Jane"
    return path


# --------------------------------------------------------------------------- phantom run


def test_cli_writes_the_recording_and_no_partial_file(phantom_run) -> None:
    out, _, rrd = phantom_run
    assert out.is_file()
    assert not partial_path(out).exists()
    assert len(rrd.recordings) == 1
    assert rrd.recordings[0].application_id == "mrc"
    rr.chunk.RrdReader(out).store()  # a finished file has its footer (manifest)


def test_per_frame_entities_have_one_row_per_frame(phantom_run) -> None:
    _, n, rrd = phantom_run
    p = MethodPaths("mrc")
    for entity in (LIVE_IMAGE, LIVE_TRUTH, LOOP_MS, *p.per_frame):
        assert rrd.frames(entity) == list(range(n)), entity
    for entity in (p.md("mm"), p.r):  # sent as columns after the loop
        assert rrd.frames(entity) == list(range(n)), entity
    assert rrd.frames(p.expected_error("mm")) == list(range(n))  # the expected error, mm
    assert rrd.frames("/confidence/threshold_mm") == list(range(n))  # sent at the start


def test_acquisition_time_timeline(phantom_run, phantom_dir: Path) -> None:
    _, _, rrd = phantom_run
    (chunk,) = [c for c in rrd.by_entity[LIVE_IMAGE] if not c.is_static][:1]
    assert "time" in chunk.timeline_names
    batch = chunk.to_record_batch()
    t = np.array(batch.column("time").cast("int64").to_pylist(), float) / 1e9
    frame = np.array(batch.column("frame").to_pylist())
    expected = load_sequence(phantom_dir).timestamps_ms() / 1e3
    np.testing.assert_allclose(t, expected[frame], atol=1e-6)


def test_static_entities_are_static(phantom_run) -> None:
    _, _, rrd = phantom_run
    p = MethodPaths("mrc")
    for entity in ("/", REFERENCE_IMAGE, REFERENCE_MASK, RUN_INFO, SUMMARY, p.modelled,
                   p.pairs_chart):
        assert rrd.is_static(entity), entity
    for entity in (LIVE_IMAGE, p.roadmap, p.vascular):
        assert not any(c.is_static for c in rrd.by_entity[entity]), entity
    assert "AnnotationContext:context" in rrd.by_entity["/"][0].to_record_batch().schema.names


def test_training_points_on_the_contrasted_frames(phantom_run, phantom_dir: Path) -> None:
    _, _, rrd = phantom_run
    cf = list(load_sequence(phantom_dir).contrast_frames)
    p = MethodPaths("mrc")
    for entity in (p.training_vascular, p.training_nonvascular):
        assert rrd.frames(entity, "Points2D:positions") == cf
        assert rrd.frames(entity, "Clear:is_recursive") == [cf[-1] + 1]  # hidden afterwards


def test_configuration_summary_and_logs(phantom_run) -> None:
    _, _, rrd = phantom_run
    info = rrd.entity_text(RUN_INFO)
    assert "## Configuration: mrc" in info and "rho_th" in info
    summary = rrd.entity_text(SUMMARY)
    assert "learning s" in summary and "mm (median" in summary
    logs = rrd.entity_text(LOGS)
    assert "mrc.viewer: mrc: learnt in" in logs


def test_recording_carries_the_software_version(phantom_run) -> None:
    import mrc

    _, _, rrd = phantom_run
    assert f"| software | mrc {mrc.__version__} |" in rrd.entity_text(RUN_INFO)
    props = rrd.entity_text(f"{rr.RECORDING_PROPERTIES_PATH}/mrc")
    assert "software_version" in props and mrc.__version__ in props


def test_blueprint_is_sent_with_the_recording(phantom_run) -> None:
    _, _, rrd = phantom_run
    assert len(rrd.blueprints) == 1
    paths = {c.entity_path for c in rrd.blueprint_chunks}
    assert "/viewport" in paths
    assert any(path.endswith("overrides/methods/mrc/roadmap/visualizers") for path in paths)
    text = rrd.text()
    for name in ("live · mrc", "reference", "configuration", "ms per stage",
                 "MD (mm) and expected error", "/methods/mrc/confidence/expected_error_mm"):
        assert name in text
    overrides = [c for c in rrd.blueprint_chunks
                 if "overrides/methods/mrc/roadmap/visualizers/" in c.entity_path]
    opacity = [
        col.to_pylist() for c in overrides for name, col in
        zip(c.to_record_batch().schema.names, c.to_record_batch().columns, strict=True)
        if name.endswith("opacity")
    ]
    assert opacity and np.allclose(np.ravel(opacity), 0.4)


# --------------------------------------------------------------------------- logger unit


def _lost_prediction(shape: tuple[int, int]) -> Prediction:
    e2 = np.empty((0, 2), np.float32)
    return Prediction(
        mask=np.zeros(shape, bool), vascular_points=np.full((3, 2), np.nan, np.float32),
        vascular_flow=np.full((3, 2), np.nan, np.float32), vascular_valid=np.zeros(3, bool),
        nonvascular_points=np.ones((2, 2), np.float32), nonvascular_flow=np.zeros((2, 2),
                                                                                  np.float32),
        nonvascular_tracked=np.zeros(2, bool), failed_points=np.ones((2, 2), np.float32),
        gof_rejected_pairs=np.empty((0, 2), np.int32), gof_rejected_points=e2,
        n_inlier_pairs=0, gof_rejection_rate=0.0, mean_displacement=float("nan"),
        timings=StageTimings(1.0, 1.0, 0.0, 0.0, 2.0), lost=True,
        lost_reason="only 0% of the non-vascular corners were tracked",
    )


def test_lost_frame_clears_the_roadmap_and_says_why(tmp_path: Path) -> None:
    out = tmp_path / "lost.rrd"
    with file_recording(out) as rec:
        logger = RecordingLogger(rec, methods=["mrc"], shape=(32, 32))
        logger.log_setup()
        logger.log_frame(0, np.zeros((32, 32), np.uint8))
        logger.log_prediction("mrc", 0, _lost_prediction((32, 32)))
    rrd = Rrd(out)
    p = MethodPaths("mrc")
    assert rrd.frames(p.roadmap, "Clear:is_recursive") == [0]
    assert rrd.frames(p.roadmap, "SegmentationImage:buffer") == []
    texts = rrd.entity_text(p.events)
    assert "tracking lost: only 0% of the non-vascular corners were tracked" in texts
    assert rrd.frames(p.lost, "Boxes2D:labels") == [0]
    assert rrd.frames(p.failed) == [0]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"jpeg_quality": 0}, "--jpeg"),
        ({"opacity": 1.5}, "--opacity"),
        ({"lossless": "tiff"}, "lossless"),
        ({"methods": []}, "at least one method"),
    ],
)
def test_logger_rejects_bad_options(kwargs: dict, match: str) -> None:
    args = {"methods": ["mrc"], "shape": (32, 32)} | kwargs
    with pytest.raises(InputError, match=match):
        RecordingLogger(rr.RecordingStream("mrc-test"), **args)


def test_several_methods_side_by_side(tmp_path: Path, phantom_dir: Path, monkeypatch) -> None:
    from mrc import methods

    others = sorted(set(methods.METHODS) - {"mrc"})
    if not others:  # only MRC registered today: a second name for it exercises the path
        monkeypatch.setitem(methods.METHODS, "mrc_copy", methods.METHODS["mrc"])
        others = ["mrc_copy"]
    second = next((m for m in others if m == "mrc_copy"), others[0])
    seq = load_sequence(phantom_dir)
    out = tmp_path / "two.rrd"
    with file_recording(out) as rec:
        summary = record_run(
            dataclasses.replace(seq, frames=seq.frames[:20]),
            reference=seq.reference, contrast_frames=seq.contrast_frames, mask=seq.mask,
            fov_mask=seq.fov_mask, method=f"mrc,{second}", config=None, recording=rec,
            jpeg_quality=85,
        )
    assert [s.method for s in summary.methods] == ["mrc", second]
    rrd = Rrd(out)
    for m in ("mrc", second):
        assert rrd.frames(MethodPaths(m).roadmap) == list(range(20))
    assert rrd.frames(LIVE_IMAGE) == list(range(20))  # the image is logged once per frame
    text = rrd.text()
    assert "live · mrc" in text and f"live · {second}" in text
    assert "image/jpeg" in text


# --------------------------------------------------------------------------- privacy


def test_no_patient_identifier_in_a_dicom_recording(
    tmp_path: Path, small_phantom, monkeypatch, capsys
) -> None:
    folder = tmp_path / "Doe^Jane 12345"  # a path can name the patient: never logged
    folder.mkdir()
    dcm = _xa_dicom(folder / "study.dcm", small_phantom.frames[:20])
    mask = folder / "mask.png"
    cv2.imwrite(str(mask), small_phantom.reference_mask.astype(np.uint8) * 255)
    monkeypatch.chdir(tmp_path)
    n_contrast = len(small_phantom.contrast_frames)
    code = main(["run", str(dcm), "--mask", str(mask), "--reference",
                 str(small_phantom.reference), "--contrast-frames", f"0-{n_contrast - 1}",
                 "--fov", "none", "--jpeg", "90"])
    assert code == 0, capsys.readouterr().err
    (out,) = (tmp_path / "recordings").glob("*.rrd")
    assert out.name.startswith("study-mrc-") and ".partial" not in out.name
    raw = out.read_bytes()
    rrd = Rrd(out)
    text = rrd.text(strings_only=True)
    assert "study" in text  # the file stem is the sequence name
    for secret in (*SECRETS, "Doe"):
        assert secret.encode() not in raw, secret
        assert secret not in text, secret
    assert str(tmp_path) not in text


# --------------------------------------------------------------------------- files, CLI


def test_interrupted_run_leaves_a_readable_partial_recording(
    tmp_path: Path, phantom_dir: Path
) -> None:
    out = tmp_path / "killed.rrd"
    script = textwrap.dedent(f"""
        import sys, time
        import rerun as rr
        from mrc.io import load_sequence
        from mrc_viewer import file_recording, record_run
        rr.set_strict_mode(True)
        seq = load_sequence({str(phantom_dir)!r})

        def on_frame(i, logger):
            if i == 20:
                logger.recording.flush()
                print("READY", flush=True)
                time.sleep(120)

        with file_recording({str(out)!r}) as rec:
            record_run(seq, reference=seq.reference, contrast_frames=seq.contrast_frames,
                       mask=seq.mask, fov_mask=seq.fov_mask, method="mrc", config=None,
                       recording=rec, on_frame=on_frame)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "READY"
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    assert not out.exists()
    with pytest.warns(rr.error_utils.RerunWarning, match="no footer"):
        rrd = Rrd(partial_path(out))  # a killed writer never wrote the footer: expected
    assert rrd.frames(LIVE_IMAGE) == list(range(21))
    assert rrd.frames(MethodPaths("mrc").roadmap) == list(range(21))
    assert rrd.is_static(REFERENCE_MASK)


def test_failed_run_leaves_no_file(tmp_path: Path, phantom_dir: Path, capsys) -> None:
    out = tmp_path / "bad.rrd"
    assert main(["run", str(phantom_dir), "--method", "nope", "--save", str(out)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("mrc-viewer: error: method: unknown method 'nope'")
    assert err.count("\n") == 1
    assert not out.exists() and not partial_path(out).exists()


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["run", "{tmp}/missing"], "no such file"),
        (["run", "{phantom}", "--reference", "x"], "reference: expected a frame index"),
        (["run", "{phantom}", "--contrast-frames", "5-2"], "contrast_frames: range"),
    ],
)
def test_bad_input_is_one_line_and_exit_1(
    argv: list[str], match: str, tmp_path: Path, phantom_dir: Path, capsys
) -> None:
    argv = [a.format(tmp=tmp_path, phantom=phantom_dir) for a in argv]
    assert main([*argv, "--save", str(tmp_path / "x.rrd")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("mrc-viewer: error: ") and match in err
    assert err.count("\n") == 1
    assert not (tmp_path / "x.rrd").exists()


@pytest.mark.parametrize("flag", [["--jpeg", "0"], ["--jpeg", "x"], ["--opacity", "2"]])
def test_bad_flag_is_a_usage_error(flag: list[str], phantom_dir: Path, capsys) -> None:
    with pytest.raises(SystemExit, match="2"):
        main(["run", str(phantom_dir), *flag])
    assert "mrc-viewer run: error: argument" in capsys.readouterr().err


def test_app_dispatch_without_the_app(capsys) -> None:
    import importlib.util

    if importlib.util.find_spec("mrc_viewer.app") is not None:
        pytest.skip("mrc_viewer.app is installed")
    assert main([]) == 1
    assert main(["app", "--port", "1"]) == 1
    err = capsys.readouterr().err.splitlines()
    assert err == [err[0]] * 2
    assert err[0].startswith("mrc-viewer: error: the app is not installed")


def test_default_recording_path() -> None:
    import datetime as dt

    now = dt.datetime(2024, 5, 6, 7, 8, 9, tzinfo=dt.UTC)
    assert default_recording_path("seq 1", ["mrc", "static"], now=now) == Path(
        "recordings/seq_1-mrc+static-20240506T070809Z.rrd"
    )


def test_truth_of_another_sequence_is_rejected(phantom_dir: Path) -> None:
    seq = load_sequence(phantom_dir)
    truth = load_truth(phantom_dir)
    with pytest.raises(InputError, match="truth: expected true masks of shape"):
        record_run(seq, reference=seq.reference, contrast_frames=seq.contrast_frames,
                   mask=seq.mask, fov_mask=None, method="mrc", config=None,
                   recording=rr.RecordingStream("mrc-test"), truth=truth.masks[:3])


def test_rerun_cli_verifies_the_recording(phantom_run) -> None:
    """The viewer's own loader (``rerun rrd verify``) accepts the file."""
    import shutil

    exe = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
    if exe is None:
        pytest.skip("the rerun command (rerun-sdk's viewer binary) is not installed")
    out, _, _ = phantom_run
    res = subprocess.run([exe, "rrd", "verify", str(out)], capture_output=True, text=True,
                         timeout=120, check=False)
    assert res.returncode == 0, res.stderr


def test_contrast_score_is_logged_when_the_phase_is_automatic(phantom_dir, tmp_path) -> None:
    from mrc_viewer.record.entities import CONTRAST_SCORE, CONTRAST_THRESHOLD

    out = tmp_path / "auto.rrd"
    argv = ["run", str(phantom_dir), "--contrast-frames", "auto", "--save", str(out)]
    assert main(argv) == 0
    rrd = Rrd(out)
    n = load_sequence(phantom_dir).n_frames
    assert rrd.frames(CONTRAST_SCORE, "Scalars:scalars") == list(range(n))
    assert rrd.frames(CONTRAST_THRESHOLD, "Scalars:scalars") == list(range(n))


def test_no_contrast_score_when_the_phase_is_given(phantom_run) -> None:
    from mrc_viewer.record.entities import CONTRAST_SCORE

    _, _, rrd = phantom_run  # a phantom folder brings its own contrast frames
    assert not rrd.by_entity[CONTRAST_SCORE]


def test_file_recording_removes_its_partial_file_when_setup_fails(tmp_path: Path,
                                                                  monkeypatch) -> None:
    from mrc.io import OutputError
    from mrc_viewer.record.sinks import file_recording, partial_path

    def refuse(self, name):
        raise RuntimeError("the viewer refused the name")

    monkeypatch.setattr(rr.RecordingStream, "send_recording_name", refuse)
    dest = tmp_path / "r.rrd"
    with pytest.raises(RuntimeError, match="refused the name"), file_recording(
        dest, recording_name="x"
    ):
        pass
    assert not dest.exists() and not partial_path(dest).exists()
    bad = Path(os.fsdecode(os.fsencode(tmp_path) + b"/r\xff.rrd"))
    with pytest.raises(OutputError, match="not valid UTF-8"), file_recording(bad):
        pass
    assert list(tmp_path.iterdir()) == []


def test_check_recording_path_checks_the_partial_file_too(tmp_path: Path) -> None:
    from mrc.io import OutputError
    from mrc_viewer.record.sinks import check_recording_path, partial_path

    dest = tmp_path / "r.rrd"
    partial_path(dest).mkdir()
    with pytest.raises(OutputError, match=r"r\.partial\.rrd: the partial file of --save is an "
                                          r"existing folder"):
        check_recording_path(dest, name="--save")


def test_two_runs_at_once_keep_their_logs_apart(tmp_path: Path, phantom_dir: Path) -> None:
    """Two sessions' runs interleaved: each recording holds only its own log lines."""
    from mrc_viewer.record.recorder import RunRecorder

    seq = load_sequence(phantom_dir)
    truth = load_truth(phantom_dir)
    paths = {k: tmp_path / f"{k}.rrd" for k in ("a", "b")}
    with file_recording(paths["a"]) as rec_a, file_recording(paths["b"]) as rec_b:
        steppers = [
            RunRecorder(
                seq, reference=seq.reference, contrast_frames=seq.contrast_frames,
                mask=seq.mask, fov_mask=seq.fov_mask, method="mrc", config=None,
                recording=rec, truth=truth, notes=(f"note-of-run-{k}",),
            ).steps()
            for k, rec in (("a", rec_a), ("b", rec_b))
        ]
        done = [False, False]
        while not all(done):
            for j, it in enumerate(steppers):
                if not done[j]:
                    done[j] = next(it, StopIteration) is StopIteration
    logs = {k: Rrd(p).entity_text(LOGS) for k, p in paths.items()}
    assert "note-of-run-a" in logs["a"] and "note-of-run-b" not in logs["a"]
    assert "note-of-run-b" in logs["b"] and "note-of-run-a" not in logs["b"]


# --------------------------------------------------------------------------- raw frames


def _raw_rows(rrd: Rrd) -> dict[int, np.ndarray]:
    """Frame -> the decoded raw frame of every temporal ``/live/raw`` row."""
    out: dict[int, np.ndarray] = {}
    for c in rrd.by_entity[LIVE_RAW]:
        if c.is_static:
            continue
        batch = c.to_record_batch()
        blob = next(n for n in batch.schema.names if n.endswith("blob"))
        for frame, cell in zip(batch.column("frame").to_pylist(), batch.column(blob).to_pylist(),
                               strict=True):
            data = np.frombuffer(bytes(cell[0]), np.uint8)
            out[frame] = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    return out


@pytest.mark.parametrize("bits", [12, 8])
def test_the_raw_frame_is_kept_at_full_bit_depth(tmp_path: Path, small_phantom, bits) -> None:
    from mrc.io.sequence import Sequence

    ph = small_phantom
    frames = ph.frames
    if bits == 12:  # 12-bit data in uint16, as a DICOM cine stores it; odd low bits
        frames = frames.astype(np.uint16) * 16 + np.arange(frames.shape[0],
                                                           dtype=np.uint16)[:, None, None] % 16
    seq = Sequence(frames=frames, name="raw12", source="test", pixel_spacing_mm=0.35,
                   frame_time_ms=ph.frame_time_ms, bits_stored=bits)
    out = tmp_path / "raw.rrd"
    with file_recording(out) as rec:
        record_run(seq, reference=ph.reference, contrast_frames=ph.contrast_frames,
                   mask=ph.reference_mask, fov_mask=None, method="static", config=None,
                   recording=rec)
    rrd = Rrd(out)
    raw = _raw_rows(rrd)
    display = seq.display_frames()
    assert sorted(raw) == list(range(seq.n_frames))  # every frame, on the frame timeline
    assert rrd.frames(LIVE_RAW) == rrd.frames(LIVE_IMAGE)
    for i, image in raw.items():
        assert image.dtype == frames.dtype and image.shape == frames.shape[1:]
        np.testing.assert_array_equal(image, frames[i])  # lossless, as stored
        assert not np.array_equal(image, display[i])  # not the 8-bit display window
    if bits == 12:
        assert max(int(im.max()) for im in raw.values()) > 255
    doc = rrd.entity_text(RUN_INFO)
    assert f"{LIVE_RAW}: {frames.dtype}, {bits}-bit as stored, lossless (PNG)" in doc


def test_the_raw_frame_is_hidden_by_default_and_can_be_left_out(tmp_path: Path,
                                                               small_phantom) -> None:
    bp = make_blueprint(["mrc"], has_truth=False)
    views = []

    def walk(node) -> None:
        views.append(node)
        for child in getattr(node, "contents", None) or ():
            if hasattr(child, "contents") or hasattr(child, "visible"):
                walk(child)

    walk(bp.root_container)
    raw_views = [v for v in views if getattr(v, "contents", None) == [LIVE_RAW]]
    assert len(raw_views) == 1 and raw_views[0].visible is False
    live = [v for v in views if str(getattr(v, "name", "")).startswith("live")]
    assert live and all(LIVE_RAW not in v.contents for v in live)

    from mrc.io.sequence import Sequence

    ph = small_phantom
    seq = Sequence(frames=ph.frames, name="noraw", source="test", pixel_spacing_mm=0.35)
    out = tmp_path / "noraw.rrd"
    with file_recording(out) as rec:
        record_run(seq, reference=ph.reference, contrast_frames=ph.contrast_frames,
                   mask=ph.reference_mask, fov_mask=None, method="static", config=None,
                   recording=rec, raw_frames=False)
    assert not Rrd(out).by_entity[LIVE_RAW]


def test_a_dicomweb_input_goes_to_the_pacs_layer(tmp_path: Path, capsys) -> None:
    """mrc-viewer run opens a dicomweb: address through mrc.sources.open_sequence: the
    error is the server's (nothing listens on port 9), not the local loader's refusal."""
    spec = "dicomweb:http://127.0.0.1:9/dicom-web/studies/1.2/series/1.2.3"
    assert main(["run", spec, "--save", str(tmp_path / "x.rrd")]) != 0
    err = capsys.readouterr().err
    assert "cannot reach the DICOMweb server" in err and "open_sequence" not in err, err
