"""Phantom folders: ``write_phantom`` and ``load_truth`` (format in docs/ARCHITECTURE.md)."""

from __future__ import annotations

import io
import json
import os
import pathlib
import re
import tempfile
import zipfile
from dataclasses import dataclass

import cv2
import numpy as np

from mrc.errors import SequenceError
from mrc.phantom._phantom import Phantom

__all__ = ["FORMAT", "VERSION", "Truth", "load_truth", "write_phantom"]

FORMAT = "mrc-phantom"
VERSION = 1
_FRAME_RE = re.compile(r"^frame_(\d{4,})\.png$")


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
    """

    masks: np.ndarray
    displacement: np.ndarray
    reference: int
    contrast_frames: tuple[int, ...]
    pixel_spacing_mm: float
    frame_time_ms: float


def _atomic_write(path: pathlib.Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _png(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise SequenceError("write_phantom: cv2.imencode failed to encode a PNG")
    return buf.tobytes()


def write_phantom(phantom: Phantom, out_dir: str | os.PathLike[str]) -> pathlib.Path:
    """Write a phantom as a folder readable by ``mrc.io.load_sequence`` and ``load_truth``.

    Writes ``frame_0000.png``... (8-bit), ``mask.png`` (reference vessel mask, 0/255),
    ``fov.png`` (collimator mask, 0/255), ``truth.npz`` (``masks`` uint8 (T, H, W),
    ``displacement`` float32 (T, H, W, 2)) and, last, ``meta.json`` (with
    ``"real_background": true`` when the frames were drawn on a real background). Each
    file is written under a temporary name in the folder and renamed into place, so no file
    is ever half-written. Frame files of an earlier, longer phantom in the folder are removed.

    Parameters
    ----------
    phantom : Phantom
    out_dir : str or PathLike
        Created (with parents) if missing.

    Returns
    -------
    pathlib.Path
        ``out_dir``.
    """
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    n = phantom.frames.shape[0]
    for i in range(n):
        _atomic_write(out / f"frame_{i:04d}.png", _png(phantom.frames[i]))
    for p in out.iterdir():
        m = _FRAME_RE.match(p.name)
        if m and int(m.group(1)) >= n:
            p.unlink()
    _atomic_write(out / "mask.png", _png(phantom.reference_mask.astype(np.uint8) * 255))
    _atomic_write(out / "fov.png", _png(phantom.fov_mask.astype(np.uint8) * 255))
    buf = io.BytesIO()
    np.savez_compressed(buf, masks=phantom.true_masks.astype(np.uint8),
                        displacement=phantom.true_displacement.astype(np.float32))
    _atomic_write(out / "truth.npz", buf.getvalue())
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
    _atomic_write(out / "meta.json", (json.dumps(meta, indent=2) + "\n").encode())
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
    except (KeyError, TypeError, ValueError) as exc:
        raise SequenceError(f"load_truth: {meta_path} lacks or garbles a field ({exc})") from None
    if not 0 <= reference < masks.shape[0]:
        raise SequenceError(f"load_truth: {meta_path} reference {reference} is outside "
                            f"0..{masks.shape[0] - 1}")
    return Truth(masks=masks.astype(bool), displacement=displacement, reference=reference,
                 contrast_frames=contrast_frames, pixel_spacing_mm=spacing,
                 frame_time_ms=frame_time)
