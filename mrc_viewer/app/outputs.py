"""What a session's run leaves behind: reviews, PNG/MP4 media, DICOM objects, copies.

Everything is written atomically into the app's ``recordings/`` folder (or beside the
run's recording, for reviews) and named ``<sequence>-<method>-<UTC time>``.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from mrc.errors import InputError
from mrc.io.paths import atomic_write
from mrc_viewer.app.session import Session, recording_name
from mrc_viewer.review import Review, review_paths, save_review

__all__ = [
    "download_copies", "export_dicom_objects", "export_media", "export_session",
    "save_session_review",
]


def save_session_review(session: Session, reviewer: str, grade: float, comment: str = ""
                        ) -> tuple[Path, Path]:
    """Write the review of the last run beside its recording (JSON and CSV, atomically)."""
    session.require_loaded()
    if session.run is None:
        raise InputError("review: run a method before grading it")
    if not (reviewer or "").strip():
        raise InputError("reviewer: the name is empty; type your name (or initials) above "
                         "the grade, then save")
    run = session.run
    flagged = sorted(session.flags)
    errors = [float(run.expected_error[f]) for f in flagged]
    lows = [bool(run.low_confidence[f]) for f in flagged]
    alarm = np.flatnonzero(run.low_confidence).tolist()
    review = Review(reviewer=reviewer or "", sequence=session.seq.name,
                    method=run.method, grade=grade, comment=comment or "",
                    flagged_frames=flagged, recording=run.recording.name,
                    flagged_expected_error=errors, flagged_low_confidence=lows,
                    low_confidence_frames=alarm,
                    expected_error_unit=run.confidence.confidence_unit,
                    confidence_threshold=run.confidence.threshold)
    return save_review(review, *review_paths(session.run.recording, review.reviewer))


def export_media(session: Session, *, png: bool = True, mp4: bool = True,
                 out_dir: str | Path | None = None) -> list[Path]:
    """The last run's overlays a colleague opens without Rerun: PNG frames and an MP4.

    Drawn with the session's display window and roadmap style and opacity
    (:mod:`mrc_viewer.exports`; every method of the run side by side), into
    ``recordings/<sequence>-<methods>-<UTC time>-frames/`` and ``...-<UTC time>.mp4``,
    each written whole or not at all. Returns the MP4 and the PNG files.
    """
    from mrc_viewer.exports import export_mp4, export_png_frames, prepare_export

    session.require_loaded()
    run = session.run
    if run is None or not run.results:
        raise InputError("export: run a method first")
    if not (png or mp4):
        raise InputError("export: choose PNG frames, an MP4 cine or both")
    out = Path(out_dir) if out_dir is not None else session.root / "recordings"
    out.mkdir(parents=True, exist_ok=True)
    v = session.view
    window = (v.center, v.width) if v.preset == "custom" else v.preset
    plan = prepare_export([run.results[m] for m in run.methods], session.seq,
                          window=window, invert=v.invert, style=v.layers.style,
                          opacity=v.layers.opacity)
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    base = f"{recording_name(session.seq.name, '+'.join(run.methods))}-{stamp}"
    written: list[Path] = []
    if mp4:
        written.append(export_mp4(plan, None, out / f"{base}.mp4", fps=session.fps))
    if png:
        written += export_png_frames(plan, None, out / f"{base}-frames")
    return written


def export_dicom_objects(session: Session, reviewer: str = "", *,
                         stow_url: str | None = None, out_dir: str | Path | None = None):
    """The last run's roadmap as DICOM: a Segmentation, a burned-in Secondary Capture and,
    when ``reviewer`` saved one, the review as a Structured Report
    (:func:`mrc.pacs.dicom_out.export_masks`), into ``recordings/<...>-dicom/``; stored on
    ``stow_url`` (STOW-RS) when given. De-identified, except when they are stored back on
    the server the session's ``dicomweb:`` series came from: they are then filed with the
    source study, as ``mrc export-dicom --stow`` does
    (:func:`mrc.pacs.dicom_out.decide_identifiers`; the notes say which). Needs a DICOM
    source (a file, a folder or a PACS series). Returns the
    :class:`~mrc.pacs.dicom_out.ExportResult`.
    """
    from mrc.pacs.dicom_out import export_masks
    from mrc_viewer.review import load_review

    session.require_loaded()
    run = session.run
    if run is None:
        raise InputError("export: run a method first")
    if not session.has_dicom_source:
        raise InputError(f"DICOM export: {session.seq.name} was not loaded from DICOM, so "
                         "there are no DICOM frames to reference; export the recording or "
                         "the MP4 instead, or load the run's DICOM file")
    review = None
    if (reviewer or "").strip():
        paths = review_paths(run.recording, reviewer.strip())
        if paths[0].is_file():
            review = load_review(paths[0])[0]
    out = Path(out_dir) if out_dir is not None else session.root / "recordings"
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    folder = out / f"{recording_name(session.seq.name, run.method)}-{stamp}-dicom"
    out.mkdir(parents=True, exist_ok=True)
    return export_masks(run.masks, session.source, folder,
                        pixel_spacing_mm=session.seq.pixel_spacing_mm, keep_identifiers=None,
                        review=review, secondary_capture=True,
                        stow_url=(stow_url or "").strip() or None, lost=run.lost,
                        contrast_frames=np.flatnonzero(~run.live).tolist(),
                        low_confidence=run.low_confidence, fallback=run.result.fallback)


def export_session(session: Session, reviewer: str = "", *, out_dir: str | Path | None = None
                   ) -> list[Path]:
    """Copy the recording, the mask PNG the run used and the review (if saved) into
    ``recordings/`` (a mask edited after the run is not the run's: it is not exported).

    ``out_dir`` defaults to ``<app folder>/recordings``; every file is written atomically
    and named ``<sequence>-<method>-<UTC time>``.
    """
    session.require_loaded()
    if session.run is None:
        raise InputError("export: run a method first")
    out = Path(out_dir) if out_dir is not None else session.root / "recordings"
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    base = f"{recording_name(session.seq.name, session.run.method)}-{stamp}"
    written = []

    def copier(src: Path) -> Callable[[Path], None]:
        return lambda tmp: shutil.copyfile(src, tmp)

    written.append(atomic_write(out / f"{base}.rrd", copier(session.run.recording)))
    mask_file = session.run.mask_file
    if mask_file is None or not mask_file.is_file():
        raise InputError("export: the vessel mask of the last run is gone from the session "
                         "folder; run the method again, then export")
    written.append(atomic_write(out / f"{base}-mask.png", copier(mask_file)))  # byte for byte
    for src in sorted(session.run.recording.parent.glob(
            f"{session.run.recording.name[:-4]}.review-*")):
        suffix = src.name.split(".review-", 1)[1]
        written.append(atomic_write(out / f"{base}.review-{suffix}", copier(src)))
    return written


def download_copies(session: Session, files: Sequence[Path]) -> list[Path]:
    """Copies of ``files`` in the session's own download folder, for the browser.

    The app's file route serves nothing of the working folder itself; a file the page
    offers for download is copied to ``<root>/mrc-sessions/.gradio/mrc-<session id>/``,
    named by the session's secret id and removed with the session.
    """
    out = []
    for src in files:
        dest = session.downloads / Path(src).name
        out.append(atomic_write(dest, lambda tmp, src=src: shutil.copyfile(src, tmp)))
    return out
