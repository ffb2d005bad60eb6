"""Loading a sequence into a session: a path, uploads, a PACS series or the demo phantom.

A loaded sequence gets its field of view, contrast phase, reference frame, cardiac phase
and a suggested vessel mask, each with a note saying how it was chosen.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path

from mrc import auto
from mrc.cardiac import cardiac_phase
from mrc.errors import InputError, MRCError, SequenceError
from mrc.inputs import truth_beside
from mrc.io import check_mask
from mrc.sources import open_sequence
from mrc_viewer.app.editing import compute_response, set_mask, suggest_mask
from mrc_viewer.app.session import Session, describe_error
from mrc_viewer.app.uploads import (
    DEFAULT_MAX_UPLOAD_BYTES,
    check_upload_name,
    check_upload_size,
    safe_name,
)

__all__ = ["load_demo", "load_input", "load_pacs", "load_uploads", "search_pacs", "series_label"]


def _set_sequence(session: Session, seq, truth, progress: Callable | None) -> str:
    frames = seq.frames
    if frames.ndim != 3 or frames.shape[0] < 3:
        raise SequenceError(f"{seq.name}: need at least 3 frames, got shape {frames.shape}")
    session.seq, session.truth, session.run = seq, truth, None
    session.flags = set()
    session.cursor = None
    session.mask, session.mask_undo = None, []  # the last sequence's mask is not undoable
    session.notes = []
    if progress:
        progress(0.3, desc="detecting the contrast phase")
    session.display = seq.display_frames()
    if seq.fov_mask is not None:
        session.fov_mask = seq.fov_mask
    else:
        from mrc.fov import detect_field_of_view

        fov = detect_field_of_view(frames)
        session.fov_mask = None if fov.all() else fov
    session.phase = auto.detect_contrast_phase(frames, fov_mask=session.fov_mask)
    _estimate_heart(session)
    if seq.contrast_frames is not None:
        session.contrast_frames = tuple(int(i) for i in seq.contrast_frames)
        session.notes.append(
            f"contrasted frames {session.contrast_frames[0]}-{session.contrast_frames[-1]} "
            f"from the phantom folder (detected: {session.phase.frames[0]}-"
            f"{session.phase.frames[-1]})")
    else:
        session.contrast_frames = tuple(session.phase.frames)
        session.notes.append(f"contrasted frames {session.contrast_frames[0]}-"
                             f"{session.contrast_frames[-1]} detected automatically: "
                             f"{session.phase.note}")
    if progress:
        progress(0.6, desc="picking the reference frame")
    if seq.reference is not None:
        session.reference = int(seq.reference)
        session.notes.append(f"reference frame {session.reference} from the phantom folder")
    else:
        session.reference = auto.pick_reference(frames, session.contrast_frames,
                                                energy=session.phase.energy)
        session.notes.append(f"reference frame {session.reference} picked near end-expiration")
    session.min_size = auto.default_min_size(frames.shape)
    if progress:
        progress(0.8, desc="suggesting the vessel mask")
    if seq.mask is not None:
        compute_response(session)
        set_mask(session, check_mask(seq.mask, frames.shape, source="mask.png"),
                  "from the phantom folder")
    else:
        suggest_mask(session)
    return session.status()


def _estimate_heart(session: Session) -> None:
    """The loaded sequence's cardiac phase (:func:`mrc.cardiac.cardiac_phase`, mode
    ``auto``: the file's heartbeat, else the image estimate), for the automatic method
    choice and the gated method; a sequence it cannot be estimated on still loads, and
    ``cardiac_error`` says why (a run that needs the phase is then refused with it)."""
    session.cardiac, session.cardiac_error = None, ""
    try:
        session.cardiac = cardiac_phase(session.seq, mode="auto", fov_mask=session.fov_mask)
    except MRCError as exc:
        session.cardiac_error = f"cardiac phase not estimated: {describe_error(exc)}"


def load_input(session: Session, path: str | os.PathLike, *, progress: Callable | None = None
               ) -> str:
    """Load any input :func:`mrc.sources.open_sequence` takes and suggest reference and mask."""
    path = Path(path)
    if progress:
        progress(0.05, desc=f"reading {path.name}")
    seq = open_sequence(path)
    text = _set_sequence(session, seq, truth_beside(path), progress)
    session.source = str(path)
    return text


def search_pacs(url: str, *, patient_id: str = "", study_date: str = "") -> list:
    """The XA/RF series of a DICOMweb server, identifiers hidden
    (:func:`mrc.pacs.dicomweb.find_series`); each row's ``spec`` opens it."""
    from mrc.pacs.dicomweb import find_series

    if not (url or "").strip():
        raise InputError("PACS: no server URL; type the DICOMweb root (e.g. "
                         "http://127.0.0.1:8042/dicom-web) or start the app with --pacs-url")
    return find_series(url.strip(), patient_id=(patient_id or "").strip() or None,
                       study_date=(study_date or "").strip() or None)


def series_label(row) -> str:
    """One line for a series of :func:`search_pacs` (no identifier in it)."""
    frames = f"{row.n_frames} frames" if row.n_frames else "frames unknown"
    number = f"series {row.series_number}" if row.series_number is not None else "series"
    return f"{row.modality} {number}, {frames}, {row.n_instances or '?'} instance(s)"


def load_pacs(session: Session, spec: str, *, progress: Callable | None = None) -> str:
    """Fetch a ``dicomweb:`` series into the session's own cache and load it.

    The cache is inside the session folder, so it goes with the session; identifiers are
    not kept (the derived objects of a DICOM export are then de-identified).
    """
    from mrc.pacs.dicomweb import load_dicomweb_sequence

    def fetched(i: int, n: int, nbytes: int) -> None:
        if progress:
            progress(0.05 + 0.25 * i / max(n, 1), desc=f"retrieving {i}/{n} ({nbytes >> 20} MiB)")

    seq = load_dicomweb_sequence(spec, cache_dir=session.workdir / "dicomweb-cache",
                                 progress=fetched)
    text = _set_sequence(session, seq, None, progress)
    session.source = spec
    return text


def load_demo(session: Session, *, n_frames: int = 40, n_contrast: int = 14, seed: int = 0,
              progress: Callable | None = None) -> str:
    """Generate the built-in phantom (no network) into the session folder and load it."""
    from mrc.phantom import make_phantom, write_phantom

    if progress:
        progress(0.0, desc="generating the demo phantom")
    folder = session.workdir / "demo-phantom"
    if not (folder / "meta.json").is_file():
        write_phantom(make_phantom(seed=seed, n_frames=n_frames, n_contrast=n_contrast), folder)
    return load_input(session, folder, progress=progress)


def load_uploads(session: Session, files: Sequence[str | os.PathLike], *,
                 max_bytes: int = DEFAULT_MAX_UPLOAD_BYTES, progress: Callable | None = None,
                 names: Sequence[str] | None = None) -> str:
    """Move uploaded files into the session folder and load them.

    One file is loaded as is (DICOM, video, array, image); several are one image/DICOM
    folder. The names (``names``, the browser's, else the files' own) are checked by
    :func:`check_upload_name` and the total size against ``max_bytes`` first; refused
    files are left where they are (the layout deletes its temporary copies). Accepted
    files are moved (renamed: no copy of a large cine) into ``<session>/input/``.
    """
    files = [Path(f) for f in files or []]
    if not files:
        raise InputError("upload: no file given")
    names = [f.name for f in files] if names is None else list(names)
    if len(names) != len(files):
        raise InputError(f"upload: {len(files)} files but {len(names)} names")
    for name in names:
        check_upload_name(name)
    check_upload_size(sum(f.stat().st_size for f in files), max_bytes)
    dest = session.workdir / "input"
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir()
    targets = [dest / safe_name(n) for n in names]
    if len(set(targets)) != len(targets):
        raise InputError("upload: two files have the same name; rename one")
    for f, target in zip(files, targets, strict=True):
        shutil.move(f, target)
    return load_input(session, dest if len(files) > 1 else targets[0], progress=progress)
