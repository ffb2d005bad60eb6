"""An MRC run as a Rerun recording: the run loop observed by a logger.

:class:`RunRecorder` drives :class:`mrc.run.RunLoop` and logs each step through a
:class:`~mrc_viewer.record.logger.RecordingLogger`; :func:`record_run` is the work
function behind ``mrc-viewer run`` (fit, predict every frame, log as it goes), and the
app's runs use :class:`RunRecorder` directly. The engine's Python log reaches the
recording through :class:`RecordingLogHandler`.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import numpy as np
import rerun as rr

from mrc.confidence import ConfidencePolicy
from mrc.config import MRCConfig
from mrc.errors import InputError
from mrc.methods import Method
from mrc.metrics import score_run, summarize
from mrc.run import RunLoop, confidence_policy
from mrc.summary import MethodSummary, RunSummary, frame_counts
from mrc_viewer.record.entities import LIVE_IMAGE, LOGS
from mrc_viewer.record.logger import RecordingLogger

__all__ = ["FITTED", "SET_UP", "Prefitted", "RecordingLogHandler", "RunRecorder", "engine_log",
           "parse_methods", "record_run"]

log = logging.getLogger("mrc.viewer")

#: What :meth:`RunRecorder.steps` yields before the frames: the set-up is logged (the
#: blueprint, the run's document, the series' names, the reference and its mask), then
#: every method is fitted (its training logged). A live stream flushes at both, so the
#: viewer lays out the run and shows the reference while the methods learn.
SET_UP, FITTED = "set-up", "fitted"


#: Methods fitted before the run on exactly its inputs (:func:`mrc.run.fit_method`), and the
#: engine's log records emitted while they were fitted (logged into the run's recording as
#: if emitted at its learning); what ``RunRecorder(fitted=...)`` gets from its callable.
Prefitted = tuple[Mapping[str, Method], Sequence[logging.LogRecord]]

_LEVEL_LOCK = threading.Lock()
_LEVEL_USERS: list[int] = []  # the ``mrc`` logger's level before the first user lowered it


@contextlib.contextmanager
def engine_log(handler: logging.Handler) -> Iterator[None]:
    """``handler`` on the ``mrc`` logger, which passes INFO records while it is there.

    Several runs and background fits use it at once, in their own threads: the level is
    lowered by the first and put back by the last (a save-and-restore per user would leave
    it lowered, or put it back under another user's feet).
    """
    log_ = logging.getLogger("mrc")
    with _LEVEL_LOCK:
        if not _LEVEL_USERS:
            _LEVEL_USERS.append(log_.level)
            if log_.getEffectiveLevel() > logging.INFO:
                log_.setLevel(logging.INFO)
        else:
            _LEVEL_USERS.append(_LEVEL_USERS[0])
        log_.addHandler(handler)
    try:
        yield
    finally:
        with _LEVEL_LOCK:
            log_.removeHandler(handler)
            level = _LEVEL_USERS.pop()
            if not _LEVEL_USERS:
                log_.setLevel(level)


# The recording whose run step is executing in this thread. Several runs (app sessions) can
# log at once on the shared ``mrc`` logger; each handler keeps only the records emitted
# while its own run's step executes, in whatever thread the step runs.
_ACTIVE = threading.local()


class RecordingLogHandler(rr.LoggingHandler):
    """Python logging into one given recording, as ``TextLog`` rows at ``entity``.

    ``rr.LoggingHandler`` writes to the thread's active recording; this one writes to the
    stream it was given, and only records emitted while that recording's run step
    executes (:meth:`RunRecorder.steps` marks it), so a run never leaks its log into
    another session's recording.
    """

    def __init__(self, recording: rr.RecordingStream, entity: str = LOGS,
                 warnings: list[str] | None = None) -> None:
        super().__init__(entity)
        self._recording = recording
        #: The messages of the warnings (and worse) it logged, for the app's page.
        self.warnings: list[str] = [] if warnings is None else warnings

    def emit(self, record: logging.LogRecord) -> None:
        """Log ``record`` as a ``TextLog`` on the current frame."""
        if getattr(_ACTIVE, "recording", None) is not self._recording:
            return
        try:
            level = self.LVL2NAME.get(record.levelno) or rr.TextLogLevel(record.levelname)
            text = f"{record.name}: {record.getMessage()}"
            self._recording.log(self.path_prefix, rr.TextLog(text, level=level))
            if record.levelno >= logging.WARNING:
                self.warnings.append(record.getMessage())
        except Exception:  # a logging handler must never raise into the caller
            self.handleError(record)


def parse_methods(method: str | Sequence[str]) -> list[str]:
    """Method names from ``"mrc"``, ``"mrc,static"`` or a list of either, in order, unique."""
    names = [method] if isinstance(method, str) else list(method)
    out: list[str] = []
    for name in names:
        for part in str(name).split(","):
            part = part.strip()
            if part and part not in out:
                out.append(part)
    if not out:
        raise InputError("method: no method given")
    return out


def _true_masks(truth: Any, shape: tuple[int, ...]) -> np.ndarray | None:
    if truth is None:
        return None
    masks = np.asarray(getattr(truth, "masks", truth))
    if masks.shape != tuple(shape):
        raise InputError(
            f"truth: expected true masks of shape {tuple(shape)} (the sequence), "
            f"got {masks.shape}; is it the truth of another sequence?"
        )
    return masks.astype(bool, copy=False)


def _raw_differs(frames: np.ndarray, display: np.ndarray) -> bool:
    """Whether the frames as stored are not the display frames (then both are logged)."""
    return not (frames.dtype == np.uint8 and frames.shape == display.shape
                and np.array_equal(frames, display))


def record_run(
    seq,
    *,
    reference: int,
    contrast_frames: Sequence[int],
    mask: np.ndarray,
    fov_mask: np.ndarray | None,
    method: str | Sequence[str],
    config: MRCConfig | None,
    recording: rr.RecordingStream,
    truth: Any = None,
    jpeg_quality: int | None = None,
    lossless: str = "png",
    opacity: float = 0.5,
    notes: Sequence[str] = (),
    send_blueprint: bool | Any = True,
    on_frame: Callable[[int, RecordingLogger], None] | None = None,
    contrast_score: np.ndarray | None = None,
    contrast_threshold: float | None = None,
    confidence: bool | ConfidencePolicy | None = True,
    confidence_threshold_mm: float | None = None,
    cardiac_phase: np.ndarray | None = None,
    raw_frames: bool = True,
) -> RunSummary:
    """Fit each method, predict every frame and log everything to ``recording``.

    Parameters
    ----------
    seq : mrc.io.Sequence
        The sequence (only its file stem ``seq.name`` and de-identified metadata are logged).
    reference, contrast_frames, mask, fov_mask, config
        As for :func:`mrc.run.fit_method`.
    method : str or sequence of str
        One method, several, or a comma list (``"mrc,static"``); side by side in one
        recording.
    recording : rr.RecordingStream
        Destination; its sinks are set up by the caller.
    truth : mrc.phantom.Truth or ndarray (T, H, W), optional
        True masks (phantom): logged per frame and used to score MD and R.
    jpeg_quality : int, optional
        JPEG quality of the live image; default lossless.
    lossless : {"png", "raw"}
    opacity : float
        Opacity of the roadmap overlay in the default blueprint.
    notes : sequence of str
        What was chosen automatically (from :func:`mrc.inputs.resolve_run_inputs`).
    send_blueprint : bool or rerun.blueprint.Blueprint
        Send the default blueprint with the recording, or this one.
    on_frame : callable, optional
        Called with ``(frame index, logger)`` after each frame is logged.
    contrast_score : ndarray, shape (T,), optional
        Per-frame contrast score of the automatic contrast phase
        (:attr:`mrc.auto.ContrastPhase.energy`), logged as a series with its threshold.
    contrast_threshold : float, optional
    confidence : bool or mrc.confidence.ConfidencePolicy
        The expected error of every frame and the low-confidence alarm (default on; see
        :func:`mrc.run.confidence_policy`); False: only fallback frames are
        low-confidence and no expected error is logged.
    confidence_threshold_mm : float, optional
        The alarm's threshold (default 1 mm; needs the sequence's pixel spacing).
    cardiac_phase : ndarray, shape (T,), optional
        The cardiac phase of every frame (:mod:`mrc.cardiac`): given to the gated method
        and logged as the series ``/sequence/cardiac_phase``.
    raw_frames : bool
        Log every frame as stored (full bit depth, ``/live/raw``, lossless, in a hidden
        view) beside the 8-bit display frame (default); not logged when the two are the
        same pixels (8-bit data the display window leaves unchanged).

    Returns
    -------
    RunSummary
    """
    recorder = RunRecorder(
        seq, reference=reference, contrast_frames=contrast_frames, mask=mask,
        fov_mask=fov_mask, method=method, config=config, recording=recording, truth=truth,
        jpeg_quality=jpeg_quality, lossless=lossless, opacity=opacity, notes=notes,
        send_blueprint=send_blueprint, contrast_score=contrast_score,
        contrast_threshold=contrast_threshold, confidence=confidence,
        confidence_threshold_mm=confidence_threshold_mm, cardiac_phase=cardiac_phase,
        raw_frames=raw_frames,
    )
    for i in recorder.steps():
        if isinstance(i, int) and on_frame is not None:
            on_frame(i, recorder.logger)
    return recorder.summary


class RunRecorder:
    """The run loop (:class:`mrc.run.RunLoop`) observed by a :class:`RecordingLogger`.

    :func:`record_run` and the browser app drive :meth:`steps`; it logs the set-up, each
    method's training, every frame and, at the end, the scores and the summary. The
    parameters are those of :func:`record_run`; ``display`` replaces the sequence's own
    display frames (T, H, W) uint8 when given. The run loop gets the sequence's pixel
    spacing and the confidence policy, so each frame's expected error and alarm
    (:meth:`mrc.run.RunLoop.verdict`) reach the recording. With ``first_live_early`` (the
    default) the contrasted frames before the first live one are logged just after it
    (:meth:`_predict_and_log`: the same rows, the first live roadmap sooner in a live
    viewer); False logs every frame as it is predicted. ``fitted``, called when the run
    would learn (after the set-up is logged: it may wait, for a fit still in progress),
    gives methods fitted beforehand on exactly these inputs (:data:`Prefitted`, or None):
    the run loop uses them without fitting again (``RunLoop(fitted=...)``), their log
    records are logged then, and the run fits the others; an exception it raises is the
    run's, as a fit's would be.

    Attributes
    ----------
    loop : mrc.run.RunLoop
        Per-method results (:meth:`mrc.run.RunLoop.result`) once :meth:`steps` is done.
    logger : RecordingLogger
    summary : RunSummary or None
        Set when :meth:`steps` is done.
    """

    def __init__(self, seq, *, reference: int, contrast_frames: Sequence[int],
                 mask: np.ndarray, fov_mask: np.ndarray | None, method: str | Sequence[str],
                 config: MRCConfig | None, recording: rr.RecordingStream, truth: Any = None,
                 jpeg_quality: int | None = None, lossless: str = "png",
                 opacity: float = 0.5, notes: Sequence[str] = (),
                 send_blueprint: bool | Any = True, contrast_score: np.ndarray | None = None,
                 contrast_threshold: float | None = None,
                 display: np.ndarray | None = None,
                 confidence: bool | ConfidencePolicy | None = True,
                 confidence_threshold_mm: float | None = None,
                 cardiac_phase: np.ndarray | None = None, raw_frames: bool = True,
                 first_live_early: bool = True,
                 fitted: Callable[[], Prefitted | None] | None = None) -> None:
        self.seq = seq
        self.first_live_early = bool(first_live_early)
        self.cardiac_phase = cardiac_phase
        self.methods = parse_methods(method)
        spacing = seq.pixel_spacing_mm
        self.confidence = confidence_policy(
            confidence, threshold_mm=confidence_threshold_mm, has_spacing=spacing is not None
        )
        self._loop_args = dict(
            reference=reference, contrast_frames=contrast_frames, mask=mask,
            methods=self.methods, config=config, fov_mask=fov_mask, pixel_spacing_mm=spacing,
            confidence=self.confidence, cardiac_phase=cardiac_phase)
        self.loop = RunLoop(seq.frames, **self._loop_args)
        self._fitted = fitted
        #: The methods the run did not fit itself (given by ``fitted``), once it has learnt.
        self.prefitted: tuple[str, ...] = ()
        #: Why each method has no roadmap on a frame (``Prediction.lost_reason``; "" where
        #: it has one), (T,) object arrays filled as the frames are predicted.
        self.lost_reason = {m: np.full(seq.frames.shape[0], "", dtype=object)
                            for m in self.methods}
        self.recording = recording
        self.true_masks = _true_masks(truth, seq.frames.shape)
        self.notes = tuple(notes)
        self.send_blueprint = send_blueprint
        self.contrast = (contrast_score, contrast_threshold)
        self.display = seq.display_frames() if display is None else display
        self._raw_requested = bool(raw_frames)
        #: The frames as stored, logged beside the display frames; None when they are the
        #: display frames themselves (uint8 that the display window leaves unchanged) or
        #: ``raw_frames`` is False.
        self.raw = seq.frames if raw_frames and _raw_differs(seq.frames, self.display) else None
        ts_ms = seq.timestamps_ms()
        self.times_s = None if ts_ms is None else np.asarray(ts_ms, np.float64) / 1e3
        h, w = seq.frames.shape[1:]
        self.logger = RecordingLogger(
            recording, methods=self.methods, shape=(h, w), jpeg_quality=jpeg_quality,
            lossless=lossless, opacity=opacity, has_truth=self.true_masks is not None,
            md_unit="px" if seq.pixel_spacing_mm is None else "mm",
            confidence=self.confidence, pixel_spacing_mm=spacing,
        )
        self.summary: RunSummary | None = None
        #: The engine's warnings during :meth:`steps` (the app shows them on the page).
        self.warnings: list[str] = []

    def _time(self, i: int) -> float | None:
        return None if self.times_s is None else float(self.times_s[i])

    def steps(self) -> Iterator[int | str]:
        """Run and log; yields :data:`SET_UP` once the set-up is logged, :data:`FITTED`
        once every method is fitted, then each frame index."""
        self._handler = handler = RecordingLogHandler(self.recording, warnings=self.warnings)
        handler.setLevel(logging.INFO)
        steps = self._steps()
        with engine_log(handler):
            try:
                while True:
                    _ACTIVE.recording = self.recording
                    try:
                        step = next(steps)
                    except StopIteration:
                        return
                    finally:
                        _ACTIVE.recording = None
                    yield step
            finally:
                steps.close()

    def _log_step(self, i: int, preds: dict, verdicts: dict, engine_ms: float,
                  loop_ms: dict[int, float]) -> None:
        """Log frame ``i``: its image, each method's prediction with its verdict, and the
        frame's loop time (``engine_ms`` of prediction plus the logging)."""
        logger, t = self.logger, time.perf_counter()
        true_mask = None if self.true_masks is None else self.true_masks[i]
        logger.log_frame(i, self.display[i], true_mask, self._time(i))
        if self.raw is not None:
            logger.log_raw_frame(i, self.raw[i], self._time(i))
        for m, pred in preds.items():
            logger.log_prediction(m, i, pred, verdicts[m])
        loop_ms[i] = engine_ms + (time.perf_counter() - t) * 1e3
        logger.log_loop_ms(loop_ms[i])

    def _predict_and_log(self, loop_ms: dict[int, float]) -> Iterator[int]:
        """Predict every frame in order (the roadmaps depend on it: warm-started tracking,
        the alarm's hold) and log it; yields each frame index once it is logged.

        The contrasted frames before the first live one (a run whose contrast comes
        first) are predicted, kept and logged just after that live frame, so the first
        live roadmap reaches a live viewer without waiting for the logging of the training
        frames. Each frame is logged as it would be in order: its prediction, its verdict
        and the state of the frame before it (:meth:`RecordingLogger.previous_frame`); the
        engine's log lines keep their frames.
        """
        loop, logger = self.loop, self.logger
        live = loop.live_frames
        first_live = int(live[0]) if len(live) and self.first_live_early else -1
        ahead: list[tuple[int, dict, dict, float]] = []  # predicted, not yet logged
        t0 = time.perf_counter()
        for i, preds in loop.predict():
            verdicts = {m: loop.verdict(m) for m in preds}
            for m, pred in preds.items():
                if pred.lost:
                    self.lost_reason[m][i] = pred.lost_reason or "no confident roadmap"
            engine_ms = (time.perf_counter() - t0) * 1e3
            if i < first_live:
                ahead.append((i, preds, verdicts, engine_ms))
                # the engine's log of the next frame goes where it would in order: at
                # this frame, the last one logged by then
                logger.set_time(i, self._time(i))
            else:
                if ahead and i == first_live:
                    before = logger.previous_frame()  # as before the first frame
                    _, last, last_verdicts, _ = ahead[-1]
                    logger.previous_frame(
                        {m: logger.roadmap_state(last[m], last_verdicts[m]) for m in last})
                self._log_step(i, preds, verdicts, engine_ms, loop_ms)
                yield i
                if ahead and i == first_live:
                    after = logger.previous_frame()
                    logger.previous_frame(before)
                    for step in ahead:
                        self._log_step(*step, loop_ms)
                        yield step[0]
                    logger.previous_frame(after)
                    ahead = []
                    logger.set_time(i, self._time(i))
            t0 = time.perf_counter()

    def _take_prefitted(self) -> RunLoop:
        """The run loop with the methods ``fitted`` gives (their log records logged now, in
        this run's step), or the loop as made."""
        given = self._fitted() if self._fitted is not None else None
        if given is None:
            return self.loop
        methods, records = given
        for record in records:
            self._handler.handle(record)
        fitted = {m: comp for m, comp in methods.items() if m in self.methods}
        self.prefitted = tuple(fitted)
        self.loop = RunLoop(self.seq.frames, **self._loop_args, fitted=fitted)
        return self.loop

    def _steps(self) -> Iterator[int | str]:
        seq, loop, logger = self.seq, self.loop, self.logger
        frames, reference, cf = seq.frames, loop.reference, loop.contrast_frames
        if self.send_blueprint is True:
            logger.send_blueprint()
        elif self.send_blueprint:
            logger.send_blueprint(self.send_blueprint)
        logger.log_setup()
        logger.log_confidence_threshold(frames.shape[0], self.times_s)
        logger.log_run_info(
            name=seq.name, shape=frames.shape, dtype=str(frames.dtype),
            metadata=dict(seq.metadata), reference=reference, contrast_frames=cf,
            configs={m: loop.config.to_dict() for m in self.methods},
            pixel_spacing_mm=seq.pixel_spacing_mm, spacing_source=seq.spacing_source,
            frame_time_ms=seq.frame_time_ms, notes=self.notes,
            raw_frame=(logger.raw_codec(self.raw.dtype, getattr(seq, "bits_stored", None))
                       if self.raw is not None else
                       f"the live image ({LIVE_IMAGE}: the display window leaves it unchanged)"
                       if self._raw_requested else ""),
        )
        if self.contrast[0] is not None:
            logger.log_contrast_score(*self.contrast, self.times_s)
        if self.cardiac_phase is not None:
            logger.log_cardiac_phase(self.cardiac_phase, self.times_s)
        logger.log_reference(self.display[reference], loop.mask)
        for note in self.notes:
            log.info("%s: %s", seq.name, note)
        yield SET_UP

        logger.set_time(reference, self._time(reference))
        loop = self._take_prefitted()
        for m, comp in loop.fit():
            log.info("%s: learnt in %.3f s%s", m, comp.learning_time_s,
                     " before Run (in the background)" if m in self.prefitted else "")
            logger.log_training(m, comp, cf)
            logger.set_time(reference, self._time(reference))
        yield FITTED

        run = RunSummary(n_frames=frames.shape[0], methods=[])
        loop_ms: dict[int, float] = {}
        yield from self._predict_and_log(loop_ms)
        run.loop_ms = [loop_ms[i] for i in sorted(loop_ms)]

        live = loop.live_frames
        spacing = seq.pixel_spacing_mm
        for m in self.methods:
            res = loop.result(m)
            s = MethodSummary(m, res.learning_time_s)
            s.ms_per_frame = res.ms_per_frame.tolist()
            s.live_ms = res.ms_per_frame[live].tolist()
            s.counts = counts = frame_counts(res)
            s.n_lost, s.n_low_confidence = counts.n_lost, counts.n_low_confidence
            s.n_expected_error, s.n_fallback = counts.n_expected_error, counts.n_fallback
            s.confidence_unit = logger.confidence_unit
            s.threshold = logger.threshold
            if len(live) and np.isfinite(res.expected_error_px[live]).any():
                scale = 1.0 if spacing is None else spacing
                s.expected_error_median = float(np.nanmedian(res.expected_error_px[live]) * scale)
            policy = self.confidence or ConfidencePolicy()
            advice = res.reinjection(policy.refresh_after_frames)
            s.refresh_advice = "" if advice is None else advice.message()
            if advice is not None:
                s.reinjection_cause, s.reinjection_onset = advice.cause, advice.onset
            if self.confidence is not None:
                s.probability = float(self.confidence.probability)
                s.hold_frames = int(self.confidence.hold_frames)
            if s.refresh_advice:
                self.recording.log(logger.paths[m].events, rr.TextLog(
                    f"{m}: {s.refresh_advice}", level=rr.TextLogLevel.WARN))
            if self.true_masks is not None:
                scores = score_run(res.masks, self.true_masks, range(frames.shape[0]),
                                   pixel_spacing_mm=seq.pixel_spacing_mm, lost=res.lost)
                logger.log_scores(m, scores, self.times_s)
                if len(live):
                    s.accuracy = summarize([scores[i] for i in live])
            run.methods.append(s)
        logger.log_summary(run)
        for s in run.methods:
            log.info("%s", s.line())
        self.summary = run
