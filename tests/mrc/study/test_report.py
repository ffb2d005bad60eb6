"""The study's export (mrc/study/report.py): ``grades.csv``'s bytes."""

from __future__ import annotations

from pathlib import Path

from mrc.study.report import export_grades


def test_grades_csv_bytes(tmp_path: Path) -> None:
    rows = [
        {"reader": "r1", "case": "c1", "method": "mrc", "label": "A", "position": 1,
         "showing": "roadmap", "imported": False, "grade": 4.5, "fit_for_use": True,
         "roadmap_off_frames": "3;7", "comment": 'two\nlines, "q" \u00e9', "time_spent_s": 12.25,
         "saved_utc": "2026-01-02T03:04:05Z", "not_exported": "x"},
        {"reader": "r2", "case": "c1", "method": "static", "grade": None},
    ]
    paths = export_grades(rows, tmp_path / "out")
    assert paths[0] == tmp_path / "out" / "grades.csv"
    # LF line ends, UTF-8, the columns in EXPORT_COLUMNS' order, a missing value empty
    assert paths[0].read_bytes() == (
        b"reader,case,method,label,position,showing,imported,grade,fit_for_use,"
        b"roadmap_off_frames,comment,time_spent_s,saved_utc\n"
        b'r1,c1,mrc,A,1,roadmap,False,4.5,True,3;7,"two\nlines, ""q"" '
        + "\u00e9".encode() + b'",12.25,2026-01-02T03:04:05Z\n'
        b"r2,c1,static,,,,,,,,,,\n")
