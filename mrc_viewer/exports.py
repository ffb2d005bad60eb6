"""Exports a colleague can open without Rerun: PNG frames and an MP4 cine of a run.

A run saved by ``mrc compensate`` (``OUT.npz``, :func:`mrc.io.runs.load_run`) or a
:class:`mrc.run.RunResult`, plus the sequence it was run on (:func:`mrc.io.load_sequence`),
become one overlay image per frame (:func:`mrc_viewer.display.render_overlay`: the
windowed frame, the roadmap, the low-confidence and lost badges of the recordings, a label
with the frame index and the method). Several runs of the same sequence (methods) are
tiled left to right in the same image (side by side).

Outputs are never half-written: the PNG folder is written into a hidden sibling
``.NAME.<random>.partial`` and renamed into place at the end; the MP4 is written to a hidden
temporary sibling, read back with ``cv2.VideoCapture`` (frame count and size checked) and
renamed into place. A failure removes the temporary output and leaves any previous one
unchanged.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from collections.abc import Sequence as SequenceABC
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mrc.errors import InputError, MRCError
from mrc.io.paths import (
    OutputError,
    check_output_file,
    check_output_folder,
    display_text,
    write_error,
)
from mrc.run import RunResult
from mrc_viewer.display import (
    ROADMAP_COLOR,
    preset_window,
    render_overlay,
    tile_horizontal,
    window_level,
)

__all__ = [
    "MP4_FOURCC",
    "ExportFrames",
    "export_mp4",
    "export_png_frames",
    "frame_file_name",
    "prepare_export",
]

#: The fourcc OpenCV's VideoWriter uses for ``.mp4`` (MPEG-4 Part 2; the H.264 encoders of
#: the opencv-python-headless wheels need hardware this machine has not).
MP4_FOURCC = "mp4v"
_DEFAULT_FPS = 15.0
_FRAME_NAME = re.compile(r"frame_\d+\.png")

RunLike = str | os.PathLike | RunResult


def frame_file_name(index: int, n_frames: int) -> str:
    """``frame_0007.png``: the sequence index, zero-padded to at least 4 digits.

    Examples
    --------
    >>> frame_file_name(7, 60), frame_file_name(7, 12000)
    ('frame_0007.png', 'frame_00007.png')
    """
    return f"frame_{index:0{max(4, len(str(n_frames - 1)))}d}.png"


def _load(run: RunLike) -> tuple[RunResult, str]:
    if isinstance(run, RunResult):
        return run, ""
    from mrc.io.runs import load_run

    result, _ = load_run(run)
    return result, Path(run).stem


@dataclass(frozen=True)
class ExportFrames:
    """What an export draws: the windowed sequence and one or more runs of it.

    Built by :func:`prepare_export`; :meth:`render` gives the image of one frame, the same
    for the PNG and the MP4 exports (and the app's previews).

    Attributes
    ----------
    display : ndarray, shape (T, H, W), uint8
        The sequence windowed once for all frames.
    runs : tuple of RunResult
        One per tile, left to right.
    labels : tuple of str
        The method label of each tile.
    indices : tuple of int
        The frames exported, in order.
    window : tuple of (float, float)
        The ``(center, width)`` applied.
    style, opacity, color
        As :func:`mrc_viewer.display.render_overlay`.
    """

    display: np.ndarray
    runs: tuple[RunResult, ...]
    labels: tuple[str, ...]
    indices: tuple[int, ...]
    window: tuple[float, float]
    style: str = "outline"
    opacity: float = 0.5
    color: tuple[int, int, int] = ROADMAP_COLOR

    @property
    def n_frames(self) -> int:
        """Frames in the whole sequence (not only those exported)."""
        return int(self.display.shape[0])

    def render(self, index: int) -> np.ndarray:
        """The RGB image of frame `index`: one tile per run, shape (H, W_all, 3), uint8."""
        tiles = []
        for run, label in zip(self.runs, self.labels, strict=True):
            lost = bool(run.lost[index])
            low = bool(run.low_confidence[index]) and not lost
            reason = str(run.confidence_reason[index]) if low else ""
            if not low and not lost and index in run.contrast_frames:
                label_t = f"{label} (contrasted)"
            else:
                label_t = label
            tiles.append(render_overlay(
                self.display[index], run.masks[index], style=self.style, opacity=self.opacity,
                low_confidence=low, lost=lost, color=self.color, frame_index=index,
                method=label_t, reason=reason,
            ))
        return tile_horizontal(tiles)

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        for i in self.indices:
            yield i, self.render(i)


def prepare_export(
    runs: RunLike | SequenceABC[RunLike],
    frames,
    *,
    window: str | tuple[float, float] = "default",
    invert: bool = False,
    style: str = "outline",
    opacity: float = 0.5,
    frames_range: tuple[int, int] | None = None,
    color: tuple[int, int, int] = ROADMAP_COLOR,
) -> ExportFrames:
    """Check a run (or several, side by side) against its sequence and window the frames.

    Parameters
    ----------
    runs : path-like or RunResult, or a sequence of them
        ``OUT.npz`` files written by ``mrc compensate`` or runs in memory; several are
        tiled left to right (side by side), in the order given.
    frames : mrc.io.Sequence or ndarray, shape (T, H, W)
        The sequence the runs were made from, at full bit depth (a Sequence also brings its
        file's VOI window, for the ``default`` and ``file`` presets, and a phantom's field
        of view, for ``contrast`` and ``vessels``).
    window : str or tuple of (float, float)
        A preset of :data:`mrc_viewer.display.PRESETS` or ``(center, width)``; computed
        over the whole sequence, whatever `frames_range` says.
    invert : bool
        Negative display.
    style, opacity, color
        As :func:`mrc_viewer.display.render_overlay`.
    frames_range : tuple of (int, int) or None
        ``(first, last)`` frame indices, inclusive; None: every frame.

    Returns
    -------
    ExportFrames

    Raises
    ------
    mrc.errors.InputError
        A run whose frame count or size differs from the sequence's, a bad window, style,
        opacity or range; :class:`mrc.errors.SequenceError` for a file that is not a run.
    """
    run_list = [runs] if isinstance(runs, str | os.PathLike | RunResult) else list(runs)
    if not run_list:
        raise InputError("runs: expected at least one run to export, got none")
    file_window = getattr(frames, "window", None)
    arr = np.asarray(getattr(frames, "frames", frames))
    if arr.ndim != 3 or arr.size == 0:
        raise InputError(
            f"frames: expected a sequence of shape (T, H, W), got shape {arr.shape}"
        )
    loaded = [_load(r) for r in run_list]
    for (run, stem), given in zip(loaded, run_list, strict=True):
        where = display_text(os.fspath(given)) if stem else f"run {run.method!r}"
        if run.masks.shape != arr.shape:
            t, h, w = run.masks.shape
            raise InputError(
                f"{where}: the run has {t} frames of {w}x{h}, the sequence "
                f"{arr.shape[0]} frames of {arr.shape[2]}x{arr.shape[1]}; export a run "
                "with the sequence it was made from"
            )
    methods = [run.method for run, _ in loaded]
    labels = tuple(
        f"{run.method} ({stem})" if stem and methods.count(run.method) > 1 else run.method
        for run, stem in loaded
    )
    t = arr.shape[0]
    if frames_range is None:
        indices = tuple(range(t))
    else:
        first, last = (int(v) for v in frames_range)
        if not 0 <= first <= last < t:
            raise InputError(
                f"frames_range: expected first <= last within 0-{t - 1}, got {first}-{last}"
            )
        indices = tuple(range(first, last + 1))
    if isinstance(window, str):
        center, width = preset_window(arr, window, file_window=file_window,
                                      fov_mask=getattr(frames, "fov_mask", None))
    else:
        center, width = (float(v) for v in window)
    display = window_level(arr, center, width, invert=invert)
    plan = ExportFrames(display=display, runs=tuple(r for r, _ in loaded), labels=labels,
                        indices=indices, window=(center, width), style=style,
                        opacity=opacity, color=color)
    plan.render(indices[0])  # a bad style or opacity fails here, before any file is made
    return plan


def _plan(runs, frames, plan_kwargs) -> ExportFrames:
    if isinstance(runs, ExportFrames):
        return runs
    return prepare_export(runs, frames, **plan_kwargs)


def _inputs_of(runs, frames) -> list:
    items = [runs] if isinstance(runs, str | os.PathLike) else (
        [r for r in runs if isinstance(r, str | os.PathLike)]
        if isinstance(runs, SequenceABC) else [])
    source = getattr(frames, "source", None)
    return [*items, *([source] if source else [])]


def export_png_frames(
    runs: RunLike | SequenceABC[RunLike] | ExportFrames,
    frames,
    out_dir: str | os.PathLike,
    *,
    window: str | tuple[float, float] = "default",
    invert: bool = False,
    style: str = "outline",
    opacity: float = 0.5,
    frames_range: tuple[int, int] | None = None,
    overwrite: bool = False,
    name: str = "out_dir",
) -> list[Path]:
    """Write one PNG per frame (RGB, 8 bits) into a folder, atomically.

    Parameters
    ----------
    runs, frames, window, invert, style, opacity, frames_range
        As :func:`prepare_export` (or `runs` an :class:`ExportFrames` already prepared;
        `frames` and the other options are then ignored).
    out_dir : path-like
        The folder; its parent must exist. An existing empty folder is filled; a non-empty
        one is refused unless `overwrite`, and even then only when it holds nothing but
        ``frame_*.png`` files (an earlier export): it is then replaced as a whole.
    overwrite : bool
    name : str
        The parameter that named `out_dir` in messages (the CLI passes ``--png``).

    Returns
    -------
    list of Path
        The PNG files, ``out_dir/frame_0000.png``... named by sequence index
        (:func:`frame_file_name`), in frame order.

    Raises
    ------
    mrc.io.OutputError
        `out_dir` cannot be written, is not empty, or a write fails (nothing is left
        behind: the partial folder is removed, any earlier folder unchanged).
    mrc.errors.InputError
        As :func:`prepare_export`.
    """
    out = check_output_folder(out_dir, inputs=_inputs_of(runs, frames), name=name)
    shown = display_text(os.fspath(out))
    existing = sorted(p.name for p in out.iterdir()) if out.is_dir() else []
    if existing and not overwrite:
        raise OutputError(
            f"{shown}: {name} exists and is not empty ({len(existing)} entries); give a new "
            "folder or ask to overwrite an earlier export (--overwrite)"
        )
    foreign = [n for n in existing if not _FRAME_NAME.fullmatch(n)]
    if foreign:
        raise OutputError(
            f"{shown}: {name} holds files that are not exported frames ({foreign[0]}); it is "
            "not replaced; give a new folder"
        )
    plan = _plan(runs, frames, dict(window=window, invert=invert, style=style,
                                    opacity=opacity, frames_range=frames_range))
    parent = out.parent if str(out.parent) else Path(".")
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name[:64]}.", suffix=".partial", dir=parent))
    except OSError as exc:
        raise write_error(out, exc, name=name) from exc
    written: list[Path] = []
    try:
        for i, rgb in plan:
            ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]))
            if not ok:
                raise OutputError(f"{shown}: OpenCV could not encode frame {i} as PNG")
            name = frame_file_name(i, plan.n_frames)
            (tmp / name).write_bytes(buf.tobytes())
            written.append(out / name)
        _replace_folder(tmp, out)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OSError) and not isinstance(exc, MRCError):
            raise write_error(out, exc, name=name) from exc
        raise
    return written


def _replace_folder(tmp: Path, out: Path) -> None:
    """Rename `tmp` to `out`; an existing `out` (an earlier export) goes only after."""
    if not out.exists():
        os.rename(tmp, out)
        return
    if not any(out.iterdir()):
        os.replace(tmp, out)  # rename(2) replaces an empty folder
        return
    old = Path(tempfile.mkdtemp(prefix=f".{out.name[:64]}.", suffix=".old", dir=out.parent))
    os.replace(out, old)
    try:
        os.rename(tmp, out)
    except OSError:
        os.replace(old, out)
        raise
    shutil.rmtree(old, ignore_errors=True)


def _fps_of(frames, fps: float | None) -> float:
    if fps is not None:
        f = float(fps)
        if not (math.isfinite(f) and 0 < f <= 1000):
            raise InputError(f"fps: expected frames per second in (0, 1000], got {fps!r}")
        return f
    timestamps = getattr(frames, "timestamps_ms", None)
    ts = timestamps() if callable(timestamps) else None
    if ts is not None and len(ts) > 1:
        step = float(np.median(np.diff(np.asarray(ts, np.float64))))
        if math.isfinite(step) and step > 0:
            return min(1000.0, 1000.0 / step)
    return _DEFAULT_FPS


def export_mp4(
    runs: RunLike | SequenceABC[RunLike] | ExportFrames,
    frames,
    out_path: str | os.PathLike,
    *,
    fps: float | None = None,
    window: str | tuple[float, float] = "default",
    invert: bool = False,
    style: str = "outline",
    opacity: float = 0.5,
    frames_range: tuple[int, int] | None = None,
    name: str = "out_path",
) -> Path:
    """Write the overlay cine as an MP4 (MPEG-4 Part 2, ``mp4v``), atomically.

    Parameters
    ----------
    runs, frames, window, invert, style, opacity, frames_range
        As :func:`export_png_frames`.
    out_path : path-like
        A ``.mp4`` file; its parent must exist. An existing file is replaced only when the
        new one is complete.
    fps : float or None
        Frames per second; None: the sequence's frame rate (from its frame time), else 15.
    name : str
        The parameter that named `out_path` in messages (the CLI passes ``--mp4``).

    Returns
    -------
    Path
        `out_path`.

    Raises
    ------
    mrc.io.OutputError
        Not a ``.mp4`` name, cannot be written, the encoder is not available in this OpenCV
        build, or the file read back has the wrong frame count or size (nothing is left
        behind).
    mrc.errors.InputError
        As :func:`prepare_export`, or a bad `fps`.
    """
    out = Path(out_path)
    shown = display_text(os.fspath(out))
    if out.suffix.lower() != ".mp4":
        raise OutputError(f"{shown}: {name}: expected a .mp4 file name, got "
                          f"{out.suffix or 'no extension'!r}; name it NAME.mp4")
    out = check_output_file(out, inputs=_inputs_of(runs, frames), name=name)
    rate = _fps_of(frames, fps)
    plan = _plan(runs, frames, dict(window=window, invert=invert, style=style,
                                    opacity=opacity, frames_range=frames_range))
    first = plan.render(plan.indices[0])
    h, w = first.shape[:2]
    # MPEG-4 needs even sizes: pad one black row/column rather than rescale.
    ph, pw = h + h % 2, w + w % 2
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{out.name[:64]}.", suffix=".tmp.mp4",
                                        dir=out.parent)
        os.close(fd)
    except OSError as exc:
        raise write_error(out, exc, name=name) from exc
    tmp = Path(tmp_name)
    try:
        writer = cv2.VideoWriter(os.fspath(tmp), cv2.VideoWriter_fourcc(*MP4_FOURCC), rate,
                                 (pw, ph), True)
        if not writer.isOpened():
            raise OutputError(
                f"{shown}: OpenCV {cv2.__version__} cannot open its MPEG-4 ('{MP4_FOURCC}') "
                "video encoder; export PNG frames instead (--png DIR)"
            )
        try:
            canvas = np.zeros((ph, pw, 3), np.uint8)
            for i in plan.indices:
                canvas[:h, :w] = plan.render(i) if i != plan.indices[0] else first
                writer.write(canvas[:, :, ::-1].copy())
        finally:
            writer.release()
        n, size = _read_back(tmp)
        if n != len(plan.indices) or size != (pw, ph):
            raise OutputError(
                f"{shown}: the MP4 written reads back as {n} frames of {size[0]}x{size[1]}, "
                f"expected {len(plan.indices)} of {pw}x{ph} (disk full, or a broken OpenCV "
                "video build?); nothing was written; export PNG frames instead (--png DIR)"
            )
        os.replace(tmp, out)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError) and not isinstance(exc, MRCError):
            raise write_error(out, exc, name=name) from exc
        raise
    return out


def _read_back(path: Path) -> tuple[int, tuple[int, int]]:
    """Frames decoded and (width, height) of a video file."""
    cap = cv2.VideoCapture(os.fspath(path))
    try:
        n, size = 0, (0, 0)
        while True:
            ok, img = cap.read()
            if not ok:
                break
            n += 1
            size = (img.shape[1], img.shape[0])
        return n, size
    finally:
        cap.release()
