"""Non-DICOM sources: image files and folders, videos, .npy/.npz arrays, masks."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from mrc.errors import MRCError
from mrc.io._common import _describe, _error, _natural_key

__all__ = [
    "IMAGE_EXTENSIONS",
    "VIDEO_EXTENSIONS",
    "check_mask",
    "load_mask",
    "read_array",
    "read_image_files",
    "read_video",
]

IMAGE_EXTENSIONS = frozenset({".png", ".tif", ".tiff"})
VIDEO_EXTENSIONS = frozenset({".mp4", ".avi", ".mov"})
_ARRAY_KINDS = "uif"  # unsigned, signed, float; never bool/complex/object


def _grey(img: np.ndarray, path: Path) -> np.ndarray:
    """A decoded image as (H, W): colour only if its three channels are equal."""
    if img.ndim == 2:
        return img
    if img.ndim == 3 and img.shape[2] == 1:
        return img[:, :, 0]
    if img.ndim == 3 and img.shape[2] in (3, 4):
        b, g, r = img[:, :, 0], img[:, :, 1], img[:, :, 2]
        if np.array_equal(b, g) and np.array_equal(b, r):
            return b.copy()
        raise _error(
            path,
            f"colour image ({img.shape[2]} channels that differ) where grey levels are expected",
            "export the frames as grey-level images",
        )
    raise _error(path, f"unsupported image shape {img.shape}")


def _decode_images(path: Path) -> list[np.ndarray]:
    """All pages of an image file at full bit depth (IMREAD_UNCHANGED), as (H, W)."""
    try:
        buf = np.fromfile(path, np.uint8)  # robust to non-ASCII paths, unlike cv2.imread
    except OSError as exc:
        raise _error(path, f"cannot read file ({_describe(exc)})") from exc
    try:
        pages: list[np.ndarray] = []
        if path.suffix.lower() in (".tif", ".tiff"):
            ok, multi = cv2.imdecodemulti(buf, cv2.IMREAD_UNCHANGED)
            if ok:
                pages = list(multi)
        if not pages:
            img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
            if img is not None:
                pages = [img]
    except cv2.error as exc:
        raise _error(path, f"cannot decode image ({_describe(exc)})") from exc
    if not pages:
        raise _error(path, "cannot decode image (corrupt or unsupported encoding)")
    return [_grey(p, path) for p in pages]


def read_image_files(paths: list[Path]) -> np.ndarray:
    """Stack grey-level PNG/TIFF files (in the given order) into (T, H, W).

    Parameters
    ----------
    paths : list of Path
        Image files; a multi-page TIFF contributes all its pages.

    Returns
    -------
    ndarray, shape (T, H, W)
        dtype as stored (uint8, uint16, float32...).

    Raises
    ------
    SequenceError
        A file cannot be decoded, is colour, or differs in size/dtype from the first.
    """
    frames: list[np.ndarray] = []
    first: Path | None = None
    for p in paths:
        for img in _decode_images(p):
            if frames and (img.shape != frames[0].shape or img.dtype != frames[0].dtype):
                raise _error(
                    p.parent,
                    f"frames of different sizes: {first.name if first else '?'} is "
                    f"{frames[0].shape} {frames[0].dtype} but {p.name} is {img.shape} "
                    f"{img.dtype}",
                    "put one cine (one image size) per folder",
                )
            if first is None:
                first = p
            frames.append(img)
    return np.stack(frames, axis=0)


def read_video(path: Path) -> tuple[np.ndarray, float | None]:
    """Read a video into grey-level uint8 frames.

    Parameters
    ----------
    path : Path
        .mp4, .avi or .mov file readable by ``cv2.VideoCapture``.

    Returns
    -------
    frames : ndarray, shape (T, H, W), uint8
        Channel 0 when the three channels are equal, else ``cv2.COLOR_BGR2GRAY``.
    frame_time_ms : float or None
        ``1000 / CAP_PROP_FPS`` when the container states a frame rate.
    """
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise _error(
                path,
                "cannot open video",
                "check the file, or convert it to .avi (MJPG) or a folder of PNG frames",
            )
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        frames: list[np.ndarray] = []
        while True:
            ok, img = cap.read()
            if not ok or img is None:
                break
            if img.ndim == 3 and img.shape[2] >= 3:
                b, g, r = img[:, :, 0], img[:, :, 1], img[:, :, 2]
                if np.array_equal(b, g) and np.array_equal(b, r):
                    grey = b.copy()
                else:
                    grey = cv2.cvtColor(img[:, :, :3], cv2.COLOR_BGR2GRAY)
            else:
                grey = img.reshape(img.shape[:2])
            if frames and grey.shape != frames[0].shape:
                raise _error(
                    path, f"frame {len(frames)} is {grey.shape}, frame 0 is {frames[0].shape}"
                )
            frames.append(grey.astype(np.uint8, copy=False))
    except MRCError:
        raise
    except cv2.error as exc:
        raise _error(path, f"cannot decode video ({_describe(exc)})") from exc
    finally:
        cap.release()
    if not frames:
        raise _error(path, "video has no readable frames", "check the file or its codec")
    frame_time = 1000.0 / fps if np.isfinite(fps) and 0.0 < fps < 10_000.0 else None
    return np.stack(frames, axis=0), frame_time


def read_array(path: Path) -> np.ndarray:
    """Read a (T, H, W) array from .npy, or .npz (key ``frames``, else its only array).

    Parameters
    ----------
    path : Path

    Returns
    -------
    ndarray, shape (T, H, W)
        dtype as stored (integer or float). Pickled objects are never loaded.
    """
    try:
        if path.suffix.lower() == ".npz":
            with np.load(path, allow_pickle=False) as data:
                keys = list(data.files)
                if "frames" in keys:
                    arr = data["frames"]
                elif len(keys) == 1:
                    arr = data[keys[0]]
                else:
                    raise _error(
                        path,
                        f"no 'frames' array among {len(keys)} arrays ({', '.join(keys[:8])})",
                        "save the cine under the key 'frames'",
                    )
        else:
            arr = np.load(path, allow_pickle=False)
    except MRCError:
        raise
    except Exception as exc:
        raise _error(path, f"cannot read array file ({_describe(exc)})") from exc
    if not isinstance(arr, np.ndarray) or arr.dtype.kind not in _ARRAY_KINDS:
        raise _error(path, f"array dtype {getattr(arr, 'dtype', '?')} is not numeric")
    if arr.ndim == 2:
        raise _error(
            path,
            f"array has shape {arr.shape}; (T, H, W) expected",
            "save a single image as shape (1, H, W)",
        )
    if arr.ndim != 3:
        raise _error(
            path,
            f"array has shape {arr.shape} ({arr.ndim}D); a (T, H, W) grey-level cine is "
            "expected, not a volume or colour stack",
        )
    if 0 in arr.shape:
        raise _error(path, f"array has shape {arr.shape}; no frames")
    return arr


def check_mask(
    mask: np.ndarray, frames_shape: tuple[int, ...], *, source: str = "mask"
) -> np.ndarray:
    """Check that a mask fits the frames; return it as bool (nonzero = True).

    Parameters
    ----------
    mask : ndarray, shape (H, W)
    frames_shape : tuple
        ``(T, H, W)`` or ``(H, W)`` of the frames.
    source : str
        Name used in the error message (file or parameter).

    Returns
    -------
    ndarray, shape (H, W), bool
        A new array; `mask` is not modified.

    Raises
    ------
    SequenceError
        The mask is not 2D or its size differs from the frames' (both shapes named).

    Examples
    --------
    >>> import numpy as np
    >>> check_mask(np.ones((2, 3), np.uint8), (5, 2, 3)).dtype
    dtype('bool')
    """
    mask = np.asarray(mask)
    expected = tuple(int(v) for v in frames_shape[-2:])
    if mask.ndim != 2 or tuple(mask.shape) != expected:
        raise _error(
            source,
            f"mask shape {tuple(mask.shape)} differs from the frames' {expected} "
            f"(frames {tuple(frames_shape)})",
            "use a mask drawn on this sequence",
        )
    return mask != 0


def load_mask(path: Path | str, shape: tuple[int, ...]) -> np.ndarray:
    """Read a vessel mask image (nonzero = vessel) and check it against `shape`.

    Parameters
    ----------
    path : path-like
        PNG (or TIFF) mask; in a colour image any nonzero channel marks vessel.
    shape : tuple
        ``(T, H, W)`` or ``(H, W)`` of the frames.

    Returns
    -------
    ndarray, shape (H, W), bool

    Raises
    ------
    SequenceError
        Missing or unreadable file, size mismatch, or an empty mask.
    """
    path = Path(path)
    if not path.is_file():
        raise _error(path, "mask file does not exist")
    try:
        img = cv2.imdecode(np.fromfile(path, np.uint8), cv2.IMREAD_UNCHANGED)
    except (OSError, cv2.error) as exc:
        raise _error(path, f"cannot read mask ({_describe(exc)})") from exc
    if img is None:
        raise _error(path, "cannot decode mask image")
    if img.ndim == 3:
        img = np.any(img[:, :, :3] != 0, axis=2)
    mask = check_mask(img, shape, source=str(path))
    if not mask.any():
        raise _error(path, "mask is empty (no nonzero pixel)", "draw the vessels in white")
    return mask


def _list_files(folder: Path, suffixes: frozenset[str]) -> list[Path]:
    files = [
        p
        for p in folder.iterdir()
        if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in suffixes
    ]
    return sorted(files, key=lambda p: _natural_key(p.name))
