"""The run file, ``OUT.npz``: :func:`save_run` writes a :class:`~mrc.run.RunResult`,
:func:`load_run` reads it back.

Every key is a plain array or string (no pickling); the keys and their shapes are listed in
:func:`save_run` (docs/USAGE.md). Files written by earlier versions, without the fallback or
the expected-error keys, still load.

Convention: frame indices are positions in the whole sequence.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from mrc.confidence import ConfidencePolicy
from mrc.errors import SequenceError
from mrc.io._common import _describe
from mrc.io.paths import atomic_write, check_input_path
from mrc.run import RunResult
from mrc.summary import frame_counts

__all__ = ["load_run", "save_run"]


#: The counts :func:`save_run` writes (attributes of :class:`mrc.summary.FrameCounts`).
_COUNT_KEYS = ("n_frames", "n_live", "n_lost", "n_lost_live", "n_lost_contrast",
               "n_low_confidence", "n_low_confidence_live", "n_low_confidence_contrast")


def save_run(
    path: str | os.PathLike,
    run: RunResult,
    *,
    pixel_spacing_mm: float | None = None,
    confidence: ConfidencePolicy | None = None,
) -> Path:
    """Save a run as ``.npz`` (atomically; see :func:`mrc.io.paths.atomic_write` for the errors).

    Keys: ``masks`` (T, H, W) uint8, ``lost`` (T,), ``reference``, ``contrast_frames``,
    ``ms_per_frame`` (T,), ``vascular_flows`` (T, N_v, 2), ``vascular_corners`` (N_v, 2),
    ``learning_time_s``, ``method``, ``config`` (JSON), ``pixel_spacing_mm`` (NaN if none),
    ``low_confidence`` (T,) bool (a fallback tier **or** an expected error over the
    threshold), ``fallback`` (T,) str (``""``, ``"floor"`` or ``"affine"``),
    ``model_fallback`` and ``model_note`` (str), and the expected error
    (docs/CONFIDENCE.md):

    ``expected_error_px`` (T,) float64
        Expected MD of each frame's roadmap, pixels; NaN where undefined (lost frames,
        a method without a calibration, the expected error turned off).
    ``expected_error_mm`` (T,) float64
        The same in mm; NaN everywhere when the run has no pixel spacing (then only
        ``expected_error_px`` is meaningful). Both keys are always written.
    ``confidence_reason`` (T,) str
        Why a frame is low-confidence ("" on confident frames).
    ``confidence_threshold_mm``, ``confidence_threshold_px`` float64
        The threshold ``confidence`` applied (the mm one NaN without spacing, the px one
        converted with it); both NaN when ``confidence`` is None (not given, or off).
    ``refresh_advice`` str
        :meth:`RunResult.refresh_advice` with ``confidence.refresh_after_frames`` (the
        default 5 when ``confidence`` is None), "" when there is none; it says why and
        since which frame.
    ``error_probability`` (T,) float64
        ``P(error > X)`` of each frame, X the threshold (:mod:`mrc.alarm`); NaN where
        undefined.
    ``confidence_probability`` float64
        p: a frame is flagged when ``P(error > X) >= p`` (NaN when the run had no
        expected error).
    ``confidence_hold_frames`` int64
        How many frames a flag holds (sticky alarm; 0 when off).
    ``alarm_causes`` (T,) str
        The abnormal causes of each frame (:data:`mrc.alarm.CAUSES`, comma-separated).
    ``reinjection_frame``, ``reinjection_onset`` int64, ``reinjection_cause`` str
        The re-injection advice: the frame it is given at, the frame its cause began and
        the cause (-1, -1 and "" when none).

    And the counts of every frame's roadmap state (:func:`mrc.summary.frame_counts`, the
    same the command line, the recordings, the app, the batch table and the exports
    report), int64 scalars: ``n_frames``, ``n_live``, ``n_lost`` (every frame without a
    roadmap), ``n_lost_live``, ``n_lost_contrast``, ``n_low_confidence`` (every frame with
    a low-confidence roadmap), ``n_low_confidence_live``, ``n_low_confidence_contrast``.

    Everything is stored without pickling.
    """
    spacing = np.nan if pixel_spacing_mm is None else float(pixel_spacing_mm)
    threshold_mm = threshold_px = np.nan
    if confidence is not None:
        if pixel_spacing_mm is None:
            threshold_px = confidence.threshold_px
        else:
            threshold_mm = confidence.threshold_mm
            threshold_px = confidence.threshold_mm / spacing
    run_length = (ConfidencePolicy.refresh_after_frames if confidence is None
                  else confidence.refresh_after_frames)
    advice = run.reinjection(run_length)
    counts = frame_counts(run)
    count_keys = {name: np.int64(getattr(counts, name)) for name in _COUNT_KEYS}

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            np.savez_compressed(
                fh,
                masks=run.masks.astype(np.uint8),
                lost=run.lost,
                reference=np.int64(run.reference),
                contrast_frames=np.asarray(run.contrast_frames, np.int64),
                ms_per_frame=run.ms_per_frame,
                vascular_flows=run.vascular_flows,
                vascular_corners=run.vascular_corners,
                learning_time_s=np.float64(run.learning_time_s),
                method=np.str_(run.method),
                config=np.str_(json.dumps(run.config)),
                pixel_spacing_mm=np.float64(spacing),
                low_confidence=run.low_confidence,
                fallback=run.fallback,
                model_fallback=np.str_(run.model_fallback),
                model_note=np.str_(run.model_note),
                expected_error_px=run.expected_error_px,
                expected_error_mm=run.expected_error_px * spacing,
                confidence_reason=np.asarray(run.confidence_reason, dtype=str),
                confidence_threshold_mm=np.float64(threshold_mm),
                confidence_threshold_px=np.float64(threshold_px),
                refresh_advice=np.str_("" if advice is None else advice.message()),
                error_probability=run.error_probability,
                confidence_probability=np.float64(run.confidence_probability),
                confidence_hold_frames=np.int64(run.confidence_hold_frames),
                alarm_causes=np.asarray(run.alarm_causes, dtype=str),
                reinjection_frame=np.int64(-1 if advice is None else advice.frame),
                reinjection_onset=np.int64(-1 if advice is None else advice.onset),
                reinjection_cause=np.str_("" if advice is None else advice.cause),
                **count_keys,
            )

    return atomic_write(path, write)


def load_run(path: str | os.PathLike) -> tuple[RunResult, float | None]:
    """Read a run written by :func:`save_run`; returns the run and its pixel spacing.

    Files written before the fallback existed (no ``low_confidence``, ``fallback``,
    ``model_fallback``, ``model_note``) load with no low-confidence frame; files written
    before the expected error (no ``expected_error_px``, ``confidence_reason``) load with
    NaN expected errors and empty reasons; files written before the alarm's probability
    (no ``error_probability``, ``alarm_causes``) with NaN and "".
    """
    p = Path(path)
    if not p.exists():
        raise SequenceError(f"{p}: run file not found; check the path")
    check_input_path(p, name="run")
    if not p.is_file():
        raise SequenceError(f"{p}: is a folder, not a run file; pass the RUN.npz file")
    try:
        with np.load(p, allow_pickle=False) as z:
            spacing = float(z["pixel_spacing_mm"])
            run = RunResult(
                masks=z["masks"].astype(bool),
                lost=z["lost"].astype(bool),
                ms_per_frame=z["ms_per_frame"],
                vascular_flows=z["vascular_flows"],
                vascular_corners=z["vascular_corners"],
                reference=int(z["reference"]),
                contrast_frames=tuple(int(i) for i in z["contrast_frames"]),
                learning_time_s=float(z["learning_time_s"]),
                method=str(z["method"]),
                config=json.loads(str(z["config"])),
                low_confidence=z["low_confidence"] if "low_confidence" in z else None,
                fallback=z["fallback"] if "fallback" in z else None,
                model_fallback=str(z["model_fallback"]) if "model_fallback" in z else "",
                model_note=str(z["model_note"]) if "model_note" in z else "",
                expected_error_px=(
                    z["expected_error_px"] if "expected_error_px" in z else None
                ),
                confidence_reason=(
                    z["confidence_reason"] if "confidence_reason" in z else None
                ),
                error_probability=(
                    z["error_probability"] if "error_probability" in z else None
                ),
                alarm_causes=z["alarm_causes"] if "alarm_causes" in z else None,
                confidence_probability=(
                    float(z["confidence_probability"])
                    if "confidence_probability" in z else float("nan")
                ),
                confidence_hold_frames=(
                    int(z["confidence_hold_frames"]) if "confidence_hold_frames" in z else 0
                ),
            )
    except Exception as exc:  # numpy and zipfile raise many types on a damaged file
        raise SequenceError(
            f"{p}: not a run file written by 'mrc compensate' ({_describe(exc)}); run "
            "'mrc compensate' again to write it"
        ) from exc
    return run, (None if np.isnan(spacing) else spacing)
