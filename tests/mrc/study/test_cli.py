"""``mrc study``: create, add (prepared through the run loop), status, export, report;
one-line errors naming the flag."""

from __future__ import annotations

import base64
import csv
import html.parser
import re
import shutil

import numpy as np
import pytest

from mrc.cli import main
from mrc.io.runs import load_run
from mrc.study.store import Study


def _grade_everything(folder, reader, base=3.0):
    with Study.open(folder) as study:
        for item in study.reader_items(reader):
            for k, p in enumerate(item.panels):
                study.save_grade(reader, item.position, p.label, grade=base + 0.5 * k,
                                 fit_for_use=k == 0, flags=[1], comment="c")


def test_create_and_add_prepare_every_method_through_the_run_loop(tmp_path, study_phantoms,
                                                                   capsys):
    st = tmp_path / "st"
    assert main(["study", "create", str(st), "--method", "static,wssd", "--seed", "4",
                 "--side-by-side", "--repeat", "0.5"]) == 0
    assert main(["study", "add", str(st), *map(str, study_phantoms), "--reader", "dr a",
                 "--reader", "dr b"]) == 0
    out = capsys.readouterr().out
    assert "prepared 2 cases: 4 run files, 0 refused, 0 failed" in out
    with Study.open(st) as study:
        renditions = study.renditions()
        assert {r["status"] for r in renditions} == {"ok"}
        for r in renditions:
            path = study.run_path(r["run_file"])
            assert r["method"] not in path.name  # the file name says nothing of the method
            run, _ = load_run(path)
            assert run.method == r["method"] and run.masks.shape[0] == 20
        assert (st / "runs" / study_phantoms[0].name / "mask.png").is_file()
    assert main(["study", "status", str(st)]) == 0
    out = capsys.readouterr().out
    assert "2 cases x 2 methods; run files: 4 ok" in out
    assert "dr a: 0 of 3 showings graded (next 1)" in out
    # adding the same runs again adds nothing and prepares nothing
    assert main(["study", "add", str(st), *map(str, study_phantoms)]) == 0
    assert "0 cases added (2 there already)" in capsys.readouterr().out


def test_export_and_report_write_the_tables_and_figures(prepared_study, capsys):
    _grade_everything(prepared_study, "dr a")
    _grade_everything(prepared_study, "dr b", base=2.5)
    out = prepared_study.parent / "out"
    assert main(["study", "report", str(prepared_study), "--out", str(out)]) == 0
    for name in ("report.md", "report.html", "mean_grade.png", "fit_for_use.png", "grades.csv",
                 "grades.parquet"):
        assert (out / name).is_file(), name
    assert (out / "mean_grade.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with open(out / "grades.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 2 * 3 * 2  # 2 readers x 3 showings x 2 roadmaps
    import pyarrow.parquet as pq

    table = pq.read_table(out / "grades.parquet").to_pylist()
    assert [r["grade"] for r in table] == [float(r["grade"]) for r in rows]
    assert {r["method"] for r in rows} == {"wssd", "static"}
    text = (out / "report.md").read_text()
    assert "## Grades per method" in text and "## Agreement between readers" in text
    # the report's mean grade of each method is the one of the export's first showings
    for method in ("wssd", "static"):
        g = [float(r["grade"]) for r in rows
             if r["method"] == method and r["showing"] == "first"]
        assert f"| {method} | 2 | 4 | {np.mean(g):.2f} |" in text
    assert "Weighted Cohen's kappa" in text
    assert "## Agreement of each reader with themselves" in text
    assert main(["study", "export", str(prepared_study), "--out", str(out / "x")]) == 0
    assert (out / "x" / "grades.csv").read_text() == (out / "grades.csv").read_text()


def test_a_batch_results_folder_is_taken_as_it_is(tmp_path, prepared_study, capsys):
    batch = tmp_path / "batch"
    (batch / "runs").mkdir(parents=True)
    with Study.open(prepared_study) as study:
        rows = [{"run": r["case"], "path": r["source"], "method": r["method"],
                 "status": "ok", "out": f"runs/{r['case']}-{r['method']}.npz"}
                for r in study.renditions()]
        for r, rend in zip(rows, study.renditions(), strict=True):
            shutil.copy(study.run_path(rend["run_file"]), batch / r["out"])
    rows.append({"run": "x", "path": "/x", "method": "gpr", "status": "failed", "out": ""})
    with open(batch / "results.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    st = tmp_path / "st2"
    assert main(["study", "create", str(st), "--method", "wssd,static"]) == 0
    assert main(["study", "add", str(st), "--batch", str(batch)]) == 0
    assert "prepared 0 cases: 0 run files" in capsys.readouterr().out  # nothing to run
    with Study.open(st) as study:
        assert len(study.renditions("ok")) == 4 and not study.renditions("pending")


@pytest.mark.parametrize(("argv", "message"), [
    (["create", "{st}", "--method", "mrc,nope"], "mrc: error: --method: unknown method 'nope'"),
    (["create", "{st}", "--method", "mrc", "--db", "mysql://h/d"],
     "mrc: error: --db: expected a postgresql:// or sqlite:// URL"),
    (["status", "{st}"], "mrc: error: STUDY: {st}: not a study folder (no study.json)"),
    (["add", "{prepared}"], "mrc: error: INPUT: nothing to add"),
    (["add", "{prepared}", "--reader", " "], "mrc: error: --reader: expected a name"),
    (["add", "{prepared}", "--batch", "{st}"], "mrc: error: --batch: {st}: no results.csv"),
])
def test_bad_input_is_one_line_naming_the_flag(tmp_path, prepared_study, capsys, argv,
                                               message):
    fill = {"st": str(tmp_path / "none"), "prepared": str(prepared_study)}
    code = main(["study", *(a.format(**fill) for a in argv)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1
    assert err[0].startswith(message.format(**fill)), err[0]


def test_a_bad_share_is_refused_by_the_parser(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        main(["study", "create", str(tmp_path / "st"), "--method", "mrc", "--repeat", "2"])
    assert info.value.code == 2
    assert "--repeat: expected a share in [0, 1], got 2.0" in capsys.readouterr().err


def test_a_missing_study_extra_is_named_in_one_line(tmp_path, capsys, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "sqlalchemy", None)  # as if not installed
    assert main(["study", "status", str(tmp_path)]) == 1
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("mrc: error: this needs the 'study' extra")
    assert "pip install 'mrc[study]'" in line


class _Page(html.parser.HTMLParser):
    """What a report page holds: its tables (cell texts), headings, images, resources."""

    def __init__(self) -> None:
        super().__init__()
        self.tables: list[list[list[str]]] = []
        self.headings: list[str] = []
        self.images: list[str] = []
        self.tags: set[str] = set()
        self.links: list[str] = []
        self._cell: list[str] | None = None
        self._heading: list[str] | None = None

    def handle_starttag(self, tag, attrs):
        self.tags.add(tag)
        a = dict(attrs)
        self.links += [v for k, v in attrs if k in ("href", "src") and v]
        if tag == "img":
            self.images.append(a["src"])
        elif tag == "table":
            self.tables.append([])
        elif tag == "tr":
            self.tables[-1].append([])
        elif tag in ("td", "th"):
            self._cell = []
        elif tag in ("h1", "h2"):
            self._heading = []

    def handle_endtag(self, tag):
        if tag in ("td", "th"):
            self.tables[-1][-1].append("".join(self._cell))
            self._cell = None
        elif tag in ("h1", "h2"):
            self.headings.append("".join(self._heading))
            self._heading = None

    def handle_data(self, data):
        for part in (self._cell, self._heading):
            if part is not None:
                part.append(data)


def _markdown_tables(text: str) -> list[list[list[str]]]:
    tables, current = [], None
    for line in text.splitlines():
        if line.startswith("|"):
            if current is None:
                current = []
                tables.append(current)
            if not line.startswith("| --- |") and not line.startswith("|" + " --- |"):
                cells = re.split(r"(?<!\\)\|", line.strip()[1:-1])
                current.append([c.strip().replace("\\|", "|") for c in cells])
        else:
            current = None
    return tables


def test_the_html_report_holds_the_markdown_report_and_its_figures(prepared_study):
    """report.html: the tables and headings of report.md, the figures embedded (the PNG
    files' bytes), every text escaped, nothing fetched from elsewhere."""
    with Study.open(prepared_study) as study:
        study.add_reader("dr <b>c</b> | x")  # a name that HTML and Markdown must escape
    _grade_everything(prepared_study, "dr a")
    _grade_everything(prepared_study, "dr b", base=2.5)
    out = prepared_study.parent / "out"
    assert main(["study", "report", str(prepared_study), "--out", str(out)]) == 0
    text = (out / "report.html").read_text(encoding="utf-8")
    md = (out / "report.md").read_text(encoding="utf-8")
    page = _Page()
    page.feed(text)
    page.close()
    assert text.startswith("<!DOCTYPE html>")
    assert page.tables and page.tables == _markdown_tables(md)
    assert ["dr <b>c</b> | x", "3", "0"] in page.tables[0]  # the name as text, escaped
    assert "b" not in page.tags and "script" not in page.tags and "link" not in page.tags
    assert page.headings == [line.lstrip("# ") for line in md.splitlines()
                             if line.startswith("#")]
    assert len(page.images) == 2 and all(s.startswith("data:image/png;base64,")
                                         for s in page.images)
    embedded = [base64.b64decode(s.split(",", 1)[1]) for s in page.images]
    assert embedded == [(out / n).read_bytes() for n in ("mean_grade.png", "fit_for_use.png")]
    assert all(link.startswith("data:") for link in page.links)
    assert "http://" not in text and "https://" not in text and "url(" not in text
    # the paragraphs too: every sentence of the Markdown is in the page's text
    for line in md.splitlines():
        if line and not line.startswith(("|", "#", "![")):
            assert html.escape(line) in text, line
