"""Running a method over a whole sequence, saving and scoring the run.

This is the layer the command line, the recorder and the app share: choose the contrasted
frames and the reference, fit, predict every frame, collect the per-frame results.

Convention: frame indices are positions in the whole sequence; points ``(x, y)`` pixels.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from mrc.config import MRCConfig
from mrc.engine.compensator import Prediction
from mrc.errors import InputError, SequenceError
from mrc.methods import METHODS, Method
from mrc.metrics import FrameScore, centerline, score_frame
from mrc.run import RunLoop, RunResult, fit_method, validate_run_spec

__all__ = [
    "METHODS",
    "Method",
    "RunResult",
    "atomic_write",
    "fit_method",
    "load_run",
    "parse_frame_range",
    "run_sequence",
    "save_run",
    "score_run",
    "validate_run_spec",
]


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
    loop = RunLoop(
        frames,
        reference=reference,
        contrast_frames=contrast_frames,
        mask=mask,
        methods=[method],
        config=config,
        fov_mask=fov_mask,
    )
    for _ in loop.fit():
        pass
    for i, preds in loop.predict():
        if on_frame is not None:
            on_frame(i, preds[method])
    return loop.result(method)


def atomic_write(
    path: str | os.PathLike, write: Callable[[Path], None], *, name: str = "path"
) -> Path:
    """Write a file through a temporary sibling and rename it into place.

    ``write`` receives the temporary path ``.<name>.<random>.tmp`` in the destination's
    folder (created with its parents if missing); if it raises, the temporary file is
    removed and the destination is untouched.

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
    from mrc.io.paths import write_error

    dest = Path(path)
    try:
        dest.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(
            prefix=f".{dest.name[:64]}.", suffix=".tmp", dir=dest.parent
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


def save_run(
    path: str | os.PathLike, run: RunResult, *, pixel_spacing_mm: float | None = None
) -> Path:
    """Save a run as ``.npz`` (atomically; see :func:`atomic_write` for the errors).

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
