"""The one run loop: fit each method on the contrasted frames, then predict every frame.

:func:`run_sequence` (the command line, the batch, the suite), the Rerun recorder
(:func:`mrc_viewer.record.recorder.record_run`) and the browser app drive this loop and observe
it; none of them writes its own. It validates the run, fits the methods in order, predicts
frame after frame (all methods on one frame before the next), and keeps per method what a
:class:`RunResult` holds. :func:`confidence_policy` makes the policy of a run from plain
values.

Convention: frame indices are positions in the whole sequence.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from mrc.alarm import ReinjectionAdvice, StickyAlarm, abnormal_causes, reinjection_advice
from mrc.confidence import SIGNAL_LABELS, ConfidenceAssessor, ConfidencePolicy
from mrc.config import MRCConfig
from mrc.engine._blas import single_threaded_blas
from mrc.engine.checks import check_pixel_spacing, check_stack
from mrc.engine.gated import GATED_TIERS
from mrc.engine.model import FALLBACK_TIERS
from mrc.engine.prediction import Prediction
from mrc.engine.window import IntensityWindow
from mrc.errors import InputError
from mrc.methods import Method, get_method

__all__ = [
    "FrameVerdict",
    "RunLoop",
    "RunResult",
    "confidence_policy",
    "fit_method",
    "flagged_by_tier",
    "judge",
    "run_sequence",
    "validate_run_spec",
]


#: Every frame tier a run can hold: MRC's (:data:`mrc.engine.model.FALLBACK_TIERS`) and the
#: gated method's (:data:`mrc.engine.gated.GATED_TIERS`).
FRAME_TIERS = tuple(dict.fromkeys((*FALLBACK_TIERS, *GATED_TIERS)))
# Fixed-width unicode: saved into .npz without pickling.
_TIER_DTYPE = f"<U{max(len(t) for t in FRAME_TIERS)}"


def validate_run_spec(
    n_frames: int, reference: int, contrast_frames: Sequence[int]
) -> tuple[int, tuple[int, ...]]:
    """Check reference and contrasted frames against the sequence length."""
    cf = tuple(int(i) for i in contrast_frames)
    if len(cf) < 3:
        raise InputError(f"contrast frames: need at least 3 contrasted frames, got {len(cf)}")
    if not all(0 <= i < n_frames for i in cf):
        raise InputError(f"contrast frames {cf} fall outside the sequence of {n_frames} frames")
    if not 0 <= reference < n_frames:
        raise InputError(
            f"reference: frame {reference} is out of range for {n_frames} frames "
            f"(0..{n_frames - 1})",
            param="reference",
        )
    if reference not in cf:
        raise InputError(
            f"reference: frame {reference} is not one of the contrasted frames "
            f"{cf[0]}..{cf[-1]}; pick a contrasted frame",
            param="reference",
        )
    return int(reference), cf


def fit_method(
    method: str,
    frames: np.ndarray,
    *,
    reference: int,
    contrast_frames: Sequence[int],
    mask: np.ndarray,
    config: MRCConfig | None = None,
    fov_mask: np.ndarray | None = None,
    cardiac_phase: np.ndarray | None = None,
) -> Method:
    """Fit ``method`` on the contrasted frames of a sequence.

    Parameters
    ----------
    method : str
        A key of :data:`METHODS` (``"mrc"`` or a baseline).
    frames : ndarray, shape (T, H, W)
        The whole sequence.
    reference : int
        Reference frame index in the sequence.
    contrast_frames : sequence of int
        Indices of the contrasted frames (they include the reference).
    mask : ndarray, shape (H, W), bool
        Vessel mask of the reference frame.
    config : MRCConfig, optional
    fov_mask : ndarray, shape (H, W), bool, optional
    cardiac_phase : ndarray, shape (T,), float, optional
        Cardiac phase of every frame in [0, 1) (:attr:`mrc.cardiac.CardiacPhase.phase`; NaN
        where unknown). Given to the methods that use it (``uses_cardiac_phase``: the gated
        method), ignored by the others.

    Returns
    -------
    Method
    """
    cls = get_method(method)
    check_stack(frames, "frames")
    reference, cf = validate_run_spec(frames.shape[0], reference, contrast_frames)
    window = IntensityWindow.from_frames(frames)
    stack = frames[list(cf)]
    # Every method's learning keeps BLAS on one thread (mrc.engine._blas: an idle OpenBLAS
    # worker would spin into the live frames).
    extra = {}
    if getattr(cls, "uses_cardiac_phase", False):
        extra["frame_phase"] = None if cardiac_phase is None else _phase_of(cardiac_phase, frames)[
            list(cf)
        ]
    with single_threaded_blas():
        return cls.fit(
            stack, cf.index(reference), mask, config, fov_mask=fov_mask, window=window, **extra
        )


def _phase_of(cardiac_phase: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """``cardiac_phase`` checked against the sequence: (T,) float64."""
    t = frames.shape[0]
    phase = np.asarray(cardiac_phase, np.float64)
    if phase.shape != (t,):
        raise InputError(
            f"cardiac_phase: expected one phase per frame, shape ({t},), got {phase.shape}",
            param="cardiac_phase",
        )
    return phase


@dataclass(frozen=True)
class RunResult:
    """Everything a run of one method over one sequence produced.

    Attributes
    ----------
    masks : ndarray, shape (T, H, W), bool
        Predicted roadmap of every frame (training frames included).
    lost : ndarray, shape (T,), bool
    ms_per_frame : ndarray, shape (T,), float64
        Wall time of each prediction.
    vascular_flows : ndarray, shape (T, N_v, 2), float32
        Predicted flows (NaN where not predicted); N_v = 0 for dense baselines.
    vascular_corners : ndarray, shape (N_v, 2), float32
        Reference positions of the vascular corners.
    reference, contrast_frames : int, tuple of int
    learning_time_s : float
    method : str
    config : dict
    low_confidence : ndarray, shape (T,), bool
        Low-confidence frames: a fallback tier's roadmap (``Prediction.low_confidence``)
        unless the method's calibration gives such a frame an expected error of its own
        (``ConfidencePolicy.flag_fallback``), an expected error over the threshold, a
        signal beyond the calibrated range, or held from a flagged frame; all False when
        omitted (older run files, methods without a fallback).
    fallback : ndarray, shape (T,), str
        Fallback tier of each frame, one of :data:`FRAME_TIERS`: ``""`` the method's own
        prediction (or a lost frame); MRC's ``"floor"``, ``"affine"`` and ``"global"``
        (:data:`mrc.engine.model.FALLBACK_TIERS`); the gated method's ``"shift"``,
        ``"phase"`` and ``"image"`` (:data:`mrc.engine.gated.GATED_TIERS`); all ``""``
        when omitted.
    model_fallback : str
        ``""`` when the method learnt the paper's model; ``"floor"`` or ``"affine"`` when
        learning fell back (then every frame is low-confidence).
    model_note : str
        Why the model fell back ("" otherwise).
    expected_error_px : ndarray, shape (T,), float64
        Expected MD of each frame's roadmap, pixels (:mod:`mrc.confidence`); NaN where
        undefined (lost frames, a method without a calibration, older run files).
    confidence_reason : ndarray, shape (T,), str
        Why a frame is low-confidence: the fallback tier, or the expected error with the
        signal that tripped, or the earlier frame whose alarm still holds (sticky); "" on
        confident frames.
    error_probability : ndarray, shape (T,), float64
        ``P(error > X)`` of each frame, X the policy's threshold (:mod:`mrc.alarm`); NaN
        where undefined (no conformal scale, the expected error off, older run files).
    alarm_causes : ndarray, shape (T,), str
        The causes of :data:`mrc.alarm.CAUSES` whose signals are abnormal in each frame,
        comma-separated, main cause first ("" when none or not assessed).
    confidence_probability : float
        p, the probability the alarm asks for (``ConfidencePolicy.probability``); NaN when
        the expected error is off or unknown.
    confidence_hold_frames : int
        How many frames a flag holds (``ConfidencePolicy.hold_frames``); 0 when off or
        unknown.
    """

    masks: np.ndarray
    lost: np.ndarray
    ms_per_frame: np.ndarray
    vascular_flows: np.ndarray
    vascular_corners: np.ndarray
    reference: int
    contrast_frames: tuple[int, ...]
    learning_time_s: float
    method: str
    config: dict[str, Any]
    low_confidence: np.ndarray | None = None
    fallback: np.ndarray | None = None
    model_fallback: str = ""
    model_note: str = ""
    expected_error_px: np.ndarray | None = None
    confidence_reason: np.ndarray | None = None
    error_probability: np.ndarray | None = None
    alarm_causes: np.ndarray | None = None
    confidence_probability: float = float("nan")
    confidence_hold_frames: int = 0

    def __post_init__(self) -> None:
        t = len(self.lost)
        prob = np.full(t, np.nan) if self.error_probability is None else self.error_probability
        causes = np.full(t, "") if self.alarm_causes is None else self.alarm_causes
        prob, causes = np.asarray(prob, np.float64), np.asarray(causes, dtype=str)
        if prob.shape != (t,) or causes.shape != (t,):
            raise InputError(
                f"RunResult: error_probability and alarm_causes must have shape ({t},), got "
                f"{prob.shape} and {causes.shape}"
            )
        object.__setattr__(self, "error_probability", prob)
        object.__setattr__(self, "alarm_causes", causes)
        low = np.zeros(t, bool) if self.low_confidence is None else self.low_confidence
        tiers = np.full(t, "", _TIER_DTYPE) if self.fallback is None else self.fallback
        err = np.full(t, np.nan) if self.expected_error_px is None else self.expected_error_px
        why = np.full(t, "") if self.confidence_reason is None else self.confidence_reason
        low, tiers = np.asarray(low, bool), np.asarray(tiers, _TIER_DTYPE)
        err, why = np.asarray(err, np.float64), np.asarray(why, dtype=str)
        if any(a.shape != (t,) for a in (low, tiers, err, why)):
            raise InputError(
                f"RunResult: low_confidence, fallback, expected_error_px and "
                f"confidence_reason must have shape ({t},), got {low.shape}, {tiers.shape}, "
                f"{err.shape} and {why.shape}"
            )
        if not np.isin(tiers, FRAME_TIERS).all():
            raise InputError(
                f"RunResult: fallback tiers must be one of {FRAME_TIERS}, got "
                f"{sorted(set(tiers.tolist()) - set(FRAME_TIERS))}"
            )
        object.__setattr__(self, "low_confidence", low)
        object.__setattr__(self, "fallback", tiers)
        object.__setattr__(self, "expected_error_px", err)
        object.__setattr__(self, "confidence_reason", why)

    def refresh_advice(self, run_length: int = ConfidencePolicy.refresh_after_frames) -> str:
        """A call for a new contrast injection after ``run_length`` low-confidence live
        frames in a row, with why and since when ("" when none; :meth:`reinjection`)."""
        found = self.reinjection(run_length)
        return "" if found is None else found.message()

    def reinjection(
        self, run_length: int = ConfidencePolicy.refresh_after_frames
    ) -> ReinjectionAdvice | None:
        """The first :class:`~mrc.alarm.ReinjectionAdvice` of the run (None when none): the
        ``run_length``-th low-confidence live frame in a row, the cause its frames'
        signals point to (:attr:`alarm_causes`) and the frame that cause began."""
        live = np.isin(np.arange(len(self.lost)), self.live_frames)
        causes = [tuple(c for c in str(v).split(",") if c) for v in self.alarm_causes]
        return reinjection_advice(self.low_confidence, live, causes, run_length)

    @property
    def n_low_confidence(self) -> int:
        """Number of low-confidence frames (all frames, contrasted ones included)."""
        return int(np.count_nonzero(self.low_confidence))

    @property
    def live_frames(self) -> np.ndarray:
        """Indices of the frames that are not contrasted."""
        live = np.ones(self.masks.shape[0], bool)
        live[list(self.contrast_frames)] = False
        return np.flatnonzero(live)




@dataclass(frozen=True)
class FrameVerdict:
    """The confidence of one frame's roadmap, as the run loop judged it.

    Attributes
    ----------
    expected_error_px : float
        The error the frame passes with probability p (the calibration's fitted error times
        the ``1 - p`` quantile of its conformal scale, :mod:`mrc.alarm`; the fitted error
        itself for a calibration without one). NaN where undefined.
    low : bool
        The expected error passed the policy's threshold X (``P(error > X) >= p``), or
        (``flag_beyond_range``) a signal passed the calibration's range
        (:attr:`FrameConfidence.beyond`), or (sticky) an earlier frame's alarm holds.
    reason : str
        Why it is low ("" otherwise), for people: the error in mm (px without spacing)
        and the signal with the largest share of it.
    signal : str
        That signal's key in :data:`mrc.confidence.SIGNALS` ("" when not low).
    probability : float
        ``P(error > X)`` (NaN without a conformal scale).
    causes : tuple of str
        :func:`mrc.alarm.abnormal_causes` of the frame's signals.
    held_from : int
        The frame whose alarm this frame's holds (sticky), -1 when the frame is judged on
        its own.
    fallback_judged : bool
        A fallback tier's frame judged on an expected error of its own
        (:attr:`mrc.confidence.ConfidenceAssessor.judges_fallback`, unless
        ``ConfidencePolicy.flag_fallback``): the tier alone does not flag it.
    """

    expected_error_px: float
    low: bool
    reason: str = ""
    signal: str = ""
    probability: float = float("nan")
    causes: tuple[str, ...] = ()
    held_from: int = -1
    fallback_judged: bool = False


def flagged_by_tier(pred: Prediction, verdict: FrameVerdict | None) -> bool:
    """Whether ``pred`` is low-confidence by its fallback tier alone: a tier's frame is,
    unless the run loop judged it on an expected error of its own
    (``verdict.fallback_judged``)."""
    judged = verdict is not None and verdict.fallback_judged
    return bool(getattr(pred, "low_confidence", False)) and not judged


def judge(
    assessor: ConfidenceAssessor,
    pred: Prediction,
    policy: ConfidencePolicy,
    pixel_spacing_mm: float | None,
    frame: np.ndarray | None = None,
) -> FrameVerdict:
    """Expected error of ``pred`` (live ``frame``: read by the static roadmap's estimate),
    ``P(error > X)`` and whether the frame is flagged on its own (not sticky: the run loop
    holds the alarm, :class:`mrc.alarm.StickyAlarm`).

    A gated frame drawn by its MRC's own prediction is judged as MRC's roadmap: MRC's
    calibration, signals and conformal scale
    (:meth:`mrc.confidence.ConfidenceAssessor.assessor_of`)."""
    assessor = assessor.assessor_of(pred)
    conf = assessor.assess(pred, frame)
    raw = conf.expected_error_px
    if pixel_spacing_mm is None:
        threshold, unit, scale_mm = policy.threshold_px, "px", 1.0
    else:
        threshold, unit, scale_mm = policy.threshold_mm / pixel_spacing_mm, "mm", pixel_spacing_mm
    cal = assessor.calibration
    scale = None if cal is None else cal.conformal
    if cal is not None and pred.fallback and cal.conformal_fallback is not None:
        scale = cal.conformal_fallback  # a fallback tier's roadmap: its own scale
    if scale is None or not np.isfinite(raw):
        err, prob = raw, float("nan")
    else:
        err = float(scale.bound(raw, 1.0 - policy.probability))
        prob = float(scale.probability_above(raw, threshold))
    causes = abnormal_causes(conf.signals, conf.beyond) if np.isfinite(raw) else ()
    value = err * scale_mm
    low = bool(np.isfinite(err) and err > threshold)
    beyond = policy.flag_beyond_range and bool(conf.beyond)
    own = bool(pred.fallback) and assessor.judges_fallback and not policy.flag_fallback
    own = own and bool(np.isfinite(err))  # an undefined error leaves it to the tier
    if not (low or beyond):
        return FrameVerdict(err, False, probability=prob, causes=causes, fallback_judged=own)
    limit = policy.threshold_px if pixel_spacing_mm is None else policy.threshold_mm
    if not low:  # the signals left the range the calibration was fitted on
        labels = "; ".join(SIGNAL_LABELS.get(s, s) for s in conf.beyond)
        reason = f"expected error {value:.2f} {unit} uncalibrated, beyond the phantoms: {labels}"
        return FrameVerdict(err, True, reason, conf.beyond[0], prob, causes, -1, own)
    chance = "" if not np.isfinite(prob) else f" (P(error > {limit:g} {unit}) = {prob:.0%})"
    reason = (
        f"expected error {value:.2f} {unit} > {limit:g} {unit}{chance}: "
        f"{SIGNAL_LABELS.get(conf.reason, conf.reason)}"
    )
    return FrameVerdict(err, True, reason, conf.reason, prob, causes, -1, own)


class _Kept:
    """Per-frame results of one method (roadmaps bit-packed: 1/8 of a bool stack)."""

    def __init__(self, n_frames: int, shape: tuple[int, int], n_corners: int) -> None:
        self.shape = shape
        self.packed: list[np.ndarray | None] = [None] * n_frames
        self.lost = np.zeros(n_frames, bool)
        self.low_confidence = np.zeros(n_frames, bool)
        self.fallback = [""] * n_frames
        self.ms = np.zeros(n_frames)
        self.flows = np.full((n_frames, n_corners, 2), np.nan, np.float32)
        self.expected_px = np.full(n_frames, np.nan)
        self.probability = np.full(n_frames, np.nan)
        self.causes = [""] * n_frames
        self.reason = [""] * n_frames

    def add(self, i: int, pred: Prediction, conf: FrameVerdict | None = None) -> None:
        self.packed[i] = np.packbits(pred.mask)
        self.lost[i] = pred.lost
        judged = conf is not None and conf.fallback_judged  # not flagged by the tier alone
        self.low_confidence[i] = pred.low_confidence and not judged
        self.fallback[i] = pred.fallback
        self.reason[i] = "" if judged else pred.confidence_reason
        self.ms[i] = pred.timings.total_ms
        if self.flows.shape[1]:
            self.flows[i] = pred.vascular_flow
        if conf is not None:
            self.expected_px[i] = conf.expected_error_px
            self.probability[i] = conf.probability
            self.causes[i] = ",".join(conf.causes)
            if conf.low:
                self.low_confidence[i] = True
                self.reason[i] = "; ".join(r for r in (pred.confidence_reason, conf.reason) if r)

    def masks(self) -> np.ndarray:
        h, w = self.shape
        out = np.zeros((len(self.packed), h, w), bool)
        for i, p in enumerate(self.packed):
            if p is not None:
                out[i] = np.unpackbits(p, count=h * w).reshape(h, w).view(bool)
        return out


class RunLoop:
    """Fit methods on a sequence's contrasted frames and predict all its frames.

    Parameters
    ----------
    frames : ndarray, shape (T, H, W)
        The whole sequence.
    reference : int
        Reference frame index; one of ``contrast_frames``.
    contrast_frames : sequence of int
        The contrasted (training) frames.
    mask : ndarray, shape (H, W), bool
        Vessel mask of the reference frame.
    methods : sequence of str
        Keys of :data:`mrc.methods.METHODS`, fitted and predicted in this order.
    config : MRCConfig, optional
        The paper's by default.
    fov_mask : ndarray, shape (H, W), bool, optional
    pixel_spacing_mm : float, optional
        Detector pixel spacing; the confidence threshold is in mm with it, in px without.
    confidence : ConfidencePolicy or None, optional
        How low-confidence frames are found (:mod:`mrc.confidence`; defaults); None skips
        the expected error (NaN) and flags only fallback frames.
    cardiac_phase : ndarray, shape (T,), float, optional
        Cardiac phase of every frame in [0, 1) (:mod:`mrc.cardiac`), given to the methods
        that use it (the gated method); None or NaN where unknown.
    fitted : mapping of str to fitted method, optional
        Methods already fitted (:func:`fit_method`) on exactly these frames,
        reference, contrasted frames, mask, configuration, field of view and cardiac
        phase, for example while the user was still checking the mask: :meth:`fit` yields
        them without fitting them again. Their live tracking is reset before the first
        frame predicted. The caller vouches for the inputs; a name not in ``methods`` is
        refused.

    Examples
    --------
    >>> from mrc.phantom import make_phantom
    >>> ph = make_phantom(seed=0, n_frames=20, n_contrast=10)
    >>> loop = RunLoop(ph.frames, reference=ph.reference, contrast_frames=ph.contrast_frames,
    ...                mask=ph.reference_mask, methods=["mrc", "static"])
    >>> [name for name, _ in loop.fit()]
    ['mrc', 'static']
    >>> n = sum(1 for _ in loop.predict())
    >>> loop.result("mrc").masks.shape, n
    ((20, 512, 512), 20)
    """

    def __init__(
        self,
        frames: np.ndarray,
        *,
        reference: int,
        contrast_frames: Sequence[int],
        mask: np.ndarray,
        methods: Sequence[str] = ("mrc",),
        config: MRCConfig | None = None,
        fov_mask: np.ndarray | None = None,
        pixel_spacing_mm: float | None = None,
        confidence: ConfidencePolicy | None = ConfidencePolicy(),  # noqa: B008 (frozen)
        cardiac_phase: np.ndarray | None = None,
        fitted: Mapping[str, Method] | None = None,
    ) -> None:
        self.cardiac_phase = None if cardiac_phase is None else _phase_of(cardiac_phase, frames)
        self.pixel_spacing_mm = check_pixel_spacing(pixel_spacing_mm)
        self.confidence = confidence
        self._assessors: dict[str, ConfidenceAssessor] = {}
        self._verdicts: dict[str, FrameVerdict] = {}
        self._alarms: dict[str, StickyAlarm] = {}
        self.frames = frames
        self.reference, self.contrast_frames = validate_run_spec(
            frames.shape[0], reference, contrast_frames
        )
        self.mask = mask
        self.methods = list(dict.fromkeys(methods))
        self.config = config or MRCConfig.default()
        self.fov_mask = fov_mask
        self.fitted: dict[str, Method] = {}
        self._prefitted: dict[str, Method] = dict(fitted or {})
        extra = sorted(set(self._prefitted) - set(self.methods))
        if extra:
            raise InputError(
                f"fitted: methods {extra} are not among the methods run {self.methods}",
                param="fitted",
            )
        self._kept: dict[str, _Kept] = {}
        live = np.ones(frames.shape[0], bool)
        live[list(self.contrast_frames)] = False
        self.live = live

    @property
    def live_frames(self) -> np.ndarray:
        """Indices of the frames outside the contrast phase."""
        return np.flatnonzero(self.live)

    def fit(self) -> Iterator[tuple[str, Method]]:
        """Fit each method in turn; yields ``(name, fitted method)`` as each is ready."""
        t, h, w = self.frames.shape
        for name in self.methods:
            comp = self._prefitted.get(name) or fit_method(
                name,
                self.frames,
                reference=self.reference,
                contrast_frames=self.contrast_frames,
                mask=self.mask,
                config=self.config,
                fov_mask=self.fov_mask,
                cardiac_phase=self.cardiac_phase,
            )
            self.fitted[name] = comp
            self._kept[name] = _Kept(t, (h, w), len(comp.vascular_corners))
            if self.confidence is not None:
                self._assessors[name] = ConfidenceAssessor(
                    comp, name, self.confidence.calibrations(),
                    reference_frame=self.frames[self.reference],
                )
            yield name, comp

    def predict(
        self, frames: Sequence[int] | None = None
    ) -> Iterator[tuple[int, dict[str, Prediction]]]:
        """Predict frames with every fitted method; yields ``(index, {name: pred})``.

        Parameters
        ----------
        frames : sequence of int, optional
            Frame indices to predict, in this order (default: all, in order). A frame not
            predicted keeps an empty roadmap and a NaN expected error in :meth:`result`.

        The confidence of each prediction is in :meth:`verdict` while its frame is current.
        A method with warm-started live tracking (``lk_live_warm_start``) starts each call
        and each frame that does not follow the previous one cold
        (``reset_live_tracking``), so no frame starts from an unrelated frame's tracks.
        """
        if not self.fitted:
            raise RuntimeError("RunLoop.predict: call fit() first")
        t = self.frames.shape[0]
        order = range(t) if frames is None else [int(i) for i in frames]
        bad = [i for i in order if not 0 <= i < t]
        if bad:
            raise InputError(f"frames: indices {bad[:5]} fall outside 0..{t - 1}", param="frames")
        previous = None
        for i in order:
            preds = {}
            self._verdicts = {}
            jump = previous is None or i != previous + 1
            previous = i
            for name, comp in self.fitted.items():
                if jump and hasattr(comp, "reset_live_tracking"):
                    comp.reset_live_tracking()
                if self.cardiac_phase is not None and getattr(comp, "uses_cardiac_phase", False):
                    pred = comp.predict(self.frames[i], phase=float(self.cardiac_phase[i]))
                else:
                    pred = comp.predict(self.frames[i])
                verdict = None
                if name in self._assessors:
                    verdict = judge(
                        self._assessors[name], pred, self.confidence, self.pixel_spacing_mm,
                        self.frames[i],
                    )
                    verdict = self._hold(name, i, verdict, pred, jump)
                    self._verdicts[name] = verdict
                self._kept[name].add(i, pred, verdict)
                preds[name] = pred
            yield i, preds

    def _hold(
        self, name: str, i: int, verdict: FrameVerdict, pred: Prediction, jump: bool
    ) -> FrameVerdict:
        """The sticky alarm (:class:`mrc.alarm.StickyAlarm`): a frame after a flagged one
        (its own verdict, or a fallback tier) stays flagged for ``hold_frames`` frames,
        unless its expected error falls to ``release_fraction`` of the threshold."""
        policy = self.confidence
        if name not in self._alarms:
            limit_px = (policy.threshold_px if self.pixel_spacing_mm is None
                        else policy.threshold_mm / self.pixel_spacing_mm)
            self._alarms[name] = StickyAlarm(policy.hold_frames, policy.release_fraction * limit_px)
        alarm = self._alarms[name]
        if jump:
            alarm.reset()
        tier_low = flagged_by_tier(pred, verdict)
        low, held = alarm.update(i, verdict.low or tier_low, verdict.expected_error_px)
        if not low or held is None:
            return verdict
        ago = i - held
        reason = (
            f"held: low-confidence at frame {held}, {ago} frame{'s' if ago > 1 else ''} ago "
            f"(the alarm holds {self.confidence.hold_frames} frames)"
        )
        return dataclasses.replace(verdict, low=True, reason=reason, signal="", held_from=held)

    def verdict(self, name: str) -> FrameVerdict | None:
        """The confidence of method ``name`` on the frame :meth:`predict` just yielded."""
        return self._verdicts.get(name)

    def result(self, name: str) -> RunResult:
        """The :class:`RunResult` of one method (after :meth:`predict`)."""
        comp, kept = self.fitted[name], self._kept[name]
        return RunResult(
            masks=kept.masks(),
            lost=kept.lost.copy(),
            ms_per_frame=kept.ms.copy(),
            vascular_flows=kept.flows,
            vascular_corners=np.asarray(comp.vascular_corners, np.float32),
            reference=int(self.reference),
            contrast_frames=tuple(int(i) for i in self.contrast_frames),
            learning_time_s=float(comp.learning_time_s),
            method=name,
            config=self.config.to_dict(),
            low_confidence=kept.low_confidence.copy(),
            fallback=np.array(kept.fallback, _TIER_DTYPE),
            model_fallback=comp.model_fallback,
            model_note=comp.model_note,
            expected_error_px=kept.expected_px.copy(),
            confidence_reason=np.array(kept.reason, dtype=str),
            error_probability=kept.probability.copy(),
            alarm_causes=np.array(kept.causes, dtype=str),
            confidence_probability=(
                float("nan") if self.confidence is None else float(self.confidence.probability)
            ),
            confidence_hold_frames=0 if self.confidence is None else self.confidence.hold_frames,
        )


def confidence_policy(
    confidence: bool | ConfidencePolicy | None = True,
    *,
    threshold_mm: float | None = None,
    has_spacing: bool = True,
    probability: float | None = None,
    hold_frames: int | None = None,
) -> ConfidencePolicy | None:
    """The :class:`~mrc.confidence.ConfidencePolicy` a run uses, from plain values.

    Parameters
    ----------
    confidence : bool, ConfidencePolicy or None
        True (default): the default policy (1 mm, or 3 px without pixel spacing); a
        policy: that one; False or None: no expected error (only fallback frames are
        low-confidence).
    threshold_mm : float, optional
        Replaces the policy's ``threshold_mm`` (> 0). Refused when ``confidence`` is off,
        and when ``has_spacing`` is False.
    has_spacing : bool
        Whether the run has a pixel spacing. Without one the expected error is in pixels
        and a mm threshold would mean nothing: ``threshold_mm`` is then refused (give the
        spacing, or a policy with ``threshold_px``).
    probability, hold_frames : optional
        Replace the policy's ``probability`` (p of "the error is above X with probability
        p") and ``hold_frames`` (the sticky alarm), checked by
        :class:`~mrc.confidence.ConfidencePolicy`. Refused when ``confidence`` is off.

    Examples
    --------
    >>> confidence_policy(threshold_mm=0.5).threshold_mm
    0.5
    >>> confidence_policy(probability=0.1, hold_frames=4).probability
    0.1
    >>> confidence_policy(False) is None
    True
    """
    given = {k: v for k, v in (("probability", probability), ("hold_frames", hold_frames))
             if v is not None}
    if confidence is None or confidence is False:
        if threshold_mm is not None:
            raise InputError(
                f"confidence_threshold_mm: given ({threshold_mm!r}) but the expected error is "
                "turned off (confidence=False); drop one of the two",
                param="confidence_threshold_mm",
            )
        if given:
            name = next(iter(given))
            raise InputError(
                f"{name}: given ({given[name]!r}) but the expected error is turned off "
                "(confidence=False); drop one of the two",
                param=name,
            )
        return None
    if confidence is True:
        policy = ConfidencePolicy()
    elif isinstance(confidence, ConfidencePolicy):
        policy = confidence
    else:
        raise InputError(
            f"confidence: expected True, False or a ConfidencePolicy, got {confidence!r}",
            param="confidence",
        )
    if given:
        policy = dataclasses.replace(policy, **given)
    if threshold_mm is None:
        return policy
    if isinstance(threshold_mm, bool) or not isinstance(threshold_mm, (int, float)) or not (
        np.isfinite(threshold_mm) and threshold_mm > 0
    ):
        raise InputError(
            f"confidence_threshold_mm: expected a positive number of mm, got {threshold_mm!r}",
            param="confidence_threshold_mm",
        )
    if not has_spacing:
        raise InputError(
            f"confidence_threshold_mm: {threshold_mm!r} mm given but the sequence has no pixel "
            "spacing, so the expected error is in pixels (threshold "
            f"{policy.threshold_px:g} px); give the pixel spacing (pixel_mm) or leave the "
            "threshold out",
            param="confidence_threshold_mm",
        )
    return dataclasses.replace(policy, threshold_mm=float(threshold_mm))


def run_sequence(
    frames: np.ndarray,
    *,
    reference: int,
    contrast_frames: Sequence[int],
    mask: np.ndarray,
    method: str = "mrc",
    config: MRCConfig | None = None,
    fov_mask: np.ndarray | None = None,
    on_frame: Callable[[int, Prediction], None] | None = None,
    pixel_spacing_mm: float | None = None,
    confidence: bool | ConfidencePolicy | None = True,
    confidence_threshold_mm: float | None = None,
    cardiac_phase: np.ndarray | None = None,
    confidence_probability: float | None = None,
) -> RunResult:
    """Fit ``method`` and predict every frame of the sequence.

    Every frame gets an expected error and a low-confidence flag (:mod:`mrc.confidence`,
    docs/CONFIDENCE.md) unless ``confidence`` is False.

    Parameters
    ----------
    frames : ndarray, shape (T, H, W)
    reference, contrast_frames, mask, method, config, fov_mask
        See :func:`fit_method`.
    on_frame : callable, optional
        Called with ``(index, prediction)`` after each frame (progress, logging).
    pixel_spacing_mm : float, optional
        The sequence's pixel spacing (``Sequence.pixel_spacing_mm``): the confidence
        threshold is then in mm; without it in px (``ConfidencePolicy.threshold_px``).
    confidence : bool or ConfidencePolicy
        See :func:`confidence_policy`.
    confidence_threshold_mm : float, optional
        A frame is low-confidence when its expected error passes this (default 1 mm).
        Needs ``pixel_spacing_mm`` (see :func:`confidence_policy`).
    cardiac_phase : ndarray, shape (T,), float, optional
        The cardiac phase of every frame (:mod:`mrc.cardiac`), for the gated method.
    confidence_probability : float, optional
        p: a frame is low-confidence when its error passes the threshold with probability
        p or more (default 0.2, :attr:`~mrc.confidence.ConfidencePolicy.probability`).

    Returns
    -------
    RunResult
        ``expected_error_px`` NaN everywhere and ``low_confidence`` only on fallback
        frames when ``confidence`` is False.
    """
    policy = confidence_policy(
        confidence, threshold_mm=confidence_threshold_mm, has_spacing=pixel_spacing_mm is not None,
        probability=confidence_probability,
    )
    loop = RunLoop(
        frames,
        reference=reference,
        contrast_frames=contrast_frames,
        mask=mask,
        methods=[method],
        config=config,
        fov_mask=fov_mask,
        pixel_spacing_mm=pixel_spacing_mm,
        confidence=policy,
        cardiac_phase=cardiac_phase,
    )
    for _ in loop.fit():
        pass
    for i, preds in loop.predict():
        if on_frame is not None:
            on_frame(i, preds[method])
    return loop.result(method)
