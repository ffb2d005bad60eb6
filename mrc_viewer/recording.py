"""Turn an MRC run into a Rerun recording: images, roadmaps, corners, flows and series.

:class:`RecordingLogger` maps engine results (a :class:`mrc.Prediction`, a fitted method,
frame scores) onto the entities of :mod:`mrc_viewer.entities`, into any
``rr.RecordingStream`` (file, viewer, memory or binary stream). :func:`record_run` is the
work function behind ``mrc-viewer run``: fit, predict every frame, log as it goes.

Convention: frame indices are positions in the whole sequence; points are ``(x, y)``
pixels, origin top-left; flows go reference -> frame.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import rerun as rr

import mrc
from mrc.confidence import ConfidencePolicy
from mrc.config import MRCConfig
from mrc.engine.checks import check_pixel_spacing
from mrc.engine.compensator import Prediction
from mrc.errors import InputError
from mrc.io.paths import display_text
from mrc.metrics import FrameScore, SequenceSummary, summarize
from mrc.pipeline import Method, confidence_policy, score_run
from mrc.run import FrameVerdict, RunLoop
from mrc.summary import FrameCounts, frame_counts
from mrc_viewer.entities import (
    CARDIAC_PHASE,
    CONTRAST_SCORE,
    CONTRAST_THRESHOLD,
    LIVE_IMAGE,
    LIVE_TRUTH,
    LOGS,
    LOOP_MS,
    REFERENCE_IMAGE,
    REFERENCE_MASK,
    RUN_INFO,
    SUMMARY,
    ClassId,
    Layers,
    MethodPaths,
    annotation_context,
    confidence_threshold,
    make_blueprint,
)

__all__ = [
    "MethodSummary",
    "RecordingLogHandler",
    "RecordingLogger",
    "RunRecorder",
    "RunSummary",
    "parse_methods",
    "record_run",
]

log = logging.getLogger("mrc.viewer")

_STAGES = ("track", "predict", "gof", "warp", "total")
# Series value of each fallback tier (see mrc.engine.model.FALLBACK_TIERS).
_TIER_CODE = {"": 0, "floor": 1, "affine": 2, "shift": 3, "phase": 4, "image": 5, "global": 6}


# The recording whose run step is executing in this thread. Several runs (app sessions) can
# log at once on the shared ``mrc`` logger; each handler keeps only the records emitted
# while its own run's step executes, in whatever thread the step runs.
_ACTIVE = threading.local()


def _outline(mask: np.ndarray, class_id: int) -> rr.LineStrips2D:
    """The contours of ``mask`` (H, W) bool as closed line strips, (x, y) pixel centres."""
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_LIST,
                                   cv2.CHAIN_APPROX_SIMPLE)
    strips = [np.vstack([c[:, 0], c[:1, 0]]).astype(np.float32) for c in contours if len(c) > 1]
    return rr.LineStrips2D(strips, class_ids=[class_id] * len(strips), radii=rr.Radius.ui_points(
        1.5), draw_order=1.5)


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


@dataclass
class MethodSummary:
    """What one method did over the sequence.

    ``counts`` is :func:`mrc.summary.frame_counts` of the run: every frame, contrasted
    ones included, the same count the command line, ``OUT.npz``, the app, the batch table
    and the exports report. ``n_lost`` and ``n_low_confidence`` are its frames without a
    roadmap, and with a low-confidence roadmap (a fallback or gated tier, or an expected
    error over the threshold); ``n_fallback`` and ``n_expected_error`` split the latter
    (a fallback frame whose expected error also passed counts as fallback).
    ``expected_error_median`` (in
    ``confidence_unit``) is the median over the live frames where it is defined (NaN if
    none); ``threshold`` the low-confidence threshold in that unit (None: the expected
    error was off); ``refresh_advice`` "" or the call for a new contrast injection.
    """

    method: str
    learning_time_s: float
    ms_per_frame: list[float] = field(default_factory=list)
    live_ms: list[float] = field(default_factory=list)
    n_lost: int = 0
    n_low_confidence: int = 0
    accuracy: SequenceSummary | None = None
    n_fallback: int = 0
    n_expected_error: int = 0
    expected_error_median: float = float("nan")
    confidence_unit: str = "mm"
    threshold: float | None = None
    refresh_advice: str = ""
    counts: FrameCounts | None = None

    def confidence_text(self) -> str:
        """``"N low-confidence (...)"`` or "" when no frame was low-confidence."""
        n = self.n_low_confidence
        if not n:
            return ""
        over = (f"expected error > {self.threshold:g} {self.confidence_unit}"
                if self.threshold is not None else "expected error")
        if n == self.n_expected_error:
            return f"{n} low-confidence ({over})"
        if not self.n_expected_error:
            return f"{n} low-confidence (fallback)"
        return f"{n} low-confidence ({self.n_fallback} fallback, {self.n_expected_error} {over})"

    def lost_text(self) -> str:
        """``"N of T frames lost (L live, C contrasted)"`` (``"N frames lost"`` without
        :attr:`counts`)."""
        return self.counts.lost_text() if self.counts else f"{self.n_lost} frames lost"

    @property
    def median_ms(self) -> float:
        """Median prediction time over the live frames, ms (NaN if none)."""
        values = self.live_ms or self.ms_per_frame
        return float(np.median(values)) if values else float("nan")

    def line(self) -> str:
        """One human-readable line."""
        text = (
            f"{self.method}: learning {self.learning_time_s:.3f} s, "
            f"{self.median_ms:.1f} ms/frame (median over live frames), {self.lost_text()}"
        )
        if self.n_low_confidence:
            text += f", {self.confidence_text()}"
        return text + (f"; {self.accuracy.line()}" if self.accuracy is not None else "")


@dataclass
class RunSummary:
    """What :func:`record_run` recorded."""

    n_frames: int
    methods: list[MethodSummary]
    loop_ms: list[float] = field(default_factory=list)

    @property
    def median_loop_ms(self) -> float:
        """Median wall time of one frame of the loop (all methods and logging), ms."""
        return float(np.median(self.loop_ms)) if self.loop_ms else float("nan")


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return "—" if math.isnan(value) else f"{value:.4g}"
    return str(value)


class RecordingLogger:
    """Logs MRC results into one recording stream.

    Parameters
    ----------
    recording : rr.RecordingStream
        Where to log (its sinks are the caller's business).
    methods : sequence of str
        Method names; each gets the entities of :class:`MethodPaths`.
    shape : (int, int)
        ``(H, W)`` of the frames.
    jpeg_quality : int, optional
        Compress the live image as JPEG at this quality (1-100); default lossless PNG.
    lossless : {"png", "raw"}
        Lossless encoding of the live image when ``jpeg_quality`` is None.
    opacity : float
        Opacity of the segmentation overlays in the default blueprint.
    has_truth : bool
        Phantom run: a true mask per frame and accuracy series.
    md_unit : {"mm", "px"}
        Unit of MD (``"px"`` when the sequence has no pixel spacing).
    confidence : mrc.confidence.ConfidencePolicy, optional
        The policy the run loop judges frames with: the expected error of each frame
        (:meth:`log_prediction`'s ``verdict``) and the threshold are then logged as series
        (:meth:`log_confidence_threshold`). None (default): no expected error.
    pixel_spacing_mm : float, optional
        Converts the expected error to mm (and the threshold is ``threshold_mm``); without
        it both are in px (``threshold_px``), like :class:`mrc.run.RunLoop`.
    """

    def __init__(
        self,
        recording: rr.RecordingStream,
        *,
        methods: Sequence[str],
        shape: tuple[int, int],
        jpeg_quality: int | None = None,
        lossless: str = "png",
        opacity: float = 0.5,
        has_truth: bool = False,
        md_unit: str = "mm",
        confidence: ConfidencePolicy | None = None,
        pixel_spacing_mm: float | None = None,
    ) -> None:
        if jpeg_quality is not None and not (
            isinstance(jpeg_quality, int) and 1 <= jpeg_quality <= 100
        ):
            raise InputError(f"--jpeg: expected a quality in 1..100, got {jpeg_quality!r}")
        if lossless not in ("png", "raw"):
            raise InputError(f"lossless: expected 'png' or 'raw', got {lossless!r}")
        if not 0.0 <= float(opacity) <= 1.0:
            raise InputError(f"--opacity: expected a value in [0, 1], got {opacity!r}")
        if md_unit not in ("mm", "px"):
            raise InputError(f"md_unit: expected 'mm' or 'px', got {md_unit!r}")
        if not methods:
            raise InputError("methods: need at least one method")
        if confidence is not None and not isinstance(confidence, ConfidencePolicy):
            raise InputError(
                f"confidence: expected None or a ConfidencePolicy, got {confidence!r}"
            )
        self.confidence = confidence
        self.pixel_spacing_mm = check_pixel_spacing(pixel_spacing_mm)
        #: Unit of the expected error and its threshold.
        self.confidence_unit = "px" if pixel_spacing_mm is None else "mm"
        self.recording = recording
        self.methods = list(methods)
        self.paths = {m: MethodPaths(m) for m in self.methods}
        self.shape = tuple(int(v) for v in shape)
        self.jpeg_quality = jpeg_quality
        self.lossless = lossless
        self.opacity = float(opacity)
        self.has_truth = has_truth
        self.md_unit = md_unit
        self._lost: dict[str, bool] = dict.fromkeys(self.methods, False)
        self._low: dict[str, bool] = dict.fromkeys(self.methods, False)
        self._training_end: dict[str, int] = {}

    # ------------------------------------------------------------------ static content

    def blueprint(self, layers: Layers | None = None):
        """The blueprint of this recording (see :func:`make_blueprint`): the default
        layers at the logger's opacity, or ``layers``; the views bounded to the image."""
        h, w = self.shape
        return make_blueprint(
            self.methods, has_truth=self.has_truth,
            opacity=self.opacity if layers is None else None, md_unit=self.md_unit,
            confidence_unit=None if self.confidence is None else self.confidence_unit,
            layers=layers, image_size=(w, h),
        )

    @property
    def threshold(self) -> float | None:
        """The low-confidence threshold in :attr:`confidence_unit` (None without a policy)."""
        if self.confidence is None:
            return None
        return (self.confidence.threshold_px if self.pixel_spacing_mm is None
                else self.confidence.threshold_mm)

    def send_blueprint(self) -> None:
        """Send the default blueprint (active and default) with the recording."""
        self.recording.send_blueprint(self.blueprint(), make_active=True, make_default=True)

    def log_setup(self) -> None:
        """Static annotation context and the names of every time series."""
        rec = self.recording
        rec.log("/", annotation_context(), static=True)
        rec.log(LOOP_MS, rr.SeriesLines(names="loop (all methods + logging)"), static=True)
        for m, p in self.paths.items():
            for stage in _STAGES:
                rec.log(p.timing_stage(stage), rr.SeriesLines(names=f"{m} {stage}"), static=True)
            rec.log(p.inlier_pairs, rr.SeriesLines(names=f"{m} inlier pairs"), static=True)
            rec.log(p.gof_rate, rr.SeriesLines(names=f"{m} GOF rejection"), static=True)
            rec.log(p.displacement, rr.SeriesLines(names=f"{m} mean displacement px"),
                    static=True)
            rec.log(p.lost_flag, rr.SeriesLines(names=f"{m} lost"), static=True)
            rec.log(p.low_confidence_flag, rr.SeriesLines(names=f"{m} low confidence"),
                    static=True)
            rec.log(p.fallback_tier,
                    rr.SeriesLines(names=f"{m} fallback tier (0 paper, 1 floor, 2 affine)"),
                    static=True)
            if self.has_truth:
                rec.log(p.md(self.md_unit), rr.SeriesLines(names=f"{m} MD {self.md_unit}"),
                        static=True)
                rec.log(p.r, rr.SeriesLines(names=f"{m} R"), static=True)
            if self.confidence is not None:
                unit = self.confidence_unit
                rec.log(p.expected_error(unit),
                        rr.SeriesLines(names=f"{m} expected error {unit}", widths=2.0),
                        static=True)
        if self.confidence is not None:
            rec.log(confidence_threshold(self.confidence_unit),
                    rr.SeriesLines(names=f"low-confidence threshold {self.confidence_unit}",
                                   colors=[(190, 90, 255)]),
                    static=True)

    def log_run_info(
        self,
        *,
        name: str,
        shape: tuple[int, ...],
        dtype: str,
        metadata: dict[str, Any],
        reference: int,
        contrast_frames: Sequence[int],
        configs: dict[str, dict[str, Any]],
        pixel_spacing_mm: float | None = None,
        spacing_source: str = "none",
        frame_time_ms: Any = None,
        notes: Sequence[str] = (),
    ) -> None:
        """Static markdown document: sequence, metadata, inputs and configuration.

        ``name`` must be the sequence's file stem and ``metadata`` its de-identified
        metadata: nothing else about the source (e.g. its absolute path) is logged.
        """
        name = display_text(name)
        if isinstance(frame_time_ms, np.ndarray):
            ft = f"per frame, median {float(np.median(frame_time_ms)):.2f} ms"
        else:
            ft = "unknown" if frame_time_ms is None else f"{float(frame_time_ms):.2f} ms"
        cf = list(contrast_frames)
        lines = [
            f"# MRC run: {name}",
            "",
            "| | |",
            "| --- | --- |",
            f"| frames | {shape[0]} x {shape[1]} x {shape[2]} ({dtype}) |",
            f"| pixel spacing | {_fmt(pixel_spacing_mm)} mm ({spacing_source}) |",
            f"| frame time | {ft} |",
            f"| reference frame | {reference} |",
            f"| contrasted frames | {cf[0]}-{cf[-1]} ({len(cf)}) |",
            f"| methods | {', '.join(self.methods)} |",
            f"| live image | {self._image_codec()} |",
            f"| software | mrc {mrc.__version__} |",
        ]
        if notes:
            lines += ["", "## Chosen automatically", "", *(f"- {n}" for n in notes)]
        lines += ["", "## Sequence metadata (de-identified)", ""]
        if metadata:
            lines += ["| field | value |", "| --- | --- |"]
            lines += [f"| {k} | {_fmt(v)} |" for k, v in sorted(metadata.items())]
        else:
            lines.append("none")
        for m, cfg in configs.items():
            lines += ["", f"## Configuration: {m}", "", "```json",
                      json.dumps(cfg, indent=2, sort_keys=True, default=str), "```"]
        self.recording.log(
            RUN_INFO, rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN),
            static=True,
        )
        # a recording property, so a reader (or the viewer's recording panel) finds which
        # version made the recording without parsing the document
        self.recording.send_property("mrc", rr.AnyValues(software_version=mrc.__version__))

    def log_reference(self, image: np.ndarray, mask: np.ndarray) -> None:
        """Static reference frame (display uint8) and its vessel mask."""
        rec = self.recording
        rec.log(REFERENCE_IMAGE, self._image(image, lossless_only=True), static=True)
        seg = np.where(np.asarray(mask, bool), ClassId.REFERENCE_VESSELS, 0).astype(np.uint8)
        rec.log(REFERENCE_MASK, rr.SegmentationImage(seg), static=True)

    def log_training(self, method: str, comp: Method, contrast_frames: Sequence[int]) -> None:
        """Tracked corners on the contrasted frames and the pairs per vascular corner.

        Methods without corners (dense baselines) log nothing here.
        """
        p = self.paths[method]
        training = getattr(comp, "training", None)  # only methods that track corners to learn
        if training is None:
            return
        corners_v = comp.vascular_corners
        rec = self.recording
        corners_n = comp.nonvascular_corners
        cf = list(contrast_frames)
        for m, frame in enumerate(cf):
            self._set_frame(frame, None)
            tv = training.vascular_tracked[m]
            tn = training.nonvascular_tracked[m]
            rec.log(p.training_vascular, rr.Points2D(
                (corners_v + training.vascular_flows[m])[tv],
                class_ids=np.full(int(tv.sum()), ClassId.TRAINING_VASCULAR, np.uint16),
                radii=2.0))
            rec.log(p.training_nonvascular, rr.Points2D(
                (corners_n + training.nonvascular_flows[m])[tn],
                class_ids=np.full(int(tn.sum()), ClassId.TRAINING_NONVASCULAR, np.uint16),
                radii=1.5))
        self._training_end[method] = max(cf) + 1
        pairs = np.asarray(training.pairs_per_vascular, np.int64)
        modelled = pairs > 0
        rec.log(p.pairs_chart, rr.BarChart(pairs.astype(np.float64)), static=True)
        if comp.model_fallback:
            rec.log(p.events, rr.TextLog(
                f"model fallback {comp.model_fallback!r} (every roadmap is low-confidence): "
                f"{comp.model_note}", level=rr.TextLogLevel.WARN))
        rec.log(p.modelled, rr.Points2D(
            corners_v,
            class_ids=np.where(modelled, ClassId.MODELLED, ClassId.UNMODELLED).astype(np.uint16),
            radii=np.where(modelled, 1.5 + 0.5 * np.log1p(pairs), 1.5).astype(np.float32),
            labels=[str(int(n)) for n in pairs],
            show_labels=False), static=True)

    # ------------------------------------------------------------------ per frame

    def set_time(self, frame: int, time_s: float | None) -> None:
        """Move the recording to ``frame`` (and acquisition ``time`` when known)."""
        self._set_frame(frame, time_s)

    def log_frame(self, frame: int, image: np.ndarray, true_mask: np.ndarray | None = None,
                  time_s: float | None = None) -> None:
        """The live image (display uint8) and, in phantom runs, the true mask."""
        self._set_frame(frame, time_s)
        self.recording.log(LIVE_IMAGE, self._image(image))
        if true_mask is not None:
            seg = np.where(true_mask, ClassId.TRUE_VESSELS, 0).astype(np.uint8)
            self.recording.log(LIVE_TRUTH, rr.SegmentationImage(seg, draw_order=0.5))

    def log_prediction(self, method: str, frame: int, pred: Prediction,
                       verdict: FrameVerdict | None = None) -> None:
        """Roadmap, points, flows and per-frame series of one prediction.

        Call after :meth:`log_frame` (same frame). On a lost frame the roadmap is cleared,
        not drawn, and a "tracking lost: <reason>" banner and log line are logged instead.
        A low-confidence roadmap (a fallback tier, ``Prediction.low_confidence``, or an
        expected error over the threshold, ``verdict.low``) is drawn in its own class
        (:attr:`ClassId.LOW_CONFIDENCE_ROADMAP`) with a "low confidence: <reason>" badge and
        log line. ``verdict`` (from :meth:`mrc.run.RunLoop.verdict`) also gives the
        expected error series when the logger has a confidence policy.
        """
        rec = self.recording
        p = self.paths[method]
        if frame == self._training_end.get(method):
            rec.log(p.training_vascular, rr.Clear(recursive=False))
            rec.log(p.training_nonvascular, rr.Clear(recursive=False))
        fallback_low = bool(getattr(pred, "low_confidence", False))
        alarm = verdict is not None and verdict.low
        low = (fallback_low or alarm) and not pred.lost
        if pred.lost:
            rec.log(p.roadmap, rr.Clear(recursive=False))
            rec.log(p.roadmap_outline, rr.Clear(recursive=False))
            message = f"tracking lost: {pred.lost_reason or 'no confident roadmap'}"
            h, w = self.shape
            rec.log(p.lost, rr.Boxes2D(mins=[0.0, 0.0], sizes=[w - 1.0, h - 1.0],
                                       labels=[message], colors=[(255, 40, 40)],
                                       show_labels=True))
            rec.log(p.events, rr.TextLog(f"frame {frame}: {message}", level=rr.TextLogLevel.WARN))
        else:
            cls = ClassId.LOW_CONFIDENCE_ROADMAP if low else ClassId.ROADMAP
            seg = np.where(pred.mask, cls, 0).astype(np.uint8)
            rec.log(p.roadmap, rr.SegmentationImage(seg, draw_order=1.0))
            rec.log(p.roadmap_outline, _outline(pred.mask, cls))
            if self._lost[method]:
                rec.log(p.lost, rr.Clear(recursive=False))
        if low:
            reasons = []
            if fallback_low:
                reasons.append(pred.confidence_reason or f"fallback {pred.fallback}")
            if alarm:
                reasons.append(verdict.reason or "expected error over the threshold")
            message = f"low confidence: {'; '.join(reasons)}"
            h, w = self.shape
            rec.log(p.low_confidence, rr.Boxes2D(
                mins=[2.0, 2.0], sizes=[w - 5.0, h - 5.0], labels=[message],
                colors=[(190, 90, 255)], show_labels=True))
            rec.log(p.events, rr.TextLog(f"frame {frame}: {message}", level=rr.TextLogLevel.WARN))
        elif self._low[method]:
            rec.log(p.low_confidence, rr.Clear(recursive=False))
        self._lost[method] = bool(pred.lost)
        self._low[method] = low
        if self.confidence is not None and verdict is not None:
            err = float(verdict.expected_error_px)
            if self.pixel_spacing_mm is not None:
                err *= self.pixel_spacing_mm
            rec.log(p.expected_error(self.confidence_unit), rr.Scalars(err))

        valid = np.asarray(pred.vascular_valid, bool)
        tracked = np.asarray(pred.nonvascular_tracked, bool)
        self._points(p.vascular, pred.vascular_points[valid], ClassId.VASCULAR, 2.5)
        self._points(p.nonvascular, pred.nonvascular_points[tracked], ClassId.NONVASCULAR, 1.5)
        self._points(p.failed, pred.failed_points, ClassId.FAILED, 2.0)
        self._points(p.gof_rejected, pred.gof_rejected_points, ClassId.GOF_REJECTED, 1.5)
        self._arrows(p.vascular_flow, pred.vascular_points[valid] - pred.vascular_flow[valid],
                     pred.vascular_flow[valid], ClassId.VASCULAR)
        self._arrows(p.nonvascular_flow,
                     pred.nonvascular_points[tracked] - pred.nonvascular_flow[tracked],
                     pred.nonvascular_flow[tracked], ClassId.NONVASCULAR)
        t = pred.timings
        for stage, value in zip(
            _STAGES, (t.track_ms, t.predict_ms, t.gof_ms, t.warp_ms, t.total_ms), strict=True
        ):
            rec.log(p.timing_stage(stage), rr.Scalars(value))
        rec.log(p.inlier_pairs, rr.Scalars(float(pred.n_inlier_pairs)))
        rec.log(p.gof_rate, rr.Scalars(float(pred.gof_rejection_rate)))
        rec.log(p.displacement, rr.Scalars(float(pred.mean_displacement)))
        rec.log(p.lost_flag, rr.Scalars(float(pred.lost)))
        rec.log(p.low_confidence_flag, rr.Scalars(float(low)))
        tier = getattr(pred, "fallback", "") if low and fallback_low else ""
        rec.log(p.fallback_tier, rr.Scalars(float(_TIER_CODE.get(tier, 0))))
        if pred.library_frame >= 0:
            rec.log(p.library_frame, rr.Scalars(float(pred.library_frame)))

    def log_loop_ms(self, ms: float) -> None:
        """Wall time of the current frame of the loop (every method and the logging)."""
        self.recording.log(LOOP_MS, rr.Scalars(float(ms)))

    def _send_series(self, entity: str, name: str, frames: np.ndarray, values: np.ndarray,
                     times_s: np.ndarray | None) -> None:
        """A named series of ``values`` at ``frames`` (and their times), sent as columns."""
        indexes = [rr.TimeColumn("frame", sequence=frames)]
        if times_s is not None:
            indexes.append(rr.TimeColumn("time", duration=np.asarray(times_s)[frames]))
        self.recording.log(entity, rr.SeriesLines(names=name), static=True)
        self.recording.send_columns(entity, indexes=indexes,
                                    columns=rr.Scalars.columns(scalars=values))

    def log_contrast_score(self, score: np.ndarray, threshold: float | None,
                           times_s: np.ndarray | None = None) -> None:
        """The per-frame contrast score (and its threshold) as series, sent as columns."""
        score = np.asarray(score, np.float64)
        frames = np.arange(score.size, dtype=np.int64)
        self._send_series(CONTRAST_SCORE, "contrast score", frames, score, times_s)
        if threshold is not None:
            self._send_series(CONTRAST_THRESHOLD, "threshold", frames,
                              np.full(score.size, threshold), times_s)

    def log_cardiac_phase(self, phase: np.ndarray, times_s: np.ndarray | None = None) -> None:
        """The cardiac phase of every frame (NaN where unknown) as a series, sent as columns."""
        phase = np.asarray(phase, np.float64)
        frames = np.flatnonzero(np.isfinite(phase)).astype(np.int64)
        if frames.size:
            self._send_series(CARDIAC_PHASE, "cardiac phase", frames, phase[frames], times_s)

    def log_confidence_threshold(self, n_frames: int,
                                 times_s: np.ndarray | None = None) -> None:
        """The low-confidence threshold as a flat series over all frames, sent as columns.

        Beside each method's expected error (``/confidence/threshold_mm``, ``_px`` without
        pixel spacing); nothing without a confidence policy.
        """
        if self.confidence is None or n_frames < 1:
            return
        frames = np.arange(int(n_frames), dtype=np.int64)
        indexes = [rr.TimeColumn("frame", sequence=frames)]
        if times_s is not None:
            indexes.append(rr.TimeColumn("time", duration=np.asarray(times_s)[frames]))
        self.recording.send_columns(
            confidence_threshold(self.confidence_unit), indexes=indexes,
            columns=rr.Scalars.columns(scalars=np.full(frames.size, float(self.threshold))))

    def log_scores(self, method: str, scores: Sequence[FrameScore],
                   times_s: np.ndarray | None = None) -> None:
        """MD and R series of a method, sent as columns (precomputed after the loop)."""
        if not scores:
            return
        p = self.paths[method]
        frames = np.array([s.frame for s in scores], np.int64)
        indexes = [rr.TimeColumn("frame", sequence=frames)]
        if times_s is not None:
            indexes.append(rr.TimeColumn("time", duration=np.asarray(times_s)[frames]))
        unit = scores[0].unit
        self.recording.send_columns(
            p.md(unit), indexes=indexes,
            columns=rr.Scalars.columns(scalars=np.array([s.md for s in scores], np.float64)))
        self.recording.send_columns(
            p.r, indexes=indexes,
            columns=rr.Scalars.columns(scalars=np.array([s.r for s in scores], np.float64)))

    def log_summary(self, summary: RunSummary) -> None:
        """Static markdown summary of the run."""
        unit = self.confidence_unit
        threshold = self.threshold
        lines = ["# Summary", "", f"{summary.n_frames} frames; loop "
                 f"{summary.median_loop_ms:.1f} ms/frame (median, all methods and logging)", "",
                 "| method | learning s | ms/frame (median, live) | "
                 "frames lost (live / contrasted) | "
                 "low confidence (fallback / expected error only) | "
                 f"expected error (median, live, {unit}) | MD | R |",
                 "| --- | --- | --- | --- | --- | --- | --- | --- |"]
        for ms in summary.methods:
            acc = ms.accuracy
            md = ("—" if acc is None
                  else f"{acc.md_mean:.3f} {acc.unit} (median {acc.md_median:.3f})")
            r = "—" if acc is None else f"{acc.r_mean:.3f} (median {acc.r_median:.3f})"
            low = f"{ms.n_low_confidence} ({ms.n_fallback} / {ms.n_expected_error})"
            c = ms.counts
            lost = (f"{ms.n_lost}" if c is None
                    else f"{c.n_lost} of {c.n_frames} ({c.n_lost_live} / {c.n_lost_contrast})")
            lines.append(f"| {ms.method} | {ms.learning_time_s:.3f} | {ms.median_ms:.1f} | "
                         f"{lost} | {low} | {_fmt(ms.expected_error_median)} | {md} | "
                         f"{r} |")
        lines += ["", "Frames are counted over the whole run, contrasted (training) frames "
                  "included: a lost frame has no roadmap; the others have one, confident or "
                  "low-confidence.", ""]
        if threshold is None:
            lines.append("Expected error: off (only fallback frames are low-confidence).")
        else:
            lines.append(f"A roadmap is low-confidence when it comes through a fallback tier "
                         f"or its expected error passes {threshold:g} {unit} "
                         "(docs/CONFIDENCE.md).")
        for ms in summary.methods:
            if ms.refresh_advice:
                lines += ["", f"**{ms.method}: {ms.refresh_advice}.**"]
        self.recording.log(
            SUMMARY, rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN),
            static=True,
        )

    # ------------------------------------------------------------------ helpers

    def _image_codec(self) -> str:
        if self.jpeg_quality is not None:
            return f"JPEG quality {self.jpeg_quality}"
        return "lossless (PNG)" if self.lossless == "png" else "lossless (raw)"

    def _image(self, image: np.ndarray, *, lossless_only: bool = False):
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim != 2:
            raise InputError(
                f"image: expected a (H, W) uint8 display frame, got {image.shape} {image.dtype}"
            )
        if self.jpeg_quality is not None and not lossless_only:
            return rr.Image(image).compress(jpeg_quality=self.jpeg_quality)
        if self.lossless == "png":
            ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
            if ok:
                return rr.EncodedImage(contents=buf.tobytes(), media_type="image/png")
        return rr.Image(image)

    def _set_frame(self, frame: int, time_s: float | None) -> None:
        self.recording.set_time("frame", sequence=int(frame))
        if time_s is not None:
            self.recording.set_time("time", duration=float(time_s))

    def _points(self, entity: str, points: np.ndarray, class_id: int, radius: float) -> None:
        pts = np.asarray(points, np.float32).reshape(-1, 2)
        self.recording.log(entity, rr.Points2D(
            pts, class_ids=np.full(len(pts), class_id, np.uint16), radii=radius))

    def _arrows(self, entity: str, origins: np.ndarray, vectors: np.ndarray,
                class_id: int) -> None:
        o = np.asarray(origins, np.float32).reshape(-1, 2)
        self.recording.log(entity, rr.Arrows2D(
            origins=o, vectors=np.asarray(vectors, np.float32).reshape(-1, 2),
            class_ids=np.full(len(o), class_id, np.uint16)))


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
        :func:`mrc.pipeline.confidence_policy`); False: only fallback frames are
        low-confidence and no expected error is logged.
    confidence_threshold_mm : float, optional
        The alarm's threshold (default 1 mm; needs the sequence's pixel spacing).
    cardiac_phase : ndarray, shape (T,), optional
        The cardiac phase of every frame (:mod:`mrc.cardiac`): given to the gated method
        and logged as the series ``/sequence/cardiac_phase``.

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
    )
    for i in recorder.steps():
        if i is not None and on_frame is not None:
            on_frame(i, recorder.logger)
    return recorder.summary


class RunRecorder:
    """The run loop (:class:`mrc.run.RunLoop`) observed by a :class:`RecordingLogger`.

    :func:`record_run` and the browser app drive :meth:`steps`; it logs the set-up, each
    method's training, every frame and, at the end, the scores and the summary. The
    parameters are those of :func:`record_run`; ``display`` replaces the sequence's own
    display frames (T, H, W) uint8 when given. The run loop gets the sequence's pixel
    spacing and the confidence policy, so each frame's expected error and alarm
    (:meth:`mrc.run.RunLoop.verdict`) reach the recording.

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
                 cardiac_phase: np.ndarray | None = None) -> None:
        self.seq = seq
        self.cardiac_phase = cardiac_phase
        self.methods = parse_methods(method)
        spacing = seq.pixel_spacing_mm
        self.confidence = confidence_policy(
            confidence, threshold_mm=confidence_threshold_mm, has_spacing=spacing is not None
        )
        self.loop = RunLoop(seq.frames, reference=reference, contrast_frames=contrast_frames,
                            mask=mask, methods=self.methods, config=config, fov_mask=fov_mask,
                            pixel_spacing_mm=spacing, confidence=self.confidence,
                            cardiac_phase=cardiac_phase)
        self.recording = recording
        self.true_masks = _true_masks(truth, seq.frames.shape)
        self.notes = tuple(notes)
        self.send_blueprint = send_blueprint
        self.contrast = (contrast_score, contrast_threshold)
        self.display = seq.display_frames() if display is None else display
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

    def steps(self) -> Iterator[int | None]:
        """Run and log; yields None once every method is fitted, then each frame index."""
        handler = RecordingLogHandler(self.recording, warnings=self.warnings)
        handler.setLevel(logging.INFO)
        mrc_log = logging.getLogger("mrc")
        old_level = mrc_log.level
        if mrc_log.getEffectiveLevel() > logging.INFO:
            mrc_log.setLevel(logging.INFO)
        mrc_log.addHandler(handler)
        steps = self._steps()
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
            mrc_log.removeHandler(handler)
            mrc_log.setLevel(old_level)

    def _steps(self) -> Iterator[int | None]:
        seq, loop, logger = self.seq, self.loop, self.logger
        frames, reference, cf = seq.frames, loop.reference, loop.contrast_frames
        if self.send_blueprint is True:
            logger.send_blueprint()
        elif self.send_blueprint:
            self.recording.send_blueprint(self.send_blueprint, make_active=True,
                                          make_default=True)
        logger.log_setup()
        logger.log_confidence_threshold(frames.shape[0], self.times_s)
        logger.log_run_info(
            name=seq.name, shape=frames.shape, dtype=str(frames.dtype),
            metadata=dict(seq.metadata), reference=reference, contrast_frames=cf,
            configs={m: loop.config.to_dict() for m in self.methods},
            pixel_spacing_mm=seq.pixel_spacing_mm, spacing_source=seq.spacing_source,
            frame_time_ms=seq.frame_time_ms, notes=self.notes,
        )
        if self.contrast[0] is not None:
            logger.log_contrast_score(*self.contrast, self.times_s)
        if self.cardiac_phase is not None:
            logger.log_cardiac_phase(self.cardiac_phase, self.times_s)
        logger.log_reference(self.display[reference], loop.mask)
        for note in self.notes:
            log.info("%s: %s", seq.name, note)

        logger.set_time(reference, self._time(reference))
        for m, comp in loop.fit():
            log.info("%s: learnt in %.3f s", m, comp.learning_time_s)
            logger.log_training(m, comp, cf)
            logger.set_time(reference, self._time(reference))
        yield None

        run = RunSummary(n_frames=frames.shape[0], methods=[])
        t0 = time.perf_counter()
        for i, preds in loop.predict():
            true_mask = None if self.true_masks is None else self.true_masks[i]
            logger.log_frame(i, self.display[i], true_mask, self._time(i))
            for m, pred in preds.items():
                logger.log_prediction(m, i, pred, loop.verdict(m))
            loop_ms = (time.perf_counter() - t0) * 1e3
            logger.log_loop_ms(loop_ms)
            run.loop_ms.append(loop_ms)
            yield i
            t0 = time.perf_counter()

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
            s.refresh_advice = res.refresh_advice(policy.refresh_after_frames)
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
