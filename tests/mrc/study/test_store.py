"""mrc.study.store: a study on SQLite and on PostgreSQL; grades saved, replaced, resumed,
checked; readers blind and apart; review files imported."""

from __future__ import annotations

import dataclasses

import pytest

from mrc.errors import InputError
from mrc.study.store import CaseSpec, Study

METHODS = ["wssd", "static"]


def _study(tmp_path, db, *, n_cases=4, side_by_side=True, repeat=0.0, readers=("dr a",)):
    study = Study.create(tmp_path / "st", name="t", methods=METHODS, seed=11,
                         side_by_side=side_by_side, repeat_fraction=repeat, db=db)
    study.add_cases([CaseSpec(f"case{i}", f"/data/run{i}.dcm") for i in range(n_cases)])
    for r in readers:
        study.add_reader(r)
    return study


def _grade_all(study, reader, grade=3.0):
    for item in study.reader_items(reader):
        for p in item.panels:
            study.save_grade(reader, item.position, p.label, grade=grade, fit_for_use=True)


def test_a_study_round_trips_through_its_folder(tmp_path, db):
    study = _study(tmp_path, db)
    items = study.reader_items("dr a")
    study.save_grade("dr a", items[0].position, "B", grade=4.5, fit_for_use=False,
                     flags=[3, 1, 3], comment="drifts", time_spent_s=12.5)
    study.close()
    again = Study.open(tmp_path / "st", db=db)
    assert again.info()["methods"] == METHODS
    (row,) = again.grade_rows()
    assert (row["reader"], row["label"], row["grade"], row["fit_for_use"]) == \
        ("dr a", "B", 4.5, False)
    assert row["roadmap_off_frames"] == "1;3" and row["comment"] == "drifts"
    assert row["time_spent_s"] == 12.5 and row["showing"] == "first"
    assert row["method"] in METHODS
    again.close()


def test_saving_again_replaces_the_grade_and_adds_the_time(tmp_path, db):
    study = _study(tmp_path, db)
    pos = study.reader_items("dr a")[0].position
    study.save_grade("dr a", pos, "A", grade=2, fit_for_use=True, flags=[1, 2],
                     time_spent_s=10)
    study.save_grade("dr a", pos, "A", grade=3.5, fit_for_use=False, flags=[5],
                     comment="second look", time_spent_s=4)
    (row,) = study.grade_rows()
    assert (row["grade"], row["fit_for_use"], row["roadmap_off_frames"], row["comment"],
            row["time_spent_s"]) == (3.5, False, "5", "second look", 14.0)
    study.close()


def test_a_reader_resumes_at_the_first_showing_not_fully_graded(tmp_path, db):
    study = _study(tmp_path, db)
    items = study.reader_items("dr a")
    assert study.resume_index("dr a") == 1
    study.save_grade("dr a", items[0].position, "A", grade=1, fit_for_use=False)
    assert study.resume_index("dr a") == 1  # B of the first showing still open
    study.save_grade("dr a", items[0].position, "B", grade=1, fit_for_use=False)
    assert study.resume_index("dr a") == 2
    _grade_all(study, "dr a")
    assert study.resume_index("dr a") == len(items) + 1
    assert study.status()["readers"][0]["next"] is None
    study.close()


def test_what_a_reader_is_given_names_no_method(tmp_path, db):
    study = _study(tmp_path, db, repeat=0.5)
    for item in study.reader_items("dr a"):
        text = repr(dataclasses.asdict(item))
        for method in METHODS:
            assert method not in text
        assert "case" not in item.source  # the source is the file, not the case's name
    study.close()


def test_readers_see_only_their_own_grades(tmp_path, db):
    study = _study(tmp_path, db, readers=("dr a", "dr b"))
    _grade_all(study, "dr a", grade=5)
    assert all(p.saved is not None for i in study.reader_items("dr a") for p in i.panels)
    assert all(p.saved is None for i in study.reader_items("dr b") for p in i.panels)
    # and a reader cannot write into another's showing: positions are their own
    pos = study.reader_items("dr b")[0].position
    study.save_grade("dr b", pos, "A", grade=0, fit_for_use=False)
    grades = {(r["reader"], r["grade"]) for r in study.grade_rows()}
    assert ("dr b", 0.0) in grades and ("dr a", 0.0) not in grades
    study.close()


def test_cases_added_later_extend_every_readers_order(tmp_path, db):
    study = _study(tmp_path, db, n_cases=3)
    before = [(i.position, i.source) for i in study.reader_items("dr a")]
    study.add_cases([CaseSpec("late", "/data/late.dcm")])
    after = [(i.position, i.source) for i in study.reader_items("dr a")]
    assert after[:3] == before and after[3][1] == "/data/late.dcm"
    study.close()


def test_repeated_showings_are_graded_apart(tmp_path, db):
    study = _study(tmp_path, db, n_cases=4, repeat=0.5)
    items = study.reader_items("dr a")
    assert len(items) == 6
    _grade_all(study, "dr a")
    showings = [r["showing"] for r in study.grade_rows()]
    assert showings.count("repeat") == 4 and showings.count("first") == 8
    study.close()


@pytest.mark.parametrize(("kwargs", "message", "param"), [
    ({"grade": 5.5}, r"grade: expected 0..5 in steps of 0.5, got 5.5", "grade"),
    ({"grade": 2.25}, r"grade: expected 0..5 in steps of 0.5", "grade"),
    ({"grade": "good"}, r"grade: expected a number 0..5, got 'good'", "grade"),
    ({"fit_for_use": None}, r"fit_for_use: answer yes or no", "fit_for_use"),
    ({"flags": [99]}, r"flags: frames \[99\] are not frames of this case", "flags"),
    ({"time_spent_s": -1}, r"time_spent_s: expected seconds >= 0", "time_spent_s"),
    ({"label": "Z"}, r"label: reader 'dr a' has no roadmap 'Z'", "label"),
])
def test_bad_grades_are_refused_naming_the_parameter(tmp_path, kwargs, message, param):
    study = _study(tmp_path, None)
    for r in study.renditions():  # every case 10 frames
        study.set_rendition(r["id"], status="pending", n_frames=10)
    pos = study.reader_items("dr a")[0].position
    args = {"grade": 3, "fit_for_use": True, "flags": [], "time_spent_s": 0, "label": "A",
            **kwargs}
    label = args.pop("label")
    with pytest.raises(InputError, match=message) as info:
        study.save_grade("dr a", pos, label, **args)
    assert info.value.param == param
    assert study.grade_rows() == []  # nothing half-saved
    study.close()


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"methods": ["wssd", "wssd"]}, "methods: expected each method once"),
    ({"methods": []}, "methods: expected 1 to 26 methods, got 0"),
    ({"repeat_fraction": 2}, r"repeat_fraction: expected a share in \[0, 1\]"),
    ({"name": " "}, "name: expected a name of 1 to 100 printable characters"),
])
def test_bad_designs_are_refused(tmp_path, kwargs, message):
    args = {"name": "t", "methods": METHODS, **kwargs}
    with pytest.raises(InputError, match=message):
        Study.create(tmp_path / "st", **args)
    assert not (tmp_path / "st" / "study.json").exists()


def test_opening_refuses_what_is_not_a_study(tmp_path):
    with pytest.raises(InputError, match="not a study folder"):
        Study.open(tmp_path)
    _study(tmp_path, None).close()
    with pytest.raises(InputError, match="a study exists here already"):
        Study.create(tmp_path / "st", name="t2", methods=METHODS)
    with pytest.raises(InputError, match="reader: 'nobody' is not a reader of this study"):
        Study.open(tmp_path / "st").reader_items("nobody")


def test_a_case_name_with_another_source_is_refused(tmp_path):
    study = _study(tmp_path, None)
    assert study.add_cases([CaseSpec("case0", "/data/run0.dcm")]) == []  # the same: skipped
    with pytest.raises(InputError, match="the study has a case 'case0' from"):
        study.add_cases([CaseSpec("case0", "/elsewhere.dcm")])
    study.close()


@dataclasses.dataclass
class _Review:  # what mrc_viewer.review.Review holds
    reviewer: str
    sequence: str
    method: str
    grade: float
    comment: str = ""
    flagged_frames: list = dataclasses.field(default_factory=list)
    recording: str = ""


def test_review_files_import_as_unblinded_grades(tmp_path, db):
    study = _study(tmp_path, db)
    reviews = [_Review("dr c", "case0", "wssd", 4.0, "ok", [2, 7], "r.rrd"),
               _Review("dr c", "old run", "static", 1.5)]
    assert study.import_reviews(reviews) == 2
    assert study.import_reviews([_Review("dr c", "case0", "wssd", 3.0)]) == 1  # replaces
    rows = {(r["case"], r["method"]): r for r in study.grade_rows()}
    assert rows[("case0", "wssd")]["grade"] == 3.0 and rows[("case0", "wssd")]["imported"]
    assert rows[("old run", "static")]["fit_for_use"] is None
    assert len(rows) == 2
    # the imported reviewer is a reader with nothing blinded to show for those grades,
    # and the imported case is never shown to the readers
    assert "dr c" in study.readers()
    assert all("old run" not in i.source for i in study.reader_items("dr a"))
    with pytest.raises(InputError, match=r"reviews: 'gpr' .* is not a method of this study"):
        study.import_reviews([_Review("dr c", "case0", "gpr", 3.0)])
    study.close()
