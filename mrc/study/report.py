"""``mrc study report`` and ``export``: the study's results as Markdown, HTML, figures, tables.

:func:`export_grades` writes every grade, unblinded (reader, case, method, label, showing,
grade, fit for use, frames flagged "roadmap off", comment, time spent), as ``grades.csv``
and, when pyarrow is installed, ``grades.parquet``. :func:`write_report` writes
``report.md`` (the design, the progress, the tables of :mod:`mrc.study.stats`), its
figures ``mean_grade.png`` and ``fit_for_use.png`` (matplotlib, the ``plots`` extra),
``report.html`` (the same content from the same blocks, :func:`report_blocks`, with the
figures embedded: one file that opens offline) and the same export. Every file is
written atomically.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import pandas as pd

from mrc._extras import require
from mrc.io.paths import atomic_write, write_csv_atomic
from mrc.study import stats
from mrc.study.store import Study

__all__ = ["EXPORT_COLUMNS", "export_grades", "report_blocks", "report_html", "report_markdown",
           "write_report"]

EXPORT_COLUMNS = ("reader", "case", "method", "label", "position", "showing", "imported",
                  "grade", "fit_for_use", "roadmap_off_frames", "comment", "time_spent_s",
                  "saved_utc")


def export_grades(rows: list[dict[str, Any]], out: str | os.PathLike) -> list[Path]:
    """``grades.csv`` (and ``grades.parquet`` with pyarrow) in the folder ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "grades.csv"]
    exported = ({k: r.get(k) for k in EXPORT_COLUMNS} for r in rows)
    write_csv_atomic(paths[0], EXPORT_COLUMNS, exported, lineterminator="\n")
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        return paths
    frame = pd.DataFrame(list(rows), columns=list(EXPORT_COLUMNS))
    frame["fit_for_use"] = frame["fit_for_use"].astype("boolean")
    paths.append(out / "grades.parquet")
    atomic_write(paths[1], lambda tmp: frame.to_parquet(tmp, index=False))
    return paths


def _f(x: Any, digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    return f"{x:.{digits}f}"


# The report as blocks, rendered to Markdown and to HTML from the same list:
# ("h1" | "h2" | "p", text), ("table", header, rows), ("figures", names).
Block = tuple[Any, ...]


def _table(header: list[str], rows: list[list[str]]) -> Block:
    return ("table", header, rows)


def report_blocks(study: Study, df: pd.DataFrame, figures: list[str]) -> list[Block]:
    """The report's content, once: what :func:`report_markdown` and :func:`report_html`
    render (figures: file names beside the report)."""
    info, status = study.info(), study.status()
    layout = "side by side" if info["side_by_side"] else "one method per showing"
    blocks: list[Block] = [
        ("h1", f"Reader study: {info['name']}"),
        ("p", f"{status['cases']} cases x {len(info['methods'])} methods "
              f"({', '.join(info['methods'])}); {layout}"
              f", repeats {info['repeat_fraction']:.0%}, seed {info['seed']}."),
        _table(["reader", "showings", "graded"],
               [[r["reader"], str(r["showings"]), str(r["graded"])]
                for r in status["readers"]]),
    ]
    n_imported = int(df["imported"].sum())
    if n_imported:
        blocks.append(("p", f"{n_imported} grades imported from review files (unblinded) are "
                            "in the export but in none of the statistics."))
    summary = stats.method_summary(df)
    blocks += [("h2", "Grades per method"),
               ("p", "Mean over cases of each case's mean grade over readers (0-5), Student's "
                     "t 95 % interval; fit for use over every reader's answer, Wilson 95 % "
                     "interval.")]
    blocks.append(_table(
        ["method", "cases", "grades", "mean grade", "95 % CI", "fit for use", "95 % CI"],
        [[r.method, str(r.cases), str(r.grades), _f(r.mean_grade),
          f"{_f(r.ci_low)} to {_f(r.ci_high)}",
          f"{r.fit_for_use}/{r.answered} ({_f(100 * r.fit_rate, 0)} %)",
          f"{_f(100 * r.fit_ci_low, 0)} to {_f(100 * r.fit_ci_high, 0)} %"]
         for r in summary.itertuples()]))
    if figures:
        blocks.append(("figures", list(figures)))
    pairs = stats.pairwise_tests(df)
    blocks += [("h2", "Methods compared"),
               ("p", "Wilcoxon signed-rank test of the per-case mean grades over the cases "
                     "graded for both; p Holm-adjusted for the number of pairs."),
               _table(["A", "B", "cases", "mean A - B", "p", "p (Holm)"],
                      [[r.method_a, r.method_b, str(r.cases), _f(r.mean_difference),
                        _f(r.p, 4), _f(r.p_holm, 4)] for r in pairs.itertuples()])]
    inter = stats.inter_reader(df)
    blocks.append(("h2", "Agreement between readers"))
    if inter["icc"] is None:
        blocks.append(("p", "Needs the grades of two readers or more."))
    else:
        i = inter["icc"]
        blocks.append(("p", f"ICC(A,1) (two-way random, absolute agreement, single reader) "
                            f"{_f(i['icc'])} (95 % CI {_f(i['ci_low'])} to "
                            f"{_f(i['ci_high'])}); ICC(A,k) {_f(i['icc_k'])}; over {i['n']} "
                            f"(case, method) items graded by all {i['raters']} readers."))
        if inter["kappa"]:
            q, li = inter["kappa"]["quadratic"], inter["kappa"]["linear"]
            blocks.append(("p", f"Weighted Cohen's kappa: quadratic {_f(q['kappa'])} (95 % CI "
                                f"{_f(q['ci_low'])} to {_f(q['ci_high'])}), linear "
                                f"{_f(li['kappa'])}; {q['n']} items."))
        fit = inter.get("fit_for_use_fleiss")
        if fit:
            blocks.append(("p", f"Fit for use, Fleiss' kappa {_f(fit['kappa'])} over "
                                f"{fit['n']} items."))
    intra = stats.intra_reader(df)
    blocks.append(("h2", "Agreement of each reader with themselves (repeated showings)"))
    if not intra["per_reader"]:
        blocks.append(("p", "No repeated showing graded yet."))
    else:
        blocks.append(_table(["reader", "pairs", "quadratic kappa", "mean |first - repeat|"],
                             [[r["reader"], str(r["pairs"]), _f(r["kappa"]),
                               _f(r["mean_abs_difference"])] for r in intra["per_reader"]]))
        i = intra["icc"]
        blocks.append(("p", f"ICC(A,1) of first and repeated grading over all readers: "
                            f"{_f(i['icc'])} (95 % CI {_f(i['ci_low'])} to "
                            f"{_f(i['ci_high'])}), {i['n']} pairs."))
    return blocks


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def report_markdown(study: Study, df: pd.DataFrame, figures: list[str]) -> str:
    """The report's Markdown text (figures: file names beside it)."""
    lines: list[str] = []
    for block in report_blocks(study, df, figures):
        kind = block[0]
        if lines:
            lines.append("")
        if kind == "h1":
            lines.append(f"# {block[1]}")
        elif kind == "h2":
            lines.append(f"## {block[1]}")
        elif kind == "p":
            lines.append(block[1])
        elif kind == "table":
            header, rows = block[1], block[2]
            lines += ["| " + " | ".join(map(_md_cell, header)) + " |",
                      "|" + " --- |" * len(header),
                      *("| " + " | ".join(map(_md_cell, r)) + " |" for r in rows)]
        else:
            lines += [f"![{f}]({f})" for f in block[1]]
    return "\n".join(lines) + "\n"


_HTML_STYLE = (
    "body{font-family:system-ui,sans-serif;max-width:60em;margin:2em auto;padding:0 1em;"
    "color:#222}table{border-collapse:collapse;margin:1em 0}th,td{border:1px solid #bbb;"
    "padding:.25em .6em;text-align:left}th{background:#eee}img{max-width:100%;margin:.5em "
    "1em .5em 0}"
)


def report_html(study: Study, df: pd.DataFrame, figures: list[str],
                folder: str | os.PathLike) -> str:
    """The report as one HTML page: the content of :func:`report_markdown`, every text
    escaped, the figures (PNG files in ``folder``) embedded as ``data:`` URIs, no script,
    style sheet or font from elsewhere (it opens offline and can be mailed as one file)."""
    import base64
    import html

    esc = html.escape
    folder = Path(folder)
    blocks = report_blocks(study, df, figures)
    title = next(b[1] for b in blocks if b[0] == "h1")
    parts = ["<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
             f"<title>{esc(title)}</title>", f"<style>{_HTML_STYLE}</style>", "</head>",
             "<body>"]
    for block in blocks:
        kind = block[0]
        if kind in ("h1", "h2", "p"):
            parts.append(f"<{kind}>{esc(block[1])}</{kind}>")
        elif kind == "table":
            header, rows = block[1], block[2]
            parts.append("<table>")
            parts.append("<tr>" + "".join(f"<th>{esc(h)}</th>" for h in header) + "</tr>")
            parts += ["<tr>" + "".join(f"<td>{esc(c)}</td>" for c in r) + "</tr>"
                      for r in rows]
            parts.append("</table>")
        else:
            parts.append("<p>")
            for name in block[1]:
                data = base64.b64encode((folder / name).read_bytes()).decode("ascii")
                parts.append(f'<img alt="{esc(name)}" src="data:image/png;base64,{data}">')
            parts.append("</p>")
    parts += ["</body>", "</html>"]
    return "\n".join(parts) + "\n"


def _figures(df: pd.DataFrame, out: Path) -> list[str]:
    plt = require("plots", "matplotlib.pyplot")
    summary = stats.method_summary(df)
    if summary.empty:
        return []
    names = []
    for name, col, lo, hi, ylabel, top in (
            ("mean_grade.png", "mean_grade", "ci_low", "ci_high", "mean grade (0-5)", 5.0),
            ("fit_for_use.png", "fit_rate", "fit_ci_low", "fit_ci_high", "fit for use", 1.0)):
        fig, ax = plt.subplots(figsize=(1.2 + 0.9 * len(summary), 3.2), dpi=120)
        y = summary[col].to_numpy(float)
        err = [y - summary[lo].to_numpy(float), summary[hi].to_numpy(float) - y]
        ax.bar(summary["method"], y, yerr=err, capsize=4, color="#4c78a8")
        ax.set_ylim(0, top)
        ax.set_ylabel(ylabel)
        fig.tight_layout()
        atomic_write(out / name, lambda tmp, fig=fig: fig.savefig(tmp, format="png"))
        plt.close(fig)
        names.append(name)
    return names


def write_report(study: Study, out: str | os.PathLike) -> list[Path]:
    """``report.md``, ``report.html`` (the same, figures embedded), the figures and the
    grade export in the folder ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = study.grade_rows()
    df = stats.grades_frame(rows)
    figures = _figures(df, out)
    text = report_markdown(study, df, figures)
    atomic_write(out / "report.md", lambda tmp: tmp.write_text(text, encoding="utf-8"))
    page = report_html(study, df, figures, out)
    atomic_write(out / "report.html", lambda tmp: tmp.write_text(page, encoding="utf-8"))
    return [out / "report.md", out / "report.html", *(out / f for f in figures),
            *export_grades(rows, out)]
