"""``mrc study report`` and ``export``: the study's results as Markdown, figures and tables.

:func:`export_grades` writes every grade, unblinded (reader, case, method, label, showing,
grade, fit for use, frames flagged "roadmap off", comment, time spent), as ``grades.csv``
and, when pyarrow is installed, ``grades.parquet``. :func:`write_report` writes
``report.md`` (the design, the progress, the tables of :mod:`mrc.study.stats`), its
figures ``mean_grade.png`` and ``fit_for_use.png`` (matplotlib, the ``plots`` extra) and
the same export. Every file is written atomically.
"""

from __future__ import annotations

import csv
import io
import math
import os
from pathlib import Path
from typing import Any

import pandas as pd

from mrc._extras import require
from mrc.io.paths import atomic_write
from mrc.study import stats
from mrc.study.store import Study

__all__ = ["EXPORT_COLUMNS", "export_grades", "report_markdown", "write_report"]

EXPORT_COLUMNS = ("reader", "case", "method", "label", "position", "showing", "imported",
                  "grade", "fit_for_use", "roadmap_off_frames", "comment", "time_spent_s",
                  "saved_utc")


def export_grades(rows: list[dict[str, Any]], out: str | os.PathLike) -> list[Path]:
    """``grades.csv`` (and ``grades.parquet`` with pyarrow) in the folder ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=EXPORT_COLUMNS, lineterminator="\n")
    w.writeheader()
    w.writerows({k: r.get(k) for k in EXPORT_COLUMNS} for r in rows)
    paths = [out / "grades.csv"]
    atomic_write(paths[0], lambda tmp: tmp.write_text(buf.getvalue(), encoding="utf-8"))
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


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header),
            *("| " + " | ".join(r) + " |" for r in rows)]


def report_markdown(study: Study, df: pd.DataFrame, figures: list[str]) -> str:
    """The report's Markdown text (figures: file names beside it)."""
    info, status = study.info(), study.status()
    layout = "side by side" if info["side_by_side"] else "one method per showing"
    lines = [f"# Reader study: {info['name']}", "",
             f"{status['cases']} cases x {len(info['methods'])} methods "
             f"({', '.join(info['methods'])}); {layout}"
             f", repeats {info['repeat_fraction']:.0%}, seed {info['seed']}.", ""]
    lines += _table(["reader", "showings", "graded"],
                    [[r["reader"], str(r["showings"]), str(r["graded"])]
                     for r in status["readers"]])
    n_imported = int(df["imported"].sum())
    if n_imported:
        lines += ["", f"{n_imported} grades imported from review files (unblinded) are in "
                  "the export but in none of the statistics."]
    summary = stats.method_summary(df)
    lines += ["", "## Grades per method", "",
              "Mean over cases of each case's mean grade over readers (0-5), Student's t "
              "95 % interval; fit for use over every reader's answer, Wilson 95 % interval.",
              ""]
    lines += _table(["method", "cases", "grades", "mean grade", "95 % CI", "fit for use",
                     "95 % CI"],
                    [[r.method, str(r.cases), str(r.grades), _f(r.mean_grade),
                      f"{_f(r.ci_low)} to {_f(r.ci_high)}",
                      f"{r.fit_for_use}/{r.answered} ({_f(100 * r.fit_rate, 0)} %)",
                      f"{_f(100 * r.fit_ci_low, 0)} to {_f(100 * r.fit_ci_high, 0)} %"]
                     for r in summary.itertuples()])
    lines += [""] + [f"![{f}]({f})" for f in figures]
    pairs = stats.pairwise_tests(df)
    lines += ["", "## Methods compared", "",
              "Wilcoxon signed-rank test of the per-case mean grades over the cases graded "
              "for both; p Holm-adjusted for the number of pairs.", ""]
    lines += _table(["A", "B", "cases", "mean A - B", "p", "p (Holm)"],
                    [[r.method_a, r.method_b, str(r.cases), _f(r.mean_difference),
                      _f(r.p, 4), _f(r.p_holm, 4)] for r in pairs.itertuples()])
    inter = stats.inter_reader(df)
    lines += ["", "## Agreement between readers", ""]
    if inter["icc"] is None:
        lines.append("Needs the grades of two readers or more.")
    else:
        i = inter["icc"]
        lines.append(f"ICC(A,1) (two-way random, absolute agreement, single reader) "
                     f"{_f(i['icc'])} (95 % CI {_f(i['ci_low'])} to {_f(i['ci_high'])}); "
                     f"ICC(A,k) {_f(i['icc_k'])}; over {i['n']} (case, method) items graded "
                     f"by all {i['raters']} readers.")
        if inter["kappa"]:
            q, li = inter["kappa"]["quadratic"], inter["kappa"]["linear"]
            lines.append(f"Weighted Cohen's kappa: quadratic {_f(q['kappa'])} (95 % CI "
                         f"{_f(q['ci_low'])} to {_f(q['ci_high'])}), linear {_f(li['kappa'])}"
                         f"; {q['n']} items.")
        fit = inter.get("fit_for_use_fleiss")
        if fit:
            lines.append(f"Fit for use, Fleiss' kappa {_f(fit['kappa'])} over {fit['n']} items.")
    intra = stats.intra_reader(df)
    lines += ["", "## Agreement of each reader with themselves (repeated showings)", ""]
    if not intra["per_reader"]:
        lines.append("No repeated showing graded yet.")
    else:
        lines += _table(["reader", "pairs", "quadratic kappa", "mean |first - repeat|"],
                        [[r["reader"], str(r["pairs"]), _f(r["kappa"]),
                          _f(r["mean_abs_difference"])] for r in intra["per_reader"]])
        i = intra["icc"]
        lines += ["", f"ICC(A,1) of first and repeated grading over all readers: "
                  f"{_f(i['icc'])} (95 % CI {_f(i['ci_low'])} to {_f(i['ci_high'])}), "
                  f"{i['n']} pairs."]
    return "\n".join(lines) + "\n"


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
    """``report.md``, its figures and the grade export in the folder ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = study.grade_rows()
    df = stats.grades_frame(rows)
    figures = _figures(df, out)
    text = report_markdown(study, df, figures)
    atomic_write(out / "report.md", lambda tmp: tmp.write_text(text, encoding="utf-8"))
    return [out / "report.md", *(out / f for f in figures), *export_grades(rows, out)]
