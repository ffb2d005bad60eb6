"""Clinicians' review files: the 0-5 grade of a run, written atomically, merged into a table.

A review is one reviewer's grade of one method on one sequence (the grade of the paper's
Table III, 0-5 in steps of 0.5), an optional comment and the frames flagged "roadmap off".
Beside each flagged frame it keeps what the run itself said of that frame (issue 10): its
expected error (``flagged_expected_error``, in ``expected_error_unit``; None where the run
had none) and whether the run's alarm flagged it low-confidence
(``flagged_low_confidence``); ``low_confidence_frames`` lists every frame the run flagged,
with the ``confidence_threshold`` it used. Sheets saved before these fields read back with
them empty.
:func:`save_review` writes it as JSON and CSV beside the recording; :func:`merge_reviews`
reads the files of several reviewers back into one table of mean grades per sequence and
method, like Table III. From a shell::

    python -m mrc_viewer.review reviews/*.json            # the table, as markdown
    python -m mrc_viewer.review reviews/*.json --csv table.csv
"""

from __future__ import annotations

import argparse
import csv
import datetime as _dt
import json
import math
import sys
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

from mrc.errors import InputError, MRCError
from mrc.frames import safe_name
from mrc.io.paths import atomic_write, write_csv_atomic

__all__ = [
    "REVIEW_FORMAT",
    "Review",
    "format_table",
    "load_review",
    "main",
    "merge_reviews",
    "review_paths",
    "save_review",
]

REVIEW_FORMAT = "mrc-review"
_CSV_FIELDS = ("reviewer", "sequence", "method", "grade", "comment", "flagged_frames",
               "recording", "saved_utc", "flagged_expected_error", "flagged_low_confidence",
               "low_confidence_frames", "expected_error_unit", "confidence_threshold")


@dataclass
class Review:
    """One reviewer's grade of one method on one sequence."""

    reviewer: str
    sequence: str
    method: str
    grade: float
    comment: str = ""
    flagged_frames: list[int] = field(default_factory=list)
    recording: str = ""
    saved_utc: str = ""
    flagged_expected_error: list[float | None] = field(default_factory=list)
    flagged_low_confidence: list[bool] = field(default_factory=list)
    low_confidence_frames: list[int] = field(default_factory=list)
    expected_error_unit: str = ""
    confidence_threshold: float | None = None

    def __post_init__(self) -> None:
        self.reviewer = self.reviewer.strip()
        if not self.reviewer:
            raise InputError("reviewer: enter your name before saving a review")
        try:
            grade = float(self.grade)
        except (TypeError, ValueError):
            raise InputError(f"grade: expected a number 0..5, got {self.grade!r}") from None
        if not (0.0 <= grade <= 5.0) or not math.isclose(grade * 2, round(grade * 2)):
            raise InputError(f"grade: expected 0..5 in steps of 0.5, got {self.grade!r}")
        self.grade = grade
        frames = [int(f) for f in self.flagged_frames]
        errors, lows = list(self.flagged_expected_error), list(self.flagged_low_confidence)
        for name, values in (("flagged_expected_error", errors),
                             ("flagged_low_confidence", lows)):
            if values and len(values) != len(frames):
                raise InputError(f"{name}: expected one value per flagged frame "
                                 f"({len(frames)}), got {len(values)}")
        errors = [_optional_float(e) for e in errors] or [None] * len(frames)
        lows = [bool(v) for v in lows] or [False] * len(frames)
        by_frame = dict(zip(frames, zip(errors, lows, strict=True), strict=True))
        self.flagged_frames = sorted(by_frame)
        has_confidence = bool(self.flagged_expected_error or self.flagged_low_confidence)
        self.flagged_expected_error = ([by_frame[f][0] for f in self.flagged_frames]
                                       if has_confidence else [])
        self.flagged_low_confidence = ([by_frame[f][1] for f in self.flagged_frames]
                                       if has_confidence else [])
        self.low_confidence_frames = sorted({int(f) for f in self.low_confidence_frames})
        self.confidence_threshold = _optional_float(self.confidence_threshold)


def _optional_float(value) -> float | None:
    """A finite float, or None for None, "", NaN (undefined)."""
    if value is None or (isinstance(value, str) and not value.strip()):
        return None
    out = float(value)
    return None if math.isnan(out) else out


def _join(values) -> str:
    return ";".join("" if v is None else str(int(v)) if isinstance(v, bool) else f"{v:g}"
                    if isinstance(v, float) else str(v) for v in values)


def _split(text: str | None) -> list[str]:
    return (text or "").split(";") if (text or "").strip() else []


def review_paths(recording: str | Path, reviewer: str) -> tuple[Path, Path]:
    """``<recording stem>.review-<reviewer>.json`` and ``.csv`` beside the recording.

    The reviewer's name is made safe by :func:`mrc.frames.safe_name` keeping ``+`` and the
    dots at its ends (``"J. Smith Jr."`` -> ``J._Smith_Jr.``): the names reviews have been
    saved under, so that a review saved before is found again (the app's DICOM export looks
    it up by the reviewer's name).
    """
    rec = Path(recording)
    stem = rec.name[:-4] if rec.name.endswith(".rrd") else rec.name
    base = f"{stem}.review-{safe_name(reviewer, keep='+', strip='_', default='x')}"
    return rec.with_name(f"{base}.json"), rec.with_name(f"{base}.csv")


def save_review(review: Review, json_path: str | Path, csv_path: str | Path) -> tuple[Path, Path]:
    """Write ``review`` as JSON and as a one-row CSV, each atomically."""
    review.saved_utc = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    doc = {"format": REVIEW_FORMAT, "version": 2, **asdict(review)}
    text = json.dumps(doc, indent=2, sort_keys=True) + "\n"
    atomic_write(json_path, lambda tmp: tmp.write_text(text, encoding="utf-8"))
    row = asdict(review)
    for key in ("flagged_frames", "flagged_expected_error", "flagged_low_confidence",
                "low_confidence_frames"):
        row[key] = _join(row[key])
    row["confidence_threshold"] = _join([review.confidence_threshold])
    write_csv_atomic(csv_path, _CSV_FIELDS, [row], lineterminator="\n")
    return Path(json_path), Path(csv_path)


def load_review(path: str | Path) -> list[Review]:
    """Reviews in a JSON review file or a CSV (one review per row)."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: review file not found")
    try:
        if p.suffix.lower() == ".csv":
            with open(p, newline="", encoding="utf-8") as fh:
                rows = list(csv.DictReader(fh))
            return [
                Review(reviewer=r["reviewer"], sequence=r["sequence"], method=r["method"],
                       grade=r["grade"], comment=r.get("comment", ""),
                       flagged_frames=[int(f) for f in (r.get("flagged_frames") or "").split(";")
                                       if f.strip()],
                       recording=r.get("recording", ""), saved_utc=r.get("saved_utc", ""),
                       flagged_expected_error=_split(r.get("flagged_expected_error")),
                       flagged_low_confidence=[v.strip() == "1" for v in
                                               _split(r.get("flagged_low_confidence"))],
                       low_confidence_frames=[int(f) for f in
                                              _split(r.get("low_confidence_frames"))],
                       expected_error_unit=r.get("expected_error_unit") or "",
                       confidence_threshold=r.get("confidence_threshold"))
                for r in rows
            ]
        doc = json.loads(p.read_text(encoding="utf-8"))
        if doc.get("format") != REVIEW_FORMAT:
            raise InputError(f"{p}: not an MRC review file (format {doc.get('format')!r})")
        fields = {k: doc[k] for k in Review.__dataclass_fields__ if k in doc}
        return [Review(**fields)]
    except (KeyError, ValueError, TypeError) as exc:
        raise InputError(f"{p}: unreadable review file ({exc})") from None


def merge_reviews(paths: Iterable[str | Path]) -> list[dict]:
    """One row per (sequence, method): reviewers, their grades and the mean grade.

    A reviewer who saved the same sequence and method twice counts once (the later save).

    Returns
    -------
    list of dict
        Keys ``sequence``, ``method``, ``n_reviewers``, ``mean_grade``, ``grades`` (reviewer
        -> grade), sorted by sequence then method.
    """
    latest: dict[tuple[str, str, str], Review] = {}
    for path in paths:
        for r in load_review(path):
            key = (r.sequence, r.method, r.reviewer)
            if key not in latest or r.saved_utc >= latest[key].saved_utc:
                latest[key] = r
    cells: dict[tuple[str, str], dict[str, float]] = {}
    for (seq, method, reviewer), r in latest.items():
        cells.setdefault((seq, method), {})[reviewer] = r.grade
    return [
        {"sequence": s, "method": m, "n_reviewers": len(g),
         "mean_grade": sum(g.values()) / len(g), "grades": dict(sorted(g.items()))}
        for (s, m), g in sorted(cells.items())
    ]


def format_table(rows: Sequence[dict]) -> str:
    """Markdown table: sequences down, methods across, mean grade (reviewers) per cell."""
    if not rows:
        return "no reviews"
    methods = sorted({r["method"] for r in rows})
    seqs = sorted({r["sequence"] for r in rows})
    cell = {(r["sequence"], r["method"]): r for r in rows}
    lines = ["| sequence | " + " | ".join(methods) + " |",
             "| --- |" + " --- |" * len(methods)]
    for s in seqs:
        vals = []
        for m in methods:
            r = cell.get((s, m))
            vals.append("—" if r is None else f"{r['mean_grade']:.2f} ({r['n_reviewers']})")
        lines.append(f"| {s} | " + " | ".join(vals) + " |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m mrc_viewer.review FILE... [--csv OUT]``: print (and save) the table."""
    parser = argparse.ArgumentParser(prog="python -m mrc_viewer.review",
                                     description="merge clinicians' review files")
    parser.add_argument("files", nargs="+", help="review files (.json or .csv)")
    parser.add_argument("--csv", default=None, help="also write the merged table as CSV")
    args = parser.parse_args(argv)
    try:
        rows = merge_reviews(args.files)
        if args.csv:
            write_csv_atomic(
                args.csv, ("sequence", "method", "n_reviewers", "mean_grade", "grades"),
                ({**r, "mean_grade": f"{r['mean_grade']:.3f}",
                  "grades": ";".join(f"{k}={v:g}" for k, v in r["grades"].items())}
                 for r in rows),
                lineterminator="\n")
    except MRCError as exc:
        print(f"mrc_viewer.review: error: {exc}", file=sys.stderr)
        return 1
    print(format_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
