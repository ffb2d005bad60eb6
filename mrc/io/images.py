"""Non-DICOM sources: image files and folders, videos, .npy/.npz arrays, masks."""

from __future__ import annotations

import re
import warnings
import zipfile
from pathlib import Path

import cv2
import numpy as np

from mrc.errors import MRCError
from mrc.io._common import LOGGER, _describe, _error, _natural_key
from mrc.io._quiet import quiet_stderr
from mrc.io.limits import check_decoded_size, format_bytes, resolve_memory_limit
from mrc.io.paths import check_input_path

__all__ = [
    "IMAGE_EXTENSIONS",
    "NEAR_GREY_LEVELS",
    "VIDEO_EXTENSIONS",
    "check_mask",
    "image_format",
    "list_image_frames",
    "load_mask",
    "read_array",
    "read_image_files",
    "read_video",
]

IMAGE_EXTENSIONS = frozenset({".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp", ".gif"})
VIDEO_EXTENSIONS = frozenset({".mp4", ".avi", ".mov"})
_ARRAY_KINDS = "uif"  # unsigned, signed, float; never bool/complex/object

# Image format (family) of each extension: a folder holds frames of one format only.
_FORMAT_BY_SUFFIX = {
    ".png": "PNG",
    ".tif": "TIFF",
    ".tiff": "TIFF",
    ".jpg": "JPEG",
    ".jpeg": "JPEG",
    ".bmp": "BMP",
    ".gif": "GIF",
}
# Files that may hold several frames (multi-page TIFF, animated GIF).
_MULTI_PAGE_FORMATS = frozenset({"TIFF", "GIF"})
# Pillow's decompression-bomb guard: a frame above twice MAX_IMAGE_PIXELS (179 million
# pixels, 13 000 x 13 000) is refused from its header (an X-ray frame is at most 4096^2).
_BOMB_PIXELS = 2 * 89_478_485
_BOMB_SIZE = re.compile(r"\((\d+) pixels\)")

# Largest channel spread (max - min of B, G, R at any pixel, in 8-bit grey levels) still
# read as grey in a lossy file (JPEG, GIF): chroma quantisation of a grey image saved as
# colour leaves the channels a few levels apart. Lossless formats need equal channels.
NEAR_GREY_LEVELS = 8


def _sniff_format(buf: np.ndarray, path: Path) -> str | None:
    """The image format from the file's signature, else from its extension."""
    head = buf[:8].tobytes()
    if head.startswith(b"\xff\xd8\xff"):
        return "JPEG"
    if head.startswith((b"GIF87a", b"GIF89a")):
        return "GIF"
    if head.startswith(b"\x89PNG"):
        return "PNG"
    if head.startswith((b"II*\x00", b"MM\x00*")):
        return "TIFF"
    if head.startswith(b"BM"):
        return "BMP"
    return _FORMAT_BY_SUFFIX.get(path.suffix.lower())


def _grey(img: np.ndarray, path: Path, *, lossy: bool = False) -> np.ndarray:
    """A decoded image as (H, W) grey levels, or a :class:`SequenceError` if it is colour.

    Parameters
    ----------
    img : ndarray
        As decoded by OpenCV: (H, W), (H, W, 1), BGR (H, W, 3) or BGRA (H, W, 4).
    path : Path
        The file, named in error messages.
    lossy : bool
        The file is JPEG or GIF (lossy colour coding).

    Returns
    -------
    ndarray, shape (H, W)
        Same dtype as `img`.

    Notes
    -----
    A colour image is read as grey when its three channels are equal (channel 0 is
    returned, exactly), or, for an 8-bit lossy file (JPEG, GIF) only, when they differ by
    at most :data:`NEAR_GREY_LEVELS` grey levels at every pixel; it is then converted to
    the ITU-R BT.601 luma ``Y = 0.299 R + 0.587 G + 0.114 B`` rounded to the nearest
    integer (``cv2.COLOR_BGR2GRAY``), the luminance a JPEG encoder stores. Any larger
    difference is refused as colour. An alpha channel must be fully opaque.
    """
    if img.ndim == 2:
        return img
    if img.ndim == 3 and img.shape[2] == 1:
        return img[:, :, 0]
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise _error(path, f"unsupported image shape {img.shape}")
    if img.shape[2] == 4:
        opaque = np.iinfo(img.dtype).max if img.dtype.kind in "ui" else 1.0
        alpha = img[:, :, 3]
        if not np.all(alpha == opaque):
            n = int(np.count_nonzero(alpha != opaque))
            raise _error(
                path,
                f"image has transparent pixels ({n} of {alpha.size} not fully opaque) where "
                "opaque grey levels are expected",
                "export the frames as grey-level images without transparency",
            )
    b, g, r = img[:, :, 0], img[:, :, 1], img[:, :, 2]
    if np.array_equal(b, g) and np.array_equal(b, r):
        return b.copy()
    if img.dtype.kind in "ui":
        bgr = img[:, :, :3]
        spread = int((bgr.max(axis=2).astype(np.int64) - bgr.min(axis=2)).max())
        if lossy and img.dtype == np.uint8 and spread <= NEAR_GREY_LEVELS:
            LOGGER.debug(
                "%s: near-grey colour image (channels within %d levels) read as BT.601 luma",
                path,
                spread,
            )
            return cv2.cvtColor(np.ascontiguousarray(bgr), cv2.COLOR_BGR2GRAY)
        limit = (
            f"; up to {NEAR_GREY_LEVELS} is read as grey in 8-bit JPEG/GIF"
            if lossy
            else "; a lossless image must have equal channels"
        )
        found = f"R, G, B channels that differ by up to {spread} grey levels{limit}"
    else:
        found = "R, G, B channels that differ"
    raise _error(
        path,
        f"colour image ({found}) where grey levels are expected",
        "export the frames as grey-level images",
    )


def _limit(memory_limit: int | str | tuple[int, str] | None) -> tuple[int, str]:
    if isinstance(memory_limit, tuple):
        return memory_limit
    return resolve_memory_limit(memory_limit)


def _image_header(path: Path) -> tuple[int, int, int, int, int] | None:
    """``(width, height, channels, bytes per sample, pages)`` from the file's header.

    Read by Pillow, which parses the header only. None when Pillow cannot read it (the
    decoder then decides). A frame above Pillow's decompression-bomb guard is refused.
    """
    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as im:
                width, height = (int(v) for v in im.size)
                mode = im.mode
                pages = int(getattr(im, "n_frames", 1) or 1)
    except Image.DecompressionBombError as exc:
        m = _BOMB_SIZE.search(str(exc))
        count = f"{int(m.group(1)):,} pixels" if m else f"more than {_BOMB_PIXELS:,} pixels"
        raise _error(
            path,
            f"image header declares a frame of {count}, above the {_BOMB_PIXELS:,}-pixel "
            "guard against decompression bombs (no X-ray frame is that large)",
            "check the file; export the frames at their acquired size",
        ) from None
    except Exception:  # not readable by Pillow: OpenCV decides (its own 2^30-pixel guard)
        return None
    if width * height > _BOMB_PIXELS:
        raise _error(
            path,
            f"image header declares a frame of {width}x{height} pixels, above the "
            f"{_BOMB_PIXELS:,}-pixel guard against decompression bombs",
            "check the file; export the frames at their acquired size",
        )
    sample = 2 if mode.startswith("I;16") else 4 if mode in ("I", "F") else 1
    channels = 4 if mode in ("P", "PA", "RGBA", "CMYK", "LA") else len(mode) if mode in (
        "RGB", "YCbCr", "LAB", "HSV") else 1
    return width, height, channels, sample, max(pages, 1)


def _read_bounded(path: Path, limit: tuple[int, str]) -> np.ndarray:
    """The bytes of a regular file, refused (from its size) above the memory limit."""
    check_input_path(path)
    try:
        size = path.stat().st_size
        if size > limit[0]:
            check_decoded_size(path, size, what=f"a file of {format_bytes(size)}", limit=limit)
        return np.fromfile(path, np.uint8)  # robust to non-ASCII paths, unlike cv2.imread
    except OSError as exc:
        raise _error(path, f"cannot read file ({_describe(exc)})", "check the file") from exc


def _decode_gif_pillow(buf: np.ndarray, path: Path) -> list[np.ndarray]:
    """All frames of a GIF as BGRA with Pillow (fallback), or [] if Pillow is absent."""
    try:
        from PIL import Image, ImageSequence
    except ImportError:
        return []
    import io

    try:
        with Image.open(io.BytesIO(buf.tobytes()), formats=["GIF"]) as im:
            return [
                cv2.cvtColor(np.asarray(frame.convert("RGBA")), cv2.COLOR_RGBA2BGRA)
                for frame in ImageSequence.Iterator(im)
            ]
    except Exception as exc:  # Pillow raises many types on corrupt data
        raise _error(path, f"cannot decode GIF ({_describe(exc)})") from exc


def _decode_images(
    path: Path, memory_limit: int | str | tuple[int, str] | None = None, *,
    header_checked: bool = False,
) -> list[np.ndarray]:
    """All pages of an image file at full bit depth (IMREAD_UNCHANGED), as (H, W).

    A multi-page TIFF gives all its pages and an animated GIF all its frames (composited
    as displayed), both with ``cv2.imdecodemulti``; when this OpenCV build has no GIF
    decoder, Pillow decodes the GIF if it is installed. Colour is handled by :func:`_grey`.
    The header is read first (unless `header_checked`): a decompression bomb or a file
    above the memory limit is refused before decoding.
    """
    limit = _limit(memory_limit)
    check_input_path(path)
    if not header_checked:
        head = _image_header(path)
        if head is not None:
            w, h, c, b, pages = head
            check_decoded_size(
                path, 2 * w * h * c * b * pages,
                what=f"{pages} page(s) of {w}x{h} x {c} channel(s) x {8 * b} bits "
                "(decoded, then grey)",
                limit=limit,
            )
    buf = _read_bounded(path, limit)
    fmt = _sniff_format(buf, path)
    try:
        pages: list[np.ndarray] = []
        with quiet_stderr(path):
            if fmt in _MULTI_PAGE_FORMATS:
                ok, multi = cv2.imdecodemulti(buf, cv2.IMREAD_UNCHANGED)
                if ok:
                    pages = list(multi)
            if not pages:
                img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
                if img is not None:
                    pages = [img]
    except cv2.error as exc:
        raise _error(
            path, f"cannot decode image ({_describe(exc)})",
            "the file is damaged or not an image; export it again",
        ) from exc
    if not pages and fmt == "GIF":
        pages = _decode_gif_pillow(buf, path)
        if not pages:
            raise _error(
                path,
                "cannot decode GIF (this OpenCV build has no GIF decoder and Pillow is not "
                "installed)",
                "pip install pillow, or convert the GIF to a folder of PNG frames",
            )
    if not pages:
        raise _error(
            path, "cannot decode image (corrupt or unsupported encoding)",
            "the file is damaged or not an image; export it again (PNG or TIFF)",
        )
    lossy = fmt in ("JPEG", "GIF")
    return [_grey(p, path, lossy=lossy) for p in pages]


def read_image_files(
    paths: list[Path], *, memory_limit: int | str | tuple[int, str] | None = None
) -> np.ndarray:
    """Stack grey-level image files (in the given order) into (T, H, W).

    Parameters
    ----------
    paths : list of Path
        PNG, TIFF, JPEG, BMP or GIF files; a multi-page TIFF contributes all its pages and
        an animated GIF all its frames.
    memory_limit : int, str or None
        Bytes the frames may take (see :mod:`mrc.io.limits`). Every header is read first:
        the declared frames (and the largest file decoded at once) are checked against it,
        and a frame above Pillow's decompression-bomb guard is refused, before any decode.

    Returns
    -------
    ndarray, shape (T, H, W)
        dtype as stored (uint8, uint16, float32...); JPEG, BMP and GIF give uint8.

    Raises
    ------
    SequenceError
        A file cannot be decoded, is colour or transparent, or differs in size/dtype from
        the first; the declared frames exceed the memory limit.

    Notes
    -----
    Grey or colour (see :func:`_grey`): a 3- or 4-channel image is grey when its channels
    are equal. An 8-bit JPEG or GIF whose B, G, R differ by at most
    :data:`NEAR_GREY_LEVELS` (8) grey levels at every pixel, as lossy coding leaves a grey
    image saved as colour, is read as its BT.601 luma ``0.299 R + 0.587 G + 0.114 B``
    (rounded). Anything else with differing channels is refused as colour; so is an image
    with a transparent pixel. A GIF's palette indices become the grey levels of their
    palette entries.
    """
    limit = _limit(memory_limit)
    heads = []
    for p in paths:
        check_input_path(p)
        heads.append(_image_header(p))
    n_pages = None
    if paths and all(h is not None for h in heads):
        n_pages = sum(hd[4] for hd in heads)
        out_bytes = sum(hd[0] * hd[1] * hd[3] * hd[4] for hd in heads)
        # The stack, plus the largest file decoded at once (all channels) with its grey copy.
        peak_file = max(hd[0] * hd[1] * hd[4] * hd[3] * (hd[2] + 1) for hd in heads)
        w, h, _, b, _ = heads[0]
        where = paths[0] if len(paths) == 1 else paths[0].parent
        check_decoded_size(
            where, out_bytes + peak_file,
            what=f"{n_pages} frame(s) of {w}x{h} x {8 * b} bits ({len(paths)} file(s))",
            limit=limit,
        )
    frames: list[np.ndarray] = []
    stack: np.ndarray | None = None
    count = 0
    first: Path | None = None
    ref_shape: tuple[int, ...] = ()
    ref_dtype = None
    for p in paths:
        for img in _decode_images(p, limit, header_checked=True):
            if count and (img.shape != ref_shape or img.dtype != ref_dtype):
                raise _error(
                    p.parent,
                    f"frames of different sizes: {first.name if first else '?'} is "
                    f"{ref_shape} {ref_dtype} but {p.name} is {img.shape} {img.dtype}",
                    "put one cine (one image size) per folder",
                )
            if first is None:
                first, ref_shape, ref_dtype = p, img.shape, img.dtype
                if n_pages is not None:
                    stack = np.empty((n_pages, *img.shape), img.dtype)
            if stack is not None and count < stack.shape[0]:
                stack[count] = img
            else:
                if stack is not None:  # more pages than the headers said: list from here
                    frames = list(stack)
                    stack = None
                frames.append(img)
                if not n_pages:
                    check_decoded_size(
                        p.parent, img.nbytes * len(frames) * 2,
                        what=f"{len(frames)} frames of {img.shape[1]}x{img.shape[0]}",
                        limit=limit,
                    )
            count += 1
    if stack is not None:
        return stack[:count] if count < stack.shape[0] else stack
    return np.stack(frames, axis=0)


def image_format(path: Path) -> str:
    """The image format a file's extension names.

    Parameters
    ----------
    path : Path

    Returns
    -------
    str
        ``"PNG"``, ``"TIFF"``, ``"JPEG"``, ``"BMP"`` or ``"GIF"`` (``.jpg``/``.jpeg`` and
        ``.tif``/``.tiff`` are one format); otherwise the extension in capitals.

    Examples
    --------
    >>> image_format(Path("frame10.JPEG"))
    'JPEG'
    """
    return _FORMAT_BY_SUFFIX.get(path.suffix.lower(), path.suffix.lower().lstrip(".").upper())


def list_image_frames(folder: Path) -> list[Path]:
    """The image files of a folder in natural name order, all of one format.

    Parameters
    ----------
    folder : Path

    Returns
    -------
    list of Path
        PNG, TIFF, JPEG, BMP or GIF files (not hidden), ``frame2`` before ``frame10``;
        ``.jpg``/``.jpeg`` and ``.tif``/``.tiff`` count as one format. Empty if none.

    Raises
    ------
    SequenceError
        The folder mixes image formats (e.g. PNG and JPEG): one cine is one format, and a
        stray file (a snapshot, a thumbnail) must not slip in as a frame.
    """
    files = _list_files(folder, IMAGE_EXTENSIONS)
    counts: dict[str, list[Path]] = {}
    for f in files:
        counts.setdefault(image_format(f), []).append(f)
    if len(counts) > 1:
        parts = ", ".join(
            f"{len(v)} {k} ({v[0].name}{', ...' if len(v) > 1 else ''})"
            for k, v in sorted(counts.items(), key=lambda kv: -len(kv[1]))
        )
        raise _error(
            folder,
            f"mixed image formats in one folder: {parts}; one format is expected",
            "keep the frames of one cine, in one format, alone in the folder",
        )
    return files


def read_video(
    path: Path, *, memory_limit: int | str | tuple[int, str] | None = None
) -> tuple[np.ndarray, float | None]:
    """Read a video into grey-level uint8 frames.

    Parameters
    ----------
    path : Path
        .mp4, .avi or .mov file readable by ``cv2.VideoCapture``.
    memory_limit : int, str or None
        Bytes the frames may take (see :mod:`mrc.io.limits`): the container's declared
        frame count and size are checked before reading, and the frames read so far after
        each frame (a count may be missing or wrong).

    Returns
    -------
    frames : ndarray, shape (T, H, W), uint8
        Channel 0 when the three channels are equal, else ``cv2.COLOR_BGR2GRAY``.
    frame_time_ms : float or None
        ``1000 / CAP_PROP_FPS`` when the container states a frame rate.
    """
    limit = _limit(memory_limit)
    check_input_path(path)
    with quiet_stderr(path):
        cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise _error(
                path,
                "cannot open video",
                "check the file, or convert it to .avi (MJPG) or a folder of PNG frames",
            )
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        n_decl = cap.get(cv2.CAP_PROP_FRAME_COUNT)
        w_decl = cap.get(cv2.CAP_PROP_FRAME_WIDTH)
        h_decl = cap.get(cv2.CAP_PROP_FRAME_HEIGHT)
        if all(np.isfinite(v) and v > 0 for v in (n_decl, w_decl, h_decl)):
            n_decl, w_decl, h_decl = int(n_decl), int(w_decl), int(h_decl)
            # Each frame is decoded as BGR (3 bytes) before its grey copy is kept.
            check_decoded_size(
                path, n_decl * w_decl * h_decl + 4 * w_decl * h_decl,
                what=f"{n_decl} video frames of {w_decl}x{h_decl}", limit=limit,
            )
        frames: list[np.ndarray] = []
        while True:
            with quiet_stderr(path):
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
                    path, f"frame {len(frames)} is {grey.shape}, frame 0 is {frames[0].shape}",
                    "convert the video to one frame size",
                )
            frames.append(grey.astype(np.uint8, copy=False))
            # The list, then its stack: twice the frames read so far.
            check_decoded_size(
                path, 2 * grey.nbytes * len(frames),
                what=f"{len(frames)}+ video frames of {grey.shape[1]}x{grey.shape[0]}",
                limit=limit,
            )
    except MRCError:
        raise
    except cv2.error as exc:
        raise _error(
            path, f"cannot decode video ({_describe(exc)})",
            "check the file, or convert it to .avi (MJPG) or a folder of PNG frames",
        ) from exc
    finally:
        cap.release()
    if not frames:
        raise _error(path, "video has no readable frames", "check the file or its codec")
    frame_time = 1000.0 / fps if np.isfinite(fps) and 0.0 < fps < 10_000.0 else None
    return np.stack(frames, axis=0), frame_time


def _npy_header(fh) -> tuple[tuple[int, ...], np.dtype]:
    """Shape and dtype from a ``.npy`` header (nothing else is read)."""
    version = np.lib.format.read_magic(fh)
    if version == (1, 0):
        shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
    elif version == (2, 0):
        shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
    else:
        shape, _, dtype = np.lib.format._read_array_header(fh, version)
    return tuple(int(v) for v in shape), np.dtype(dtype)


def _check_array_header(path: Path, limit: tuple[int, str]) -> None:
    """Check the declared shape and dtype of a .npy (or the .npz's frames) before loading."""
    try:
        if path.suffix.lower() == ".npz":
            with zipfile.ZipFile(path) as zf:
                names = [n for n in zf.namelist() if n.endswith(".npy")]
                pick = "frames.npy" if "frames.npy" in names else names[0] if len(
                    names) == 1 else None
                if pick is None:
                    return  # read_array names the problem
                with zf.open(pick) as fh:
                    shape, dtype = _npy_header(fh)
        else:
            with open(path, "rb") as fh:
                shape, dtype = _npy_header(fh)
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, IndexError) as exc:
        raise _error(
            path, f"not a NumPy array file ({_describe(exc)})",
            "save the cine with numpy.save (.npy) or numpy.savez (.npz, key 'frames')",
        ) from exc
    if dtype.hasobject or dtype.kind not in _ARRAY_KINDS:
        raise _error(
            path, f"array dtype {dtype} is not numeric",
            "save the frames as an integer or float array",
        )
    n_bytes = int(np.prod(shape, dtype=np.float64) * dtype.itemsize)
    check_decoded_size(path, n_bytes, what=f"an array of shape {shape} {dtype}", limit=limit)


def read_array(
    path: Path, *, memory_limit: int | str | tuple[int, str] | None = None
) -> np.ndarray:
    """Read a (T, H, W) array from .npy, or .npz (key ``frames``, else its only array).

    Parameters
    ----------
    path : Path
    memory_limit : int, str or None
        Bytes the array may take (see :mod:`mrc.io.limits`), checked from its header
        before loading.

    Returns
    -------
    ndarray, shape (T, H, W)
        dtype as stored (integer or float). Pickled objects are never loaded.
    """
    check_input_path(path)
    _check_array_header(path, _limit(memory_limit))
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
        raise _error(
            path, f"cannot read array file ({_describe(exc)})",
            "the file is damaged; save the cine again with numpy.save",
        ) from exc
    if not isinstance(arr, np.ndarray) or arr.dtype.kind not in _ARRAY_KINDS:
        raise _error(
            path, f"array dtype {getattr(arr, 'dtype', '?')} is not numeric",
            "save the frames as an integer or float array",
        )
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
            "save one grey-level cine of shape (T, H, W)",
        )
    if 0 in arr.shape:
        raise _error(
            path, f"array has shape {arr.shape}; no frames",
            "save a cine with at least one frame of at least one pixel",
        )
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

    The file must be a regular file; its header's size is checked against `shape` before
    it is decoded.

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
    if not path.exists():
        raise _error(path, "mask file does not exist", "check the path of the mask")
    check_input_path(path, name="mask")
    if not path.is_file():
        raise _error(path, "mask is a folder, not an image file", "pass the mask PNG itself")
    head = _image_header(path)
    expected = tuple(int(v) for v in shape[-2:])
    if head is not None and (head[1], head[0]) != expected:
        raise _error(
            path,
            f"mask shape {(head[1], head[0])} differs from the frames' {expected} "
            f"(frames {tuple(shape)})",
            "use a mask drawn on this sequence",
        )
    limit = resolve_memory_limit(None)
    try:
        data = _read_bounded(path, limit)
        with quiet_stderr(path):
            img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:
        raise _error(
            path, f"cannot read mask ({_describe(exc)})", "save the mask again as a PNG"
        ) from exc
    if img is None:
        raise _error(path, "cannot decode mask image", "save the mask again as a PNG")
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
