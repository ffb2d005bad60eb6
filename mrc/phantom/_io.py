"""Phantom folders: ``write_phantom`` and ``load_truth`` (format in docs/ARCHITECTURE.md)."""

from __future__ import annotations

import json
import os
import pathlib
import re
import shutil
import uuid
import zipfile
from dataclasses import dataclass

import cv2
import numpy as np

from mrc.errors import InputError, SequenceError
from mrc.phantom._phantom import Phantom

__all__ = [
    "FORMAT",
    "VERSION",
    "Truth",
    "check_phantom_folder",
    "is_phantom_folder",
    "load_truth",
    "write_phantom",
]

FORMAT = "mrc-phantom"
VERSION = 1
_FRAME_RE = re.compile(r"^frame_(\d{4,})\.png$")
_PHANTOM_FILES = frozenset({"mask.png", "fov.png", "truth.npz", "meta.json"})


@dataclass(frozen=True)
class Truth:
    """Ground truth of a phantom folder.

    Attributes
    ----------
    masks : ndarray, shape (T, H, W), bool
        Vessel mask in every frame.
    displacement : ndarray, shape (T, H, W, 2), float32
        Forward displacement reference -> frame, ``(dx, dy)`` at reference pixel
        ``[row, col]``.
    reference : int
    contrast_frames : tuple of int
    pixel_spacing_mm : float
    frame_time_ms : float
    heart_rate_bpm : float or None
        Mean heart rate of a beating phantom; None when it does not beat.
    r_wave_frames : tuple of int
        0-based frames where an R wave falls; empty when it does not beat.
    """

    masks: np.ndarray
    displacement: np.ndarray
    reference: int
    contrast_frames: tuple[int, ...]
    pixel_spacing_mm: float
    frame_time_ms: float
    heart_rate_bpm: float | None = None
    r_wave_frames: tuple[int, ...] = ()


def _png(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise SequenceError("write_phantom: cv2.imencode failed to encode a PNG")
    return buf.tobytes()


def _is_phantom_file(name: str) -> bool:
    """A file :func:`write_phantom` writes (or an earlier, longer phantom's frame)."""
    return name in _PHANTOM_FILES or _FRAME_RE.match(name) is not None


def is_phantom_folder(folder: str | os.PathLike[str]) -> bool:
    """Whether `folder` is a phantom folder: its ``meta.json`` says ``format: "mrc-phantom"``.

    The one test of a phantom folder (the batch's walk, the suite's folders, the truth
    beside a run, the writer's refusal to replace anything else use it); False for a
    file, a missing folder or an unreadable ``meta.json``.
    """
    try:
        meta = json.loads((pathlib.Path(folder) / "meta.json").read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False
    return isinstance(meta, dict) and meta.get("format") == FORMAT


def check_phantom_folder(out_dir: str | os.PathLike[str]) -> pathlib.Path:
    """Check that :func:`write_phantom` may write ``out_dir``, before any work.

    It may: be missing, be an empty folder, or be a phantom folder (its ``meta.json`` has
    ``format: "mrc-phantom"``), which the new phantom then replaces.

    Parameters
    ----------
    out_dir : str or PathLike

    Returns
    -------
    pathlib.Path
        ``out_dir``.

    Raises
    ------
    mrc.errors.InputError
        ``out_dir`` is a file, or a non-empty folder that is not a phantom folder (its
        files are never touched).

    Examples
    --------
    >>> import tempfile
    >>> check_phantom_folder(pathlib.Path(tempfile.mkdtemp()) / "new").name
    'new'
    """
    out = pathlib.Path(out_dir)
    if not (out.exists() or out.is_symlink()):
        return out
    if not out.is_dir():
        raise InputError(f"out_dir: {out} exists and is not a folder; give a new folder, an "
                         "empty one or a phantom folder to replace", param="out_dir")
    if any(out.iterdir()) and not is_phantom_folder(out):
        raise InputError(f"out_dir: {out} is a folder that is neither empty nor a phantom "
                         f"folder (no meta.json of format {FORMAT!r}); nothing was written; "
                         "give a new or empty folder", param="out_dir")
    return out


def _write_files(phantom: Phantom, folder: pathlib.Path) -> None:
    """Every file of a phantom folder into ``folder`` (which exists), ``meta.json`` last."""
    n = phantom.frames.shape[0]
    for i in range(n):
        (folder / f"frame_{i:04d}.png").write_bytes(_png(phantom.frames[i]))
    (folder / "mask.png").write_bytes(_png(phantom.reference_mask.astype(np.uint8) * 255))
    (folder / "fov.png").write_bytes(_png(phantom.fov_mask.astype(np.uint8) * 255))
    with open(folder / "truth.npz", "wb") as fh:
        np.savez_compressed(fh, masks=phantom.true_masks.astype(np.uint8),
                            displacement=phantom.true_displacement.astype(np.float32))
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "pixel_spacing_mm": phantom.pixel_spacing_mm,
        "frame_time_ms": phantom.frame_time_ms,
        "reference": phantom.reference,
        "contrast_frames": list(phantom.contrast_frames),
        "seed": phantom.seed,
        "realistic": phantom.realistic,
        "size": phantom.size,
        "n_frames": n,
    }
    if phantom.real_background:
        meta["real_background"] = True
    if phantom.heart_rate_bpm is not None:
        meta["heart_rate_bpm"] = phantom.heart_rate_bpm
        meta["r_wave_frames"] = list(phantom.r_wave_frames)
    (folder / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")


def _sibling(out: pathlib.Path, kind: str) -> pathlib.Path:
    """A new, empty hidden folder next to ``out`` (``.NAME.<random>.<kind>``)."""
    path = out.parent / f".{out.name}.{uuid.uuid4().hex[:12]}.{kind}"
    path.mkdir()
    return path


def _replace_folder(new: pathlib.Path, out: pathlib.Path) -> None:
    """Put the folder ``new`` in the place of the phantom folder ``out``.

    The previous phantom is renamed aside, ``new`` renamed into place (the previous one is
    put back if that fails), then the files the user added to the previous folder are
    moved into the new one and the rest of the previous phantom is removed (kept, and named
    in the error, if a file cannot be moved).
    """
    old = _sibling(out, "old")
    try:
        os.replace(out, old)
    except BaseException:
        old.rmdir()
        raise
    try:
        os.replace(new, out)
    except BaseException:
        os.replace(old, out)
        raise
    try:
        for entry in old.iterdir():
            if not _is_phantom_file(entry.name):
                os.replace(entry, out / entry.name)
    except OSError as exc:
        from mrc.io.paths import OutputError, os_error_message

        raise OutputError(f"out_dir: the new phantom is in {out}, but the files added to the "
                          f"previous one could not all be moved back; they are in {old} "
                          f"({os_error_message(exc)})") from exc
    shutil.rmtree(old, ignore_errors=True)


def write_phantom(phantom: Phantom, out_dir: str | os.PathLike[str]) -> pathlib.Path:
    """Write a phantom as a folder readable by ``mrc.io.load_sequence`` and ``load_truth``.

    Writes ``frame_0000.png``... (8-bit), ``mask.png`` (reference vessel mask, 0/255),
    ``fov.png`` (collimator mask, 0/255), ``truth.npz`` (``masks`` uint8 (T, H, W),
    ``displacement`` float32 (T, H, W, 2)) and, last, ``meta.json`` (with
    ``"real_background": true`` when the frames were drawn on a real background, and
    ``"heart_rate_bpm"`` and ``"r_wave_frames"`` (0-based) when the phantom beats).

    The folder appears whole or not at all: the files are written into a temporary
    sibling folder (``.NAME.<random>.partial``), which is renamed to ``out_dir`` at the end
    and removed on any failure. A previous phantom folder at ``out_dir`` is replaced as a
    whole (its frames, masks, truth and meta; files the user added there, such as a run,
    are kept); for the instant between the two renames it sits at ``.NAME.<random>.old``.
    A folder that is neither empty nor a phantom folder is refused
    (:func:`check_phantom_folder`).

    Parameters
    ----------
    phantom : Phantom
    out_dir : str or PathLike
        Created (with parents) if missing.

    Returns
    -------
    pathlib.Path
        ``out_dir``.

    Raises
    ------
    mrc.errors.InputError
        ``out_dir`` is a file or a folder that is not a phantom folder.
    mrc.io.paths.OutputError
        The files cannot be written (disk full, read-only, permission); nothing was
        written and a previous phantom folder is unchanged.
    """
    from mrc.io.paths import OutputError, write_error

    out = check_phantom_folder(out_dir)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = _sibling(out, "partial")
    except OSError as exc:
        raise write_error(out, exc, name="out_dir") from exc
    try:
        _write_files(phantom, tmp)
        if out.is_dir() and any(out.iterdir()):
            _replace_folder(tmp, out)
        else:
            os.replace(tmp, out)  # a missing or empty folder: one rename
    except OutputError:
        raise
    except OSError as exc:
        raise write_error(out, exc, name="out_dir") from exc
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def load_truth(folder: str | os.PathLike[str]) -> Truth:
    """Read ``truth.npz`` and ``meta.json`` of a folder written by :func:`write_phantom`.

    Parameters
    ----------
    folder : str or PathLike

    Returns
    -------
    Truth

    Raises
    ------
    mrc.errors.SequenceError
        A file is missing or garbled (the message names it).
    """
    folder = pathlib.Path(folder)
    meta_path = folder / "meta.json"
    truth_path = folder / "truth.npz"
    try:
        meta = json.loads(meta_path.read_text())
    except FileNotFoundError:
        raise SequenceError(f"load_truth: {meta_path} is missing; not a phantom folder "
                            "(write one with `mrc phantom OUT_DIR`)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SequenceError(f"load_truth: {meta_path} is not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise SequenceError(f"load_truth: {meta_path} has format "
                            f"{meta.get('format') if isinstance(meta, dict) else meta!r}, "
                            f"expected {FORMAT!r}")
    if meta.get("version") != VERSION:
        raise SequenceError(f"load_truth: {meta_path} has version {meta.get('version')!r}, "
                            f"this reader supports {VERSION}")
    try:
        with np.load(truth_path) as z:
            masks = z["masks"]
            displacement = z["displacement"]
    except FileNotFoundError:
        raise SequenceError(f"load_truth: {truth_path} is missing") from None
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as exc:
        raise SequenceError(f"load_truth: {truth_path} is garbled ({exc})") from None
    if (masks.ndim != 3 or displacement.shape != (*masks.shape, 2)
            or displacement.dtype != np.float32):
        raise SequenceError(f"load_truth: {truth_path} holds masks {masks.shape} and "
                            f"displacement {displacement.shape} {displacement.dtype}; expected "
                            "(T, H, W) and (T, H, W, 2) float32")
    try:
        reference = int(meta["reference"])
        contrast_frames = tuple(int(i) for i in meta["contrast_frames"])
        spacing = float(meta["pixel_spacing_mm"])
        frame_time = float(meta["frame_time_ms"])
        heart_rate = meta.get("heart_rate_bpm")
        heart_rate = None if heart_rate is None else float(heart_rate)
        r_waves = tuple(int(i) for i in meta.get("r_wave_frames", ()))
    except (KeyError, TypeError, ValueError) as exc:
        raise SequenceError(f"load_truth: {meta_path} lacks or garbles a field ({exc})") from None
    if not 0 <= reference < masks.shape[0]:
        raise SequenceError(f"load_truth: {meta_path} reference {reference} is outside "
                            f"0..{masks.shape[0] - 1}")
    if any(not 0 <= i < masks.shape[0] for i in r_waves):
        raise SequenceError(f"load_truth: {meta_path} r_wave_frames {list(r_waves)} fall "
                            f"outside 0..{masks.shape[0] - 1}")
    return Truth(masks=masks.astype(bool), displacement=displacement, reference=reference,
                 contrast_frames=contrast_frames, pixel_spacing_mm=spacing,
                 frame_time_ms=frame_time, heart_rate_bpm=heart_rate, r_wave_frames=r_waves)
