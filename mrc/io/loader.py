"""`load_sequence`: one entry point for every supported cine source."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from mrc.errors import InputError, MRCError, SequenceError
from mrc.io._common import LOGGER, _describe, _error, _natural_key
from mrc.io.dicom import _is_dicom_file, read_dicom, read_dicom_series
from mrc.io.images import (
    IMAGE_EXTENSIONS,
    VIDEO_EXTENSIONS,
    _decode_images,
    image_format,
    list_image_frames,
    read_array,
    read_image_files,
    read_video,
)
from mrc.io.limits import resolve_memory_limit
from mrc.io.paths import check_input_path, display_text, is_dicomweb
from mrc.io.sequence import Sequence

__all__ = [
    "MIN_RUN_FRAMES", "SUPPORTED_FORMATS", "check_pixel_mm", "check_run_frames", "load_sequence"
]

#: Frames a run needs: at least 3 contrasted frames to learn from (mrc.run.validate_run_spec,
#: mrc.auto.detect_contrast_phase).
MIN_RUN_FRAMES = 3

SUPPORTED_FORMATS = (
    "DICOM XA/RF cines (X-Ray Angiographic, X-Ray Radiofluoroscopic, Enhanced XA/XRF; "
    "native, RLE, JPEG Lossless, JPEG baseline, JPEG-LS, JPEG 2000)",
    "a folder of single-frame DICOM files (one series)",
    "video: .mp4, .avi, .mov (grey-level uint8)",
    "a PNG/TIFF/JPEG/BMP file or a folder of such frames (one format; natural name order; "
    "full bit depth), a multi-page TIFF, an animated GIF",
    ".npy / .npz arrays of shape (T, H, W) (.npz key 'frames')",
    "an MRC phantom folder (meta.json with format 'mrc-phantom')",
)
_DICOM_EXTENSIONS = frozenset({".dcm", ".dicom", ".dic", ".ima"})
_ARRAY_EXTENSIONS = frozenset({".npy", ".npz"})
_BITS_BY_DTYPE = {"uint8": 8, "int8": 8, "uint16": 16, "int16": 16}


def check_pixel_mm(pixel_mm: float | None) -> float | None:
    """`pixel_mm` as a float (None stays None); InputError unless a positive number."""
    if pixel_mm is None:
        return None
    try:
        value = float(pixel_mm)
    except (TypeError, ValueError) as exc:
        raise InputError(f"pixel_mm must be a number of mm; got {pixel_mm!r}") from exc
    if not math.isfinite(value) or value <= 0:
        raise InputError(f"pixel_mm must be a positive number of mm; got {pixel_mm!r}")
    return value


def _resolve_spacing(
    file_mm: float | None, file_source: str, pixel_mm: float | None, path: Path
) -> tuple[float | None, str]:
    """The file's spacing wins; `pixel_mm` fills in only when the file has none."""
    if file_mm is not None:
        if pixel_mm is not None and abs(pixel_mm - file_mm) > 0.01 * file_mm:
            LOGGER.warning(
                "%s: pixel spacing %.4g mm from %s is used; --pixel-mm %.4g mm ignored",
                path,
                file_mm,
                file_source,
                pixel_mm,
            )
        return file_mm, file_source
    if pixel_mm is not None:
        return pixel_mm, "--pixel-mm"
    return None, "none"


def _bits_of(arr: np.ndarray) -> int:
    return _BITS_BY_DTYPE.get(arr.dtype.name, arr.dtype.itemsize * 8)


def _load_phantom(folder: Path, meta: dict, pixel_mm: float | None, limit) -> Sequence:
    files = sorted(
        (p for p in folder.glob("frame_*.png") if p.is_file()), key=lambda p: _natural_key(p.name)
    )
    if not files:
        raise _error(
            folder, "phantom folder has no frame_*.png files",
            "write the phantom again with 'mrc phantom'",
        )
    frames = read_image_files(files, memory_limit=limit)
    mask_path = folder / "mask.png"
    if not mask_path.is_file():
        raise _error(
            folder, "phantom folder has no mask.png", "write the phantom again with 'mrc phantom'"
        )
    from mrc.io.images import check_mask

    mask = check_mask(_decode_images(mask_path, limit)[0], frames.shape, source=str(mask_path))
    fov_path = folder / "fov.png"
    fov = None
    if fov_path.is_file():
        fov = check_mask(_decode_images(fov_path, limit)[0], frames.shape, source=str(fov_path))
    try:
        reference = int(meta.get("reference", 0))
        contrast = tuple(int(i) for i in meta.get("contrast_frames", []))
        spacing = meta.get("pixel_spacing_mm")
        spacing = None if spacing is None else float(spacing)
        ft = meta.get("frame_time_ms")
        ft = None if ft is None else float(ft)
    except (TypeError, ValueError, OverflowError) as exc:
        raise _error(
            folder / "meta.json", f"invalid value ({_describe(exc)})",
            "write the phantom again with 'mrc phantom'",
        ) from exc
    t = frames.shape[0]
    if not 0 <= reference < t or any(not 0 <= i < t for i in contrast):
        raise _error(
            folder / "meta.json",
            f"reference {reference} or contrast_frames {list(contrast)[:8]} outside 0..{t - 1}",
            "write the phantom again with 'mrc phantom'",
        )
    spacing_mm, source = _resolve_spacing(
        spacing if spacing and spacing > 0 else None, "meta.json", pixel_mm, folder
    )
    metadata = {
        k: meta[k]
        for k in ("format", "version", "seed", "realistic", "size")
        if k in meta and isinstance(meta[k], str | int | float | bool | list)
    }
    metadata["n_frames"] = t
    metadata.update(_phantom_heartbeat(folder, meta, t))
    return Sequence(
        frames=frames,
        pixel_spacing_mm=spacing_mm,
        spacing_source=source,
        frame_time_ms=ft,
        name=display_text(folder.name),
        source=str(folder),
        metadata=metadata,
        bits_stored=_bits_of(frames),
        window=None,
        reference=reference,
        contrast_frames=contrast,
        mask=mask,
        fov_mask=fov,
    )


def _phantom_heartbeat(folder: Path, meta: dict, n_frames: int) -> dict:
    """``r_wave_frames`` (0-based) and ``heart_rate_bpm`` of a beating phantom's meta.json.

    Absent keys give nothing (a respiratory phantom has no heartbeat); bad values are
    refused, naming the key.
    """
    out: dict = {}
    if meta.get("r_wave_frames") is not None:
        raw = meta["r_wave_frames"]
        if not isinstance(raw, list) or not all(
            isinstance(v, int) and not isinstance(v, bool) for v in raw
        ):
            raise _error(
                folder / "meta.json", f"r_wave_frames must be a list of frame indices; got "
                f"{str(raw)[:60]}", "write the phantom again with 'mrc phantom'",
            )
        if any(not 0 <= v < n_frames for v in raw):
            raise _error(
                folder / "meta.json",
                f"r_wave_frames {raw[:8]} outside the frames 0..{n_frames - 1}",
                "write the phantom again with 'mrc phantom'",
            )
        out["r_wave_frames"] = sorted(set(raw))
    if meta.get("heart_rate_bpm") is not None:
        bpm = meta["heart_rate_bpm"]
        if isinstance(bpm, bool) or not isinstance(bpm, int | float) or not (
            math.isfinite(bpm) and bpm >= 0
        ):
            raise _error(
                folder / "meta.json", f"heart_rate_bpm must be a number >= 0; got {bpm!r}",
                "write the phantom again with 'mrc phantom'",
            )
        out["heart_rate_bpm"] = float(bpm)
    return out


def _from_dicom_parts(parts, path: Path, pixel_mm: float | None, name: str) -> Sequence:
    spacing_mm, source = _resolve_spacing(parts.spacing_mm, parts.spacing_source, pixel_mm, path)
    parts.metadata["spacing_source"] = source
    return Sequence(
        frames=parts.frames,
        pixel_spacing_mm=spacing_mm,
        spacing_source=source,
        frame_time_ms=parts.frame_time_ms,
        name=display_text(name),
        source=str(path),
        metadata=parts.metadata,
        bits_stored=parts.bits_stored,
        window=parts.window,
    )


def _plain_sequence(
    frames: np.ndarray,
    path: Path,
    pixel_mm: float | None,
    frame_time: float | None,
    kind: str,
) -> Sequence:
    spacing_mm, source = _resolve_spacing(None, "none", pixel_mm, path)
    return Sequence(
        frames=frames,
        pixel_spacing_mm=spacing_mm,
        spacing_source=source,
        frame_time_ms=frame_time,
        name=display_text(path.stem if path.is_file() else path.name),
        source=str(path),
        metadata={
            "format": kind,
            "n_frames": int(frames.shape[0]),
            "rows": int(frames.shape[1]),
            "columns": int(frames.shape[2]),
            "dtype": frames.dtype.name,
            "spacing_source": source,
        },
        bits_stored=_bits_of(frames),
    )


_MAX_META_BYTES = 1 << 20  # a phantom's meta.json is a few hundred bytes


def _load_folder(
    folder: Path, pixel_mm: float | None, keep_identifiers: bool, limit
) -> Sequence:
    meta_path = folder / "meta.json"
    if meta_path.is_file():
        try:
            if meta_path.stat().st_size > _MAX_META_BYTES:
                raise ValueError(f"larger than {_MAX_META_BYTES} bytes")
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
            raise _error(
                meta_path, f"cannot read meta.json ({_describe(exc)})",
                "fix or delete meta.json (a phantom folder's is written by 'mrc phantom')",
            ) from exc
        if isinstance(meta, dict) and meta.get("format") == "mrc-phantom":
            return _load_phantom(folder, meta, pixel_mm, limit)
    entries = sorted(
        (p for p in folder.iterdir() if p.is_file() and not p.name.startswith(".")),
        key=lambda p: _natural_key(p.name),
    )
    dicoms = [
        p
        for p in entries
        if p.name.upper() != "DICOMDIR"
        and (p.suffix.lower() in _DICOM_EXTENSIONS or _is_dicom_file(p))
    ]
    if dicoms:
        parts, _ = read_dicom_series(
            dicoms, keep_identifiers=keep_identifiers, memory_limit=limit
        )
        parts.metadata["format"] = "dicom-series" if len(dicoms) > 1 else "dicom"
        return _from_dicom_parts(parts, folder, pixel_mm, folder.name)
    images = list_image_frames(folder)
    if images:
        frames = read_image_files(images, memory_limit=limit)
        seq = _plain_sequence(frames, folder, pixel_mm, None, "image-folder")
        seq.metadata["image_format"] = image_format(images[0])
        return seq
    raise _error(
        folder,
        "empty folder: no DICOM, PNG, TIFF, JPEG, BMP or GIF frames",
        "pass a folder of frames, a DICOM/video/.npy file, or a phantom folder",
    )


def _check_finite(frames: np.ndarray, path: Path) -> None:
    """Refuse NaN or infinite pixels (tracking and display need numbers), naming the frame."""
    if frames.dtype.kind != "f":
        return
    for i in range(frames.shape[0]):
        bad = ~np.isfinite(frames[i])
        if bad.any():
            n_bad_frames = sum(
                1 for j in range(i, frames.shape[0]) if not np.isfinite(frames[j]).all()
            )
            row, col = (int(v) for v in np.argwhere(bad)[0])
            whole = " (all of it)" if bad.all() else ""
            raise _error(
                path,
                f"frame {i} has {int(bad.sum())} NaN or infinite pixels{whole}, first at row "
                f"{row}, column {col} ({n_bad_frames} of {frames.shape[0]} frames have some)",
                "replace them by numbers (e.g. numpy.nan_to_num) or drop those frames",
            )


def check_run_frames(seq: Sequence, *, min_frames: int = MIN_RUN_FRAMES) -> None:
    """Refuse, naming the input, a sequence too short for a run (a single image).

    Raises
    ------
    mrc.errors.SequenceError
        ``seq`` has fewer than `min_frames` frames; the message starts with the path it
        was read from.

    Examples
    --------
    >>> import numpy as np
    >>> one = Sequence(np.zeros((1, 4, 4), np.uint8), source="x.png")
    >>> check_run_frames(one)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    mrc.errors.SequenceError: x.png: a single image (1 frame), not a cine: ...
    """
    n = int(seq.frames.shape[0])
    if n >= min_frames:
        return
    what = "a single image (1 frame), not a cine" if n == 1 else f"only {n} frames"
    raise SequenceError(
        f"{display_text(str(seq.source or seq.name))}: {what}: a run needs at least "
        f"{min_frames} frames (contrasted ones to learn from, then live ones); load the whole "
        "XA/RF run (a multi-frame file, or the folder of its frames)"
    )


def load_sequence(
    path: str | Path,
    *,
    pixel_mm: float | None = None,
    keep_identifiers: bool = False,
    memory_limit: int | str | None = None,
) -> Sequence:
    """Load a 2D grey-level cine from any supported source.

    Supported: DICOM XA/RF cines (classic and Enhanced; native, RLE, JPEG Lossless,
    JPEG baseline, JPEG-LS, JPEG 2000 via python-gdcm), folders of single-frame DICOM files
    (ordered by InstanceNumber, then AcquisitionTime/ContentTime), .mp4/.avi/.mov videos,
    PNG/TIFF/JPEG/BMP files and folders (natural name order, ``frame2`` before
    ``frame10``; full bit depth), multi-page TIFF and animated GIF files (all pages/frames,
    as one sequence), .npy/.npz arrays of shape (T, H, W), and MRC phantom folders
    (``meta.json`` with ``"format": "mrc-phantom"``).

    Image folders hold one format (``.jpg``/``.jpeg`` and ``.tif``/``.tiff`` count as one);
    a folder mixing e.g. PNG and JPEG is refused. Images must be grey: a colour image is
    accepted when its channels are equal, or, in an 8-bit JPEG or GIF, when they differ by
    at most 8 grey levels at every pixel (lossy coding of a grey image saved as colour); it
    is then read as its BT.601 luma ``0.299 R + 0.587 G + 0.114 B``. Other colour images
    and transparent images are refused. GIF palette entries become their grey levels.
    ``metadata["image_format"]`` names the format (``"JPEG"``...).

    Pixel spacing: for DICOM, (0018,1164) ImagerPixelSpacing / (0018,1114)
    EstimatedRadiographicMagnificationFactor, else (0028,0030) PixelSpacing, else
    ImagerPixelSpacing corrected by SOD/SID, else ImagerPixelSpacing at the detector
    (Enhanced objects: the functional groups too). Non-square pixels: the mean of row and
    column spacing, both kept in ``metadata["pixel_spacing_row_col_mm"]`` (a warning is
    logged when they differ by more than 1 %). The file's spacing always wins over
    `pixel_mm`, which is used only when the source has none; a conflict (> 1 %) is logged
    as a warning on the ``mrc.io`` logger.

    Parameters
    ----------
    path : str or Path
        A local file or folder. A DICOMweb series (``"dicomweb:URL/studies/S/series/R"``)
        is opened by :func:`mrc.sources.open_sequence`, which fetches it and reads the
        cache through this function (docs/PACS.md).
    pixel_mm : float, optional
        Pixel size in mm to use when the source states none (``spacing_source`` is then
        ``"--pixel-mm"``).
    keep_identifiers : bool
        Explicit opt-in: DICOM patient/study identifiers are added to
        ``metadata["identifiers"]``. Otherwise nothing identifying reaches the result, the
        log or error messages.
    memory_limit : int or str, optional
        Bytes the decoded frames may take (``"8G"`` works too); default the environment
        variable ``MRC_MEMORY_LIMIT``, else half of the available memory
        (:mod:`mrc.io.limits`). What the source declares (DICOM Rows, Columns,
        NumberOfFrames, BitsAllocated; image headers; the video's frame count; the
        ``.npy`` header) is checked against it before anything is decoded.

    Returns
    -------
    Sequence
        ``frames`` of shape (T, H, W) at full bit depth.

    Raises
    ------
    SequenceError
        One-line message naming the file, the problem and a remedy: missing path, not a
        regular file (FIFO, device), unknown format, not an image, colour or volume data,
        missing decoder, truncated or corrupt data, a damaged element (named), frames of
        different sizes, mixed image formats in a folder, empty folder, unreadable video,
        declared frames above the memory limit, NaN or infinite pixels (frame named).
    InputError
        `pixel_mm` or `memory_limit` is not a positive number; `path` is a ``dicomweb:``
        address (:func:`mrc.sources.open_sequence` opens those).

    Examples
    --------
    >>> import numpy as np, tempfile, pathlib
    >>> tmp = pathlib.Path(tempfile.mkdtemp()) / "cine.npy"
    >>> np.save(tmp, np.zeros((3, 8, 8), np.uint16))
    >>> seq = load_sequence(tmp, pixel_mm=0.2)
    >>> seq.frames.shape, seq.pixel_spacing_mm, seq.spacing_source
    ((3, 8, 8), 0.2, '--pixel-mm')
    """
    pixel_mm = check_pixel_mm(pixel_mm)
    limit = resolve_memory_limit(memory_limit)
    if is_dicomweb(path):
        raise InputError(
            "path: a dicomweb: series address, not a local file or folder; load it with "
            "mrc.sources.open_sequence (which fetches it over DICOMweb)",
            param="path",
        )
    if not str(path).strip():
        raise InputError(
            "path: empty; give a DICOM file, video, image folder or .npy file",
            param="path",
        )
    path = Path(path)
    if "\x00" in str(path):
        raise InputError("path: contains a NUL character; give a file or folder name", param="path")
    check_input_path(path)
    try:
        if path.is_dir():
            seq = _load_folder(path, pixel_mm, keep_identifiers, limit)
        else:
            suffix = path.suffix.lower()
            if suffix in VIDEO_EXTENSIONS:
                frames, ft = read_video(path, memory_limit=limit)
                seq = _plain_sequence(frames, path, pixel_mm, ft, "video")
            elif suffix in IMAGE_EXTENSIONS:
                frames = read_image_files([path], memory_limit=limit)
                seq = _plain_sequence(frames, path, pixel_mm, None, "image")
                seq.metadata["image_format"] = image_format(path)
            elif suffix in _ARRAY_EXTENSIONS:
                frames = read_array(path, memory_limit=limit)
                seq = _plain_sequence(frames, path, pixel_mm, None, "array")
            else:
                parts = read_dicom(path, keep_identifiers=keep_identifiers, memory_limit=limit)
                parts.metadata["format"] = "dicom"
                seq = _from_dicom_parts(parts, path, pixel_mm, path.stem)
        _check_finite(seq.frames, path)
    except MRCError:
        raise
    except MemoryError as exc:
        raise _error(
            path, "not enough memory to load the sequence",
            "close other programs, or lower MRC_MEMORY_LIMIT to refuse such files up front",
        ) from exc
    except Exception as exc:  # a library failure must not escape as a bare exception
        raise _error(
            path, f"cannot read ({_describe(exc)})", "the file may be damaged; export it again"
        ) from exc
    LOGGER.info(
        "%s: %d frames %dx%d %s, spacing %s (%s)",
        seq.name,
        seq.n_frames,
        seq.frames.shape[1],
        seq.frames.shape[2],
        seq.frames.dtype,
        seq.pixel_spacing_mm,
        seq.spacing_source,
    )
    return seq
