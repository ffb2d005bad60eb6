"""The recordings the app streams to its viewer: the loaded sequence, and runs.

:func:`preview_recording` streams the sequence before a run
(:mod:`mrc_viewer.record.preview`); :func:`run_live` runs the methods on the session's
inputs through :class:`~mrc_viewer.record.recorder.RunRecorder`, streaming the recording
as frames are computed and writing it to the session folder; :func:`run_detached` runs it
in a thread of its own so a reload does not stop it; :func:`reattach_recording` is what a
reattached tab shows; :func:`stream_into_shown` adds to the recording the viewer shows
(:mod:`mrc_viewer.app.view`); :func:`welcome_recording` is what the viewer shows before a
load. Every one streams through :meth:`LiveRecording.stream`.
:func:`run_blueprint` is the app's one run blueprint.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
import uuid
from collections.abc import Callable, Generator, Iterator, Sequence
from pathlib import Path
from typing import TypeVar

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from rerun import bindings as _rr_bindings

from mrc.confidence import ConfidencePolicy
from mrc.config import MRCConfig
from mrc.errors import InputError
from mrc.inputs import save_mask
from mrc.methods import AUTO_METHOD, METHODS
from mrc_viewer.app.prefit import (
    keep_run_fits,
    resolve_run_methods,
    run_cardiac_phase,
    run_fit_spec,
    schedule_fit,
    take_fit,
)
from mrc_viewer.app.registry import release_session
from mrc_viewer.app.session import (
    AlarmSettings,
    RunOutcome,
    RunSettings,
    Session,
    recording_name,
)
from mrc_viewer.record.entities import MethodPaths, make_blueprint
from mrc_viewer.record.preview import log_preview_frame, log_preview_setup
from mrc_viewer.record.recorder import FITTED, SET_UP, RunRecorder
from mrc_viewer.record.sinks import (
    APPLICATION_ID,
    abort_partial,
    finish_partial,
    partial_path,
    send_blueprint,
)

__all__ = [
    "AUTO_LABEL",
    "FLUSH_S",
    "LAYOUTS",
    "WELCOME",
    "LiveRecording",
    "available_methods",
    "method_choices",
    "preview_recording",
    "reading_layout",
    "reattach_recording",
    "run_blueprint",
    "run_detached",
    "run_live",
    "stream_into_shown",
    "welcome_recording",
]

log = logging.getLogger("mrc.app")

T = TypeVar("T")

WELCOME_DOC = "/welcome"


class LiveRecording:
    """A recording streamed to the viewer as bytes, and to ``dest`` when given.

    The file is written as ``<dest stem>.partial.rrd`` and renamed to ``dest`` by
    :meth:`finish`; :meth:`abort` removes it. Each new recording opens a generation of the
    session's :class:`ViewerEventGate`. With ``into`` (a recording id: the one the viewer
    shows) the bytes belong to that recording instead, so the viewer merges them into it:
    no name, no file, no new generation (the viewer opens nothing). :meth:`stream` drives
    what logs into it. :meth:`release` must end every use: rerun-sdk 0.39 keeps two
    threads and about 1 MB per recording stream until
    ``flush_and_cleanup_orphaned_recordings`` runs after the last reference is gone.
    """

    def __init__(self, session: Session, name: str = "", *, dest: Path | None = None,
                 into: str | None = None) -> None:
        recording_id = into or uuid.uuid4().hex
        self.recording_id = recording_id
        self.rec: rr.RecordingStream | None = rr.RecordingStream(
            APPLICATION_ID, recording_id=recording_id)
        self._bytes = self.rec.binary_stream()
        self.dest = None if into else dest
        self.tmp = None if self.dest is None else partial_path(self.dest)
        if self.tmp is not None:
            self.rec.set_sinks(rr.FileSink(str(self.tmp)), self._bytes)
        if not into:
            self.rec.send_recording_name(name)
        self.n_bytes = 0
        self._gate = session.gate
        self._generation = None if into else session.gate.begin(recording_id)

    def read(self) -> bytes:
        """The bytes logged since the last read (may be empty)."""
        data = self._bytes.read() or b""
        self.n_bytes += len(data)
        return data

    def stream(self, steps: Generator[bool, None, T]) -> Generator[bytes, None, T]:
        """Drive ``steps`` (a generator that logs into :attr:`rec`), yielding the bytes
        logged each time it yields True, then the last bytes (:meth:`finish`); returns
        what ``steps`` returns. The one loop that streams the app's recordings to the
        viewer (a preview, a run, a change of the shown one); the caller aborts on an
        error and releases (``with live:``)."""
        while True:
            try:
                flush = next(steps)
            except StopIteration as stop:
                value = stop.value
                break
            if flush and (data := self.read()):
                yield data
        if data := self.finish():
            yield data
        return value

    def finish(self) -> bytes:
        """Flush and close the recording, rename the file into place; the last bytes.

        The close-and-rename is :func:`mrc_viewer.record.sinks.finish_partial` (a full disk is
        one OutputError and the partial file is removed). A stream's last bytes (its end)
        come after the disconnect.
        """
        if self.tmp is not None:
            finish_partial(self.rec, self.dest)
        else:
            self.rec.flush()
            self.rec.disconnect()
        return self.read()

    def abort(self) -> None:
        """Close the recording and remove its partial file."""
        if self.rec is not None and self.tmp is not None:
            abort_partial(self.rec, self.dest)
        elif self.rec is not None:
            self.rec.disconnect()
        elif self.tmp is not None:
            self.tmp.unlink(missing_ok=True)

    def __enter__(self) -> LiveRecording:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *_: object) -> None:
        """On an error (a closed stream's GeneratorExit too) :meth:`abort`; then always
        :meth:`release`."""
        try:
            if exc_type is not None:
                self.abort()
        finally:
            self.release()

    def release(self) -> None:
        """Drop the recording and free what rerun keeps of it; the viewer may settle."""
        self.rec = self._bytes = None  # (the recorder holding it is dropped first)
        _rr_bindings.flush_and_cleanup_orphaned_recordings()
        if self._generation is not None:
            self._gate.end(self._generation)


def stream_into_shown(session: Session,
                      log: Callable[[rr.RecordingStream], Generator[bool, None, None]]
                      ) -> Iterator[bytes]:
    """Run ``log`` on a stream of the recording the viewer shows (same application and
    recording id, so the viewer merges it: nothing logged before is removed); its bytes
    each time ``log`` yields True and at the end (:meth:`LiveRecording.stream`)."""
    with LiveRecording(session, into=session.view.recording_id) as live:
        yield from live.stream(log(live.rec))


def reattach_recording(session: Session, *, poll_s: float = 0.5,
                       max_wait_s: float = 3600.0) -> Iterator[bytes]:
    """What the viewer of a reattached tab (a reload, a second tab) should show.

    The last run's recording (its file, as written), once a run in progress has ended
    (the run goes on on the server while no tab shows it); else the loaded sequence
    (:func:`preview_recording`); the page's own text when no sequence is loaded
    (:func:`welcome_recording`); nothing for a closed session.
    """
    waited = 0.0
    while session.running and waited < max_wait_s:
        time.sleep(poll_s)
        waited += poll_s
    if session.closed:
        return
    if not session.loaded:
        yield from welcome_recording(session)
        return
    run = session.run
    if run is not None and run.recording.is_file():
        session.gate.begin(run.recording_id)
        session.gate.end(session.gate.generation)
        session.show(run.recording_id, "run")
        yield run.recording.read_bytes()
        return
    yield from preview_recording(session)


#: What the viewer shows before a sequence is loaded (the page's own words, not the viewer's).
WELCOME = (
    "## No sequence loaded\n\n"
    "Load a sequence on the left (tab **1 · Load**): the demo phantom, an upload (DICOM, "
    "video, frames, .npy/.npz, a .zip of a folder), a path inside the working folder or a "
    "PACS series. It plays here; check the reference (tab 2) and the vessel mask (tab 3), "
    "then **Run** (tab 4)."
)


def welcome_recording(session: Session) -> Iterator[bytes]:
    """The viewer before a load: :data:`WELCOME` in a text view (the viewer would otherwise
    show its own start page). ``session.view.kind`` is then ``"welcome"``."""
    live = LiveRecording(session, "MRC · no sequence loaded")
    session.show(live.recording_id, "welcome")

    def steps() -> Iterator[bool]:
        live.rec.log(WELCOME_DOC, rr.TextDocument(WELCOME, media_type=rr.MediaType.MARKDOWN),
                     static=True)
        send_blueprint(live.rec, rrb.Blueprint(
            rrb.TextDocumentView(name="MRC", origin=WELCOME_DOC), collapse_panels=True))
        yield True

    with live:
        yield from live.stream(steps())


def preview_inputs(session: Session) -> dict:
    """What the preview shows of the loaded sequence, as
    :func:`mrc_viewer.record.preview.log_preview_setup` takes it."""
    return dict(reference_image=session.display[session.reference], mask=session.mask,
                energy=session.phase.energy, threshold=session.phase.threshold,
                contrast_frames=session.contrast_frames, fps=session.fps)


#: Seconds between two flushes of a recording streamed to the viewer. Each flush is one
#: segment the page fetches and the viewer ingests and draws: with software rendering a
#: draw of the page's viewer takes a good part of a second or more, so a segment per frame
#: would leave the viewer far behind the run; a run still flushes at once when set up
#: and when its first frame is logged.
FLUSH_S = 0.5


def _flush_clock(flush_s: float) -> Callable[[bool], bool]:
    """``due(now=False)``: True at most once every ``flush_s`` seconds, or when ``now``."""
    last = time.perf_counter()

    def due(now: bool = False) -> bool:
        nonlocal last
        t = time.perf_counter()
        if not now and t - last < flush_s:
            return False
        last = t
        return True

    return due


def preview_recording(session: Session, *, flush_s: float = FLUSH_S) -> Iterator[bytes]:
    """The loaded sequence for the viewer, at its frame rate, with the contrast energy.

    Entities: ``/live/image`` per frame, ``/reference/image`` and ``/reference/vessel_mask``
    (click a vessel there to keep or drop it), ``/contrast/energy``, ``/contrast/threshold``
    and ``/contrast/contrasted`` (1 on the training frames) as time series. Only the
    ``frame`` timeline: a click on it is a frame index. The bytes come every ``flush_s``
    seconds and at the end.
    """
    session.require_loaded()
    live = LiveRecording(session, f"{session.seq.name} · sequence")
    session.show(live.recording_id, "preview")

    def steps() -> Iterator[bool]:
        log_preview_setup(live.rec, **preview_inputs(session))
        due = _flush_clock(flush_s)
        for i in range(session.n_frames):
            log_preview_frame(live.rec, i, session.display[i])
            yield due()

    with live:
        yield from live.stream(steps())


def available_methods() -> list[str]:
    """Names of the registered methods, ``mrc`` first (the registry's order)."""
    return list(METHODS)


#: The label of the automatic choice in the method drop-down.
AUTO_LABEL = "Automatic (gated when the run beats, else MRC)"


def method_choices() -> list[tuple[str, str]]:
    """The method drop-down's ``(label, value)`` pairs: the automatic choice first (the
    default, :func:`mrc.methods.resolve_method`), then every registered method."""
    return [(AUTO_LABEL, AUTO_METHOD), *((m, m) for m in available_methods())]


def run_live(session: Session, method: str = AUTO_METHOD, config: MRCConfig | None = None,
             *, flush_s: float = FLUSH_S,
             on_progress: Callable[[int, int], None] | None = None,
             alarm: AlarmSettings | None = None,
             compare: Sequence[str] = ()) -> Iterator[bytes]:
    """Learn on the contrasted frames, compensate every frame, stream the recording.

    ``method``: a registered method, or ``"auto"`` (the default): ``gated`` when the
    loaded sequence beats with the heart (``session.cardiac``), ``mrc`` otherwise
    (:func:`mrc.methods.resolve_method`); the run, its recording's name and
    ``session.run.method`` are the resolved method's, and ``session.run.method_note``
    says which and why. ``compare``: further methods run on the same inputs in the same
    loop and shown side by side with ``method`` (one live view each, on the shared
    timeline); ``method`` is the one graded. The automatic choice and the gated method
    get the cardiac phase (logged as ``/sequence/cardiac_phase``, its note among the
    recording's notes); a method chosen by name other than ``gated`` runs without it.

    Yields encoded Rerun bytes (for the embedded viewer) as frames are computed: once set
    up (the layout and the reference, before learning), once the first frame is logged (the
    first live one, :class:`~mrc_viewer.record.recorder.RunRecorder`), then every
    ``flush_s`` seconds and at the end (:data:`FLUSH_S`); the same
    recording is written to ``<session>/<sequence>-<method>.rrd`` (``.partial.rrd`` until
    it is complete). Entities are those of ``mrc-viewer run`` (:class:`RecordingLogger`).
    The run loop gets the sequence's pixel spacing and the confidence policy of ``alarm``
    (default: ``session.alarm``, the page's alarm controls; :meth:`AlarmSettings.policy`,
    decided once here, before any file is written), so each frame's expected error and
    alarm reach the recording and ``session.run``. The vessel mask the run uses is saved
    beside the recording (``<sequence>-<method>.run-mask.png``) when it starts: the export
    copies that file.
    Methods learnt in the background on exactly these inputs (:mod:`mrc_viewer.app.prefit`,
    :func:`~mrc_viewer.app.prefit.take_fit`) are used without fitting again, once a fit in
    progress has ended; a fit of other inputs is dropped; what the run fitted is kept for
    the next run on the same inputs.
    When the generator is done, ``session.run`` holds the :class:`RunOutcome`; the
    recording stream is released whatever happens, and a session closed during the run
    is released when it ends.
    """
    session.run_settings = RunSettings(method, config, tuple(compare or ()))  # the page's
    method, compare, method_note, uses_heart = resolve_run_methods(session, method, compare)
    for m in (method, *compare):
        _check_run(session, m)
    spec = run_fit_spec(session, method, compare, config)
    taken = take_fit(session, spec)  # learnt in the background on these inputs, or None
    alarm = session.alarm if alarm is None else alarm
    policy = alarm.policy(has_spacing=session.seq.pixel_spacing_mm is not None)  # fail first
    label = "+".join((method, *compare))
    dest = session.workdir / f"{recording_name(session.seq.name, label)}.rrd"
    mask_file = dest.with_name(f"{dest.name[:-4]}.run-mask.png")
    mask_partial = dest.with_name(f"{dest.name[:-4]}.run-mask.partial.png")
    mask = session.mask.copy()
    save_mask(mask_partial, mask)
    live = LiveRecording(session, f"{session.seq.name} · {label}", dest=dest)
    session.show(live.recording_id, "run")
    session.running = True
    recorder, done = None, False
    try:
        recorder = _run_recorder(session, [method, *compare], config, live.rec, mask,
                                 policy, uses_heart=uses_heart, method_note=method_note,
                                 fitted=None if taken is None else taken.result)
        fps = yield from live.stream(_run_steps(recorder, session.n_frames, flush_s,
                                                on_progress))
        keep_run_fits(session, spec, recorder.loop.fitted, taken)
        os.replace(mask_partial, mask_file)
        session.run = RunOutcome(method=method, recording=dest, summary=recorder.summary,
                                 results={m: recorder.loop.result(m)
                                          for m in (method, *compare)},
                                 fps=fps, n_bytes=live.n_bytes,
                                 pixel_spacing_mm=session.seq.pixel_spacing_mm,
                                 mask_file=mask_file,
                                 warnings=tuple(dict.fromkeys(recorder.warnings)),
                                 recording_id=live.recording_id, compared=compare,
                                 method_note=method_note,
                                 lost_reason=recorder.lost_reason[method])
        session.flags = set()
        done = True
    except BaseException:
        live.abort()
        with contextlib.suppress(OSError):
            mask_partial.unlink()
        raise
    finally:
        recorder = None
        live.release()
        session.running = False
        if session.closed.startswith("pending: "):
            release_session(session, session.closed.removeprefix("pending: "))
        elif done:  # edits made during the run: the next run's learning
            schedule_fit(session)


def run_detached(session: Session, method: str = AUTO_METHOD, config: MRCConfig | None = None,
                 *, on_progress: Callable[[int, int], None] | None = None,
                 on_done: Callable[[], None] | None = None, **kwargs) -> Iterator[bytes]:
    """:func:`run_live` in a thread of its own, its bytes yielded here.

    The run does not depend on the page: when the generator is closed (the tab was
    reloaded or closed, Gradio cancelled the event) the run goes on to its end, writes its
    recording and sets ``session.run``; a reattached tab then shows it. ``on_progress`` is
    called here (in the caller's thread), ``on_done`` in the run's thread when the run has
    ended, whatever the outcome. Errors of the run are raised here while it is attached.
    """
    import queue

    messages: queue.Queue = queue.Queue()
    attached = threading.Event()
    attached.set()

    def progress(i: int, n: int) -> None:
        if attached.is_set():
            messages.put(("progress", (i, n)))

    def work() -> None:
        try:
            for chunk in run_live(session, method, config, on_progress=progress, **kwargs):
                if attached.is_set():
                    messages.put(("data", chunk))
            messages.put(("done", None))
        except BaseException as exc:
            if not attached.is_set():
                log.warning("run of %s in a detached session failed: %s", method, exc)
            messages.put(("error", exc))
        finally:
            session.running = False
            if on_done is not None:
                on_done()

    session.running = True  # before the thread starts: a reattach waits for it
    threading.Thread(target=work, daemon=True,
                     name=f"mrc-run-{session.session_id[:8]}").start()
    try:
        while True:
            kind, value = messages.get()
            if kind == "data":
                yield value
            elif kind == "progress":
                if on_progress is not None:
                    on_progress(*value)
            elif kind == "done":
                return
            else:
                raise value
    finally:
        attached.clear()


def _check_run(session: Session, method: str) -> None:
    session.require_loaded()
    if method not in available_methods():
        raise InputError(f"method: unknown {method!r}; expected {AUTO_METHOD!r} or one of "
                         f"{', '.join(available_methods())}")
    if session.mask is None or not session.mask.any():
        raise InputError("mask: the vessel mask is empty; suggest, paint or upload one")


def _run_recorder(session: Session, methods: Sequence[str], config: MRCConfig | None,
                  rec: rr.RecordingStream, mask: np.ndarray, policy: ConfidencePolicy, *,
                  uses_heart: bool = False, method_note: str = "",
                  fitted: Callable | None = None) -> RunRecorder:
    """The run loop of ``methods`` on the session's inputs and ``mask``, logged to ``rec``
    (with the cardiac phase and its notes when ``uses_heart``), judged by ``policy``;
    ``fitted`` gives the methods learnt beforehand (:mod:`mrc_viewer.app.prefit`)."""
    phase = session.phase
    notes = [*session.notes, *(session.cardiac_notes() if uses_heart else ())]
    if method_note:
        notes.append(method_note)
    recorder = RunRecorder(
        session.seq, reference=session.reference, contrast_frames=session.contrast_frames,
        mask=mask, fov_mask=session.fov_mask, method=list(methods), config=config,
        confidence=policy, recording=rec, truth=session.truth,
        notes=[*notes, f"vessel mask: {session.mask_source}"],
        cardiac_phase=run_cardiac_phase(session, uses_heart), fitted=fitted,
        contrast_score=None if phase is None else phase.energy,
        contrast_threshold=None if phase is None else phase.threshold,
        display=session.display, send_blueprint=run_blueprint(session, methods),
        raw_frames=False,  # streamed to the browser's viewer: the 8-bit frames only
        # lossless and uncompressed: no PNG to encode per frame here nor to decode in the
        # viewer when it plays the run (the stream's own compression still applies)
        lossless="raw",
    )
    return recorder


def _run_steps(recorder: RunRecorder, n_frames: int, flush_s: float,
               on_progress: Callable[[int, int], None] | None) -> Generator[bool, None, float]:
    """Drive the recorder (for :meth:`LiveRecording.stream`: True when the bytes logged
    should go to the viewer: once set up, before learning, so the viewer lays out the run
    and shows the reference while the methods learn; once the first frame is logged (the
    recorder logs the first live frame first); then at most every ``flush_s`` seconds);
    returns the frames/s of the loop. The progress counts the frames logged, every one."""
    t_start = t_end = time.perf_counter()
    done = 0
    due = _flush_clock(flush_s)
    if on_progress:
        on_progress(0, n_frames)  # learning on the contrasted frames
    for i in recorder.steps():
        if i == FITTED:  # the training goes with the first frame
            t_start = time.perf_counter()
        elif i != SET_UP:
            done += 1
            t_end = time.perf_counter()
            if on_progress:
                on_progress(done, n_frames)
        yield i != FITTED and due(i == SET_UP or done == 1)
    return n_frames / max(t_end - t_start, 1e-9)


def run_blueprint(session: Session, methods: Sequence[str] | None = None) -> rrb.Blueprint:
    """The blueprint of a run recording of the session: ``methods`` side by side (default:
    those of the last run), the session's layers, its frame rate in the time panel.

    ``session.view.layout`` ``"reading"`` (the default) gives the live views most of the
    viewer (:func:`reading_layout`); ``"debugging"`` is the recordings' own layout
    (:func:`mrc_viewer.record.entities.make_blueprint`: the timing, tracking and contrast
    series, the configuration, the log). The roadmap outline is drawn without labels in
    either (one label per contour would cover the image).

    The one builder of the app's run blueprint: the run sends it first in its stream
    (:class:`~mrc_viewer.record.recorder.RunRecorder`), and a change of the layers sends
    it again with the new ones (:func:`mrc_viewer.app.view.view_stream`). The app's runs
    always judge confidence, so the expected error has its series view.
    """
    methods = session.run.methods if methods is None else tuple(methods)
    spacing = session.seq.pixel_spacing_mm
    unit = "px" if spacing is None else "mm"
    h, w = session.seq.frames.shape[1:]
    bp = make_blueprint(methods, has_truth=session.truth is not None, md_unit=unit,
                        confidence_unit=unit, layers=session.view.layers,
                        image_size=(w, h))
    for view in bp.root_container.contents[0].contents[:len(methods)]:  # the live views
        # the outline's strips carry the roadmap's class: without this the viewer writes
        # the class label at every contour, overlapping and cut, over the image
        view.defaults.append(rr.LineStrips2D.from_fields(show_labels=False))
    if session.view.layout == "reading":
        bp = reading_layout(bp, methods)
    if session.fps:
        bp.time_panel = rrb.TimePanel(timeline="frame", fps=session.fps)
    return bp


#: The layouts of a run in the app's viewer (``ViewSettings.layout``).
LAYOUTS = ("reading", "debugging")


def reading_layout(debugging: rrb.Blueprint, methods: Sequence[str]) -> rrb.Blueprint:
    """The layout a clinician reads, made of the views of ``debugging`` (the recordings'
    layout of one live view per method, :func:`mrc_viewer.record.entities.make_blueprint`):
    the live views take three quarters of the width and the whole height; beside them, the
    reference as a small view, the per-frame confidence (the expected error, with the true
    MD on a phantom) and the frames without a roadmap or with a low-confidence one (the
    recordings' ``tracking/lost`` and ``tracking/low_confidence`` series, 1 on such a
    frame: their marks line up with the time cursor). The timing, tracking and contrast
    series, the configuration and the log are in the debugging layout.
    """
    n_live = len(methods)
    top, series = debugging.root_container.contents
    live_views, (reference, _tabs) = top.contents[:n_live], top.contents[n_live].contents
    confidence = series.contents[-1]  # expected error (and MD), else the tracking tabs
    paths = [MethodPaths(m) for m in methods]
    flags = rrb.TimeSeriesView(
        name="no roadmap · low confidence (1 on the frame)",
        contents=[e for p in paths for e in (p.lost_flag, p.low_confidence_flag)])
    side = rrb.Vertical(reference, confidence, flags, row_shares=[2, 2, 1])
    return rrb.Blueprint(
        rrb.Horizontal(*live_views, side, column_shares=[3] * n_live + [1]),
        collapse_panels=False,
    )
