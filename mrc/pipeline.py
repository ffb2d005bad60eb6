"""Running a method over a whole sequence, saving and scoring the run.

This is the layer the command line, the recorder and the app share: choose the contrasted
frames and the reference, fit, predict every frame, collect the per-frame results.

Convention: frame indices are positions in the whole sequence; points ``(x, y)`` pixels.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from mrc.confidence import ConfidencePolicy
from mrc.config import MRCConfig
from mrc.engine.compensator import Prediction
from mrc.errors import InputError, SequenceError
from mrc.frames import parse_frame_range
from mrc.methods import METHODS, Method
from mrc.metrics import FrameScore, centerline, score_frame
from mrc.run import RunLoop, RunResult, fit_method, validate_run_spec
from mrc.summary import frame_counts

__all__ = [
    "METHODS",
    "Method",
    "RunResult",
    "atomic_write",
    "confidence_counts",
    "confidence_policy",
    "fit_method",
    "load_run",
    "parse_frame_range",
    "run_sequence",
    "save_run",
    "score_run",
    "validate_run_spec",
]


def confidence_policy(
    confidence: bool | ConfidencePolicy | None = True,
    *,
    threshold_mm: float | None = None,
    has_spacing: bool = True,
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

    Examples
    --------
    >>> confidence_policy(threshold_mm=0.5).threshold_mm
    0.5
    >>> confidence_policy(False) is None
    True
    """
    if confidence is None or confidence is False:
        if threshold_mm is not None:
            raise InputError(
                f"confidence_threshold_mm: given ({threshold_mm!r}) but the expected error is "
                "turned off (confidence=False); drop one of the two",
                param="confidence_threshold_mm",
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

    Returns
    -------
    RunResult
        ``expected_error_px`` NaN everywhere and ``low_confidence`` only on fallback
        frames when ``confidence`` is False.
    """
    policy = confidence_policy(
        confidence, threshold_mm=confidence_threshold_mm, has_spacing=pixel_spacing_mm is not None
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


def confidence_counts(run: RunResult) -> tuple[int, int, int]:
    """Low-confidence live frames of a run: ``(all, by the expected error only, fallback)``.

    Lost frames are never counted (they have no roadmap). A fallback frame whose expected
    error also passed the threshold counts as fallback. What the command line, the
    recordings, the app, the batch table and the exports report is
    :func:`mrc.summary.frame_counts`, over every frame, contrasted ones included.

    Returns
    -------
    tuple of int
        ``n_low == n_expected_only + n_fallback``.
    """
    live = np.zeros(len(run.lost), bool)
    live[run.live_frames] = True
    low = run.low_confidence & ~run.lost & live
    fallback = low & (run.fallback != "")
    return int(low.sum()), int((low & ~fallback).sum()), int(fallback.sum())


def atomic_write(
    path: str | os.PathLike, write: Callable[[Path], None], *, name: str = "path"
) -> Path:
    """Write a file through a temporary sibling and rename it into place.

    ``write`` receives the temporary path ``.<name>.<pid>.<random>.tmp`` in the
    destination's folder (created with its parents if missing); if it raises, the
    temporary file is removed and the destination is untouched. The temporaries of the
    same destination that a killed run left (their process gone) are removed first
    (:func:`mrc.io.paths.remove_stale_temporaries`).

    Parameters
    ----------
    path : path-like
        The destination.
    write : callable
        Writes the whole file at the path it is given.
    name : str
        The parameter that named the destination, used in error messages.

    Returns
    -------
    Path
        The destination.

    Raises
    ------
    mrc.io.OutputError
        An :class:`OSError` while writing (disk full, read-only folder or file system,
        permission, the destination is a folder), as one line naming the file; it is also
        an ``OSError``. The previous file, if any, is unchanged.
    """
    from mrc.errors import MRCError
    from mrc.io.paths import remove_stale_temporaries, temporary_prefix, write_error

    dest = Path(path)
    try:
        dest.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(dest)
        fd, tmp_name = tempfile.mkstemp(
            prefix=temporary_prefix(dest), suffix=".tmp", dir=dest.parent
        )
    except OSError as exc:
        raise write_error(dest, exc, name=name) from exc
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        write(tmp)
        os.replace(tmp, dest)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, MRCError):
            raise
        raise write_error(dest, exc, name=name) from exc
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return dest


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
    """Save a run as ``.npz`` (atomically; see :func:`atomic_write` for the errors).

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
        default 5 when ``confidence`` is None), "" when there is none.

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
                refresh_advice=np.str_(run.refresh_advice(run_length)),
                **count_keys,
            )

    return atomic_write(path, write)


def load_run(path: str | os.PathLike) -> tuple[RunResult, float | None]:
    """Read a run written by :func:`save_run`; returns the run and its pixel spacing.

    Files written before the fallback existed (no ``low_confidence``, ``fallback``,
    ``model_fallback``, ``model_note``) load with no low-confidence frame; files written
    before the expected error (no ``expected_error_px``, ``confidence_reason``) load with
    NaN expected errors and empty reasons.
    """
    from mrc.io.paths import check_input_path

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
            )
    except Exception as exc:  # numpy and zipfile raise many types on a damaged file
        from mrc.io._common import _describe

        raise SequenceError(
            f"{p}: not a run file written by 'mrc compensate' ({_describe(exc)}); run "
            "'mrc compensate' again to write it"
        ) from exc
    return run, (None if np.isnan(spacing) else spacing)


def score_run(
    masks: np.ndarray,
    true_masks: np.ndarray,
    frames: Sequence[int],
    *,
    pixel_spacing_mm: float | None,
    lost: np.ndarray | None = None,
) -> list[FrameScore]:
    """R and MD of the given frames of a run against the true masks."""
    if masks.shape != true_masks.shape:
        raise InputError(
            f"the run has masks of shape {masks.shape} but the truth has {true_masks.shape}: "
            "they are not from the same sequence"
        )
    scores = []
    for i in frames:
        pred = masks[i] if lost is None or not lost[i] else np.zeros_like(masks[i])
        scores.append(
            score_frame(
                true_masks[i],
                pred,
                pixel_spacing_mm=pixel_spacing_mm,
                frame=int(i),
                true_centerline=centerline(true_masks[i]),
            )
        )
    return scores
