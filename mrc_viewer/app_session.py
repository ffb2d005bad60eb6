"""The clinician app's state and callbacks, as plain Python (no Gradio, no browser).

One :class:`Session` per browser tab, each with its own working folder under
``<app folder>/mrc-sessions/<id>/``. Every callback takes the session and plain values,
changes the session, and returns what the page shows; user mistakes raise
:class:`mrc.errors.MRCError` with a one-line message (the layout in :mod:`mrc_viewer.app`
shows it as a warning). Nothing painted is lost: every mask edit is saved atomically to
``mask.png`` in the session folder, and the previous mask to ``mask-history/``.

Convention: images ``[row, col]``; clicked positions ``(x, y)`` pixels, origin top-left.
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from scipy import ndimage

from mrc import auto
from mrc.config import MRCConfig
from mrc.errors import InputError, MRCError, SequenceError
from mrc.inputs import build_config, save_mask, truth_beside
from mrc.io import check_mask, load_mask, load_sequence
from mrc.pipeline import METHODS, atomic_write, validate_run_spec
from mrc_viewer.recording import RunRecorder, RunSummary
from mrc_viewer.review import Review, review_paths, save_review
from mrc_viewer.sinks import APPLICATION_ID, partial_path

__all__ = [
    "DEFAULT_MAX_UPLOAD_BYTES",
    "RunOutcome",
    "Session",
    "apply_painting",
    "available_methods",
    "build_config",
    "describe_error",
    "editor_value",
    "export_session",
    "frame_of_time",
    "load_demo",
    "load_input",
    "load_uploads",
    "mask_overlay",
    "new_session",
    "preview_recording",
    "resolve_user_path",
    "run_live",
    "save_session_review",
    "set_contrast_range",
    "set_reference",
    "suggest_mask",
    "toggle_component",
    "toggle_flag",
    "upload_mask",
]

log = logging.getLogger("mrc.app")

DEFAULT_MAX_UPLOAD_BYTES = 2 * 1024**3
SESSIONS_DIR = "mrc-sessions"
_MASK_RGBA = (255, 60, 40, 255)


@dataclass
class RunOutcome:
    """What one run in the app produced."""

    method: str
    recording: Path
    masks: np.ndarray
    lost: np.ndarray
    summary: RunSummary
    fps: float
    n_bytes: int

    @property
    def accuracy(self):
        """MD and R of the live frames (phantom only), or None."""
        return self.summary.methods[0].accuracy


@dataclass
class Session:
    """State of one browser tab."""

    root: Path
    workdir: Path
    seq: Any = None
    display: np.ndarray | None = None
    truth: Any = None
    phase: auto.ContrastPhase | None = None
    contrast_frames: tuple[int, ...] = ()
    reference: int = 0
    fov_mask: np.ndarray | None = None
    response: auto.VesselResponse | None = None
    threshold: float | None = None
    min_size: int = 100
    mask: np.ndarray | None = None
    mask_source: str = ""
    mask_edits: int = 0
    editor_sent: list[bytes] = field(default_factory=list)  # masks given to the editor
    notes: list[str] = field(default_factory=list)
    run: RunOutcome | None = None
    flags: set[int] = field(default_factory=set)
    running: bool = False
    playing: bool = False
    timeline: str = "frame"
    ignore_events_until: float = 0.0
    last_error: str = ""

    @property
    def loaded(self) -> bool:
        return self.seq is not None

    @property
    def n_frames(self) -> int:
        return 0 if self.seq is None else int(self.seq.frames.shape[0])

    @property
    def mask_path(self) -> Path:
        return self.workdir / "mask.png"

    def require_loaded(self) -> None:
        if self.seq is None:
            raise InputError("no sequence loaded: load a file, a folder or the demo first")

    def status(self) -> str:
        """A short markdown description of the session."""
        if self.seq is None:
            return "No sequence loaded."
        t, h, w = self.seq.frames.shape
        fps = self.fps
        cf = self.contrast_frames
        lines = [
            f"**{self.seq.name}**: {t} frames of {w}x{h}"
            + (f" at {fps:.1f} frames/s" if fps else " (frame rate unknown)"),
            f"contrasted (training) frames {cf[0]}-{cf[-1]}; reference frame {self.reference}"
            if cf else "no contrasted frames",
        ]
        if self.phase is not None:
            lines.append(_score_line(self.phase, cf))
        if self.mask is not None:
            lines.append(f"vessel mask: {int(self.mask.sum())} pixels ({self.mask_source}), "
                         f"{self.mask.mean():.1%} of the image")
            warning = auto.mask_area_note(self.mask, self.fov_mask)
            if warning:
                lines.append(f"**warning:** {warning}")
        return "  \n".join(lines)

    @property
    def fps(self) -> float | None:
        ft = None if self.seq is None else self.seq.frame_time_ms
        if ft is None:
            return None
        ft = float(np.median(ft)) if isinstance(ft, np.ndarray) else float(ft)
        return 1000.0 / ft if ft > 0 else None


def _score_line(phase: auto.ContrastPhase, chosen: tuple[int, ...]) -> str:
    """The per-frame contrast score as a one-line sparkline, chosen frames marked."""
    bars = " ▁▂▃▄▅▆▇█"
    score = np.asarray(phase.energy, float)
    top = float(score.max()) or 1.0
    chosen_set = set(chosen)
    spark = "".join(bars[min(8, int(8 * v / top + 0.5))] for v in score)
    marks = "".join("^" if i in chosen_set else "·" for i in range(score.size))
    return (f"contrast score per frame (why these frames; threshold {phase.threshold:.3g}):"
            f"  \n`{spark}`  \n`{marks}`")


def new_session(root: str | os.PathLike) -> Session:
    """A fresh session with its own working folder under ``root/mrc-sessions/``."""
    root = Path(root).resolve()
    workdir = root / SESSIONS_DIR / uuid.uuid4().hex[:12]
    workdir.mkdir(parents=True)
    return Session(root=root, workdir=workdir)


def resolve_user_path(root: str | os.PathLike, text: str) -> Path:
    """A path typed by the user, resolved inside the app's working folder ``root``.

    Relative paths are taken from ``root``; anything that resolves outside it (``..``,
    absolute paths elsewhere, symbolic links leading out) is refused.
    """
    text = (text or "").strip()
    if not text:
        raise InputError("path: type a file or folder inside the app's working folder")
    root = Path(root).resolve()
    candidate = Path(text).expanduser()
    resolved = (candidate if candidate.is_absolute() else root / candidate).resolve()
    if resolved != root and root not in resolved.parents:
        raise InputError(
            f"path: {text!r} is outside the app's working folder {root}; "
            "copy the file there or upload it"
        )
    if not resolved.exists():
        raise SequenceError(f"{text}: no such file or folder in the app's working folder")
    return resolved


# ---------------------------------------------------------------------------- loading


def _set_sequence(session: Session, seq, truth, progress: Callable | None) -> str:
    frames = seq.frames
    if frames.ndim != 3 or frames.shape[0] < 3:
        raise SequenceError(f"{seq.name}: need at least 3 frames, got shape {frames.shape}")
    session.seq, session.truth, session.run = seq, truth, None
    session.flags = set()
    session.notes = []
    if progress:
        progress(0.3, desc="detecting the contrast phase")
    session.display = seq.display_frames()
    if seq.fov_mask is not None:
        session.fov_mask = seq.fov_mask
    else:
        from mrc.fov import detect_field_of_view

        fov = detect_field_of_view(frames)
        session.fov_mask = None if fov.all() else fov
    session.phase = auto.detect_contrast_phase(frames, fov_mask=session.fov_mask)
    if seq.contrast_frames is not None:
        session.contrast_frames = tuple(int(i) for i in seq.contrast_frames)
        session.notes.append(
            f"contrasted frames {session.contrast_frames[0]}-{session.contrast_frames[-1]} "
            f"from the phantom folder (detected: {session.phase.frames[0]}-"
            f"{session.phase.frames[-1]})")
    else:
        session.contrast_frames = tuple(session.phase.frames)
        session.notes.append(f"contrasted frames {session.contrast_frames[0]}-"
                             f"{session.contrast_frames[-1]} detected automatically: "
                             f"{session.phase.note}")
    if progress:
        progress(0.6, desc="picking the reference frame")
    if seq.reference is not None:
        session.reference = int(seq.reference)
        session.notes.append(f"reference frame {session.reference} from the phantom folder")
    else:
        session.reference = auto.pick_reference(frames, session.contrast_frames,
                                                energy=session.phase.energy)
        session.notes.append(f"reference frame {session.reference} picked near end-expiration")
    session.min_size = auto.default_min_size(frames.shape)
    if progress:
        progress(0.8, desc="suggesting the vessel mask")
    if seq.mask is not None:
        _compute_response(session)
        _set_mask(session, check_mask(seq.mask, frames.shape, source="mask.png"),
                  "from the phantom folder")
    else:
        suggest_mask(session)
    return session.status()


def load_input(session: Session, path: str | os.PathLike, *, progress: Callable | None = None
               ) -> str:
    """Load any input :func:`mrc.io.load_sequence` takes and suggest reference and mask."""
    path = Path(path)
    if progress:
        progress(0.05, desc=f"reading {path.name}")
    seq = load_sequence(path)
    return _set_sequence(session, seq, truth_beside(path), progress)


def load_demo(session: Session, *, n_frames: int = 40, n_contrast: int = 14, seed: int = 0,
              progress: Callable | None = None) -> str:
    """Generate the built-in phantom (no network) into the session folder and load it."""
    from mrc.phantom import make_phantom, write_phantom

    if progress:
        progress(0.0, desc="generating the demo phantom")
    folder = session.workdir / "demo-phantom"
    if not (folder / "meta.json").is_file():
        write_phantom(make_phantom(seed=seed, n_frames=n_frames, n_contrast=n_contrast), folder)
    return load_input(session, folder, progress=progress)


def _safe_name(name: str) -> str:
    base = re.sub(r"[^A-Za-z0-9._-]+", "_", Path(name).name).lstrip(".")
    return base or "upload"


def load_uploads(session: Session, files: Sequence[str | os.PathLike], *,
                 max_bytes: int = DEFAULT_MAX_UPLOAD_BYTES, progress: Callable | None = None
                 ) -> str:
    """Copy uploaded files into the session folder and load them.

    One file is loaded as is (DICOM, video, array, image); several are one image/DICOM
    folder. Files over ``max_bytes`` in total are refused.
    """
    files = [Path(f) for f in files or []]
    if not files:
        raise InputError("upload: no file given")
    total = sum(f.stat().st_size for f in files)
    if total > max_bytes:
        raise InputError(f"upload: {total / 1e6:.0f} MB is over the limit of "
                         f"{max_bytes / 1e6:.0f} MB (start the app with --max-upload-mb)")
    dest = session.workdir / "input"
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir()
    for f in files:
        shutil.copyfile(f, dest / _safe_name(f.name))
    target = dest if len(files) > 1 else dest / _safe_name(files[0].name)
    return load_input(session, target, progress=progress)


# ---------------------------------------------------------------------------- reference


def set_contrast_range(session: Session, first: int, last: int) -> str:
    """Contrasted (training) frames ``first..last`` inclusive; keeps the reference inside."""
    session.require_loaded()
    first, last = int(first), int(last)
    if first > last:
        first, last = last, first
    cf = tuple(range(max(first, 0), min(last, session.n_frames - 1) + 1))
    if len(cf) < 3:
        raise InputError(f"contrast frames: need at least 3 contrasted frames, got {len(cf)}")
    session.contrast_frames = cf
    if session.reference not in cf:
        set_reference(session, min(cf, key=lambda i: abs(i - session.reference)))
    return session.status()


def set_reference(session: Session, frame: int) -> str:
    """Use ``frame`` as the reference; the automatic mask follows, an edited one is kept."""
    session.require_loaded()
    frame = round(float(frame))
    validate_run_spec(session.n_frames, frame, session.contrast_frames)
    if frame == session.reference:
        return session.status()
    session.reference = frame
    _compute_response(session)
    if session.mask_source.startswith("automatic"):
        try:  # a new reference has its own response, hence its own Otsu threshold
            suggest_mask(session, min_size=session.min_size)
        except InputError as exc:
            session.notes.append(f"the mask of frame {frame} could not be suggested: {exc}")
    return session.status()


# ---------------------------------------------------------------------------- mask


def _compute_response(session: Session) -> None:
    session.response = auto.vessel_response(session.seq.frames, session.reference,
                                            session.contrast_frames, fov_mask=session.fov_mask)


def _set_mask(session: Session, mask: np.ndarray, source: str) -> None:
    mask = np.asarray(mask, bool)
    if session.mask is not None and session.mask_edits:
        history = session.workdir / "mask-history"
        save_mask(history / f"mask-{session.mask_edits:04d}.png", session.mask)
    session.mask = mask
    session.mask_source = source
    session.mask_edits += 1
    save_mask(session.mask_path, mask)


def suggest_mask(session: Session, *, threshold: float | None = None,
                 min_size: int | None = None) -> str:
    """The automatic vessel mask at ``threshold`` (Otsu's by default) and ``min_size``."""
    session.require_loaded()
    if session.response is None:
        _compute_response(session)
    if min_size is not None:
        session.min_size = max(0, int(min_size))
    session.threshold = session.response.threshold if threshold is None else float(threshold)
    mask = auto.segment_vessels(session.response, threshold=session.threshold,
                                min_size=session.min_size)
    _set_mask(session, mask, f"automatic, {session.response.kind} image, threshold "
              f"{session.threshold:.4g}, min size {session.min_size}")
    return session.status()


def toggle_component(session: Session, x: float, y: float) -> str:
    """Drop the mask component at ``(x, y)``, or add the vessel component found there."""
    session.require_loaded()
    if session.mask is None:
        raise InputError("mask: suggest or upload a mask first")
    h, w = session.mask.shape
    col, row = round(float(x)), round(float(y))
    if not (0 <= col < w and 0 <= row < h):
        raise InputError(f"position ({x:.0f}, {y:.0f}) is outside the {w}x{h} image")
    mask = session.mask.copy()
    if mask[row, col]:
        labels, _ = ndimage.label(mask)
        mask[labels == labels[row, col]] = False
        what = "dropped"
    else:
        if session.response is None:
            _compute_response(session)
        thr = session.response.threshold if session.threshold is None else session.threshold
        # the components the automatic mask is made of (seeds grown by hysteresis), so a
        # dropped component comes back whole
        try:
            cand = auto.segment_vessels(session.response, threshold=thr,
                                        min_size=session.min_size)
        except InputError:
            cand = np.zeros(mask.shape, bool)
        if not cand[row, col]:
            # a click beside a thin vessel: take the strongest response within 3 pixels
            r0, c0 = max(row - 3, 0), max(col - 3, 0)
            win = np.where(cand[r0:row + 4, c0:col + 4],
                           session.response.image[r0:row + 4, c0:col + 4], -np.inf)
            if not np.isfinite(win).any():
                raise InputError(f"no vessel at ({col}, {row}): paint it in the mask editor")
            dr, dc = np.unravel_index(int(np.argmax(win)), win.shape)
            row, col = r0 + int(dr), c0 + int(dc)
        labels, _ = ndimage.label(cand)
        mask |= labels == labels[row, col]
        what = "added"
    _set_mask(session, mask, f"edited ({what} the component at {col}, {row})")
    return session.status()


def _rgb(image: np.ndarray) -> np.ndarray:
    return np.repeat(np.asarray(image, np.uint8)[..., None], 3, axis=2)


def mask_overlay(session: Session, alpha: float = 0.45) -> np.ndarray | None:
    """Reference frame (RGB uint8) with the mask in red, for the preview image."""
    if session.display is None or session.mask is None:
        return None
    img = _rgb(session.display[session.reference]).astype(np.float32)
    m = session.mask
    img[m] = (1 - alpha) * img[m] + alpha * np.array(_MASK_RGBA[:3], np.float32)
    edge = m & ~ndimage.binary_erosion(m)
    img[edge] = _MASK_RGBA[:3]
    return img.astype(np.uint8)


def editor_value(session: Session) -> dict | None:
    """Value of the mask editor: reference frame background, the mask as one layer."""
    if session.display is None or session.mask is None:
        return None
    h, w = session.mask.shape
    session.editor_sent = [*session.editor_sent[-31:], _digest(session.mask)]
    layer = np.zeros((h, w, 4), np.uint8)
    layer[session.mask] = _MASK_RGBA
    bg = np.dstack([_rgb(session.display[session.reference]), np.full((h, w), 255, np.uint8)])
    return {"background": bg, "layers": [layer], "composite": None}


def _digest(mask: np.ndarray) -> bytes:
    import hashlib

    return hashlib.sha1(np.packbits(np.asarray(mask, bool)).tobytes()).digest()


def apply_painting(session: Session, value: dict | None, *, force: bool = False) -> str:
    """The mask is every pixel painted (alpha >= 128) on any layer of the editor.

    The editor starts with the current mask as its layer, so the brush adds vessel and the
    eraser removes it. The editor also fires its input event with values it was given
    (sometimes late, after a click edit): unless ``force``, a value equal to one of the
    last 32 masks given to the editor is such an echo and is ignored.
    """
    session.require_loaded()
    if not value or not value.get("layers"):
        raise InputError("mask editor: nothing to apply (paint on the reference frame first)")
    h, w = session.seq.frames.shape[1:]
    mask = np.zeros((h, w), bool)
    for layer in value["layers"]:
        if layer is None:
            continue
        arr = np.asarray(layer)
        if arr.ndim != 3 or arr.shape[2] != 4:
            raise InputError(f"mask editor: expected RGBA layers, got shape {arr.shape}")
        if arr.shape[:2] != (h, w):
            arr = cv2.resize(arr, (w, h), interpolation=cv2.INTER_NEAREST)
        mask |= arr[..., 3] >= 128
    if session.mask is not None and np.array_equal(mask, session.mask):
        return session.status()
    if not force and _digest(mask) in session.editor_sent:
        # the editor echoes a value it was given (even late, after a click edit): no edit
        return session.status()
    _set_mask(session, mask, "painted")
    session.editor_sent = [*session.editor_sent[-31:], _digest(mask)]
    return session.status()


def upload_mask(session: Session, path: str | os.PathLike) -> str:
    """A mask PNG (nonzero = vessel) of the frames' size."""
    session.require_loaded()
    mask = load_mask(path, session.seq.frames.shape)
    _set_mask(session, mask, f"uploaded ({Path(path).name})")
    return session.status()


# ---------------------------------------------------------------------------- viewer


def preview_recording(session: Session, *, chunk_frames: int = 10) -> Iterator[bytes]:
    """The loaded sequence for the viewer, at its frame rate, with the contrast energy.

    Entities: ``/live/image`` per frame, ``/reference/image`` and ``/reference/vessel_mask``
    (click a vessel there to keep or drop it), ``/contrast/energy``, ``/contrast/threshold``
    and ``/contrast/contrasted`` (1 on the training frames) as time series. Only the
    ``frame`` timeline: a click on it is a frame index.
    """
    from mrc_viewer.entities import REFERENCE_IMAGE, REFERENCE_MASK, annotation_context

    session.require_loaded()
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=uuid.uuid4().hex)
    stream = rec.binary_stream()
    rec.send_recording_name(f"{session.seq.name} · sequence")
    cf = session.contrast_frames
    bp = rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(origin="/live", name="sequence"),
            rrb.Vertical(
                rrb.Spatial2DView(origin="/reference", name="reference + mask (click a vessel)"),
                rrb.TimeSeriesView(origin="/contrast", name="contrast energy"),
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="frame", fps=session.fps or 15.0, play_state="paused",
                      loop_mode="off",
                      time_selection=rrb.components.AbsoluteTimeRange(min=cf[0], max=cf[-1])
                      if cf else None),
        collapse_panels=False,
    )
    rec.send_blueprint(bp, make_active=True, make_default=True)
    rec.log("/", annotation_context(), static=True)
    buf = cv2.imencode(".png", session.display[session.reference])[1]
    rec.log(REFERENCE_IMAGE, rr.EncodedImage(contents=buf.tobytes(), media_type="image/png"),
            static=True)
    if session.mask is not None:
        rec.log(REFERENCE_MASK, rr.SegmentationImage(np.where(session.mask, 3, 0).astype(
            np.uint8)), static=True)
    n = session.n_frames
    idx = [rr.TimeColumn("frame", sequence=np.arange(n))]
    energy = session.phase.energy
    rec.log("/contrast/energy", rr.SeriesLines(names="vesselness energy"), static=True)
    rec.log("/contrast/threshold", rr.SeriesLines(names="contrast threshold"), static=True)
    rec.log("/contrast/contrasted", rr.SeriesPoints(names="training frame"), static=True)
    rec.send_columns("/contrast/energy", indexes=idx,
                     columns=rr.Scalars.columns(scalars=np.asarray(energy, np.float64)))
    rec.send_columns("/contrast/threshold", indexes=idx, columns=rr.Scalars.columns(
        scalars=np.full(n, float(session.phase.threshold))))
    flag = np.zeros(n)
    flag[list(cf)] = float(np.max(energy))
    rec.send_columns("/contrast/contrasted", indexes=idx,
                     columns=rr.Scalars.columns(scalars=np.where(flag > 0, flag, np.nan)))
    for i in range(n):
        rec.set_time("frame", sequence=i)
        rec.log("/live/image", rr.Image(session.display[i]).compress(jpeg_quality=85))
        if (i + 1) % chunk_frames == 0:
            data = stream.read()
            if data:
                yield data
    rec.flush()
    rec.disconnect()
    data = stream.read()
    if data:
        yield data


# ---------------------------------------------------------------------------- run


def available_methods() -> list[str]:
    """Names of the registered methods, ``mrc`` first (the registry's order)."""
    return list(METHODS)


def _recording_name(seq_name: str, method: str) -> str:
    return re.sub(r"[^A-Za-z0-9._+-]+", "_", f"{seq_name}-{method}")


def run_live(session: Session, method: str = "mrc", config: MRCConfig | None = None,
             *, chunk_frames: int = 1, on_progress: Callable[[int, int], None] | None = None
             ) -> Iterator[bytes]:
    """Learn on the contrasted frames, compensate every frame, stream the recording.

    Yields encoded Rerun bytes (for the embedded viewer) as frames are computed; the same
    recording is written to ``<session>/<sequence>-<method>.rrd`` (``.partial.rrd`` until
    it is complete). Entities are those of ``mrc-viewer run`` (:class:`RecordingLogger`).
    When the generator is done, ``session.run`` holds the :class:`RunOutcome`.
    """
    session.require_loaded()
    if method not in available_methods():
        raise InputError(f"method: unknown {method!r}; expected one of "
                         f"{', '.join(available_methods())}")
    if session.mask is None or not session.mask.any():
        raise InputError("mask: the vessel mask is empty; suggest, paint or upload one")
    seq = session.seq
    t_frames = seq.frames.shape[0]
    dest = session.workdir / f"{_recording_name(seq.name, method)}.rrd"
    tmp = partial_path(dest)
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=uuid.uuid4().hex)
    stream = rec.binary_stream()
    rec.set_sinks(rr.FileSink(str(tmp)), stream)
    rec.send_recording_name(f"{seq.name} · {method}")
    session.running = True
    n_bytes = 0
    try:
        recorder = RunRecorder(
            seq, reference=session.reference, contrast_frames=session.contrast_frames,
            mask=session.mask, fov_mask=session.fov_mask, method=[method], config=config,
            recording=rec, truth=session.truth,
            notes=[*session.notes, f"vessel mask: {session.mask_source}"],
            contrast_score=None if session.phase is None else session.phase.energy,
            contrast_threshold=None if session.phase is None else session.phase.threshold,
            display=session.display,
        )
        bp = recorder.logger.blueprint()
        if session.fps:
            bp.time_panel = rrb.TimePanel(timeline="frame", fps=session.fps)
        recorder.send_blueprint = bp
        t_start = t_end = time.perf_counter()
        for i in recorder.steps():
            if i is None:  # fitted: the reference and the training are in the stream
                t_start = time.perf_counter()
            else:
                t_end = time.perf_counter()
                if on_progress:
                    on_progress(i + 1, t_frames)
            if i is None or (i + 1) % chunk_frames == 0:
                data = stream.read()
                if data:
                    n_bytes += len(data)
                    yield data
        fps = t_frames / max(t_end - t_start, 1e-9)
        rec.flush()
        rec.disconnect()
        data = stream.read()
        if data:
            n_bytes += len(data)
            yield data
        os.replace(tmp, dest)
        result = recorder.loop.result(method)
        session.run = RunOutcome(method=method, recording=dest, masks=result.masks,
                                 lost=result.lost, summary=recorder.summary, fps=fps,
                                 n_bytes=n_bytes)
        session.flags = set()
    except BaseException:
        rec.disconnect()
        tmp.unlink(missing_ok=True)
        raise
    finally:
        session.running = False


def run_summary(session: Session) -> str:
    """Markdown summary of the last run (MD and R when the truth is known)."""
    run = session.run
    if run is None:
        return "No run yet."
    s = run.summary.methods[0]
    lines = [
        f"**{run.method}** on **{session.seq.name}**: learning {s.learning_time_s:.2f} s, "
        f"{s.median_ms:.1f} ms/frame (median, live frames), {run.fps:.1f} frames/s in the app "
        f"(acquisition {session.fps or float('nan'):.1f} frames/s), {s.n_lost} frames lost",
    ]
    acc = run.accuracy
    if acc is not None:
        lines.append(f"MD {acc.md_mean:.3f} {acc.unit} (median {acc.md_median:.3f}), "
                     f"R {acc.r_mean:.3f} (median {acc.r_median:.3f}) over the live frames")
    else:
        lines.append("MD and R need ground truth (phantom); none for this sequence")
    return "  \n".join(lines)


# ---------------------------------------------------------------------------- review


def frame_of_time(session: Session, value: float) -> int:
    """Frame index of a viewer time on the current timeline (``frame`` or ``time``, s)."""
    if session.timeline == "time" and session.seq is not None:
        ts = session.seq.timestamps_ms()
        if ts is not None:
            return int(np.argmin(np.abs(np.asarray(ts, np.float64) / 1e3 - float(value))))
    return round(float(value))


def toggle_flag(session: Session, frame: int) -> list[int]:
    """Mark frame ``frame`` "roadmap off" (or unmark it); returns the flagged frames."""
    session.require_loaded()
    frame = round(float(frame))
    if not 0 <= frame < session.n_frames:
        raise InputError(f"flag: frame {frame} is out of range 0..{session.n_frames - 1}")
    session.flags.symmetric_difference_update({frame})
    return sorted(session.flags)


def save_session_review(session: Session, reviewer: str, grade: float, comment: str = ""
                        ) -> tuple[Path, Path]:
    """Write the review of the last run beside its recording (JSON and CSV, atomically)."""
    session.require_loaded()
    if session.run is None:
        raise InputError("review: run a method before grading it")
    review = Review(reviewer=reviewer or "", sequence=session.seq.name,
                    method=session.run.method, grade=grade, comment=comment or "",
                    flagged_frames=sorted(session.flags),
                    recording=session.run.recording.name)
    return save_review(review, *review_paths(session.run.recording, review.reviewer))


def export_session(session: Session, reviewer: str = "", *, out_dir: str | Path | None = None
                   ) -> list[Path]:
    """Copy the recording, the mask PNG and the review (if saved) into ``recordings/``.

    ``out_dir`` defaults to ``<app folder>/recordings``; every file is written atomically
    and named ``<sequence>-<method>-<UTC time>``.
    """
    session.require_loaded()
    if session.run is None:
        raise InputError("export: run a method first")
    out = Path(out_dir) if out_dir is not None else session.root / "recordings"
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    base = f"{_recording_name(session.seq.name, session.run.method)}-{stamp}"
    written = []

    def copier(src: Path) -> Callable[[Path], None]:
        return lambda tmp: shutil.copyfile(src, tmp)

    written.append(atomic_write(out / f"{base}.rrd", copier(session.run.recording)))
    written.append(save_mask(out / f"{base}-mask.png", session.mask))
    for src in sorted(session.run.recording.parent.glob(
            f"{session.run.recording.name[:-4]}.review-*")):
        suffix = src.name.split(".review-", 1)[1]
        written.append(atomic_write(out / f"{base}.review-{suffix}", copier(src)))
    return written


def describe_error(exc: BaseException) -> str:
    """One line for the page: the MRCError message, or the exception's type and text."""
    if isinstance(exc, MRCError):
        return str(exc)
    return f"unexpected error ({type(exc).__name__}: {exc}); see the app's terminal"
