"""Engine results as Rerun entities: :class:`RecordingLogger`.

:class:`RecordingLogger` maps engine results (a :class:`mrc.Prediction`, a fitted method,
frame scores) onto the entities of :mod:`mrc_viewer.record.entities`, into any
``rr.RecordingStream`` (file, viewer, memory or binary stream).

Convention: frame indices are positions in the whole sequence; points are ``(x, y)``
pixels, origin top-left; flows go reference -> frame.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

import mrc
from mrc.confidence import ConfidencePolicy
from mrc.engine.checks import check_pixel_spacing
from mrc.engine.compensator import Prediction
from mrc.errors import InputError
from mrc.io.paths import display_text
from mrc.methods import Method
from mrc.metrics import FrameScore
from mrc.run import FrameVerdict, flagged_by_tier
from mrc.summary import RunSummary
from mrc_viewer.record.documents import fmt_value, summary_document
from mrc_viewer.record.entities import (
    CARDIAC_PHASE,
    CONFIDENCE_HOLD,
    CONFIDENCE_PROBABILITY,
    CONTRAST_SCORE,
    CONTRAST_THRESHOLD,
    LIVE_IMAGE,
    LIVE_RAW,
    LIVE_TRUTH,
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
from mrc_viewer.record.raw import raw_codec, raw_image
from mrc_viewer.record.sinks import send_blueprint

__all__ = ["RecordingLogger"]


_STAGES = ("track", "predict", "gof", "warp", "total")
# Series value of each fallback tier (see mrc.engine.model.FALLBACK_TIERS).
_TIER_CODE = {"": 0, "floor": 1, "affine": 2, "shift": 3, "phase": 4, "image": 5, "global": 6}


def _outline(mask: np.ndarray, class_id: int) -> rr.LineStrips2D:
    """The contours of ``mask`` (H, W) bool as closed line strips, (x, y) pixel centres.

    Without labels: the strips carry the roadmap's class, and the viewer would otherwise
    write the class label at every contour, overlapping and cut, over the image."""
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_LIST,
                                   cv2.CHAIN_APPROX_SIMPLE)
    strips = [np.vstack([c[:, 0], c[:1, 0]]).astype(np.float32) for c in contours if len(c) > 1]
    return rr.LineStrips2D(strips, class_ids=[class_id] * len(strips), radii=rr.Radius.ui_points(
        1.5), draw_order=1.5, show_labels=False)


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

    def send_blueprint(self, blueprint: rrb.Blueprint | None = None) -> None:
        """Send ``blueprint`` (default: :meth:`blueprint`) as the recording's active and
        default blueprint, through :func:`mrc_viewer.record.sinks.send_blueprint` (no
        leaked stream)."""
        send_blueprint(self.recording, self.blueprint() if blueprint is None else blueprint)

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
                rec.log(p.error_probability,
                        rr.SeriesLines(names=f"{m} P(error > {self.threshold:g} {unit})"),
                        static=True)
        if self.confidence is not None:
            rec.log(confidence_threshold(self.confidence_unit),
                    rr.SeriesLines(names=f"low-confidence threshold {self.confidence_unit}",
                                   colors=[(190, 90, 255)]),
                    static=True)
            rec.log(CONFIDENCE_PROBABILITY, rr.Scalars(float(self.confidence.probability)),
                    static=True)
            rec.log(CONFIDENCE_HOLD, rr.Scalars(float(self.confidence.hold_frames)),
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
        raw_frame: str = "",
    ) -> None:
        """Static markdown document: sequence, metadata, inputs and configuration.

        ``raw_frame`` says how the raw frame is logged (:meth:`raw_codec`); empty: the row
        is left out.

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
            f"| pixel spacing | {fmt_value(pixel_spacing_mm)} mm ({spacing_source}) |",
            f"| frame time | {ft} |",
            f"| reference frame | {reference} |",
            f"| contrasted frames | {cf[0]}-{cf[-1]} ({len(cf)}) |",
            f"| methods | {', '.join(self.methods)} |",
            f"| live image | {self._image_codec()} |",
            *([f"| raw frame | {raw_frame} |"] if raw_frame else []),
            f"| software | mrc {mrc.__version__} |",
        ]
        if notes:
            lines += ["", "## Chosen automatically", "", *(f"- {n}" for n in notes)]
        lines += ["", "## Sequence metadata (de-identified)", ""]
        if metadata:
            lines += ["| field | value |", "| --- | --- |"]
            lines += [f"| {k} | {fmt_value(v)} |" for k, v in sorted(metadata.items())]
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
        choice = getattr(comp, "choice_note", "")  # the gated method: library or MRC
        if choice:
            rec.log(p.events, rr.TextLog(f"{method}: {choice}", level=rr.TextLogLevel.INFO))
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

    def log_raw_frame(self, frame: int, raw: np.ndarray, time_s: float | None = None) -> None:
        """The frame as stored, (H, W) at full bit depth, at :data:`LIVE_RAW`.

        ``uint8`` and ``uint16`` frames (8- to 16-bit data) are stored as lossless PNG, so
        the pixels read back exactly; other dtypes (``int16``, ``float32`` after a rescale)
        as an uncompressed image. See :meth:`raw_codec`.
        """
        raw = np.asarray(raw)
        if raw.ndim != 2 or raw.shape != self.shape:
            raise InputError(f"raw: expected a ({self.shape[0]}, {self.shape[1]}) frame, got "
                             f"{raw.shape} {raw.dtype}")
        self._set_frame(frame, time_s)
        self.recording.log(LIVE_RAW, raw_image(raw))

    raw_codec = staticmethod(raw_codec)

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
        tier_low = flagged_by_tier(pred, verdict)
        alarm = verdict is not None and verdict.low
        _, low = self.roadmap_state(pred, verdict)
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
            if tier_low:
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
            rec.log(p.error_probability, rr.Scalars(float(verdict.probability)))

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

    @staticmethod
    def roadmap_state(pred: Prediction, verdict: FrameVerdict | None = None
                      ) -> tuple[bool, bool]:
        """``(lost, low-confidence)`` of a roadmap as :meth:`log_prediction` draws it: a
        fallback tier's frame is low by its tier unless the run loop judged it on an
        expected error of its own (``verdict.fallback_judged``), and any frame is low when
        ``verdict.low``."""
        low = flagged_by_tier(pred, verdict) or bool(verdict is not None and verdict.low)
        return bool(pred.lost), low and not pred.lost

    def previous_frame(self, state: dict | None = None) -> dict[str, tuple[bool, bool]]:
        """Per method the :meth:`roadmap_state` of the frame logged last, whose banner or
        badge the next frame clears; ``state`` sets it first (frames logged out of order)."""
        for m, (lost, low) in (state or {}).items():
            self._lost[m], self._low[m] = bool(lost), bool(low)
        return {m: (self._lost[m], self._low[m]) for m in self.methods}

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
        """Static markdown summary of the run (:func:`summary_document`)."""
        doc = summary_document(summary, unit=self.confidence_unit, threshold=self.threshold,
                               policy=self.confidence)
        self.recording.log(SUMMARY, rr.TextDocument(doc, media_type=rr.MediaType.MARKDOWN),
                           static=True)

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
