"""``mrc pacs find`` and ``mrc export-dicom``: DICOMweb query and DICOM out (issue 15).

``mrc compensate dicomweb:URL/studies/S/series/R`` needs nothing here: the address flows to
:func:`mrc.io.load_sequence`, which fetches the series (docs/PACS.md).
"""

from __future__ import annotations

import argparse

from mrc.sources import is_dicomweb

__all__ = ["add_pacs_parsers", "format_series"]


def format_series(series: list, *, keep_identifiers: bool = False) -> list[str]:
    """The lines ``mrc pacs find`` prints: one per series, then how to open it."""
    lines = []
    for i, s in enumerate(series, 1):
        frames = "?" if s.n_frames is None else str(s.n_frames)
        head = (f"{i:3d}. {s.modality} series {s.series_number if s.series_number else '?'}: "
                f"{s.n_instances if s.n_instances is not None else '?'} instance(s), "
                f"{frames} frames")
        if keep_identifiers and s.identifiers:
            head += " | " + ", ".join(f"{k} {v}" for k, v in s.identifiers.items())
        lines.append(head)
        lines.append(f"     {s.spec}")
    return lines


def _cmd_find(args: argparse.Namespace) -> int:
    from mrc.pacs.dicomweb import PacsError, configured_server, find_series

    url = args.url or configured_server()
    if not url:
        raise PacsError("pacs find: no server URL; give one (e.g. "
                        "http://127.0.0.1:8042/dicom-web) or set MRC_DICOMWEB_URL")
    args.url = url
    series = find_series(
        args.url, patient_id=args.patient_id, study_date=args.study_date,
        modality=args.modality, keep_identifiers=args.show_identifiers, limit=args.limit,
        timeout_s=args.timeout,
    )
    if not series:
        print(f"no {'/'.join(args.modality or ('XA', 'RF'))} series found on {args.url}")
        return 0
    for line in format_series(series, keep_identifiers=args.show_identifiers):
        print(line)
    if not args.show_identifiers:
        print("(patient and study identifiers hidden; --show-identifiers shows them)")
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from mrc.io.paths import check_output_folder
    from mrc.pacs.dicom_out import decide_identifiers, export_dicom

    keep = True if args.keep_identifiers else False if args.deidentify else None
    decide_identifiers(args.source, args.stow, keep, name="--stow")  # named as typed
    reads = [args.run] if is_dicomweb(args.source) else [args.run, args.source]
    check_output_folder(args.out, inputs=reads, name="--out")  # named as the user typed it
    result = export_dicom(
        args.run, args.source, args.out, keep_identifiers=keep,
        review=args.review, secondary_capture=args.secondary_capture, stow_url=args.stow,
        uid_salt=args.uid_salt,
    )
    for note in result.notes:
        print(note)
    return 0


def add_pacs_parsers(sub: argparse._SubParsersAction) -> None:
    """Register ``mrc pacs find`` and ``mrc export-dicom``."""
    p = sub.add_parser("pacs", help="query a PACS over DICOMweb")
    pacs_sub = p.add_subparsers(dest="pacs_command", required=True)
    f = pacs_sub.add_parser("find", help="list the XA/RF series of a DICOMweb server (QIDO-RS)")
    f.add_argument("url", nargs="?", default=None,
                   help="DICOMweb root, e.g. http://127.0.0.1:8042/dicom-web "
                        "(default MRC_DICOMWEB_URL)")
    f.add_argument("--patient-id", default=None, help="only this Patient ID")
    f.add_argument("--study-date", default=None, help="YYYYMMDD or YYYYMMDD-YYYYMMDD")
    f.add_argument("--modality", action="append", default=None,
                   help="modality to list (repeatable; default XA and RF)")
    f.add_argument("--limit", type=int, default=None, help="at most this many per modality")
    f.add_argument("--show-identifiers", action="store_true",
                   help="show patient name and ID, dates, descriptions (hidden by default)")
    f.add_argument("--timeout", type=float, default=None,
                   help="seconds per request (default MRC_DICOMWEB_TIMEOUT or 30)")
    f.set_defaults(func=_cmd_find)

    e = sub.add_parser(
        "export-dicom",
        help="write a run as DICOM: Segmentation, optional Secondary Capture and review SR",
    )
    e.add_argument("run", help="RUN.npz written by 'mrc compensate'")
    e.add_argument("--source", required=True,
                   help="the DICOM file or dicomweb: series the run was computed from")
    e.add_argument("--out", required=True, help="folder for the DICOM files")
    e.add_argument("--review", default=None, help="the clinician's review JSON: adds an SR")
    e.add_argument("--secondary-capture", action="store_true",
                   help="also the roadmap burned into the frames (multi-frame SC)")
    e.add_argument("--stow", default=None, metavar="URL",
                   help="also store the objects on this DICOMweb root (STOW-RS); when it is "
                        "the server the dicomweb: --source came from, they are filed with "
                        "the source study (identifiers kept) unless --deidentify")
    who = e.add_mutually_exclusive_group()
    who.add_argument("--keep-identifiers", action="store_true",
                     help="keep the source's patient and study (default: only when --stow "
                          "is the source's server; de-identified otherwise)")
    who.add_argument("--deidentify", action="store_true",
                     help="de-identify, even when --stow is the server the source came from")
    e.add_argument("--uid-salt", default=None,
                   help="secret that makes the new UIDs of de-identified exports repeatable")
    e.set_defaults(func=_cmd_export)
