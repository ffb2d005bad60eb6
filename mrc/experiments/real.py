"""Evaluation on real runs without ground truth: ``mrc evaluate-real``.

A real angiogram comes without labelled vessels, but its contrasted frames show them. So
the run's contrast phase is split in two: each method learns from the first part (the
training frames, which hold the reference) and predicts the roadmap of the later
contrasted frames (the test frames); each predicted roadmap is scored (R and MD, Eqs.
(8)-(9) of the paper) against the vessels segmented automatically in that very frame
(:func:`mrc.auto.vessel_response` and :func:`mrc.auto.segment_vessels`). The static
roadmap (the reference mask, never moved) is always scored too: it is the yardstick, and
``MD / static MD`` below 1 means the method follows the motion.

What this measures, honestly:

* The "truth" is an automatic segmentation, not a physician's labelling: it misses faint
  branches, may hold the catheter, and changes from frame to frame with the filling and
  the noise, so even a perfect motion compensation does not score MD = 0 or R = 1.
* The test frames are contrasted: the vessels are visible in them, unlike the live frames
  the paper scores (where the contrast has washed out), so a test frame looks like the
  reference and tracking is easier than in practice, most of all for the dense-flow
  baseline, whose flow is computed over the whole image, vessels included.
* MD is in pixels when the run has no pixel spacing (many anonymised XA files have none).

Convention: frame indices are positions in the whole sequence.

Examples
--------
>>> from mrc.experiments.real import default_split
>>> train, test = default_split(range(18, 96))      # the RCA run's contrast phase
>>> (train[0], train[-1]), (test[0], test[-1])
((18, 49), (50, 95))
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage

from mrc._logs import engine_log_quiet
from mrc.auto import fuse_filled_phase
from mrc.confidence import ConfidencePolicy
from mrc.config import PRESETS, MRCConfig
from mrc.errors import InputError, MRCError, UnsupportedMethodError
from mrc.frames import format_frame_ranges, parse_frame_range
from mrc.inputs import (
    resolve_contrast_frames,
    resolve_field_of_view,
    resolve_reference,
    segment_frame,
)
from mrc.methods import METHODS, VARIANTS, parse_labels
from mrc.metrics import FrameScore, SequenceSummary, centerline, score_frame, summarize
from mrc.run import RunLoop, RunResult

__all__ = [
    "TRAIN_SHARE",
    "MethodResult",
    "RealEvaluation",
    "default_split",
    "evaluate_real",
    "save_overlay",
    "write_csv",
]

log = logging.getLogger("mrc")

#: Share of the contrast phase used for training by default (at least 3 frames).
TRAIN_SHARE = 0.4
# The paper's premise: motion over a breathing cycle (3-6 s at rest).
_BREATH_S = 3.0


@dataclass(frozen=True)
class MethodResult:
    """One method on the test frames of a real run.

    Attributes
    ----------
    label : str
        Row name (``"mrc"``, ``"mrc-robust"``, ``"static"``...).
    method : str
        Key of :data:`mrc.methods.METHODS`.
    preset : str
        Configuration preset name (``"paper"``, ``"robust"``) or ``"custom"``.
    status : str
        ``"ok"``, ``"not applicable"`` (the method refused the run,
        :class:`~mrc.errors.UnsupportedMethodError`, e.g. CRD without a diaphragm) or
        ``"failed"`` (another :class:`~mrc.errors.MRCError` while fitting or predicting).
    reason : str
        Why it is not ``"ok"`` ("" otherwise).
    scores : tuple of FrameScore
        One per scored test frame, in frame order (MD NaN where the frame has no roadmap).
    lost : tuple of int
        Test frames the method reported lost (R = 0, MD excluded).
    lost_reasons : tuple of str
        Why, frame by frame (``Prediction.lost_reason``).
    low_confidence : tuple of int
        Test frames whose roadmap came through a fallback tier (MRC only).
    expected_error : tuple of float
        Not in the paper: the expected error of each scored frame's roadmap
        (:mod:`mrc.confidence`, calibrated on phantoms), in ``unit``; NaN where undefined
        (a lost frame, a method without a calibration: the baselines).
    over_threshold : tuple of int
        Scored frames whose expected error passes the default alarm threshold (1 mm; 3 px
        without a pixel spacing).
    learning_time_s : float
    ms_per_frame : tuple of float
        Prediction time of each scored test frame.
    md_back : tuple of float
        Not in the paper: the reverse MD of each scored frame, from the predicted
        roadmap's centerline to the segmented one (NaN without a roadmap). The paper's MD
        runs from the truth to the prediction, so vessels segmented in a test frame but
        absent from the reference mask (branches that filled later) raise it for every
        method alike; the reverse MD is blind to them.
    masks : ndarray, shape (N_test, H, W), bool, or None
        Predicted roadmaps of the test frames (``keep_masks=True`` only).
    model_note : str
        For MRC-like methods: how many vascular corners the learnt model can predict (a
        pair with rho above the threshold), and its fallback tier if any; "" otherwise.
    """

    label: str
    method: str
    preset: str
    status: str
    reason: str = ""
    scores: tuple[FrameScore, ...] = ()
    lost: tuple[int, ...] = ()
    lost_reasons: tuple[str, ...] = ()
    low_confidence: tuple[int, ...] = ()
    expected_error: tuple[float, ...] = ()
    over_threshold: tuple[int, ...] = ()
    learning_time_s: float = float("nan")
    ms_per_frame: tuple[float, ...] = ()
    md_back: tuple[float, ...] = ()
    masks: np.ndarray | None = field(default=None, repr=False)
    model_note: str = ""

    @property
    def ok(self) -> bool:
        """The method ran on the run."""
        return self.status == "ok"

    @property
    def summary(self) -> SequenceSummary | None:
        """Mean and median of MD and R over the scored frames (None unless ``ok``)."""
        return summarize(list(self.scores)) if self.ok and self.scores else None

    @property
    def md_back_mean(self) -> float:
        """Mean reverse MD over the frames with a roadmap (NaN when none)."""
        v = np.asarray(self.md_back, float)
        return float(v[np.isfinite(v)].mean()) if np.isfinite(v).any() else float("nan")

    @property
    def expected_error_mean(self) -> float:
        """Mean expected error over the scored frames that have one (NaN when none)."""
        v = np.asarray(self.expected_error, float)
        return float(v[np.isfinite(v)].mean()) if np.isfinite(v).any() else float("nan")

    @property
    def median_ms(self) -> float:
        """Median prediction time per frame (NaN unless ``ok``)."""
        return float(np.median(self.ms_per_frame)) if self.ms_per_frame else float("nan")


@dataclass(frozen=True)
class RealEvaluation:
    """Every method scored on the later contrasted frames of a real run.

    Attributes
    ----------
    name : str
        Sequence name.
    shape : tuple of int
        ``(T, H, W)`` of the whole sequence.
    phase : tuple of int
        The contrasted frames (detected, or given).
    phase_kind : str
        ``"rise"`` (a contrast injection was detected), ``"uniform"`` (no rise: every
        frame counts as contrasted) or ``"given"``.
    train, test : tuple of int
        Training frames (the reference among them) and scored test frames.
    reference : int
    reference_mask : ndarray, shape (H, W), bool
        The roadmap every method maps: the segmentation of the reference frame.
    truth_masks : ndarray, shape (N_scored, H, W), bool
        The automatic segmentation of each scored test frame (``scored`` order).
    scored : tuple of int
        Test frames with a segmentation (a frame where nothing was segmented is skipped,
        with a note).
    segmentation : str
        How the vessels were segmented, in one line.
    unit : str
        ``"mm"`` or ``"px"`` (no pixel spacing).
    pixel_spacing_mm : float or None
    results : tuple of MethodResult
        In the order asked, ``static`` included (added when not asked: the yardstick).
    notes : tuple of str
        How each choice was made and what limits the evaluation.
    """

    name: str
    shape: tuple[int, int, int]
    phase: tuple[int, ...]
    phase_kind: str
    train: tuple[int, ...]
    test: tuple[int, ...]
    reference: int
    reference_mask: np.ndarray = field(repr=False)
    truth_masks: np.ndarray = field(repr=False)
    scored: tuple[int, ...]
    segmentation: str
    unit: str
    pixel_spacing_mm: float | None
    results: tuple[MethodResult, ...]
    notes: tuple[str, ...] = ()

    def get(self, label: str) -> MethodResult | None:
        """The result of ``label`` (None when it was not run)."""
        return next((r for r in self.results if r.label == label), None)

    def ratio_to_static(self, label: str) -> float:
        """Mean MD of ``label`` over the static roadmap's mean MD (NaN when unavailable).

        Below 1: the method moves the roadmap closer to the vessels than not moving it.
        """
        res, static = self.get(label), self.get("static")
        if res is None or static is None or res.summary is None or static.summary is None:
            return float("nan")
        base = static.summary.md_mean
        return res.summary.md_mean / base if base > 0 else float("nan")

    def lines(self) -> list[str]:
        """The human-readable report: setup, notes, one line per method."""
        out = [
            f"{self.name}: train {_ranges(self.train)} ({len(self.train)} frames, reference "
            f"{self.reference}), test {_ranges(self.test)} ({len(self.scored)} scored), "
            f"truth: {self.segmentation}"
        ]
        out += [f"{self.name}: note: {n}" for n in self.notes]
        for res in self.results:
            head = f"{self.name}: {res.label:<10s}"
            if not res.ok:
                out.append(f"{head} {res.status}: {res.reason}")
                continue
            s = res.summary
            assert s is not None
            low = f" ({len(res.low_confidence)} low-confidence)" if res.low_confidence else ""
            exp = res.expected_error_mean
            expected = (
                f", expected error {exp:.2f} {s.unit} ({len(res.over_threshold)} over "
                f"{_threshold_text(self.unit)})"
                if math.isfinite(exp)
                else ""
            )
            out.append(
                f"{head} MD {s.md_mean:.2f} {s.unit} (median {s.md_median:.2f}), "
                f"R {s.r_mean:.3f}, MD back {res.md_back_mean:.2f}, "
                f"{len(res.lost)}/{s.n_frames} frames lost{low}{expected}, "
                f"MD/static {self.ratio_to_static(res.label):.2f}, learning "
                f"{res.learning_time_s:.2f} s, {res.median_ms:.1f} ms/frame"
                + (f"; {res.model_note}" if res.model_note else "")
                + (f"; lost: {res.lost_reasons[0]}" if res.lost_reasons else "")
            )
        return out


def _threshold_text(unit: str) -> str:
    policy = ConfidencePolicy()
    return f"{policy.threshold_mm:g} mm" if unit == "mm" else f"{policy.threshold_px:g} px"


# --- choices -------------------------------------------------------------------------------


def default_split(
    phase: Sequence[int], *, share: float = TRAIN_SHARE
) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """The first ``share`` of the contrast phase (at least 3 frames) and the rest.

    Raises
    ------
    InputError
        When the phase has fewer than 4 frames (3 to train and 1 to test).
    """
    ph = tuple(sorted({int(i) for i in phase}))
    if len(ph) < 4:
        raise InputError(
            f"train: the contrast phase has only {len(ph)} frames; need at least 4 (3 to train, "
            "1 to test): give the training and test frames explicitly",
            param="train",
        )
    n = min(len(ph) - 1, max(3, math.ceil(share * len(ph))))
    return ph[:n], ph[n:]


def _as_frames(value: Any, n: int, name: str) -> tuple[int, ...]:
    if isinstance(value, str):
        return parse_frame_range(value, n, name=name)
    try:
        idx = sorted({int(i) for i in value})
    except (TypeError, ValueError):
        raise InputError(
            f"{name}: expected frame indices (or 'A-B'), got {value!r}",
            param=name,
        ) from None
    bad = [i for i in idx if not 0 <= i < n]
    if bad:
        raise InputError(
            f"{name}: frame {bad[0]} is out of range for {n} frames (0..{n - 1})",
            param=name,
        )
    return tuple(idx)


def _ranges(idx: Sequence[int]) -> str:
    """``(0, 1, 2, 5)`` -> ``"0-2,5"`` (``"none"`` for no frame)."""
    return format_frame_ranges(idx, empty="none")


def _check_split(train: tuple[int, ...], test: tuple[int, ...]) -> None:
    if len(train) < 3:
        raise InputError(f"train: need at least 3 training frames, got {len(train)}", param="train")
    if not test:
        raise InputError("test: no test frame; give at least one frame to predict", param="test")
    both = sorted(set(train) & set(test))
    if both:
        raise InputError(
            f"test: frame(s) {_ranges(both)} are also training frames; train and test must "
            "not overlap",
            param="test",
        )


def _preset_name(cfg: MRCConfig) -> str:
    return next((name for name, make in PRESETS.items() if make() == cfg), "custom")


def _resolve(label: str, config: MRCConfig) -> tuple[str, MRCConfig]:
    """(registered method, configuration) of a label."""
    if label in METHODS:
        return label, config
    if label in VARIANTS:
        v = VARIANTS[label]
        return v.method, v.config()
    raise InputError(f"methods: unknown method {label!r}", param="methods")


# --- the evaluation ------------------------------------------------------------------------


@dataclass(frozen=True)
class _Truth:
    """The automatic segmentation a run is scored against.

    ``frames`` maps each scored test frame ``k`` to its mask, the mask's centerline and the
    distance to that centerline (all (H, W)); ``description`` says how they were made.
    """

    reference_mask: np.ndarray
    frames: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]
    scored: tuple[int, ...]
    description: str


def _model_note(comp: Any) -> str:
    """How much of the roadmap the learnt motion-related model covers."""
    model = getattr(comp, "model", None)
    n_v = getattr(model, "n_vascular", None)
    unmodelled = getattr(model, "unmodelled", None)
    if model is None or n_v is None or unmodelled is None:
        return ""
    note = f"{n_v - len(unmodelled)} of {n_v} vascular corners modelled (rho > {model.rho_th:.2f})"
    if comp.model_fallback:
        note += f", fallback model {comp.model_fallback!r}"
    return note


def _predict_frames(
    loop: RunLoop, method: str, frames: Sequence[int]
) -> tuple[RunResult, dict[int, str]]:
    """Predict up to the last of ``frames`` (the scored test frames), in order from the
    first frame, as ``mrc compensate`` does: with warm-started live tracking (robust
    preset) a frame's roadmap depends on the frames before it, so the scored roadmaps are
    exactly those of a run. Returns the run and why scored frames were lost."""
    reasons: dict[int, str] = {}
    scored = set(frames)
    last = max(scored, default=-1)
    for i, preds in loop.predict(range(last + 1)):
        if i in scored and preds[method].lost:
            reasons[i] = preds[method].lost_reason
    return loop.result(method), reasons


def _score_roadmap(
    roadmap: np.ndarray, k: int, truth: _Truth, spacing: float | None
) -> tuple[FrameScore, float]:
    """R and MD of one roadmap against frame ``k``'s segmentation, and the reverse MD."""
    true_mask, true_cl, true_dist = truth.frames[k]
    score = score_frame(
        true_mask, roadmap, pixel_spacing_mm=spacing, frame=k, true_centerline=true_cl
    )
    pred_cl = centerline(roadmap)
    scale = 1.0 if spacing is None else float(spacing)
    back = float(true_dist[pred_cl].mean()) * scale if pred_cl.any() else float("nan")
    return score, back


def _scored_result(
    label: str,
    preset: str,
    comp: Any,
    run: RunResult,
    reasons: dict[int, str],
    truth: _Truth,
    *,
    spacing: float | None,
    keep_masks: bool,
) -> MethodResult:
    """A method's :class:`MethodResult` from its run over the scored test frames."""
    scored = truth.scored
    roadmaps = [np.zeros_like(run.masks[k]) if run.lost[k] else run.masks[k] for k in scored]
    pairs = [_score_roadmap(m, k, truth, spacing) for m, k in zip(roadmaps, scored, strict=True)]
    lost = tuple(k for k in scored if run.lost[k])
    scale = 1.0 if spacing is None else float(spacing)
    policy = ConfidencePolicy()
    limit_px = policy.threshold_px if spacing is None else policy.threshold_mm / scale
    return MethodResult(
        label=label,
        method=run.method,
        preset=preset,
        status="ok",
        scores=tuple(score for score, _ in pairs),
        lost=lost,
        lost_reasons=tuple(reasons[k] for k in lost),
        # Fallback tiers only: the expected error has its own fields.
        low_confidence=tuple(k for k in scored if run.fallback[k] and not run.lost[k]),
        expected_error=tuple(float(run.expected_error_px[k]) * scale for k in scored),
        over_threshold=tuple(k for k in scored if run.expected_error_px[k] > limit_px),
        learning_time_s=float(run.learning_time_s),
        ms_per_frame=tuple(float(run.ms_per_frame[k]) for k in scored),
        md_back=tuple(back for _, back in pairs),
        masks=np.stack(roadmaps) if keep_masks else None,
        model_note=_model_note(comp),
    )


def _run_method(
    label: str,
    frames: np.ndarray,
    *,
    reference: int,
    train: tuple[int, ...],
    config: MRCConfig,
    fov_mask: np.ndarray | None,
    truth: _Truth,
    spacing: float | None,
    keep_masks: bool,
    cardiac_phase: np.ndarray | None = None,
) -> MethodResult:
    """Fit one row on the training frames (:class:`~mrc.run.RunLoop`) and score it."""
    method, cfg = _resolve(label, config)
    preset = _preset_name(cfg)
    try:
        loop = RunLoop(
            frames,
            reference=reference,
            contrast_frames=train,
            mask=truth.reference_mask,
            methods=[method],
            config=cfg,
            fov_mask=fov_mask,
            pixel_spacing_mm=spacing,
            cardiac_phase=cardiac_phase,
        )
        for _ in loop.fit():
            pass
    except UnsupportedMethodError as exc:
        return MethodResult(label, method, preset, "not applicable", str(exc))
    except MRCError as exc:
        return MethodResult(label, method, preset, "failed", f"{type(exc).__name__}: {exc}")
    try:
        run, reasons = _predict_frames(loop, method, truth.scored)
    except MRCError as exc:
        return MethodResult(label, method, preset, "failed", f"{type(exc).__name__}: {exc}")
    return _scored_result(
        label, preset, loop.fitted[method], run, reasons, truth,
        spacing=spacing, keep_masks=keep_masks,
    )


def _run_methods(
    labels: Sequence[str],
    frames: np.ndarray,
    *,
    name: str,
    progress: bool,
    **run: Any,
) -> tuple[MethodResult, ...]:
    """:func:`_run_method` for each label in turn (``run``: its keyword arguments), the
    engine's warnings silenced unless ``progress``; logs one line per method, and counts
    the methods on stderr (:func:`mrc._progress.progress`: a bar on a terminal, plain
    lines elsewhere)."""
    from mrc._progress import progress as show_progress

    results = []
    with engine_log_quiet(not progress), \
            show_progress(len(labels), "mrc evaluate-real", unit="method") as bar:
        for label in labels:
            t0 = time.perf_counter()
            res = _run_method(label, frames, **run)
            results.append(res)
            log.info("%s: %s %s (%.1f s)", name, label, res.status, time.perf_counter() - t0)
            bar.advance()
    return tuple(results)


def _given_frames(
    train: Sequence[int] | str | None,
    test: Sequence[int] | str | None,
    reference: int | None,
    n: int,
) -> tuple[tuple[int, ...] | None, tuple[int, ...] | None]:
    """Check the frames the caller gave (before any slow step); None where not given."""
    tr = None if train is None else _as_frames(train, n, "train")
    te = None if test is None else _as_frames(test, n, "test")
    if tr is not None and len(tr) < 3:
        raise InputError(f"train: need at least 3 training frames, got {len(tr)}", param="train")
    if tr is not None and te is not None:
        _check_split(tr, te)
    if te is not None and not te:
        raise InputError("test: no test frame; give at least one frame to predict", param="test")
    if reference is not None and tr is not None and int(reference) not in tr:
        raise InputError(
            f"reference: frame {int(reference)} is not one of the training frames {_ranges(tr)}",
            param="reference",
        )
    return tr, te


def _field_of_view(
    seq_or_frames: Any, fov_mask: np.ndarray | None, frames: np.ndarray, notes: list[str]
) -> np.ndarray | None:
    """The given field of view, the sequence's, or the detected one (None: everything):
    :func:`mrc.inputs.resolve_field_of_view`, as a run chooses it."""
    if fov_mask is None:
        fov_mask = getattr(seq_or_frames, "fov_mask", None)
    if fov_mask is not None:
        if np.asarray(fov_mask).shape != frames.shape[1:]:
            raise InputError(
                f"fov_mask: expected shape {frames.shape[1:]}, got {np.asarray(fov_mask).shape}",
                param="fov_mask",
            )
        fov_mask = np.asarray(fov_mask, bool)
    fov, note = resolve_field_of_view(frames, fov_mask)
    if note:
        notes.append(note)
    return fov


def _contrast_phase(
    frames: np.ndarray,
    contrast_frames: Sequence[int] | str | None,
    fov: np.ndarray | None,
    notes: list[str],
) -> tuple[tuple[int, ...], str, np.ndarray | None]:
    """The contrast phase (given, or detected by :func:`mrc.inputs.resolve_contrast_frames`
    as a run's), its kind and the contrast energy (or None)."""
    if contrast_frames is None:
        detected, ph, _ = resolve_contrast_frames(frames, "auto", fov_mask=fov)
        phase = tuple(detected)
        notes.append(f"contrast phase {_ranges(phase)} detected ({ph.kind}): {ph.note}")
        return phase, ph.kind, ph.energy
    phase = _as_frames(contrast_frames, frames.shape[0], "contrast_frames")
    if not phase:
        raise InputError("contrast_frames: no frame given", param="contrast_frames")
    return phase, "given", None


def _complete_split(
    phase: tuple[int, ...], tr: tuple[int, ...] | None, te: tuple[int, ...] | None
) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Training and test frames: the given ones, else the default split of the phase."""
    if tr is None:
        pool = tuple(i for i in phase if te is None or i not in te)
        tr = default_split(pool)[0]
    if te is None:
        te = tuple(i for i in phase if i > tr[-1])
        if not te:
            raise InputError(
                f"test: no contrasted frame after the training frames (phase "
                f"{_ranges(phase)}, train {_ranges(tr)}); give the test frames",
                param="test",
            )
    _check_split(tr, te)
    return tr, te


def _pick_reference(
    frames: np.ndarray,
    train: tuple[int, ...],
    reference: int | None,
    energy: np.ndarray | None,
    notes: list[str],
    fov: np.ndarray | None = None,
) -> int:
    """The given reference (checked against the training frames), else picked among them
    (:func:`mrc.inputs.resolve_reference`, with the field of view, as a run's)."""
    if reference is None:
        reference, _ = resolve_reference(frames, "auto", train, energy=energy, fov_mask=fov)
        notes.append(f"reference frame {reference} picked automatically among the training frames")
        return int(reference)
    reference = int(reference)
    if reference not in train:
        raise InputError(
            f"reference: frame {reference} is not one of the training frames {_ranges(train)}",
            param="reference",
        )
    return reference


def _segment_truth(
    frames: np.ndarray,
    *,
    phase: tuple[int, ...],
    train: tuple[int, ...],
    test: tuple[int, ...],
    reference: int,
    fov: np.ndarray | None,
    notes: list[str],
) -> _Truth:
    """Segment the reference frame and every test frame (the frames without a vessel are
    left unscored, with a note)."""
    contrasted = tuple(sorted(set(phase) | set(train) | set(test)))
    outside = sorted((set(train) | set(test)) - set(phase))
    if outside:
        notes.append(
            f"frames {_ranges(outside)} lie outside the contrast phase; they are segmented as "
            "contrasted frames"
        )

    def segment(k: int) -> tuple[np.ndarray, str, int]:
        mask, response, min_size = segment_frame(frames, k, contrasted, fov_mask=fov)
        return mask, response.kind, min_size

    ref_mask, ref_kind, min_size = segment(reference)
    per_frame: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    kinds: set[str] = {ref_kind}
    empty: list[int] = []
    for k in test:
        try:
            m, kind_k, _ = segment(k)
        except InputError:
            empty.append(k)
            continue
        kinds.add(kind_k)
        cl = centerline(m)
        per_frame[k] = (m, cl, ndimage.distance_transform_edt(~cl))
    if empty:
        notes.append(f"no vessel segmented in test frame(s) {_ranges(empty)}: not scored")
    scored = tuple(k for k in test if k in per_frame)
    if not scored:
        raise InputError(
            f"test: no vessel segmented in any test frame ({_ranges(test)})",
            param="test",
        )
    if "vesselness" in kinds:
        notes.append(
            "no frame without contrast to subtract: the vessels are segmented from the "
            "vesselness alone, so every dark tube (catheter, guidewire, edges) counts"
        )
    description = (
        f"automatic segmentation of each frame (mrc.auto, {' + '.join(sorted(kinds))} image, "
        f"hysteresis, components > {min_size} px), not a ground truth"
    )
    return _Truth(ref_mask, per_frame, scored, description)


def _cardiac(
    seq_or_frames: Any,
    frames: np.ndarray,
    mode: str,
    fov: np.ndarray | None,
    train: tuple[int, ...],
    notes: list[str],
) -> np.ndarray | None:
    """The cardiac phase of every frame (None without a heartbeat), with a note."""
    from mrc.cardiac import cardiac_phase, cycle_note

    heart = cardiac_phase(
        seq_or_frames if hasattr(seq_or_frames, "frames") else frames, mode=mode, fov_mask=fov
    )
    notes.append(f"cardiac phase: {heart.note}")
    if not heart.has_heartbeat:
        return None
    covered = cycle_note(heart, train)
    if covered:
        notes.append(covered)
    return heart.phase


def _limit_notes(seq_or_frames: Any, spacing: float | None, train: tuple[int, ...]) -> list[str]:
    """What limits the evaluation: no pixel spacing, training shorter than a breath."""
    notes = []
    if spacing is None:
        notes.append("no pixel spacing: MD in pixels")
    dt = getattr(seq_or_frames, "frame_time_ms", None)
    if dt is not None:
        step = float(np.median(np.diff(dt))) if np.ndim(dt) else float(dt)
        span = step * (train[-1] - train[0]) / 1e3
        if 0 < span < _BREATH_S:
            notes.append(
                f"the training frames span {span:.1f} s, less than one breathing cycle "
                f"(about {_BREATH_S:.0f}-6 s): the model sees only part of any breathing motion"
            )
    return notes


def evaluate_real(
    seq_or_frames: Any,
    *,
    train: Sequence[int] | str | None = None,
    test: Sequence[int] | str | None = None,
    methods: Sequence[str] | str = ("mrc", "static"),
    config: MRCConfig | None = None,
    reference: int | None = None,
    fov_mask: np.ndarray | None = None,
    pixel_spacing_mm: float | None = None,
    contrast_frames: Sequence[int] | str | None = None,
    keep_masks: bool = False,
    progress: bool = False,
    cardiac: str = "auto",
    mask_fusion: int = 0,
) -> RealEvaluation:
    """Train on the first part of the contrast phase, score the roadmaps of the rest.

    Parameters
    ----------
    seq_or_frames : Sequence, Phantom or ndarray of shape (T, H, W)
        A loaded sequence (:func:`mrc.io.load_sequence`), anything with ``frames`` (and
        optionally ``pixel_spacing_mm``, ``fov_mask``, ``frame_time_ms``), or the frames.
    train : sequence of int or str, optional
        Training frames (``"A-B"`` accepted). Default: the first 40 % of the contrast phase,
        at least 3 frames (of the phase without the test frames, when ``test`` is given).
    test : sequence of int or str, optional
        Scored frames. Default: the contrasted frames after the last training frame.
    methods : sequence of str or str
        Registered methods (``"mrc"``, ``"static"``, ``"wssd"``, ``"crd"``, ``"gpr"``,
        ``"dense"``), rows of :data:`mrc.methods.VARIANTS` (``"mrc-robust"``...) or
        ``"all"``. ``static`` is added when missing (the yardstick).
    config : MRCConfig, optional
        Configuration of the registered methods (the paper preset by default); a
        ``VARIANTS`` row keeps its own.
    reference : int, optional
        Reference frame, one of the training frames. Default: :func:`mrc.auto.pick_reference`
        among the training frames.
    fov_mask : ndarray, shape (H, W), bool, optional
        Default: the sequence's, else detected (:func:`mrc.fov.detect_field_of_view`).
    pixel_spacing_mm : float, optional
        Used when the sequence has none; without any, MD is in pixels.
    contrast_frames : sequence of int or str, optional
        The contrast phase; detected (:func:`mrc.auto.detect_contrast_phase`) when omitted.
        Frames outside it are those the segmentation subtracts.
    keep_masks : bool
        Keep the predicted roadmaps of the test frames (``MethodResult.masks``).
    progress : bool
        Log one line per finished method (``mrc`` logger, INFO).
    cardiac : {"auto", "dicom", "image", "off"}
        Where the cardiac phase of every frame comes from (:func:`mrc.cardiac.cardiac_phase`
        ``mode``), for the methods that use it (the gated method); read and noted only when
        one of ``methods`` uses it.
    mask_fusion : int
        0 (default): the reference mask is the reference's own segmentation. Otherwise it
        is fused over this many other training frames (:func:`mrc.auto.fuse_filled_phase`,
        as ``mrc compensate``'s automatic mask is over the contrasted frames); the test
        frames never enter it. Every method and the static roadmap start from that mask.

    Returns
    -------
    RealEvaluation

    Raises
    ------
    InputError
        Bad frames (naming ``train``, ``test`` or ``reference``: out of range, overlapping,
        fewer than 3 training frames, an empty test, a reference outside the training
        frames), or no vessel segmented in the reference frame.

    Notes
    -----
    The truth of each test frame ``k`` is ``segment_vessels(vessel_response(frames, k,
    contrasted))``, where ``contrasted`` is the contrast phase together with the training
    and test frames: the vesselness of frame ``k`` in the log domain, gated by its digital
    subtraction from the most similar registered frame outside ``contrasted``, grown by
    hysteresis. When every frame is contrasted (no contrast rise) there is nothing to
    subtract and the vesselness alone is segmented: every dark tube (catheter, guidewire,
    rib edges) then counts as a vessel. The reference mask is the same segmentation of the
    reference frame.
    """
    frames = np.asarray(getattr(seq_or_frames, "frames", seq_or_frames))
    if frames.ndim != 3:
        raise InputError(f"frames: expected (T, H, W), got shape {frames.shape}", param="frames")
    name = str(getattr(seq_or_frames, "name", "") or "sequence")
    spacing = getattr(seq_or_frames, "pixel_spacing_mm", None)
    spacing = pixel_spacing_mm if spacing is None else float(spacing)
    config = config or MRCConfig.default()
    labels = parse_labels(methods, expand_all=True)
    if "static" not in labels:
        labels = (*labels, "static")
    notes: list[str] = []

    # Explicit frames are checked first: a mistake is reported before any slow step.
    tr, te = _given_frames(train, test, reference, frames.shape[0])
    fov = _field_of_view(seq_or_frames, fov_mask, frames, notes)
    phase, kind, energy = _contrast_phase(frames, contrast_frames, fov, notes)
    tr, te = _complete_split(phase, tr, te)
    reference = _pick_reference(frames, tr, reference, energy, notes, fov)
    truth = _segment_truth(
        frames, phase=phase, train=tr, test=te, reference=reference, fov=fov, notes=notes
    )
    if mask_fusion:
        fused = fuse_filled_phase(frames, reference, tr, truth.reference_mask, fov_mask=fov,
                                  n_frames=int(mask_fusion))
        truth = dataclasses.replace(truth, reference_mask=fused.mask)
        notes.append(f"{fused.note} (training frames only)")
    notes += _limit_notes(seq_or_frames, spacing, tr)
    uses_phase = any(
        getattr(METHODS.get(_resolve(label, config)[0]), "uses_cardiac_phase", False)
        for label in labels
    )
    heart = _cardiac(seq_or_frames, frames, cardiac, fov, tr, notes) if uses_phase else None

    results = _run_methods(
        labels, frames, name=name, reference=reference, train=tr, config=config, fov_mask=fov,
        truth=truth, spacing=spacing, keep_masks=keep_masks, progress=progress,
        cardiac_phase=heart,
    )
    return RealEvaluation(
        name=name,
        shape=frames.shape,
        phase=phase,
        phase_kind=kind,
        train=tr,
        test=te,
        reference=reference,
        reference_mask=truth.reference_mask,
        truth_masks=np.stack([truth.frames[k][0] for k in truth.scored]),
        scored=truth.scored,
        segmentation=truth.description,
        unit="px" if spacing is None else "mm",
        pixel_spacing_mm=spacing,
        results=results,
        notes=tuple(notes),
    )


# --- outputs -------------------------------------------------------------------------------


def write_csv(path: str | Path, ev: RealEvaluation) -> Path:
    """Per-frame rows (method, frame, lost, low-confidence, expected error, MD, R, reverse MD,
    static MD), written atomically (CRLF line ends).

    A method that did not run gets one row with its status and reason and no frame.
    """
    from mrc.io.paths import write_csv_atomic

    unit = ev.unit
    static = ev.get("static")
    static_md = {s.frame: s.md for s in static.scores} if static is not None else {}
    fields = [
        "method",
        "status",
        "frame",
        "lost",
        "low_confidence",
        f"expected_error_{unit}",
        f"md_{unit}",
        "r",
        f"md_back_{unit}",
        f"static_md_{unit}",
        "ms",
        "reason",
    ]
    rows: list[dict[str, Any]] = []
    for res in ev.results:
        if not res.ok:
            rows.append({"method": res.label, "status": res.status, "reason": res.reason})
            continue
        why = dict(zip(res.lost, res.lost_reasons, strict=True))
        expected = res.expected_error or (float("nan"),) * len(res.scores)
        for s, ms, back, exp in zip(
            res.scores, res.ms_per_frame, res.md_back, expected, strict=True
        ):
            rows.append(
                {
                    "method": res.label,
                    "status": res.status,
                    "frame": s.frame,
                    "lost": s.frame in res.lost,
                    "low_confidence": s.frame in res.low_confidence,
                    f"expected_error_{unit}": "" if math.isnan(exp) else round(exp, 4),
                    f"md_{unit}": s.md,
                    "r": s.r,
                    f"md_back_{unit}": back,
                    f"static_md_{unit}": static_md.get(s.frame),
                    "ms": round(ms, 3),
                    "reason": why.get(s.frame, ""),
                }
            )
    return write_csv_atomic(path, fields, rows)


_GREEN = (0, 200, 0)  # BGR: the segmented vessels
_RED = (0, 0, 255)    # BGR: a roadmap


def _worst_static_frame(ev: RealEvaluation) -> int:
    """The scored frame where the static roadmap is farthest from the vessels."""
    static = ev.get("static")
    md = np.array([s.md for s in static.scores]) if static is not None else np.zeros(0)
    ok = np.isfinite(md)
    return ev.scored[int(np.nanargmax(np.where(ok, md, -np.inf)))] if ok.any() else ev.scored[0]


def _display_bgr(frame: np.ndarray) -> np.ndarray:
    """An (H, W) frame as 8-bit BGR, stretched between its 0.5 and 99.5 percentiles."""
    import cv2

    img = np.asarray(frame, np.float32)
    lo, hi = np.percentile(img, (0.5, 99.5))
    grey = np.clip((img - lo) / max(hi - lo, 1e-6) * 255, 0, 255).astype(np.uint8)
    return cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)


def _draw_contours(img: np.ndarray, mask: np.ndarray, colour: tuple[int, int, int]) -> None:
    import cv2

    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL,
                                   cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(img, contours, -1, colour, 1)


def _outlined(base: np.ndarray, mask: np.ndarray, colour: tuple[int, int, int]) -> np.ndarray:
    """``base`` with ``mask`` tinted and outlined in ``colour``."""
    import cv2

    over = base.copy()
    over[mask] = colour
    out = cv2.addWeighted(over, 0.45, base.copy(), 0.55, 0)
    _draw_contours(out, mask, colour)
    return out


def _captioned(img: np.ndarray, text: str) -> np.ndarray:
    """``img`` under a black strip with ``text``."""
    import cv2

    strip = np.zeros((28, img.shape[1], 3), np.uint8)
    cv2.putText(strip, text, (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1,
                cv2.LINE_AA)
    return np.concatenate([strip, img], axis=0)


def save_overlay(
    path: str | Path,
    frames: np.ndarray,
    ev: RealEvaluation,
    *,
    frame: int | None = None,
    labels: Sequence[str] = ("mrc", "static"),
) -> Path:
    """A PNG of one test frame: its segmentation, then each method's roadmap over it.

    Needs ``evaluate_real(..., keep_masks=True)``. By default the frame is the scored one
    where the static roadmap is farthest from the vessels (where motion matters most).
    Green: the segmented vessels (the "truth") of that frame; red: the predicted roadmap.
    """
    import cv2

    from mrc.io.paths import atomic_write

    frame = _worst_static_frame(ev) if frame is None else frame
    if frame not in ev.scored:
        raise InputError(
            f"frame: {frame} is not a scored test frame ({_ranges(ev.scored)})",
            param="frame",
        )
    j = ev.scored.index(frame)
    base = _display_bgr(frames[frame])
    truth = ev.truth_masks[j]
    panels = [
        _captioned(base.copy(), f"frame {frame}"),
        _captioned(_outlined(base, truth, _GREEN), "segmented vessels (truth)"),
    ]
    for label in labels:
        res = ev.get(label)
        if res is None or not res.ok or res.masks is None:
            raise InputError(
                f"labels: no roadmap kept for {label!r} (run it with keep_masks=True)",
                param="labels",
            )
        both = _outlined(base, res.masks[j], _RED)
        _draw_contours(both, truth, _GREEN)
        s = res.scores[j]
        panels.append(_captioned(both, f"{label}: MD {s.md:.1f} {s.unit}, R {s.r:.2f}"))
    sheet = np.concatenate(panels, axis=1)

    def write(tmp: Path) -> None:
        ok, buf = cv2.imencode(".png", sheet)
        if not ok:
            raise InputError(f"{path}: could not encode the image as PNG")
        tmp.write_bytes(buf.tobytes())

    return atomic_write(path, write)
