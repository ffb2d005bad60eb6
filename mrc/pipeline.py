"""Running a method over a whole sequence, saving and scoring the run.

This is the layer the command line, the recorder and the app share: choose the contrasted
frames and the reference, fit, predict every frame, collect the per-frame results.

Convention: frame indices are positions in the whole sequence; points ``(x, y)`` pixels.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from mrc.compensator import Compensator, IntensityWindow, Prediction, check_stack
from mrc.config import MRCConfig
from mrc.errors import InputError, SequenceError, UnsupportedMethodError
from mrc.metrics import FrameScore, centerline, score_frame
from mrc.model import FALLBACK_TIERS

__all__ = [
    "METHODS",
    "Method",
    "RunResult",
    "atomic_write",
    "fit_method",
    "iter_predictions",
    "load_run",
    "parse_frame_range",
    "run_sequence",
    "save_run",
    "score_run",
    "validate_run_spec",
]


# Fixed-width unicode: saved into .npz without pickling.
_TIER_DTYPE = f"<U{max(len(t) for t in FALLBACK_TIERS)}"


class Method(Protocol):
    """What every compensation method offers (MRC and the baselines)."""

    method_name: str
    learning_time_s: float

    def predict(self, frame: np.ndarray) -> Prediction:  # pragma: no cover - protocol
        """Roadmap of one live frame (a protocol method: implementations provide it)."""


def _fit_mrc(frames, reference, mask, config, fov_mask, window):
    return Compensator.fit(frames, reference, mask, config, fov_mask=fov_mask, window=window)


#: Registered methods: name -> fit function (contrast_frames, reference, mask, config,
#: fov_mask, window) -> Method. Baselines register themselves in :mod:`mrc.baselines`.
METHODS: dict[str, Callable[..., Method]] = {"mrc": _fit_mrc}


def _registry() -> dict[str, Callable[..., Method]]:
    try:  # baselines are optional extras of the engine, registered on import
        import mrc.baselines  # noqa: F401
    except ImportError as exc:  # pragma: no cover - only when the subpackage is absent
        if exc.name != "mrc.baselines":
            raise
    return METHODS


def parse_frame_range(
    text: str, n_frames: int, *, name: str = "contrast_frames"
) -> tuple[int, ...]:
    """Parse ``"A-B"`` (inclusive), ``"A,B,C"`` or ``"A"`` into sorted frame indices.

    Examples
    --------
    >>> parse_frame_range("0-3", 10)
    (0, 1, 2, 3)
    """
    parts: list[int] = []
    for chunk in text.split(","):
        chunk = chunk.strip()
        try:
            bounds = [int(v) for v in chunk.split("-", 1)]
        except ValueError:
            raise InputError(
                f"{name}: expected A-B or a comma-separated list of frame indices, got {text!r}"
            ) from None
        if len(bounds) == 2:
            if bounds[1] < bounds[0]:
                raise InputError(f"{name}: range {chunk!r} ends before it starts")
            parts.extend(range(bounds[0], bounds[1] + 1))
        else:
            parts.append(bounds[0])
    idx = tuple(sorted(set(parts)))
    bad = [i for i in idx if not 0 <= i < n_frames]
    if bad:
        raise InputError(
            f"{name}: frame {bad[0]} is out of range for {n_frames} frames (0..{n_frames - 1})"
        )
    return idx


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
            f"(0..{n_frames - 1})"
        )
    if reference not in cf:
        raise InputError(
            f"reference: frame {reference} is not one of the contrasted frames "
            f"{cf[0]}..{cf[-1]}; pick a contrasted frame"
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

    Returns
    -------
    Method
    """
    registry = _registry()
    if method not in registry:
        raise UnsupportedMethodError(
            f"method: unknown method {method!r}; expected one of {', '.join(sorted(registry))}"
        )
    check_stack(frames, "frames")
    reference, cf = validate_run_spec(frames.shape[0], reference, contrast_frames)
    window = IntensityWindow.from_frames(frames)
    stack = frames[list(cf)]
    return registry[method](stack, cf.index(reference), mask, config, fov_mask, window)


def iter_predictions(
    comp: Method, frames: np.ndarray, indices: Sequence[int] | None = None
) -> Iterator[tuple[int, Prediction]]:
    """Predict frame after frame; yields ``(frame index, Prediction)``."""
    for i in range(frames.shape[0]) if indices is None else indices:
        yield i, comp.predict(frames[i])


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
        Frames whose roadmap came through a fallback tier (``Prediction.low_confidence``);
        all False when omitted (older run files, methods without a fallback).
    fallback : ndarray, shape (T,), str
        Fallback tier of each frame, one of :data:`mrc.model.FALLBACK_TIERS`: ``""`` the
        paper's method (or a lost frame), ``"floor"`` tier 1, ``"affine"`` tier 2; all
        ``""`` when omitted.
    model_fallback : str
        ``""`` when the method learnt the paper's model; ``"floor"`` or ``"affine"`` when
        learning fell back (then every frame is low-confidence).
    model_note : str
        Why the model fell back ("" otherwise).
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

    def __post_init__(self) -> None:
        t = len(self.lost)
        low = np.zeros(t, bool) if self.low_confidence is None else self.low_confidence
        tiers = np.full(t, "", _TIER_DTYPE) if self.fallback is None else self.fallback
        low, tiers = np.asarray(low, bool), np.asarray(tiers, _TIER_DTYPE)
        if low.shape != (t,) or tiers.shape != (t,):
            raise InputError(
                f"RunResult: low_confidence and fallback must have shape ({t},), got "
                f"{low.shape} and {tiers.shape}"
            )
        if not np.isin(tiers, FALLBACK_TIERS).all():
            raise InputError(
                f"RunResult: fallback tiers must be one of {FALLBACK_TIERS}, got "
                f"{sorted(set(tiers.tolist()) - set(FALLBACK_TIERS))}"
            )
        object.__setattr__(self, "low_confidence", low)
        object.__setattr__(self, "fallback", tiers)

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
) -> RunResult:
    """Fit ``method`` and predict every frame of the sequence.

    Parameters
    ----------
    frames : ndarray, shape (T, H, W)
    reference, contrast_frames, mask, method, config, fov_mask
        See :func:`fit_method`.
    on_frame : callable, optional
        Called with ``(index, prediction)`` after each frame (progress, logging).

    Returns
    -------
    RunResult
    """
    config = config or MRCConfig.paper()
    comp = fit_method(
        method,
        frames,
        reference=reference,
        contrast_frames=contrast_frames,
        mask=mask,
        config=config,
        fov_mask=fov_mask,
    )
    t, h, w = frames.shape
    masks = np.zeros((t, h, w), bool)
    lost = np.zeros(t, bool)
    low = np.zeros(t, bool)
    tiers = np.full(t, "", _TIER_DTYPE)
    ms = np.zeros(t)
    corners = np.asarray(getattr(comp, "vascular_corners", np.empty((0, 2))), np.float32)
    flows = np.full((t, len(corners), 2), np.nan, np.float32)
    for i, pred in iter_predictions(comp, frames):
        masks[i] = pred.mask
        lost[i] = pred.lost
        low[i] = pred.low_confidence
        tiers[i] = pred.fallback
        ms[i] = pred.timings.total_ms
        if len(corners):
            flows[i] = pred.vascular_flow
        if on_frame is not None:
            on_frame(i, pred)
    return RunResult(
        masks=masks,
        lost=lost,
        ms_per_frame=ms,
        vascular_flows=flows,
        vascular_corners=corners,
        reference=int(reference),
        contrast_frames=tuple(int(i) for i in contrast_frames),
        learning_time_s=float(comp.learning_time_s),
        method=method,
        config=config.to_dict(),
        low_confidence=low,
        fallback=tiers,
        model_fallback=str(getattr(comp, "model_fallback", "")),
        model_note=str(getattr(getattr(comp, "model", None), "note", "")),
    )


def atomic_write(path: str | os.PathLike, write: Callable[[Path], None]) -> Path:
    """Write a file through a temporary sibling and rename it into place.

    ``write`` receives the temporary path; if it raises, the destination is untouched.
    """
    dest = Path(path)
    dest.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        write(tmp)
        os.replace(tmp, dest)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return dest


def save_run(
    path: str | os.PathLike, run: RunResult, *, pixel_spacing_mm: float | None = None
) -> Path:
    """Save a run as ``.npz`` (atomically).

    Keys: ``masks`` (T, H, W) uint8, ``lost`` (T,), ``reference``, ``contrast_frames``,
    ``ms_per_frame`` (T,), ``vascular_flows`` (T, N_v, 2), ``vascular_corners`` (N_v, 2),
    ``learning_time_s``, ``method``, ``config`` (JSON), ``pixel_spacing_mm`` (NaN if none),
    ``low_confidence`` (T,) bool, ``fallback`` (T,) str (``""``, ``"floor"`` or
    ``"affine"``), ``model_fallback`` and ``model_note`` (str). Everything is stored
    without pickling.
    """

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
                pixel_spacing_mm=np.float64(
                    np.nan if pixel_spacing_mm is None else pixel_spacing_mm
                ),
                low_confidence=run.low_confidence,
                fallback=run.fallback,
                model_fallback=np.str_(run.model_fallback),
                model_note=np.str_(run.model_note),
            )

    return atomic_write(path, write)


def load_run(path: str | os.PathLike) -> tuple[RunResult, float | None]:
    """Read a run written by :func:`save_run`; returns the run and its pixel spacing.

    Files written before the fallback existed (no ``low_confidence``, ``fallback``,
    ``model_fallback``, ``model_note``) load with no low-confidence frame.
    """
    p = Path(path)
    if not p.is_file():
        raise SequenceError(f"{p}: run file not found")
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
            )
    except (KeyError, ValueError, OSError) as exc:
        raise SequenceError(f"{p}: not a run file written by 'mrc compensate' ({exc})") from exc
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
