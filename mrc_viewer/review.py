"""Clinicians' review files: the 0-5 grade of a run, written atomically, merged into a table.

A review is one reviewer's grade of one method on one sequence (the grade of the paper's
Table III, 0-5 in steps of 0.5), an optional comment and the frames flagged "roadmap off".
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
import io
import json
import math
import re
import sys
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

from mrc.errors import InputError, MRCError
from mrc.pipeline import atomic_write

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
               "recording", "saved_utc")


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
        self.flagged_frames = sorted({int(f) for f in self.flagged_frames})


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._+-]+", "_", text).strip("_") or "x"


def review_paths(recording: str | Path, reviewer: str) -> tuple[Path, Path]:
    """``<recording stem>.review-<reviewer>.json`` and ``.csv`` beside the recording."""
    rec = Path(recording)
    stem = rec.name[:-4] if rec.name.endswith(".rrd") else rec.name
    base = f"{stem}.review-{_safe(reviewer)}"
    return rec.with_name(f"{base}.json"), rec.with_name(f"{base}.csv")


def save_review(review: Review, json_path: str | Path, csv_path: str | Path) -> tuple[Path, Path]:
    """Write ``review`` as JSON and as a one-row CSV, each atomically."""
    review.saved_utc = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    doc = {"format": REVIEW_FORMAT, "version": 1, **asdict(review)}
    text = json.dumps(doc, indent=2, sort_keys=True) + "\n"
    atomic_write(json_path, lambda tmp: tmp.write_text(text, encoding="utf-8"))
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=_CSV_FIELDS, lineterminator="\n")
    writer.writeheader()
    row = asdict(review)
    row["flagged_frames"] = ";".join(str(f) for f in review.flagged_frames)
    writer.writerow(row)
    atomic_write(csv_path, lambda tmp: tmp.write_text(buf.getvalue(), encoding="utf-8"))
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
                       recording=r.get("recording", ""), saved_utc=r.get("saved_utc", ""))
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
            buf = io.StringIO()
            w = csv.writer(buf, lineterminator="\n")
            w.writerow(["sequence", "method", "n_reviewers", "mean_grade", "grades"])
            for r in rows:
                w.writerow([r["sequence"], r["method"], r["n_reviewers"],
                            f"{r['mean_grade']:.3f}",
                            ";".join(f"{k}={v:g}" for k, v in r["grades"].items())])
            atomic_write(args.csv, lambda tmp: tmp.write_text(buf.getvalue(), encoding="utf-8"))
    except MRCError as exc:
        print(f"mrc_viewer.review: error: {exc}", file=sys.stderr)
        return 1
    print(format_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
