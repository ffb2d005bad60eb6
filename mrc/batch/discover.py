"""What a batch runs on: inputs walked from files, folders and manifest CSVs.

A batch input is a file, a folder or a manifest CSV. Folders are walked recursively:

- a phantom folder (``meta.json`` with format ``mrc-phantom``) is one run;
- a multi-frame DICOM file (XA/RF cine) is one run; the single-frame DICOM files of one
  folder are one run (a series, as :func:`mrc.io.load_sequence` reads a folder);
- a video (``.mp4``, ``.avi``, ``.mov``), an array (``.npy``, ``.npz``), a multi-page
  TIFF or an animated GIF is one run;
- a folder holding two or more image frames of one format (PNG, TIFF, JPEG, BMP) is one
  run (a lone PNG is taken for a mask and left out).

A manifest CSV has a ``path`` column and optional ``reference``, ``mask``,
``contrast_frames`` and ``pixel_mm`` columns (aliases: ``contrast frames``, ``spacing``,
``pixel_spacing_mm``); relative paths are read from the CSV's folder; an empty cell means
"automatic" (or the file's own spacing).
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from mrc.errors import InputError
from mrc.sources import is_dicomweb

__all__ = ["RunSpec", "discover_runs", "read_manifest"]

_DICOM_EXTENSIONS = frozenset({".dcm", ".dicom", ".dic", ".ima"})
_ARRAY_EXTENSIONS = frozenset({".npy", ".npz"})
_ONE_FILE_IMAGES = frozenset({".tif", ".tiff", ".gif"})
_MANIFEST_COLUMNS = {
    "path": "path",
    "reference": "reference",
    "mask": "mask",
    "contrast_frames": "contrast_frames",
    "contrast frames": "contrast_frames",
    "contrast": "contrast_frames",
    "pixel_mm": "pixel_mm",
    "spacing": "pixel_mm",
    "pixel_spacing_mm": "pixel_mm",
}


@dataclass(frozen=True)
class RunSpec:
    """One run of a batch: where its frames are and what it is given.

    Attributes
    ----------
    name : str
        Unique name in the batch (the path relative to the walked input, ``/``-separated).
    path : str
        The file or folder :func:`mrc.io.load_sequence` reads (absolute).
    kind : str
        ``"phantom"``, ``"dicom"``, ``"dicom-series"``, ``"video"``, ``"array"``,
        ``"frames"`` or ``"image"``; ``"dicomweb"`` for a ``dicomweb:`` series (``path`` is
        then its address); ``"manifest"`` when a manifest named it.
    reference, contrast_frames : str or None
        As :func:`mrc.inputs.resolve_run_inputs` takes them (None: the run's own or
        automatic).
    mask : str or None
        A vessel mask PNG (absolute path), ``"auto"``, or None.
    pixel_mm : float or None
        Pixel spacing used when the file has none.
    """

    name: str
    path: str
    kind: str
    reference: str | None = None
    contrast_frames: str | None = None
    mask: str | None = None
    pixel_mm: float | None = None




def _is_dicom(path: Path) -> bool:
    from mrc.io.dicom import _is_dicom_file

    return path.name.upper() != "DICOMDIR" and (
        path.suffix.lower() in _DICOM_EXTENSIONS or _is_dicom_file(path)
    )


def _n_dicom_frames(path: Path) -> int:
    """Number of Frames of a DICOM file (1 when absent). A file that cannot be read or is no
    image counts as a cine: a run of its own, so the worker's loader names its problem in
    its row (and a series beside it is not spoilt)."""
    import pydicom

    try:
        ds = pydicom.dcmread(path, stop_before_pixels=True,
                             specific_tags=["NumberOfFrames", "Rows"])
        if "Rows" not in ds:
            return 2
        return int(getattr(ds, "NumberOfFrames", 1) or 1)
    except Exception:  # a damaged file becomes a failed row, not a failed walk
        return 2


def _walk(folder: Path, skip: set[Path]) -> Iterable[tuple[Path, str]]:
    """(path, kind) of every run under ``folder``, in natural name order."""
    from mrc.io._common import _natural_key
    from mrc.io.images import IMAGE_EXTENSIONS, VIDEO_EXTENSIONS
    from mrc.phantom import is_phantom_folder

    if is_phantom_folder(folder):
        yield folder, "phantom"
        return
    try:
        entries = sorted(
            (p for p in folder.iterdir() if not p.name.startswith(".")),
            key=lambda p: _natural_key(p.name),
        )
    except OSError as exc:
        raise InputError(f"{folder}: cannot list the folder ({exc.strerror}); check it") from exc
    files = [p for p in entries if p.is_file()]
    dicoms = [p for p in files if _is_dicom(p)]
    single = [p for p in dicoms if _n_dicom_frames(p) <= 1]
    if single:
        yield folder, "dicom-series"
    for p in dicoms:
        if p not in single:
            yield p, "dicom"
    images = [p for p in files if p.suffix.lower() in IMAGE_EXTENSIONS]
    if len(images) >= 2 and not dicoms:
        yield folder, "frames"
    else:
        for p in images:
            if p.suffix.lower() in _ONE_FILE_IMAGES:
                yield p, "image"
    for p in files:
        ext = p.suffix.lower()
        if ext in VIDEO_EXTENSIONS:
            yield p, "video"
        elif ext in _ARRAY_EXTENSIONS:
            yield p, "array"
    for p in entries:
        if p.is_dir() and p.resolve() not in skip:
            yield from _walk(p, skip)


def _number(text: str, what: str) -> float | None:
    if not text.strip():
        return None
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not math.isfinite(value) or value <= 0:
        raise InputError(f"{what}: expected a positive pixel spacing in mm, got {text!r}")
    return value


def read_manifest(path: str | os.PathLike) -> list[RunSpec]:
    """The runs of a manifest CSV (see the module docstring for its columns).

    Raises
    ------
    InputError
        No ``path`` column, an unknown column, an empty path, a bad spacing: the message
        names the file and line.
    """
    p = Path(path)
    try:
        with open(p, newline="", encoding="utf-8-sig") as fh:
            rows = list(csv.reader(fh))
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{p}: cannot read the manifest ({exc}); check the file") from exc
    if not rows:
        raise InputError(f"{p}: empty manifest; expected a header with a 'path' column")
    header = [h.strip().lower() for h in rows[0]]
    unknown = [h for h in header if h not in _MANIFEST_COLUMNS]
    if unknown:
        raise InputError(
            f"{p}: unknown manifest column {unknown[0]!r}; expected path, reference, mask, "
            "contrast_frames, pixel_mm"
        )
    cols = [_MANIFEST_COLUMNS[h] for h in header]
    if "path" not in cols:
        raise InputError(f"{p}: the manifest has no 'path' column (header: {rows[0]})")
    specs = []
    for line, row in enumerate(rows[1:], start=2):
        if not any(cell.strip() for cell in row):
            continue
        values = {c: (row[i].strip() if i < len(row) else "") for i, c in enumerate(cols)}
        where = f"{p}:{line}"
        if not values["path"]:
            raise InputError(f"{where}: empty path; give the run's file or folder")
        run = (p.parent / values["path"]).absolute()
        mask = values.get("mask") or None
        if mask is not None and mask != "auto":
            mask = str((p.parent / mask).absolute())
        specs.append(RunSpec(
            name=values["path"], path=str(run), kind="manifest",
            reference=values.get("reference") or None,
            contrast_frames=values.get("contrast_frames") or None, mask=mask,
            pixel_mm=_number(values.get("pixel_mm", ""), f"{where}: pixel_mm"),
        ))
    return specs


def _dicomweb_run(text: str) -> RunSpec:
    """A ``dicomweb:URL/studies/S/series/R`` input: one run, read by the worker over
    DICOMweb (:func:`mrc.sources.open_sequence`). Its name is a short hash of
    the address (the UIDs are not shown)."""
    import hashlib

    from mrc.pacs.dicomweb import parse_address

    spec = parse_address(text).spec()
    return RunSpec(name=f"dicomweb/{hashlib.sha256(spec.encode()).hexdigest()[:12]}",
                   path=spec, kind="dicomweb")


def discover_runs(
    inputs: Sequence[str | os.PathLike], *, skip: Sequence[str | os.PathLike] = ()
) -> list[RunSpec]:
    """Every run of the batch inputs, in the order given (folders in natural name order).

    Parameters
    ----------
    inputs : sequence of path-like
        Files, folders (walked), manifest CSVs (``.csv``) and ``dicomweb:`` series.
    skip : sequence of path-like
        Folders never walked (the batch's own output folder).

    Returns
    -------
    list of RunSpec
        Names are unique (a repeated name gets ``#2``, ``#3``...); a run found twice (the
        same path, e.g. a folder and a file inside it) is kept once.

    Raises
    ------
    InputError
        An input that does not exist, a bad manifest, or no run found at all.
    """
    if not inputs:
        raise InputError("INPUTS: no input given; pass files, folders or a manifest CSV")
    skip_set = {Path(s).resolve() for s in skip}
    specs: list[RunSpec] = []
    for item in inputs:
        if is_dicomweb(item):
            specs.append(_dicomweb_run(item))
            continue
        p = Path(item)
        if not p.exists():
            raise InputError(f"{p}: no such file or folder; check the path")
        if p.is_file() and p.suffix.lower() == ".csv":
            specs.extend(read_manifest(p))
        elif p.is_dir():
            found = list(_walk(p, skip_set))
            if not found:
                raise InputError(
                    f"{p}: no run found (DICOM XA/RF, video, .npy/.npz, frame folders or "
                    "phantom folders); check the folder"
                )
            base = p.absolute()
            for run, kind in found:
                rel = run.absolute().relative_to(base).as_posix()
                name = p.absolute().name if rel == "." else f"{base.name}/{rel}"
                specs.append(RunSpec(name=name, path=str(run.absolute()), kind=kind))
        else:
            specs.append(RunSpec(name=p.name, path=str(p.absolute()), kind="file"))
    out: list[RunSpec] = []
    seen_paths: set[tuple[str, str | None, str | None, str | None]] = set()
    names: dict[str, int] = {}
    for s in specs:
        ident = (s.path, s.reference, s.contrast_frames, s.mask)
        if ident in seen_paths:
            continue
        seen_paths.add(ident)
        n = names.get(s.name, 0) + 1
        names[s.name] = n
        out.append(s if n == 1 else replace(s, name=f"{s.name}#{n}"))
    return out
