"""Entity paths, class ids and the default blueprint of MRC review recordings.

The paths are a contract (documented in ``docs/RECORDINGS.md``): the app and any script
that reads a recording back rely on them, so change them only together with that file.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import rerun as rr
import rerun.blueprint as rrb

from mrc_viewer.palette import CLASSES, ClassId

__all__ = [
    "CLASSES", "CONFIDENCE_HOLD", "CONFIDENCE_PROBABILITY", "CONFIDENCE_THRESHOLD",
    "CONTRAST_SCORE", "CONTRAST_THRESHOLD", "LIVE_IMAGE",
    "LIVE_TRUTH", "LOGS", "LOOP_MS", "REFERENCE_IMAGE", "REFERENCE_MASK", "RUN_INFO", "SUMMARY",
    "ClassId", "Layers", "MethodPaths", "annotation_context", "confidence_threshold",
    "make_blueprint",
]

#: Sequence-level entities (shared by every method of a recording).
LIVE_IMAGE = "/live/image"
LIVE_TRUTH = "/live/truth"
# The frame as stored (full bit depth, e.g. uint16 12-bit), beside the 8-bit display frame
# LIVE_IMAGE; in a hidden view of the blueprint. Not logged when it equals the display frame.
LIVE_RAW = "/live/raw"
REFERENCE_IMAGE = "/reference/image"
REFERENCE_MASK = "/reference/vessel_mask"
RUN_INFO = "/info/run"
SUMMARY = "/info/summary"
LOGS = "/logs"
LOOP_MS = "/timing/loop_ms"
# Per-frame contrast score of the automatic contrast phase (why frames were chosen).
CONTRAST_SCORE = "/sequence/contrast_score"
CONTRAST_THRESHOLD = "/sequence/contrast_threshold"
# The cardiac phase of every frame in [0, 1) (mrc.cardiac), when the run beats.
CARDIAC_PHASE = "/sequence/cardiac_phase"
# The low-confidence threshold of the expected error (same for every method), as a series
# beside each method's expected error: ``/confidence/threshold_mm`` (``_px`` without spacing).
CONFIDENCE_THRESHOLD = "/confidence/threshold"
# The alarm's rule "error above X with probability p" (mrc.alarm), static: p and the number
# of frames a flag holds, as scalars at ``/confidence/probability`` and
# ``/confidence/hold_frames``.
CONFIDENCE_PROBABILITY = "/confidence/probability"
CONFIDENCE_HOLD = "/confidence/hold_frames"
# The app's preview of a loaded sequence (before a run, record/preview.py): its contrast
# energy, the threshold and the chosen training frames, as time series.
PREVIEW_ENERGY = "/contrast/energy"
PREVIEW_THRESHOLD = "/contrast/threshold"
PREVIEW_CONTRASTED = "/contrast/contrasted"


def confidence_threshold(unit: str) -> str:
    """The threshold series, ``"/confidence/threshold_mm"`` or ``"..._px"``."""
    return f"{CONFIDENCE_THRESHOLD}_{unit}"


def annotation_context() -> rr.AnnotationContext:
    """The annotation context logged statically at the root of every recording."""
    return rr.AnnotationContext(
        [rr.AnnotationInfo(id=i, label=label, color=color) for i, label, color in CLASSES]
    )


class MethodPaths:
    """Entity paths of one method, all under ``/methods/<name>``."""

    def __init__(self, method: str) -> None:
        self.method = method
        self.root = f"/methods/{rr.escape_entity_path_part(method)}"
        r = self.root
        self.roadmap = f"{r}/roadmap"
        self.roadmap_outline = f"{r}/roadmap_outline"
        self.lost = f"{r}/lost"
        self.low_confidence = f"{r}/low_confidence"
        self.events = f"{r}/events"
        self.vascular = f"{r}/points/vascular"
        self.nonvascular = f"{r}/points/nonvascular"
        self.failed = f"{r}/points/failed"
        self.gof_rejected = f"{r}/points/gof_rejected"
        self.vascular_flow = f"{r}/flows/vascular"
        self.nonvascular_flow = f"{r}/flows/nonvascular"
        self.training_vascular = f"{r}/training/vascular"
        self.training_nonvascular = f"{r}/training/nonvascular"
        self.modelled = f"{r}/training/modelled_corners"
        self.pairs_chart = f"{r}/training/pairs_per_vascular"
        self.timing = f"{r}/timing_ms"
        self.inlier_pairs = f"{r}/tracking/inlier_pairs"
        self.gof_rate = f"{r}/tracking/gof_rejection_rate"
        self.displacement = f"{r}/tracking/mean_displacement_px"
        self.lost_flag = f"{r}/tracking/lost"
        self.low_confidence_flag = f"{r}/tracking/low_confidence"
        self.fallback_tier = f"{r}/tracking/fallback_tier"
        # The gated method only: which contrasted frame's roadmap the frame was given.
        self.library_frame = f"{r}/tracking/library_frame"
        self.accuracy = f"{r}/accuracy"
        self.confidence = f"{r}/confidence"

    def timing_stage(self, stage: str) -> str:
        """Series of one stage (``track``, ``predict``, ``gof``, ``warp``, ``total``)."""
        return f"{self.timing}/{stage}"

    def md(self, unit: str) -> str:
        """Mean distance series; ``unit`` is ``"mm"`` or ``"px"`` (no pixel spacing)."""
        return f"{self.accuracy}/md_{unit}"

    def expected_error(self, unit: str) -> str:
        """Expected error series (:mod:`mrc.confidence`); ``unit`` ``"mm"`` or ``"px"``."""
        return f"{self.confidence}/expected_error_{unit}"

    @property
    def error_probability(self) -> str:
        """``P(error > X)`` series of each frame (:mod:`mrc.alarm`)."""
        return f"{self.confidence}/error_probability"

    @property
    def r(self) -> str:
        """Centerline coverage series."""
        return f"{self.accuracy}/r"

    @property
    def per_frame(self) -> tuple[str, ...]:
        """Entities logged on every frame of the live loop."""
        return (
            self.roadmap,
            self.roadmap_outline,
            self.vascular,
            self.nonvascular,
            self.failed,
            self.gof_rejected,
            self.vascular_flow,
            self.nonvascular_flow,
            *(self.timing_stage(s) for s in ("track", "predict", "gof", "warp", "total")),
            self.inlier_pairs,
            self.gof_rate,
            self.displacement,
            self.lost_flag,
            self.low_confidence_flag,
            self.fallback_tier,
        )


@dataclass(frozen=True, kw_only=True)
class Layers:
    """What the live views show: blueprint visibility, never a change to the data.

    By default a live view shows the frame, the roadmap (filled, at ``opacity``) and the
    true vessels of a phantom; the corners, the flows, the GOF-rejected pair predictions
    and the training corners are logged but hidden (one toggle each: here, in the app, or
    the eye icons of the viewer's blueprint panel). ``style`` ``"outline"`` draws the
    roadmap as its contour (``roadmap_outline``) instead of a filled overlay.
    """

    corners: bool = False
    flows: bool = False
    gof_rejected: bool = False
    training: bool = False
    truth: bool = True
    style: str = "fill"
    opacity: float = 0.5

    def __post_init__(self) -> None:
        if self.style not in ("fill", "outline"):
            raise ValueError(f"style: expected 'fill' or 'outline', got {self.style!r}")
        if not 0.0 <= float(self.opacity) <= 1.0:
            raise ValueError(f"opacity: expected a value in [0, 1], got {self.opacity}")

    def visibility(self, p: MethodPaths) -> dict[str, bool]:
        """Entity path -> visible, for one method's live view."""
        return {
            p.roadmap: self.style == "fill",
            p.roadmap_outline: self.style == "outline",
            p.vascular: self.corners, p.nonvascular: self.corners, p.failed: self.corners,
            p.gof_rejected: self.gof_rejected,
            p.vascular_flow: self.flows, p.nonvascular_flow: self.flows,
            p.training_vascular: self.training, p.training_nonvascular: self.training,
        }


def make_blueprint(
    methods: Sequence[str],
    *,
    has_truth: bool,
    opacity: float | None = None,
    md_unit: str = "mm",
    confidence_unit: str | None = None,
    layers: Layers | None = None,
    image_size: tuple[int, int] | None = None,
) -> rrb.Blueprint:
    """The default layout: live views on top, reference beside them, series below.

    One live view per method (image, predicted roadmap at ``opacity``, true mask in
    phantom runs, corners and flows); the reference frame with its vessel mask and the
    modelled corners beside them, above tabs with the run's configuration, the summary,
    the pairs per vascular corner, the log and (hidden) the raw frame at full bit depth;
    time series of stage timings, tracking and (with truth) accuracy below. Low-confidence
    roadmaps (a fallback tier, or an expected error over the threshold) are drawn in their
    own class colour with a badge, and have
    their own series tab. With ``confidence_unit`` (``"mm"`` or ``"px"``; None: the run
    has no expected error) the expected error of each method and the threshold are shown
    in the MD view (phantom runs) or in a view of their own.

    ``layers`` (:class:`Layers`) says which overlays the live views show (``opacity``, if
    given, replaces its opacity); ``image_size`` ``(width, height)`` fixes the views'
    bounds to the image, so flow arrows pointing outside never shrink the frame.
    """
    layers = layers or Layers()
    if opacity is not None:
        if not 0.0 <= opacity <= 1.0:
            raise ValueError(f"opacity: expected a value in [0, 1], got {opacity}")
        layers = Layers(**{**layers.__dict__, "opacity": float(opacity)})
    opacity = layers.opacity
    bounds = None
    if image_size is not None:
        w, h = image_size
        bounds = rrb.VisualBounds2D(x_range=[-0.5, w - 0.5], y_range=[-0.5, h - 0.5])
    if confidence_unit not in (None, "mm", "px"):
        raise ValueError(f"confidence_unit: expected None, 'mm' or 'px', got {confidence_unit!r}")
    paths = [MethodPaths(m) for m in methods]
    seg = rr.SegmentationImage.from_fields(opacity=opacity).visualizer
    live_views = []
    for p in paths:
        contents = [LIVE_IMAGE, p.roadmap, p.roadmap_outline, p.lost, p.low_confidence,
                    f"{p.root}/points/**", f"{p.root}/flows/**", p.training_vascular,
                    p.training_nonvascular]
        overrides: dict = {path: rrb.EntityBehavior(visible=shown)
                           for path, shown in layers.visibility(p).items()}
        overrides[p.roadmap] = [seg(), rrb.EntityBehavior(visible=layers.style == "fill")]
        if has_truth:
            contents.append(LIVE_TRUTH)
            overrides[LIVE_TRUTH] = [seg(), rrb.EntityBehavior(visible=layers.truth)]
        live_views.append(
            rrb.Spatial2DView(
                name=f"live · {p.method}", origin="/", contents=contents, overrides=overrides,
                visual_bounds=bounds,
            )
        )
    reference = rrb.Spatial2DView(
        name="reference",
        origin="/",
        contents=[REFERENCE_IMAGE, REFERENCE_MASK, *(p.modelled for p in paths)],
        overrides={REFERENCE_MASK: seg(),
                   **{p.modelled: rrb.EntityBehavior(visible=layers.corners) for p in paths}},
        visual_bounds=bounds,
    )
    tabs = rrb.Tabs(
        rrb.TextDocumentView(name="configuration", origin=RUN_INFO),
        rrb.TextDocumentView(name="summary", origin=SUMMARY),
        *(rrb.BarChartView(name=f"pairs per vascular corner · {p.method}", origin=p.pairs_chart)
          for p in paths),
        rrb.TextLogView(name="log", contents=[f"{LOGS}/**", *(p.events for p in paths)]),
        # hidden: the eye icon in the blueprint panel shows it (for debugging the tracking)
        rrb.Spatial2DView(name="raw frame (full bit depth)", origin="/", contents=[LIVE_RAW],
                          visual_bounds=bounds, visible=False),
    )
    top = rrb.Horizontal(
        *live_views,
        rrb.Vertical(reference, tabs, row_shares=[3, 2]),
        column_shares=[3] * len(live_views) + [2],
    )
    expected: list[str] = []
    if confidence_unit is not None:
        expected = [*(p.expected_error(confidence_unit) for p in paths),
                    confidence_threshold(confidence_unit)]
    series = [
        rrb.TimeSeriesView(
            name="ms per stage", contents=[LOOP_MS, *(f"{p.timing}/**" for p in paths)]
        ),
        rrb.Tabs(
            rrb.TimeSeriesView(
                name="contrast score", contents=[CONTRAST_SCORE, CONTRAST_THRESHOLD]
            ),
            rrb.TimeSeriesView(name="inlier pairs", contents=[p.inlier_pairs for p in paths]),
            rrb.TimeSeriesView(name="GOF rejection rate", contents=[p.gof_rate for p in paths]),
            rrb.TimeSeriesView(
                name="mean displacement (px)", contents=[p.displacement for p in paths]
            ),
            rrb.TimeSeriesView(name="tracking lost", contents=[p.lost_flag for p in paths]),
            rrb.TimeSeriesView(
                name="low confidence",
                contents=[e for p in paths for e in (p.low_confidence_flag, p.fallback_tier)],
            ),
        ),
    ]
    if has_truth:
        md_name = f"MD ({md_unit})" + (" and expected error" if expected else "")
        series.append(
            rrb.Tabs(
                rrb.TimeSeriesView(name=md_name,
                                   contents=[*(p.md(md_unit) for p in paths), *expected]),
                rrb.TimeSeriesView(name="R", contents=[p.r for p in paths]),
            )
        )
    elif expected:
        series.append(
            rrb.TimeSeriesView(name=f"expected error ({confidence_unit})", contents=expected)
        )
    return rrb.Blueprint(
        rrb.Vertical(top, rrb.Horizontal(*series), row_shares=[3, 2]),
        collapse_panels=False,
    )
