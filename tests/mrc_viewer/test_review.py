"""Review files (mrc_viewer/review.py): their names, so that a saved review is found again."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from mrc_viewer.review import Review, load_review, review_paths, save_review


def _name_saved_before(reviewer: str) -> str:
    """How review files have been named since the app saved reviews (pinned, not shared):
    a review a user saved under this name must still be found by :func:`review_paths`."""
    return re.sub(r"[^A-Za-z0-9._+-]+", "_", reviewer).strip("_") or "x"


@pytest.mark.parametrize(
    ("reviewer", "part"),
    [
        ("dr a", "dr_a"),
        ("Dr.O+Brien", "Dr.O+Brien"),
        ("J. Smith Jr.", "J._Smith_Jr."),
        (".x", ".x"),
        ("  _x_ ", "x"),
        ("Ren\u00e9e M\u00fcller", "Ren_e_M_ller"),
        ("\u5c71\u7530", "x"),
        ("a/b\\c", "a_b_c"),
    ],
)
def test_review_file_names_are_those_saved_before(reviewer: str, part: str) -> None:
    json_path, csv_path = review_paths(Path("recs/run-mrc-20240506T070809Z.rrd"), reviewer)
    assert part == _name_saved_before(reviewer)
    assert json_path == Path(f"recs/run-mrc-20240506T070809Z.review-{part}.json")
    assert csv_path == json_path.with_suffix(".csv")


def test_a_review_saved_before_is_found_again(tmp_path: Path) -> None:
    rec = tmp_path / "HasFragmentSequence-mrc-20240506T070809Z.rrd"
    rec.write_bytes(b"")
    # The files as an earlier version wrote them, under their literal names.
    old_json = tmp_path / "HasFragmentSequence-mrc-20240506T070809Z.review-J._Smith_Jr..json"
    old_csv = old_json.with_suffix(".csv")
    save_review(Review(reviewer="J. Smith Jr.", sequence="HasFragmentSequence",
                       method="mrc", grade=4.5, flagged_frames=[3]), old_json, old_csv)
    json_path, _ = review_paths(rec, "J. Smith Jr.")
    assert json_path == old_json and json_path.is_file()
    (found,) = load_review(json_path)
    assert (found.reviewer, found.grade, found.flagged_frames) == ("J. Smith Jr.", 4.5, [3])


def test_review_and_table_csv_bytes(tmp_path: Path) -> None:
    from mrc_viewer.review import main

    a = Review(reviewer='Dr, "A"', sequence="s;1", method="mrc", grade=4.5,
               comment="two\nlines", flagged_frames=[3, 1])
    json_a, csv_a = save_review(a, tmp_path / "a.json", tmp_path / "a.csv")
    json_b, _ = save_review(Review(reviewer="b", sequence="s;1", method="mrc", grade=3),
                            tmp_path / "b.json", tmp_path / "b.csv")
    assert csv_a.read_bytes() == (
        b"reviewer,sequence,method,grade,comment,flagged_frames,recording,saved_utc,"
        b"flagged_expected_error,flagged_low_confidence,low_confidence_frames,"
        b"expected_error_unit,confidence_threshold\n"
        b'"Dr, ""A""",s;1,mrc,4.5,"two\nlines",1;3,,' + a.saved_utc.encode() + b",,,,,\n")
    assert main([str(json_a), str(json_b), "--csv", str(tmp_path / "t.csv")]) == 0
    assert (tmp_path / "t.csv").read_bytes() == (
        b'sequence,method,n_reviewers,mean_grade,grades\ns;1,mrc,2,3.750,"Dr, ""A""=4.5;b=3"\n')
