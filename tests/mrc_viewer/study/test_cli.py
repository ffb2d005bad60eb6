"""``mrc-viewer study``: review files into a study; one-line errors."""

from __future__ import annotations

import pytest

from mrc.study.store import Study
from mrc_viewer.cli import main
from mrc_viewer.review import Review, review_paths, save_review


def test_review_files_of_the_app_import_into_a_study(prepared_study, tmp_path, capsys):
    rec = tmp_path / "ph0-wssd.rrd"
    j1, c1 = review_paths(rec, "dr c")
    save_review(Review("dr c", "ph0", "wssd", 3.5, "good", [4, 2]), j1, c1)
    j2, c2 = review_paths(tmp_path / "old-static.rrd", "dr d")
    save_review(Review("dr d", "old", "static", 1.0), j2, c2)
    assert main(["study", "import-reviews", str(prepared_study), str(j1), str(c2)]) == 0
    assert "imported 2 reviews from 2 files" in capsys.readouterr().out
    with Study.open(prepared_study) as study:
        rows = {(r["reader"], r["case"], r["method"]): r for r in study.grade_rows()}
    assert rows[("dr c", "ph0", "wssd")]["grade"] == 3.5
    assert rows[("dr c", "ph0", "wssd")]["roadmap_off_frames"] == "2;4"
    assert rows[("dr d", "old", "static")]["imported"] is True


@pytest.mark.parametrize(("argv", "message"), [
    (["serve", "{st}", "--reader", "dr z"],
     "mrc-viewer: error: reader: 'dr z' is not a reader of this study"),
    (["serve", "{none}", "--reader", "dr a"], "mrc-viewer: error: {none}: not a study folder"),
    (["import-reviews", "{st}", "{none}/x.json"], "mrc-viewer: error: {none}/x.json: review "
     "file not found"),
])
def test_errors_are_one_line(prepared_study, tmp_path, capsys, argv, message):
    fill = {"st": str(prepared_study), "none": str(tmp_path / "none")}
    assert main(["study", *(a.format(**fill) for a in argv)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(message.format(**fill)), err
