"""mrc_viewer.study.reader and render: a showing as the reader gets it, blind; saving."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from sqlalchemy import select

from mrc.errors import InputError
from mrc.io.runs import load_run
from mrc.study.models import Assignment, Label, Method, Reader
from mrc.study.store import Study
from mrc_viewer.display import preset_window, render_overlay, tile_horizontal, window_level
from mrc_viewer.study.reader import PanelAnswer, ReaderPage
from mrc_viewer.study.render import ShowingFrames
from tests.mrc_viewer.study.conftest import STUDY_METHODS


def _key(study: Study, reader: str, position: int) -> dict[str, str]:
    """The investigator's key of one showing: label -> method (read from the tables)."""
    with study.sessions() as s:
        rows = s.execute(select(Label.label, Method.name)
                         .join(Method, Label.method_id == Method.id)
                         .join(Assignment, Label.assignment_id == Assignment.id)
                         .join(Reader, Assignment.reader_id == Reader.id)
                         .where(Assignment.position == position, Reader.name == reader)).all()
    return dict(rows)


def test_a_showing_carries_no_method_and_no_case_name(prepared_study, study_phantoms):
    with Study.open(prepared_study) as study:
        page = ReaderPage(study, "dr a")
        for index in range(1, 4):
            view = page.show(index, 3)
            text = repr([dataclasses.replace(view, image=None)])
            for word in (*STUDY_METHODS, *(p.name for p in study_phantoms), "repeat"):
                assert word not in text, word
            assert view.header.startswith(f"### Case {index} of 3")
            assert [p.label for p in view.panels] == ["A", "B"]


def test_each_label_draws_the_run_of_its_method(prepared_study):
    with Study.open(prepared_study) as study:
        item = study.reader_items("dr a")[0]
        key = _key(study, "dr a", item.position)
        assert sorted(key.values()) == sorted(STUDY_METHODS)
        frames = ShowingFrames(item.source, item.pixel_mm,
                               [(p.label, p.run_file) for p in item.panels])
        from mrc.sources import open_sequence

        seq = open_sequence(item.source)
        c, w = preset_window(seq.frames, "default", file_window=seq.window,
                             fov_mask=seq.fov_mask)
        shown = window_level(seq.frames, c, w)[15]
        expected = []
        for p in item.panels:
            run, _ = load_run(p.run_file)
            assert run.method == key[p.label]  # the label's file is its method's run
            expected.append(render_overlay(shown, run.masks[15], lost=bool(run.lost[15]),
                                           low_confidence=bool(run.low_confidence[15]),
                                           frame_index=15, method=p.label))
        np.testing.assert_array_equal(frames.render(15), tile_horizontal(expected))


def test_saving_checks_every_panel_first_and_splits_the_time(prepared_study):
    with Study.open(prepared_study) as study:
        page = ReaderPage(study, "dr b")
        with pytest.raises(InputError, match="grade: choose a grade for roadmap B"):
            page.save(1, [PanelAnswer("A", "4", "yes", [2], ""),
                          PanelAnswer("B", None, "no", [], "")], shown_at=0.0, now=10.0)
        with pytest.raises(InputError, match="fit_for_use: answer yes or no for roadmap A"):
            page.save(1, [PanelAnswer("A", "4", None, [], ""),
                          PanelAnswer("B", "1", "no", [], "")], shown_at=0.0, now=10.0)
        assert study.grade_rows() == []  # nothing saved of a refused showing
        page.save(1, [PanelAnswer("A", "4", "yes", [2, 5], "fine"),
                      PanelAnswer("B", "1.5", "no", [], "")], shown_at=100.0, now=130.0)
        rows = study.grade_rows()
        assert [(r["label"], r["grade"], r["fit_for_use"], r["time_spent_s"]) for r in rows] \
            == [("A", 4.0, True, 15.0), ("B", 1.5, False, 15.0)]
        assert rows[0]["roadmap_off_frames"] == "2;5"
        assert page.resume_index() == 2
        again = page.show(1)
        assert [(p.grade, p.fit_for_use, p.flags) for p in again.panels] == \
            [("4", "yes", (2, 5)), ("1.5", "no", ())]


def test_an_unknown_reader_is_refused_up_front(prepared_study):
    with Study.open(prepared_study) as study, \
            pytest.raises(InputError, match="reader: 'dr z' is not a reader of this study"):
        ReaderPage(study, "dr z")


def test_one_method_per_showing_shows_one_labelled_roadmap(tmp_path, prepared_template):
    from mrc.study.store import CaseSpec

    with Study.open(prepared_template) as source:  # its run files, taken as a batch's
        made: dict[str, list] = {}
        for r in source.renditions():
            made.setdefault((r["case"], r["source"]), []).append(
                (r["method"], str(source.run_path(r["run_file"]))))
    with Study.create(tmp_path / "single", name="single", methods=STUDY_METHODS,
                      seed=9) as study:
        study.add_cases([CaseSpec(c, src, None, tuple(runs))
                         for (c, src), runs in made.items()])
        study.add_reader("dr a")
        page = ReaderPage(study, "dr a")
        views = [page.show(i) for i in range(1, 5)]
        assert [v.total for v in views] == [4] * 4
        assert all(len(v.panels) == 1 for v in views)
        assert views[0].image.shape[1] < 2 * views[0].image.shape[0]  # one panel wide
        page.save(1, [PanelAnswer(views[0].panels[0].label, "2.5", "no", [], "")],
                  shown_at=0.0, now=8.0)
        (row,) = study.grade_rows()
        assert row["time_spent_s"] == 8.0 and row["grade"] == 2.5
