"""Loading a sequence into a session: a path, uploads, a PACS series or the demo phantom.

A loaded sequence gets its field of view, contrast phase, reference frame and a suggested
vessel mask from :func:`mrc.inputs.resolve_run_inputs` (each with its note), and its
cardiac phase. A load replaces everything of the previous input, or, when it fails,
nothing.
"""

from __future__ import annotations

import os
import re
import shutil
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path

from mrc import auto
from mrc.cardiac import cardiac_phase
from mrc.errors import InputError, MRCError
from mrc.inputs import resolve_run_inputs, truth_beside
from mrc.io import check_run_frames
from mrc.sources import open_sequence
from mrc_viewer.app.editing import automatic_mask_source, set_mask
from mrc_viewer.app.session import Session, ViewSettings, describe_error
from mrc_viewer.app.uploads import (
    DEFAULT_MAX_UPLOAD_BYTES,
    check_upload_name,
    check_upload_size,
    safe_name,
)

__all__ = [
    "extract_zip", "folder_name", "load_demo", "load_input", "load_pacs", "load_uploads",
    "search_pacs", "series_label",
]


def _set_sequence(session: Session, seq, truth, source: str,
                  progress: Callable | None) -> str:
    """Make ``seq`` the session's input, or leave the previous input whole.

    The automatic choices are :func:`mrc.inputs.resolve_run_inputs`' (field of view,
    contrasted frames with the contrast score, reference, vessel mask; a phantom folder's
    own where it has them) and so are their notes. Everything is computed before the
    session changes; then every field of the previous input is replaced
    (:meth:`Session.replace_input`): its vessel response, mask and undo steps, reference,
    contrasted frames, flags, run, cursor and view, and its background fit is cancelled
    (:mod:`mrc_viewer.app.prefit`). A load that fails at any point leaves the previous
    input as it was.
    """
    if session.running:
        raise InputError(f"load: a run is in progress on {session.seq.name}; wait for its "
                         "summary, then load the next input")
    check_run_frames(seq)
    if progress:
        progress(0.3, desc="contrasted frames, reference and vessel mask")
    inputs = resolve_run_inputs(seq, score_contrast=True)
    display = seq.display_frames()
    response = inputs.response
    if response is None:  # the phantom's own mask: the response serves the editing tools
        response = auto.vessel_response(seq.frames, inputs.reference, inputs.contrast_frames,
                                        fov_mask=inputs.fov_mask)
    if inputs.mask_is_auto:
        min_size, threshold = inputs.mask_min_size, response.threshold
        mask_source = automatic_mask_source(response, threshold, min_size)
        if inputs.mask_fused is not None:
            mask_source += (f", fused over {len(inputs.mask_fused.frames)} filled frames "
                            f"(+{int(inputs.mask_fused.added.sum())} px)")
    else:
        min_size, threshold = auto.default_min_size(seq.frames.shape), None
        mask_source = "from the phantom folder"
    if progress:
        progress(0.8, desc="estimating the cardiac phase")
    cardiac, cardiac_error = _estimate_heart(seq, inputs.fov_mask)
    previous = session.input_state()
    session.replace_input(
        seq=seq, display=display, truth=truth, phase=inputs.phase, cardiac=cardiac,
        cardiac_error=cardiac_error, contrast_frames=tuple(inputs.contrast_frames),
        reference=int(inputs.reference), fov_mask=inputs.fov_mask, response=response,
        threshold=threshold, min_size=min_size, notes=list(inputs.notes), source=source,
        view=ViewSettings.for_input(has_truth=truth is not None))
    try:
        set_mask(session, inputs.mask, mask_source)  # no undo step: a new input
    except BaseException:
        session.replace_input(**previous)
        raise
    if previous["prefit"] is not None:  # the previous input's learning, in flight or done
        previous["prefit"].cancel()
    return session.status()


def _estimate_heart(seq, fov_mask) -> tuple:
    """The sequence's cardiac phase (:func:`mrc.cardiac.cardiac_phase`, mode ``auto``: the
    file's heartbeat, else the image estimate), for the automatic method choice and the
    gated method, and "" or why it could not be estimated: such a sequence still loads (a
    run that needs the phase is then refused with the reason)."""
    try:
        return cardiac_phase(seq, mode="auto", fov_mask=fov_mask), ""
    except MRCError as exc:
        return None, f"cardiac phase not estimated: {describe_error(exc)}"


def load_input(session: Session, path: str | os.PathLike, *, progress: Callable | None = None,
               max_bytes: int = DEFAULT_MAX_UPLOAD_BYTES) -> str:
    """Load any input :func:`mrc.sources.open_sequence` takes, or a zip archive of one
    (:func:`extract_zip`, into the session folder, at most ``max_bytes`` unpacked), and
    suggest reference and mask."""
    path = Path(path)
    if path.suffix.lower() == ".zip" and path.is_file():
        if path.parent.parent == session.workdir and path.parent.name.startswith("upload-"):
            # an upload: its own folder holds it
            target = extract_zip(path, path.parent, max_bytes=max_bytes)
            path.unlink()
            return load_input(session, target, progress=progress)
        staging = session.workdir / f"upload-{uuid.uuid4().hex[:8]}"
        return _load_staged(session, staging, lambda: load_input(
            session, extract_zip(path, staging, max_bytes=max_bytes), progress=progress))
    if progress:
        progress(0.05, desc=f"reading {path.name}")
    seq = open_sequence(path)
    return _set_sequence(session, seq, truth_beside(path), str(path), progress)


def extract_zip(path: str | os.PathLike, dest: str | os.PathLike, *,
                max_bytes: int = DEFAULT_MAX_UPLOAD_BYTES) -> Path:
    """The files of a zip archive in one folder ``dest/<archive name>/``; returns what to
    load: that folder, or its only file.

    Every member's name is checked (:func:`check_upload_name`: no absolute path, no
    ``..``, a type the app reads; folders inside are flattened, macOS's ``__MACOSX/`` and
    hidden files left out) and the declared sizes together against ``max_bytes`` before a
    byte is written.
    """
    import zipfile
    from pathlib import PurePosixPath

    path = Path(path)
    folder = Path(dest) / (safe_name(path.stem) or "upload")
    try:
        with zipfile.ZipFile(path) as archive:
            members = []
            for info in archive.infolist():
                parts = PurePosixPath(info.filename.replace("\\", "/")).parts
                if info.is_dir() or not parts or parts[0] == "__MACOSX" or (
                        parts[-1].startswith(".")):
                    continue
                if info.filename.startswith(("/", "\\")) or ".." in parts:
                    raise InputError(f"upload: {path.name} holds {info.filename!r}, a path "
                                     "outside the archive; zip the frames themselves")
                check_upload_name(parts[-1])
                members.append((info, folder / safe_name(parts[-1])))
            if not members:
                raise InputError(f"upload: {path.name} holds no file the app reads")
            check_upload_size(sum(info.file_size for info, _ in members), max_bytes)
            if len({target for _, target in members}) != len(members):
                raise InputError(f"upload: {path.name} holds two files of the same name in "
                                 "different folders; zip one run per archive")
            folder.mkdir(parents=True)
            for info, target in members:
                with archive.open(info) as src, open(target, "wb") as out:
                    shutil.copyfileobj(src, out)
    except zipfile.BadZipFile as exc:
        raise InputError(f"upload: {path.name} is not a readable zip archive ({exc})") from None
    return members[0][1] if len(members) == 1 else folder


def _load_staged(session: Session, staging: Path, load: Callable[[], str]) -> str:
    """``load`` an input stored in ``staging``: on success the earlier uploads' folders go
    (no longer loaded), on failure ``staging`` goes and the loaded input keeps its files."""
    try:
        text = load()
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    for old in session.workdir.glob("upload-*"):
        if old != staging:
            shutil.rmtree(old, ignore_errors=True)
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
    return _set_sequence(session, seq, None, spec, progress)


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

    One file is loaded as is (DICOM, video, array, image, a zip archive of a folder);
    several are one image/DICOM folder, named by :func:`folder_name`. The names
    (``names``, the browser's, else the files' own) are checked by
    :func:`check_upload_name` and the total size against ``max_bytes`` first; refused
    files are left where they are (the layout deletes its temporary copies). Accepted
    files are moved (renamed: no copy of a large cine) into a folder of their own,
    ``<session>/upload-<random>/``; it replaces the previous upload's only once it has
    loaded (a refused or unreadable upload leaves the loaded input and its files as they
    were).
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
    # a folder of its own per upload: the previous input's files stay until this one loads
    staging = session.workdir / f"upload-{uuid.uuid4().hex[:8]}"
    dest = staging / folder_name(names) if len(files) > 1 else staging
    dest.mkdir(parents=True)
    targets = [dest / safe_name(n) for n in names]

    def load() -> str:
        if len(set(targets)) != len(targets):
            raise InputError("upload: two files have the same name; rename one")
        for f, target in zip(files, targets, strict=True):
            shutil.move(f, target)
        return load_input(session, dest if len(files) > 1 else targets[0], progress=progress,
                          max_bytes=max_bytes)

    return _load_staged(session, staging, load)


def folder_name(names: Sequence[str]) -> str:
    """The name of a folder of uploaded frames: what their names share, without the frame
    number (``run7_000.png``, ``run7_001.png`` -> ``run7``), else ``upload``.

    Examples
    --------
    >>> folder_name(["run7_000.png", "run7_001.png"]), folder_name(["a.dcm", "b.dcm"])
    ('run7', 'upload')
    """
    stems = [Path(n).stem for n in names]
    shared = stems[0] if stems else ""
    for stem in stems[1:]:  # the characters every name starts with
        while not stem.startswith(shared):
            shared = shared[:-1]
    shared = re.sub(r"[-_. ]*\d*$", "", shared)  # the frame number's start
    return safe_name(shared) if shared else "upload"
