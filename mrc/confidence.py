"""How far off is this roadmap? A per-frame expected error and a low-confidence alarm.

Not in the paper. No published dynamic-roadmap method reports its own error; a roadmap
that is 2 mm off and drawn as confidently as a good one misleads the clinician. This
module turns what a fitted method sees at prediction time into an *expected error* of the
frame's roadmap, in pixels (mm once the pixel spacing is known), and flags frames whose
expected error passes a threshold, with the signal that tripped.

Signals (all computed from the :class:`~mrc.engine.compensator.Prediction` of a frame and
what the method learnt; none needs the truth):

``spread_px``
    Weighted standard deviation of the per-pair predictions of each vascular corner,
    over the pairs that survived GOF and tracking, with the weights the prediction used
    (``Prediction.pair_spread_px``, computed where the engine combines the pairs); median
    over the vascular corners that have one.
    Pairs that agree give a tight prediction; pairs that disagree signal a motion the
    model does not explain.
``extrapolation_px``
    How far the live flows of the modelled non-vascular corners lie outside the box of
    flows seen on the contrasted frames (per corner and axis); mean over the corners. A
    breath deeper than every contrasted one, or a shift of the whole patient, drives it up.
``untracked_share``
    Share of the modelled non-vascular corners whose live track failed.
``unpredicted_share``
    Share of the modelled vascular corners without a prediction.
``gof_rejection_rate``
    Share of the pairs dropped by the Gaussian outlier filter.
``field_residual_px``
    RMS residual of a quadratic displacement field fitted to the predicted vascular flows
    (breathing moves the liver smoothly; a ragged predicted field is suspect).
``fallback``
    1 when the frame came through a fallback tier (floor or affine), else 0.
``outlier_track_share``
    Share of the modelled non-vascular corners tracked in the live frame whose flow lies
    more than 2 px from the median flow of their 8 nearest modelled neighbours: a track
    that LK reports as good but that left the tissue around it (the paper's preset has no
    forward-backward check to drop it). Not used by the paper's algorithm; read only.
``tissue_gap_px``
    How far each predicted vascular flow departs from the live flow of the tissue around
    it (the median flow of its 8 nearest modelled non-vascular corners that are tracked),
    beyond the range of that departure on the contrasted frames; mean over the predicted
    vascular corners. A whole-patient shift moves vessels and tissue alike while a linear
    model scales it by the breathing slope; a bad track pulls a prediction but not the
    neighbourhood's median. Read only (MRC and dense).
``still_motion_px``
    Median norm of the live flows of the tracked non-vascular corners that stayed still on
    the contrasted frames (training flow range under 1 px on both axes: spine, table,
    ruler): breathing does not move them, a shift of the whole patient does. MRC, dense
    and gated; read by the re-injection advice (:mod:`mrc.alarm`).
``fallback_residual_px``
    A frame whose roadmap came through a fallback tier (one motion of the whole roadmap,
    an affine, a library roadmap drawn unmoved): how far its vascular flows lie from those
    of the contrasted frame nearest in motion, median over the vascular corners. The live
    motion is the phase-correlation shift reference -> frame around the vessel mask
    (:func:`global_shift`), or, where that correlation has no peak (a response under
    0.15), the roadmap's own median flow. A translation leaves the non-rigid part of the
    breathing motion, which grows with the breath; a library roadmap drawn unmoved leaves
    the motion between its frame and the live one. NaN on the method's own predictions.
``fallback_state_gap_px``
    The same frames: how far that live shift lies from the nearest contrasted frame's
    median vascular flow (a motion beyond every contrasted state, or a shift the
    tier did not apply).
``library_correction_px``
    The gated method: median norm of how far the chosen library roadmap was moved to the
    live frame (the breathing correction, ``Prediction.vascular_flow`` minus the library
    frame's flows); NaN when MRC's own prediction replaced the library's. A live frame far
    from every library state needs a large correction.
``motion_px``
    How far the roadmap has to follow the tissue from the reference: the median norm of
    the predicted vascular flows; for a method that predicts no points (the static
    roadmap), the shift between the reference and the live frame around the vessel mask
    by phase correlation (:func:`global_shift`), since a static roadmap's error is that
    motion.

Every method has a calibration of its own (the baselines a simpler one: the signals its
prediction carries). ``dense`` is MRC's model on DIS flows and has all of MRC's signals;
``gpr`` has the extrapolation of its non-vascular inputs beyond the training flows (where
the GP's predictive variance grows), the untracked and unpredicted shares (a corner whose
combined variance passes ``v_th`` is not predicted) and the motion; ``crd`` the
extrapolation of its predicted vessel motion beyond that of the contrasted frames'
respiratory states and the motion; ``wssd`` the motion; ``static`` the frame's shift.
The frames a fallback tier predicted (every track lost: the other signals are undefined)
have a calibration of their own where the method has one (``"<key>/fallback"``, the robust
preset and the gated method): on ``fallback_residual_px`` and ``fallback_state_gap_px``,
fitted on the calibration's phantoms with every live track taken away. A frame of the
gated method that its MRC drew (``Prediction.library_frame`` -1) is MRC's roadmap and is
assessed as MRC's, with the calibration of its MRC's configuration
(:meth:`ConfidenceAssessor.assessor_of`).

The expected error is a non-negative linear combination of the signals,
``e = c0 + sum_i c_i s_i`` (pixels), calibrated on phantom runs with ground truth
(``benchmarks/calibrate_confidence.py``, one calibration per MRC preset, held-out split by
sequence) as the **80th percentile** of the true MD given the signals (linear quantile
regression with ``c_i >= 0``): a bound the frame's error stays under four times in five,
rather than a mean that a safety alarm would cross too late. The coefficients and their
held-out scores ship in ``mrc/data/confidence.json`` and are described in
``docs/CONFIDENCE.md``. The reason given for a flagged frame is the signal with the
largest share ``c_i s_i`` of the error. That fitted error is then scaled by the conformal
scale of its calibration (:mod:`mrc.alarm`, measured on families of cases held out from
each other) into the expected error the run loop reports, and the probability that the
error passes the alarm's threshold (:func:`mrc.run.judge`).

Conventions: flows go reference -> frame, ``(x, y)`` pixels, as everywhere in the engine.
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from importlib import resources
from typing import Any

import cv2
import numpy as np

from mrc.alarm import ConformalScale, _is_prob
from mrc.engine.compensator import Compensator, Prediction
from mrc.errors import InputError

__all__ = [
    "CALIBRATION_ENV",
    "FALLBACK_SUFFIX",
    "SIGNALS",
    "SIGNAL_LABELS",
    "Calibration",
    "ConfidenceAssessor",
    "ConfidencePolicy",
    "FrameConfidence",
    "calibration_key",
    "global_shift",
    "load_calibration",
    "phase_shift",
    "refresh_advice",
]

SIGNALS: tuple[str, ...] = (
    "spread_px",
    "extrapolation_px",
    "untracked_share",
    "unpredicted_share",
    "gof_rejection_rate",
    "field_residual_px",
    "fallback",
    "motion_px",
    "outlier_track_share",
    "tissue_gap_px",
    "still_motion_px",
    "library_correction_px",
    "fallback_residual_px",
    "fallback_state_gap_px",
)

#: What to tell a user when a signal is the main contributor of a flagged frame.
SIGNAL_LABELS: dict[str, str] = {
    "spread_px": "the corner pairs disagree (spread of the pair predictions)",
    "extrapolation_px": "motion beyond the range seen on the contrasted frames",
    "untracked_share": "non-vascular tracks lost",
    "unpredicted_share": "vascular corners without a prediction",
    "gof_rejection_rate": "many pairs rejected as outliers (GOF)",
    "field_residual_px": "the predicted vessel motion is not smooth",
    "fallback": "the roadmap came through a fallback tier",
    "motion_px": "large motion from the reference frame",
    "outlier_track_share": "tracks that disagree with their neighbours",
    "tissue_gap_px": "the vessels are predicted to move unlike the tissue around them",
    "still_motion_px": "anatomy that was still on the contrasted frames moves (a bulk shift)",
    "library_correction_px": "the live frame is far from every library roadmap",
    "fallback_residual_px": "a fallback tier's roadmap far from the nearest contrasted frame's",
    "fallback_state_gap_px": "the live motion lies between or beyond the contrasted frames'",
}

#: The calibration of the frames a method's fallback tiers predicted is stored under its
#: key plus this suffix (``"mrc/robust/fallback"``, ``"gated/fallback"``).
FALLBACK_SUFFIX = "/fallback"


@dataclass(frozen=True)
class Calibration:
    """Coefficients of the expected error of one method, pixels.

    Attributes
    ----------
    method : str
        The calibration's key (:func:`calibration_key`: ``"mrc/paper"``, ``"mrc/robust"``).
    intercept_px : float
        ``c0``, the error floor of a frame with no warning signal.
    coefficients : dict of str to float
        ``c_i >= 0`` per signal of :data:`SIGNALS`; a signal that is missing is 0.
    heldout : dict
        Scores of the calibration on the held-out sequences (AUROC, Spearman, shares).
    source : str
        How the calibration was made (command, suites, date).
    signal_max : dict of str to float
        The largest value of each signal on the calibration's training frames: beyond it
        the linear fit extrapolates from nothing it has seen (:attr:`FrameConfidence.beyond`).
        Empty for a calibration written before it existed.
    conformal : ConformalScale or None
        The ratio true / fitted error on held-out families of cases
        (:class:`mrc.alarm.ConformalScale`, ``benchmarks/bench_alarm.py``): the scale of the
        expected error and the probability that the error passes the alarm's threshold.
        None for a calibration written before it existed (the fitted error is then the
        expected error, and no probability is given).
    conformal_fallback : ConformalScale or None
        The same ratio on the frames whose roadmap came through a fallback tier, used for
        those frames (their fitted error is the ``"<method>/fallback"`` calibration's, where
        there is one: :data:`FALLBACK_SUFFIX`); None where the families had too few of them
        (then :attr:`conformal`).
    """

    method: str
    intercept_px: float
    coefficients: dict[str, float]
    heldout: dict[str, Any] = field(default_factory=dict)
    source: str = ""
    signal_max: dict[str, float] = field(default_factory=dict)
    conformal: ConformalScale | None = None
    conformal_fallback: ConformalScale | None = None

    def __post_init__(self) -> None:
        unknown = set(self.coefficients) - set(SIGNALS)
        if unknown:
            raise InputError(
                f"Calibration.coefficients: unknown signal(s) {sorted(unknown)}; "
                f"expected names from {SIGNALS}"
            )
        bad = {k: v for k, v in self.coefficients.items() if not (np.isfinite(v) and v >= 0)}
        if bad or not (np.isfinite(self.intercept_px) and self.intercept_px >= 0):
            raise InputError(
                f"Calibration {self.method!r}: coefficients must be finite and >= 0, got "
                f"intercept {self.intercept_px!r}, {bad}"
            )

    def vector(self) -> np.ndarray:
        """Coefficients in the order of :data:`SIGNALS`, shape (S,)."""
        return np.array([self.coefficients.get(s, 0.0) for s in SIGNALS], np.float64)

    def to_dict(self) -> dict[str, Any]:
        """Plain dictionary (for ``confidence.json``)."""
        out = {
            "method": self.method,
            "intercept_px": float(self.intercept_px),
            "coefficients": {s: float(self.coefficients.get(s, 0.0)) for s in SIGNALS},
            "heldout": self.heldout,
            "source": self.source,
            "signal_max": {s: float(v) for s, v in self.signal_max.items()},
        }
        if self.conformal is not None:
            out["conformal"] = self.conformal.to_dict()
        if self.conformal_fallback is not None:
            out["conformal_fallback"] = self.conformal_fallback.to_dict()
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Calibration:
        """Inverse of :meth:`to_dict`."""
        try:
            return cls(
                method=str(data["method"]),
                intercept_px=float(data["intercept_px"]),
                coefficients={str(k): float(v) for k, v in data["coefficients"].items()},
                heldout=dict(data.get("heldout", {})),
                source=str(data.get("source", "")),
                signal_max={str(k): float(v) for k, v in data.get("signal_max", {}).items()},
                conformal=(
                    ConformalScale.from_dict(data["conformal"]) if data.get("conformal") else None
                ),
                conformal_fallback=(
                    ConformalScale.from_dict(data["conformal_fallback"])
                    if data.get("conformal_fallback")
                    else None
                ),
            )
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise InputError(
                f"confidence calibration: expected keys method, intercept_px, coefficients "
                f"({exc!r})"
            ) from None


def calibration_key(name: str, config: Any) -> str:
    """The calibration a fitted method uses: ``"mrc/robust"`` or ``"mrc/paper"``, else its name.

    MRC's signals mean different things with and without the forward-backward check (the
    paper's preset lets badly tracked points into the pair spread), so MRC has one
    calibration per preset; a custom configuration uses the robust one when it has a
    forward-backward check (``fb_max_error``), the paper's otherwise.

    >>> from mrc.config import MRCConfig
    >>> calibration_key("mrc", MRCConfig.paper()), calibration_key("mrc", MRCConfig.robust())
    ('mrc/paper', 'mrc/robust')
    """
    if name == "mrc":
        fb = getattr(config, "fb_max_error", None)
        return "mrc/robust" if fb is not None else "mrc/paper"
    return name


@dataclass(frozen=True)
class ConfidencePolicy:
    """When a frame's roadmap is low-confidence, and when to ask for a new injection.

    The alarm reads "the error is above X mm with probability p": X is ``threshold_mm``
    (``threshold_px`` without pixel spacing), p is ``probability`` (:mod:`mrc.alarm`).

    Attributes
    ----------
    threshold_mm : float
        X: a frame is low-confidence when its error passes this with probability
        ``probability`` or more (runs with a pixel spacing). Default 1 mm.
    threshold_px : float
        The same for runs without a pixel spacing (default 3 px, about 1 mm at 0.35 mm/px).
    probability : float
        p, in (0, 1): flag a frame when ``P(error > X) >= p``, read from the calibration's
        conformal scale (:class:`mrc.alarm.ConformalScale`). The expected error is then the
        bound the error passes with probability p (the ``1 - p`` quantile), so a frame is
        flagged exactly when its expected error passes X. Default 0.2 (one frame in five
        over X may go unflagged, docs/CONFIDENCE.md). A calibration without a conformal
        scale ignores it (its fitted error is the expected error).
    hold_frames : int
        Sticky alarm: a frame stays low-confidence while one of the ``hold_frames`` frames
        before it was (>= 0; 0 turns it off). Default 8 (1.07 s at 7.5 frames/s: a heartbeat
        at 56 bpm or faster), so that a roadmap that went wrong does not flicker back to
        confident for a frame.
    release_fraction : float
        In [0, 1]: a frame whose expected error is at most this fraction of X releases a
        held alarm early (default 0.5; 0: only ``hold_frames`` releases it). A roadmap that
        a deep breath takes off at inspiration only is then not flagged at expiration,
        where it is good again (docs/CONFIDENCE.md, the alarm's held-out families).
    refresh_after_frames : int
        This many low-confidence live frames in a row call for refreshing the roadmap (a
        new contrast injection), with the reason (:func:`mrc.alarm.reinjection_advice`).
        Default 5 (under a second at 7.5 frames/s).
    calibration_path : str or None
        A ``confidence.json`` of one's own (None: the one shipped with the package).
    flag_beyond_range : bool
        Also flag a frame whose signals pass their largest value on the calibration's
        training frames (:attr:`FrameConfidence.beyond`), whatever its expected error: the
        phantom calibration knows nothing there. Default True (not in the issue; on the
        real runs the signals sit beyond the phantoms' range while the roadmap is far off,
        docs/CONFIDENCE.md).
    flag_fallback : bool
        Flag every frame whose roadmap came through a fallback tier, whatever its expected
        error. Default False: such a frame is flagged when its own expected error passes X
        (the ``"<method>/fallback"`` calibration, :data:`FALLBACK_SUFFIX`); a method
        without one (the paper's preset) still has every fallback frame flagged.

    Examples
    --------
    >>> ConfidencePolicy(threshold_mm=1.5, probability=0.1).probability
    0.1
    >>> ConfidencePolicy(probability=1.0)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    mrc.errors.InputError: probability: expected a probability p in (0, 1) ... got 1.0
    """

    threshold_mm: float = 1.0
    threshold_px: float = 3.0
    refresh_after_frames: int = 5
    calibration_path: str | None = None
    flag_beyond_range: bool = True
    probability: float = 0.2
    hold_frames: int = 8
    release_fraction: float = 0.5
    flag_fallback: bool = False

    def __post_init__(self) -> None:
        for name in ("threshold_mm", "threshold_px"):
            value = getattr(self, name)
            if (
                isinstance(value, bool)
                or not isinstance(value, (int, float))
                or not (np.isfinite(value) and value > 0)
            ):
                raise InputError(f"{name}: expected a positive number, got {value!r}", param=name)
        if not _is_prob(self.probability):
            raise InputError(
                "probability: expected a probability p in (0, 1) (flag a frame when "
                f"P(error > X) >= p), got {self.probability!r}",
                param="probability",
            )
        r = self.release_fraction
        if isinstance(r, bool) or not isinstance(r, (int, float)) or not 0.0 <= r <= 1.0:
            raise InputError(
                f"release_fraction: expected a number in [0, 1] (a fraction of the threshold "
                f"X), got {r!r}",
                param="release_fraction",
            )
        for name in ("flag_beyond_range", "flag_fallback"):
            if not isinstance(getattr(self, name), bool):
                raise InputError(
                    f"{name}: expected True or False, got {getattr(self, name)!r}", param=name
                )
        for name, low in (("refresh_after_frames", 1), ("hold_frames", 0)):
            n = getattr(self, name)
            if isinstance(n, bool) or not isinstance(n, int) or n < low:
                raise InputError(f"{name}: expected an int >= {low}, got {n!r}", param=name)

    def calibrations(self) -> dict[str, Calibration]:
        """The calibrations this policy uses (read once per path)."""
        return _cached_calibration(self.calibration_path)


def _cached_calibration(path: str | None) -> dict[str, Calibration]:
    if path not in _CALIBRATIONS:
        _CALIBRATIONS[path] = load_calibration(path)
    return _CALIBRATIONS[path]


_CALIBRATIONS: dict[str | None, dict[str, Calibration]] = {}


#: Environment variable naming a ``confidence.json`` to use in place of the shipped one
#: wherever no path is given (``load_calibration()``, ``ConfidencePolicy()``, so also
#: ``mrc evaluate-real`` and ``mrc compensate``): a calibration fitted apart, tried
#: without installing it. Read when a calibration is first loaded in the process.
CALIBRATION_ENV = "MRC_CONFIDENCE_CALIBRATION"


def load_calibration(path: str | None = None) -> dict[str, Calibration]:
    """Calibrations by method name, from ``path`` or the one shipped with the package.

    Parameters
    ----------
    path : str, optional
        A ``confidence.json`` written by ``benchmarks/calibrate_confidence.py``. Default:
        the file named by the environment variable ``MRC_CONFIDENCE_CALIBRATION``
        (:data:`CALIBRATION_ENV`) where it is set and not empty, else the shipped one.

    Returns
    -------
    dict of str to Calibration

    Raises
    ------
    InputError
        The file cannot be read or is not a calibration (naming the file, and the
        environment variable when the path came from it).
    """
    if path is None and os.environ.get(CALIBRATION_ENV):
        try:
            return load_calibration(os.environ[CALIBRATION_ENV])
        except InputError as exc:
            raise InputError(f"{CALIBRATION_ENV}={exc}") from None
    if path is None:
        text = resources.files("mrc").joinpath("data/confidence.json").read_text("utf-8")
        where = "mrc/data/confidence.json"
    else:
        where = str(path)
        try:
            with open(path, encoding="utf-8") as fh:
                text = fh.read()
        except OSError as exc:
            raise InputError(f"{where}: cannot read the calibration ({exc.strerror})") from None
    try:
        data = json.loads(text)
        entries = data["calibrations"]
    except (ValueError, KeyError, TypeError):
        raise InputError(
            f"{where}: expected JSON with a 'calibrations' list (made by "
            "benchmarks/calibrate_confidence.py)"
        ) from None
    cals = [Calibration.from_dict(e) for e in entries]
    return {c.method: c for c in cals}


@dataclass(frozen=True)
class FrameConfidence:
    """The confidence of one frame's roadmap.

    Attributes
    ----------
    expected_error_px : float
        Expected MD of the roadmap, pixels; NaN when undefined (lost frame, a method
        without a calibration).
    signals : dict of str to float
        The value of each signal of :data:`SIGNALS` (NaN where the method has none).
    reason : str
        The signal with the largest share of the error (a key of :data:`SIGNALS`), ""
        when undefined.
    beyond : tuple of str
        The signals above their largest value on the calibration's training frames
        (:attr:`Calibration.signal_max`): the expected error is then an extrapolation of
        the fit, not a calibrated number (docs/CONFIDENCE.md, real runs).
    calibration : str
        The key of the calibration that assessed the frame (``"gated"``,
        ``"gated/fallback"``, ``"mrc/robust"`` for a gated frame MRC drew: see
        :meth:`ConfidenceAssessor.assessor_of`); "" when none did.
    """

    expected_error_px: float
    signals: dict[str, float]
    reason: str = ""
    beyond: tuple[str, ...] = ()
    calibration: str = ""

    def is_low(self, threshold_px: float) -> bool:
        """True when the expected error passes ``threshold_px``."""
        return bool(np.isfinite(self.expected_error_px) and self.expected_error_px > threshold_px)


#: Signals the re-injection advice reads (:data:`mrc.alarm.CAUSE_SIGNALS`) that cost next
#: to nothing; an assessment computes them whatever its calibration weighs.
ADVICE_SIGNALS: tuple[str, ...] = (
    "spread_px",
    "extrapolation_px",
    "untracked_share",
    "unpredicted_share",
    "still_motion_px",
    "library_correction_px",
)


class _ModelPairs:
    """What a fitted MRC model learnt that the signals compare a live frame with: which
    corners the pairs use, and the box of each non-vascular corner's training flows."""

    def __init__(self, comp: Compensator) -> None:
        model = comp.model
        self.used_nonvascular = np.unique(np.asarray(model.pair_nonvascular, np.int64))
        self.modelled_vascular = np.asarray(model.pairs_per_vascular) > 0
        tr = comp.training
        flows = np.asarray(tr.nonvascular_flows, np.float64)
        ok = np.asarray(tr.nonvascular_tracked, bool)
        masked = np.where(ok[..., None], flows, np.nan)
        with warnings.catch_warnings():  # all-NaN columns: corners never tracked
            warnings.simplefilter("ignore", RuntimeWarning)
            self.lo = np.nanmin(masked, axis=0)  # (Nn, 2)
            self.hi = np.nanmax(masked, axis=0)

    def extrapolation(self, pred: Prediction) -> float:
        idx = self.used_nonvascular
        d = np.asarray(pred.nonvascular_flow, np.float64)[idx]
        ok = np.asarray(pred.nonvascular_tracked, bool)[idx] & np.isfinite(d).all(1)
        lo, hi = self.lo[idx], self.hi[idx]
        ok &= np.isfinite(lo).all(1) & np.isfinite(hi).all(1)
        if not ok.any():
            return float("nan")
        out = np.maximum(np.maximum(lo[ok] - d[ok], d[ok] - hi[ok]), 0.0)
        return float(np.mean(np.hypot(out[:, 0], out[:, 1])))

    def untracked(self, pred: Prediction) -> float:
        tracked = np.asarray(pred.nonvascular_tracked, bool)
        if not self.used_nonvascular.size:
            return float("nan")
        return float(1.0 - tracked[self.used_nonvascular].mean())

    def unpredicted(self, pred: Prediction) -> float:
        if not self.modelled_vascular.any():
            return float("nan")
        valid = np.asarray(pred.vascular_valid, bool)
        return float(1.0 - valid[self.modelled_vascular].mean())


class _FlowBox:
    """The box of the training flows of some corners of a baseline, and how far a live
    prediction's flows of those corners lie outside it (as ``_ModelPairs.extrapolation``).

    Parameters
    ----------
    flows : ndarray, shape (k, N, 2)
        Training flows (NaN where not tracked).
    field : str
        ``"nonvascular"`` (compared with ``Prediction.nonvascular_flow`` where tracked) or
        ``"vascular"`` (``Prediction.vascular_flow`` where valid).
    index : ndarray of int, optional
        The corners compared (all by default).
    """

    def __init__(self, flows: np.ndarray, field: str, index: np.ndarray | None = None) -> None:
        flows = np.asarray(flows, np.float64)
        self.field = field
        self.index = np.arange(flows.shape[1]) if index is None else np.asarray(index, np.int64)
        with warnings.catch_warnings():  # all-NaN columns: corners never tracked
            warnings.simplefilter("ignore", RuntimeWarning)
            self.lo = np.nanmin(flows, axis=0)[self.index]
            self.hi = np.nanmax(flows, axis=0)[self.index]

    def extrapolation(self, pred: Prediction) -> float:
        if self.field == "nonvascular":
            d, ok = pred.nonvascular_flow, pred.nonvascular_tracked
        else:
            d, ok = pred.vascular_flow, pred.vascular_valid
        d = np.asarray(d, np.float64)[self.index]
        ok = np.asarray(ok, bool)[self.index] & np.isfinite(d).all(1)
        ok &= np.isfinite(self.lo).all(1) & np.isfinite(self.hi).all(1)
        if not ok.any():
            return float("nan")
        out = np.maximum(np.maximum(self.lo[ok] - d[ok], d[ok] - self.hi[ok]), 0.0)
        return float(np.mean(np.hypot(out[:, 0], out[:, 1])))


def _baseline_box(method: Any) -> _FlowBox | None:
    """The training box of a baseline that learns a motion: GPR's non-vascular inputs, or
    CRD's vessel motion at the contrasted frames' respiratory states; None otherwise."""
    model = getattr(method, "model", None)
    if hasattr(model, "x_train") and hasattr(model, "partners"):  # GPR
        flows = model.x_train * model.x_std[..., None] + model.x_mean[..., None]  # (Nn, 2, k)
        return _FlowBox(np.moveaxis(flows, -1, 0), "nonvascular", np.unique(model.partners))
    states = getattr(method, "states", None)
    if states is not None and hasattr(method, "affine_at"):  # CRD
        corners = np.asarray(method.vascular_corners, np.float64)
        finite = np.asarray(states, np.float64)
        finite = finite[np.isfinite(finite)]
        if not finite.size or not len(corners):
            return None
        flows = []
        for state in (finite.min(), finite.max()):  # the flow is linear in the state
            a = method.affine_at(float(state))
            flows.append(corners @ a[:, :2].T + a[:, 2] - corners)
        return _FlowBox(np.stack(flows), "vascular")
    return None


def global_shift(
    reference: np.ndarray,
    frame: np.ndarray,
    *,
    size: int = 128,
    region: np.ndarray | None = None,
    margin_px: int = 40,
) -> float:
    """Norm of the translation reference -> ``frame`` by phase correlation, pixels.

    Both images (cropped to the bounding box of ``region`` grown by ``margin_px``, when
    given) are reduced (area average) to at most ``size`` pixels on their long side and
    compared with a Hann window (:func:`cv2.phaseCorrelate`); the shift is scaled back to
    full-resolution pixels. Cost: about 0.5 ms at 512 x 512.

    Parameters
    ----------
    reference, frame : ndarray, shape (H, W)
        Any real dtype (a linear intensity window does not change the shift).
    size : int, keyword-only
        Long side after reduction.
    region : ndarray, shape (H, W), bool, optional, keyword-only
        Where the motion matters (the static roadmap: its vessel mask, so that the shift
        is the tissue's around the vessels, not the spine's). The whole image if None or
        empty.
    margin_px : int, keyword-only
        Growth of the region's bounding box, pixels.

    Returns
    -------
    float

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> img = cv2.GaussianBlur(rng.random((256, 256)).astype(np.float32), (0, 0), 3)
    >>> moved = np.roll(img, (8, -6), axis=(0, 1))
    >>> round(global_shift(img, moved), 0)
    10.0
    """
    (dx, dy), _ = phase_shift(reference, frame, size=size, region=region, margin_px=margin_px)
    return float(np.hypot(dx, dy))


def phase_shift(
    reference: np.ndarray,
    frame: np.ndarray,
    *,
    size: int = 128,
    region: np.ndarray | None = None,
    margin_px: int = 40,
) -> tuple[np.ndarray, float]:
    """The translation ``(dx, dy)`` reference -> ``frame`` of :func:`global_shift` (full
    resolution pixels, shape (2,), float64) and the phase correlation's peak response
    (about 0.6-1 between two views of one scene, under 0.1 between unrelated images).

    Convention: ``(x, y)`` pixels, reference -> frame.

    >>> rng = np.random.default_rng(0)
    >>> img = cv2.GaussianBlur(rng.random((256, 256)).astype(np.float32), (0, 0), 3)
    >>> shift, response = phase_shift(img, np.roll(img, (8, -6), axis=(0, 1)))
    >>> np.round(shift).tolist(), bool(response > 0.5)
    ([-6.0, 8.0], True)
    """
    ref = np.asarray(reference)
    cur = np.asarray(frame)
    if ref.ndim != 2 or ref.shape != cur.shape:
        raise InputError(
            f"global_shift: expected two (H, W) images of one shape, got {ref.shape} and "
            f"{cur.shape}"
        )
    if region is not None and np.asarray(region).shape == ref.shape and np.any(region):
        rows, cols = np.nonzero(region)
        y0, x0 = max(0, rows.min() - margin_px), max(0, cols.min() - margin_px)
        y1, x1 = rows.max() + margin_px + 1, cols.max() + margin_px + 1
        ref, cur = ref[y0:y1, x0:x1], cur[y0:y1, x0:x1]
    h, w = ref.shape
    scale = max(1.0, max(h, w) / size)
    dsize = (max(8, round(w / scale)), max(8, round(h / scale)))

    def reduce(img: np.ndarray) -> np.ndarray:
        return cv2.resize(img.astype(np.float32), dsize, interpolation=cv2.INTER_AREA)

    window = cv2.createHanningWindow(dsize, cv2.CV_32F)
    (dx, dy), response = cv2.phaseCorrelate(reduce(ref), reduce(cur), window)
    return np.array([dx * w / dsize[0], dy * h / dsize[1]], np.float64), float(response)


_NEIGHBOURS = 8
_OUTLIER_PX = 2.0


class _Neighbours:
    """The nearest modelled neighbours of each modelled non-vascular corner (fixed at
    fitting), and the share of live tracks that disagree with theirs."""

    def __init__(self, corners: np.ndarray, index: np.ndarray) -> None:
        from scipy.spatial import cKDTree

        self.index = np.asarray(index, np.int64)
        pts = np.asarray(corners, np.float64)[self.index]
        k = min(_NEIGHBOURS + 1, len(pts))
        self.near = cKDTree(pts).query(pts, k=k)[1][:, 1:] if k > 1 else None

    def outlier_share(self, pred: Prediction) -> float:
        if self.near is None or not self.near.size:
            return float("nan")
        flow = np.asarray(pred.nonvascular_flow, np.float64)[self.index]
        ok = np.asarray(pred.nonvascular_tracked, bool)[self.index] & np.isfinite(flow).all(1)
        if np.count_nonzero(ok) < 2:
            return float("nan")
        near = np.where(ok[self.near, None], flow[self.near], np.nan)  # (N, K, 2)
        with warnings.catch_warnings():  # a corner whose neighbours all failed
            warnings.simplefilter("ignore", RuntimeWarning)
            local = np.nanmedian(near, axis=1)
        dev = np.hypot(*(flow - local).T)
        judged = ok & np.isfinite(dev)
        if not judged.any():
            return float("nan")
        return float(np.mean(dev[judged] > _OUTLIER_PX))


def _local_median(flows: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Median over the last-but-one axis of ``flows`` (..., K, 2) where ``ok`` (..., K)."""
    masked = np.where(ok[..., None], flows, np.nan)
    with warnings.catch_warnings():  # no tracked neighbour: NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmedian(masked, axis=-2)


class _TissueGap:
    """Predicted vascular flow minus the local tissue flow, against its training range."""

    def __init__(self, comp: Compensator, used_nonvascular: np.ndarray) -> None:
        from scipy.spatial import cKDTree

        used = np.asarray(used_nonvascular, np.int64)
        self.vascular = np.flatnonzero(np.asarray(comp.model.pairs_per_vascular) > 0)
        self.near = None
        if not used.size or not self.vascular.size:
            return
        k = min(_NEIGHBOURS, used.size)
        tree = cKDTree(np.asarray(comp.nonvascular_corners, np.float64)[used])
        idx = tree.query(np.asarray(comp.vascular_corners, np.float64)[self.vascular], k=k)[1]
        self.near = used[np.asarray(idx).reshape(len(self.vascular), k)]  # (V, K)
        tr = comp.training
        local = _local_median(
            np.asarray(tr.nonvascular_flows, np.float64)[:, self.near],
            np.asarray(tr.nonvascular_tracked, bool)[:, self.near],
        )  # (k, V, 2)
        vf = np.asarray(tr.vascular_flows, np.float64)[:, self.vascular]
        ok = np.asarray(tr.vascular_tracked, bool)[:, self.vascular]
        diff = np.where(ok[..., None], vf - local, np.nan)
        with warnings.catch_warnings():  # a corner never tracked
            warnings.simplefilter("ignore", RuntimeWarning)
            self.lo, self.hi = np.nanmin(diff, axis=0), np.nanmax(diff, axis=0)  # (V, 2)

    def gap(self, pred: Prediction) -> float:
        if self.near is None:
            return float("nan")
        local = _local_median(
            np.asarray(pred.nonvascular_flow, np.float64)[self.near],
            np.asarray(pred.nonvascular_tracked, bool)[self.near],
        )
        d = np.asarray(pred.vascular_flow, np.float64)[self.vascular] - local
        ok = np.asarray(pred.vascular_valid, bool)[self.vascular] & np.isfinite(d).all(1)
        ok &= np.isfinite(self.lo).all(1) & np.isfinite(self.hi).all(1)
        if not ok.any():
            return float("nan")
        out = np.maximum(np.maximum(self.lo[ok] - d[ok], d[ok] - self.hi[ok]), 0.0)
        return float(np.mean(np.hypot(out[:, 0], out[:, 1])))


#: A non-vascular corner whose training flows span less than this (px, each axis) is still.
_STILL_PX = 1.0
_NAN = float("nan")  # one object: undefined signals of two assessments compare equal


class _StillCorners:
    """The non-vascular corners that did not move on the contrasted frames."""

    def __init__(self, comp: Compensator) -> None:
        tr = comp.training
        flows = np.asarray(tr.nonvascular_flows, np.float64)
        ok = np.asarray(tr.nonvascular_tracked, bool)
        masked = np.where(ok[..., None], flows, np.nan)
        with warnings.catch_warnings():  # corners never tracked
            warnings.simplefilter("ignore", RuntimeWarning)
            lo, hi = np.nanmin(masked, axis=0), np.nanmax(masked, axis=0)
            still = np.isfinite(lo).all(1) & ((hi - lo) < _STILL_PX).all(1)
            still &= (np.abs(np.nanmedian(masked, axis=0)) < _STILL_PX).all(1)
        self.index = np.flatnonzero(still)

    def motion(self, pred: Prediction) -> float:
        if self.index.size < 3:
            return _NAN
        flow = np.asarray(pred.nonvascular_flow, np.float64)[self.index]
        ok = np.asarray(pred.nonvascular_tracked, bool)[self.index] & np.isfinite(flow).all(1)
        if np.count_nonzero(ok) < 3:
            return _NAN
        return float(np.median(np.hypot(flow[ok, 0], flow[ok, 1])))


#: A phase correlation peak under this is noise (unrelated images peak at 0.02-0.1).
_MIN_RESPONSE = 0.15


class _FallbackStates:
    """Where the vascular corners lay on each contrasted frame, to tell how far a fallback
    tier's roadmap lies from the nearest of them (``fallback_residual_px``,
    ``fallback_state_gap_px``).

    Parameters
    ----------
    flows : ndarray, shape (k, N_v, 2)
        The contrasted frames' vascular flows (NaN where unknown): MRC's training tracks,
        the gated method's library roadmaps.
    """

    def __init__(self, flows: np.ndarray) -> None:
        self.flows = np.asarray(flows, np.float64)
        with warnings.catch_warnings():  # a frame without a known corner
            warnings.simplefilter("ignore", RuntimeWarning)
            self.centre = np.nanmedian(self.flows, axis=1)  # (k, 2)
        self.ok = np.isfinite(self.centre).all(1)

    def residuals(self, pred: Prediction, shift: np.ndarray | None) -> tuple[float, float]:
        """(residual, gap) of one fallback prediction; ``shift`` the live frame's own
        estimate of its motion (None: the roadmap's median flow)."""
        flow = np.asarray(pred.vascular_flow, np.float64)
        ok = np.asarray(pred.vascular_valid, bool) & np.isfinite(flow).all(1)
        if not ok.any() or not self.ok.any():
            return _NAN, _NAN
        live = np.median(flow[ok], axis=0) if shift is None else np.asarray(shift, np.float64)
        dist = np.where(self.ok, np.hypot(*(self.centre - live).T), np.inf)
        k = int(np.argmin(dist))
        d = np.hypot(*(self.flows[k][ok] - flow[ok]).T)
        d = d[np.isfinite(d)]
        return (float(np.median(d)) if d.size else _NAN), float(dist[k])


def _training_states(method: Any, comp: Compensator | None) -> _FallbackStates | None:
    """The contrasted frames' vascular flows of a method with fallback tiers."""
    library = getattr(method, "library", None)
    if library is not None and hasattr(library, "vascular_flows"):
        return _FallbackStates(library.vascular_flows)
    if isinstance(comp, Compensator):
        tr = comp.training
        ok = np.asarray(tr.vascular_tracked, bool)[..., None]
        return _FallbackStates(np.where(ok, np.asarray(tr.vascular_flows, np.float64), np.nan))
    return None


def _library_correction(library: Any, pred: Prediction) -> float:
    """Median norm of the gated prediction's flows minus its library frame's (NaN when
    the library frame is unknown: MRC's own prediction)."""
    j = int(pred.library_frame)
    if library is None or not 0 <= j < len(library.vascular_flows):
        return _NAN
    d = np.asarray(pred.vascular_flow, np.float64) - np.asarray(library.vascular_flows[j])
    ok = np.asarray(pred.vascular_valid, bool) & np.isfinite(d).all(1)
    return float(np.median(np.hypot(d[ok, 0], d[ok, 1]))) if ok.any() else float("nan")


def _median_motion(pred: Prediction) -> float:
    """Median norm of the valid predicted vascular flows (NaN without any)."""
    flow = np.asarray(pred.vascular_flow, np.float64)
    ok = np.asarray(pred.vascular_valid, bool) & np.isfinite(flow).all(1)
    return float(np.median(np.hypot(flow[ok, 0], flow[ok, 1]))) if ok.any() else float("nan")


def _median_spread(pred: Prediction) -> float:
    """Median of ``pred.pair_spread_px`` over the corners that have one (NaN if none)."""
    spread = np.asarray(pred.pair_spread_px)
    spread = spread[np.isfinite(spread)]
    return float(np.median(spread)) if spread.size else float("nan")


def _field_residual(points: np.ndarray, flows: np.ndarray, valid: np.ndarray) -> float:
    """RMS residual of a quadratic field ``(x, y) -> (dx, dy)`` fitted to valid flows."""
    ok = valid & np.isfinite(flows).all(1)
    if np.count_nonzero(ok) < 12:
        return float("nan")
    p = points[ok].astype(np.float64)
    centre, scale = p.mean(0), max(float(np.ptp(p, axis=0).max()), 1.0)
    x, y = ((p - centre) / scale).T
    basis = np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], axis=1)
    f = flows[ok].astype(np.float64)
    coef, *_ = np.linalg.lstsq(basis, f, rcond=None)
    res = f - basis @ coef
    return float(np.sqrt(np.mean(np.sum(res**2, axis=1))))


class ConfidenceAssessor:
    """Compute the expected error of every prediction of one fitted method.

    Parameters
    ----------
    method : Method
        A fitted method (:class:`~mrc.engine.compensator.Compensator`, or a baseline: those
        without a motion model get the signals their predictions carry).
    name : str
        The method's name; with its configuration it picks the calibration
        (:func:`calibration_key`).
    calibrations : dict of str to Calibration, optional
        From :func:`load_calibration` (the shipped one by default).
    reference_frame : ndarray, shape (H, W), optional, keyword-only
        The reference frame. Only a method that predicts no points (the static roadmap)
        needs it, with the live frame given to :meth:`assess`, for its ``motion_px``
        (:func:`global_shift`); without both, its expected error is NaN.

    Examples
    --------
    >>> from mrc.phantom import make_phantom
    >>> ph = make_phantom(seed=0, n_frames=24, n_contrast=10)
    >>> comp = Compensator.fit(ph.frames[:10], ph.reference, ph.reference_mask)
    >>> conf = ConfidenceAssessor(comp, "mrc").assess(comp.predict(ph.frames[20]))
    >>> bool(0.0 < conf.expected_error_px < 5.0), sorted(conf.signals) == sorted(SIGNALS)
    (True, True)
    """

    def __init__(
        self,
        method: Any,
        name: str,
        calibrations: Mapping[str, Calibration] | None = None,
        *,
        reference_frame: np.ndarray | None = None,
    ) -> None:
        cals = load_calibration() if calibrations is None else calibrations
        self.name = name
        self.key = calibration_key(name, getattr(method, "config", None))
        self.calibration = cals.get(self.key)
        comp = method if isinstance(method, Compensator) else getattr(method, "compensator", None)
        if comp is None:  # the gated method: its MRC's tracks and model
            comp = getattr(method, "mrc", None)
        self._pairs = _ModelPairs(comp) if isinstance(comp, Compensator) else None
        self._still = _StillCorners(comp) if isinstance(comp, Compensator) else None
        self._library = getattr(method, "library", None)
        self._box = None if self._pairs else _baseline_box(method)
        self._gap = None
        if self._pairs is not None:
            self._near = _Neighbours(comp.nonvascular_corners, self._pairs.used_nonvascular)
            self._gap = _TissueGap(comp, self._pairs.used_nonvascular)
        elif self._box is not None and self._box.field == "nonvascular":
            self._near = _Neighbours(method.nonvascular_corners, self._box.index)
        else:
            self._near = None
        self._corners = np.asarray(method.vascular_corners, np.float64)
        self._reference = None if reference_frame is None else np.asarray(reference_frame)
        self._region = getattr(method, "reference_mask", None)
        self._states = _training_states(method, comp)
        #: The calibration of the frames the method's fallback tiers predicted (None: such
        #: frames use :attr:`calibration`, and the run loop flags them whatever their error).
        self.fallback_calibration = (
            cals.get(self.key + FALLBACK_SUFFIX) if self.calibration is not None else None
        )
        self._needed = _needed(self.calibration)
        self._needed_fallback = _needed(self.fallback_calibration)
        #: The assessor of the gated method's frames that its MRC drew
        #: (:meth:`drawn_by_mrc`): MRC's calibration for its MRC's configuration
        #: (:func:`calibration_key`), with MRC's signals. None for a method without a
        #: library, or where that calibration is missing (the method's own then serves).
        self.mrc_assessor: ConfidenceAssessor | None = None
        inner = getattr(method, "mrc", None)
        if (
            self._library is not None
            and isinstance(inner, Compensator)
            and self.calibration is not None
            and calibration_key("mrc", inner.config) in cals
        ):
            self.mrc_assessor = ConfidenceAssessor(
                inner, "mrc", cals, reference_frame=reference_frame
            )

    def drawn_by_mrc(self, pred: Prediction) -> bool:
        """Whether ``pred`` is the gated method's frame drawn by its MRC's own prediction
        (``Prediction.library_frame`` -1, no tier: MRC's model follows the tree,
        ``GatedCompensator.follows_mrc``, or a badly followed library roadmap gave way), to
        be judged as MRC's roadmap by :attr:`mrc_assessor`."""
        return (
            self.mrc_assessor is not None
            and not pred.lost
            and not pred.fallback
            and int(pred.library_frame) == -1
        )

    def assessor_of(self, pred: Prediction) -> ConfidenceAssessor:
        """The assessor that judges ``pred``: :attr:`mrc_assessor` for a gated frame its
        MRC drew (:meth:`drawn_by_mrc`), else this one. Its :attr:`calibration` holds the
        conformal scale the run loop applies (:func:`mrc.run.judge`)."""
        if self.drawn_by_mrc(pred):
            return self.mrc_assessor  # type: ignore[return-value]
        return self

    @property
    def judges_fallback(self) -> bool:
        """Whether a fallback tier's frame gets an expected error of its own (from
        :attr:`fallback_calibration`), so that the alarm can judge it on that error."""
        return self.fallback_calibration is not None

    def signals(
        self,
        pred: Prediction,
        frame: np.ndarray | None = None,
        only: Iterable[str] | None = None,
    ) -> dict[str, float]:
        """The signals of :data:`SIGNALS` for one prediction (NaN where undefined).

        ``frame`` (the live frame) is read only for the ``motion_px`` of a method without
        points, with the ``reference_frame`` the assessor was given. ``only``: compute
        just these (the others are NaN); :meth:`assess` asks for the ones its calibration
        weighs or bounds, so that a signal it does not read costs nothing.
        """
        nan = float("nan")
        pairs = self._pairs
        box = pairs or self._box
        corners = self._corners

        def motion() -> float:
            if len(corners):
                return _median_motion(pred)
            if frame is not None and self._reference is not None:
                return global_shift(self._reference, frame, region=self._region)
            return nan

        def untracked() -> float:
            if pairs:
                return pairs.untracked(pred)
            tracked = np.asarray(pred.nonvascular_tracked)
            return float(1.0 - np.mean(tracked)) if tracked.size else nan

        def unpredicted() -> float:
            if pairs:
                return pairs.unpredicted(pred)
            valid = np.asarray(pred.vascular_valid)
            return float(1.0 - np.mean(valid)) if valid.size else nan

        def residual() -> float:
            if not len(corners):
                return nan
            return _field_residual(
                corners, np.asarray(pred.vascular_flow), np.asarray(pred.vascular_valid)
            )

        fb: dict[str, float] = {}

        def fallback(key: str) -> float:
            # Only a fallback tier's roadmap: one phase correlation (0.5 ms) for both.
            if not pred.fallback or self._states is None:
                return _NAN
            if not fb:
                shift = None
                if frame is not None and self._reference is not None:
                    found, response = phase_shift(self._reference, frame, region=self._region)
                    if response >= _MIN_RESPONSE and np.isfinite(found).all():
                        shift = found
                fb["fallback_residual_px"], fb["fallback_state_gap_px"] = self._states.residuals(
                    pred, shift
                )
            return fb[key]

        compute = {
            "spread_px": lambda: _median_spread(pred),
            "extrapolation_px": lambda: box.extrapolation(pred) if box else nan,
            "untracked_share": untracked,
            "unpredicted_share": unpredicted,
            "gof_rejection_rate": lambda: float(pred.gof_rejection_rate),
            "field_residual_px": residual,
            "fallback": lambda: 1.0 if pred.fallback else 0.0,
            "motion_px": motion,
            "outlier_track_share": lambda: self._near.outlier_share(pred) if self._near else nan,
            "tissue_gap_px": lambda: self._gap.gap(pred) if self._gap else nan,
            "still_motion_px": lambda: self._still.motion(pred) if self._still else nan,
            "library_correction_px": lambda: _library_correction(self._library, pred),
            "fallback_residual_px": lambda: fallback("fallback_residual_px"),
            "fallback_state_gap_px": lambda: fallback("fallback_state_gap_px"),
        }
        wanted = set(SIGNALS) if only is None else set(only)
        return {k: compute[k]() if k in wanted else nan for k in SIGNALS}

    def assess(self, pred: Prediction, frame: np.ndarray | None = None) -> FrameConfidence:
        """Expected error of one prediction; NaN on a lost frame or without calibration.

        The signals are only computed where they are used: on a lost frame, or for a
        method without a calibration, they are all NaN. The error is NaN too when every
        signal the calibration weighs is undefined (the static roadmap without its frames:
        nothing seen, nothing to say). ``frame`` is the live frame (see :meth:`signals`).
        A frame whose roadmap came through a fallback tier is assessed with
        :attr:`fallback_calibration` where there is one; a gated frame drawn by its MRC's
        own prediction by :attr:`mrc_assessor` (:meth:`assessor_of`).
        """
        if self.drawn_by_mrc(pred):
            return self.mrc_assessor.assess(pred, frame)  # type: ignore[union-attr]
        if pred.lost or self.calibration is None:
            return FrameConfidence(float("nan"), dict.fromkeys(SIGNALS, float("nan")), "")
        cal, needed = self.calibration, self._needed
        if pred.fallback and self.fallback_calibration is not None:
            cal, needed = self.fallback_calibration, self._needed_fallback
        sig = self.signals(pred, frame, needed)
        values = np.array([sig[s] for s in SIGNALS], np.float64)
        coef = cal.vector()
        if (coef > 0).any() and not np.isfinite(values[coef > 0]).any():
            return FrameConfidence(float("nan"), sig, "", calibration=cal.method)
        terms = coef * np.nan_to_num(values, nan=0.0)
        err = float(cal.intercept_px + terms.sum())
        reason = SIGNALS[int(np.argmax(terms))] if terms.max() > 0 else ""
        top = cal.signal_max
        beyond = tuple(k for k in SIGNALS if k in top and np.isfinite(sig[k]) and sig[k] > top[k])
        return FrameConfidence(err, sig, reason, beyond, cal.method)


def _needed(cal: Calibration | None) -> tuple[str, ...]:
    """The signals an assessment with ``cal`` computes: those it weighs or bounds, and
    those the re-injection advice reads."""
    if cal is None:
        return ()
    return tuple(
        k
        for k in SIGNALS
        if cal.coefficients.get(k, 0.0) > 0 or k in cal.signal_max or k in ADVICE_SIGNALS
    )


def refresh_advice(
    low_confidence: Iterable[bool], live: Iterable[bool], run_length: int
) -> tuple[int, int] | None:
    """The first run of ``run_length`` low-confidence live frames in a row, if any.

    Parameters
    ----------
    low_confidence : iterable of bool, length T
    live : iterable of bool, length T
        Frames outside the contrast phase (only those count).
    run_length : int
        How many low-confidence live frames in a row call for a new contrast injection.

    Returns
    -------
    tuple (first frame, length of the run) or None

    Examples
    --------
    >>> refresh_advice([0, 1, 1, 1, 0], [1, 1, 1, 1, 1], 3)
    (1, 3)
    >>> refresh_advice([0, 1, 1, 0, 1], [1, 1, 1, 1, 1], 3) is None
    True
    """
    if run_length < 1:
        raise InputError(f"run_length: expected >= 1, got {run_length!r}", param="run_length")
    start, n, best = -1, 0, None
    for i, (low, is_live) in enumerate(zip(low_confidence, live, strict=True)):
        if not is_live:
            continue
        if low:
            if n == 0:
                start = i
            n += 1
            if n >= run_length and (best is None or best[0] == start):
                best = (start, n)
        else:
            if best is not None:
                return best
            n = 0
    return best
