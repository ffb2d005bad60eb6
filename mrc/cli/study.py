"""``mrc study``: reader studies, blinded and randomised, in a database (docs/STUDY.md).

``create`` a study folder (methods, seed, side by side, repeats; SQLite in the folder or
``--db postgresql://...``), ``add`` runs and readers (runs are prepared at once: every
method through the run loop, unless ``--no-prepare``; ``--batch`` takes the run files of
an ``mrc batch`` results folder), ``prepare`` what is left, ``status``, ``export`` the
grades (CSV, Parquet) and ``report`` the statistics (``report.md`` and ``report.html``).
Readers grade in their own page, ``mrc-viewer study serve STUDY --reader NAME``.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path
from typing import Any

from mrc._extras import require
from mrc.cli._flags import bounded, flag_map, flag_names
from mrc.config import DEFAULT_PRESET, PRESETS
from mrc.errors import InputError

__all__ = ["add_study_parser"]

_FLAGS = flag_map("db", "name", "reader", methods="--method", repeat_fraction="--repeat",
                  folder="STUDY", inputs="INPUT")


def _open(args: argparse.Namespace):
    from mrc.study.store import Study

    return Study.open(args.study, db=args.db)


def _cmd_create(args: argparse.Namespace) -> int:
    from mrc.methods import METHODS, parse_labels
    from mrc.study.store import Study

    methods = parse_labels(args.method, known=[*METHODS, "auto"], name="methods")
    name = args.name or Path(args.study).absolute().name
    with Study.create(args.study, name=name, methods=methods, seed=args.seed,
                      side_by_side=args.side_by_side, repeat_fraction=args.repeat,
                      description=args.description, db=args.db) as study:
        info = study.info()
    print(f"mrc study: created {info['name']!r} in {args.study}: methods "
          f"{', '.join(info['methods'])}, seed {info['seed']}, "
          f"{'side by side' if info['side_by_side'] else 'one method per showing'}, "
          f"repeats {info['repeat_fraction']:.0%}; database {info['db']}")
    return 0


def _batch_cases(folder: str) -> list[Any]:
    from mrc.study.store import CaseSpec

    table = Path(folder) / "results.csv"
    if not table.is_file():
        raise InputError(f"--batch: {folder}: no results.csv (an mrc batch results folder?)",
                         param="--batch")
    with open(table, newline="", encoding="utf-8") as fh:
        rows = [r for r in csv.DictReader(fh) if r.get("status") == "ok"]
    cases: dict[str, dict[str, Any]] = {}
    for r in rows:
        c = cases.setdefault(r["run"], {"source": r["path"], "runs": {}})
        c["runs"][r["method"]] = str((Path(folder) / r["out"]).absolute())
    return [CaseSpec(name, c["source"], None, tuple(sorted(c["runs"].items())))
            for name, c in cases.items()]


def _cmd_add(args: argparse.Namespace) -> int:
    from mrc.study.store import CaseSpec

    specs = []
    if args.inputs:
        from mrc.batch.discover import discover_runs

        for run in discover_runs(args.inputs):
            if run.reference or run.contrast_frames or (run.mask and run.mask != "auto"):
                raise InputError(f"INPUT: {run.name}: a study chooses each case's reference, "
                                 "contrasted frames and mask itself (a phantom's own, else "
                                 "automatic); leave those manifest columns empty",
                                 param="INPUT")
            specs.append(CaseSpec(run.name, run.path, run.pixel_mm or args.pixel_mm))
    if args.batch:
        specs += _batch_cases(args.batch)
    if not specs and not args.reader:
        raise InputError("INPUT: nothing to add; give runs, --batch DIR or --reader NAME",
                         param="INPUT")
    with _open(args) as study:
        if args.batch:
            unknown = {m for s in specs for m, _ in s.run_files} - set(study.info()["methods"])
            if unknown:
                print(f"mrc study: --batch: methods not in the study left out: "
                      f"{', '.join(sorted(unknown))}")
        added = study.add_cases(specs)
        print(f"mrc study: {len(added)} cases added ({len(specs) - len(added)} there already)")
        for reader in args.reader or []:
            n = study.add_reader(reader)
            print(f"mrc study: reader {reader.strip()!r}: {n} showings")
        if added and not args.no_prepare:
            return _prepare(study, args)
    return 0


def _prepare(study: Any, args: argparse.Namespace) -> int:
    from mrc.inputs import build_config
    from mrc.study.prepare import prepare_study

    config = build_config(args.preset)
    result = prepare_study(study, config=config, retry_failed=args.retry_failed,
                           on_line=lambda line: print(f"mrc study: {line}"))
    print(f"mrc study: prepared {result.cases} cases: {result.ok} run files, "
          f"{result.refused} refused, {result.failed} failed")
    if result.failed:
        print(f"mrc: error: {result.failed} runs failed (see above); fix the inputs and run "
              "mrc study prepare --retry-failed", file=sys.stderr)
        return 1
    return 0


def _cmd_prepare(args: argparse.Namespace) -> int:
    with _open(args) as study:
        return _prepare(study, args)


def _cmd_status(args: argparse.Namespace) -> int:
    with _open(args) as study:
        st = study.status()
    r = st["renditions"]
    print(f"{st['name']}: {st['cases']} cases x {len(st['methods'])} methods; run files: "
          f"{r.get('ok', 0)} ok, {r.get('pending', 0)} pending, {r.get('refused', 0)} "
          f"refused, {r.get('failed', 0)} failed; database {st['db']}")
    for reader in st["readers"]:
        nxt = "done" if reader["next"] is None else f"next {reader['next']}"
        print(f"  {reader['reader']}: {reader['graded']} of {reader['showings']} showings "
              f"graded ({nxt})")
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from mrc.study.report import export_grades

    with _open(args) as study:
        rows = study.grade_rows()
    for path in export_grades(rows, args.out):
        print(f"wrote {path}")
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from mrc.study.report import write_report

    require("plots", "matplotlib")
    with _open(args) as study:
        paths = write_report(study, args.out)
    for path in paths:
        print(f"wrote {path}")
    return 0


_DATABASE = ("sqlalchemy", "alembic")
_STATISTICS = (*_DATABASE, "pandas", "scipy", "statsmodels", "pingouin")


def _run(func, modules: tuple[str, ...] = _DATABASE):
    def run(args: argparse.Namespace) -> int:
        for module in modules:  # a missing extra is named before any work
            require("study", module)
        with flag_names(_FLAGS):
            return func(args)

    return run


def add_study_parser(sub: Any) -> argparse.ArgumentParser:
    """Register ``mrc study`` and its commands on the ``mrc`` subparsers."""
    p = sub.add_parser("study", help="reader studies: blinded grading by several clinicians",
                       description="A reader study: runs x methods, prepared once, graded "
                       "blind by several readers in their own page (mrc-viewer study serve), "
                       "kept in SQLite or PostgreSQL, with agreement statistics "
                       "(docs/STUDY.md).")
    cmds = p.add_subparsers(dest="study_command", required=True)

    def common(q: argparse.ArgumentParser) -> None:
        q.add_argument("study", metavar="STUDY", help="the study folder")
        q.add_argument("--db", default=None, metavar="URL",
                       help="the database: postgresql://user@host/name (default: the "
                       "study's, SQLite STUDY/study.db)")

    def preparing(q: argparse.ArgumentParser) -> None:
        q.add_argument("--preset", default=DEFAULT_PRESET, choices=sorted(PRESETS),
                       help=f"MRC's parameter preset (default {DEFAULT_PRESET})")
        q.add_argument("--retry-failed", action="store_true",
                       help="prepare the failed and refused runs again")

    q = cmds.add_parser("create", help="create a study folder and its database")
    common(q)
    q.add_argument("--method", required=True,
                   help="comma list of methods to compare, e.g. mrc,static,dense")
    q.add_argument("--name", default=None, help="the study's name (default: the folder's)")
    q.add_argument("--seed", type=int, default=0, help="seed of every reader's order")
    q.add_argument("--side-by-side", action="store_true",
                   help="all methods of a case in one showing, labels in random order")
    q.add_argument("--repeat", type=bounded(float, 0.0, 1.0, what="a share"), default=0.0,
                   metavar="SHARE",
                   help="share of the showings shown again at the end (intra-reader "
                   "agreement; default 0)")
    q.add_argument("--description", default="", help="a line about the study")
    q.set_defaults(func=_run(_cmd_create))

    q = cmds.add_parser("add", help="add runs (prepared at once) and readers")
    common(q)
    q.add_argument("inputs", nargs="*", metavar="INPUT",
                   help="runs: files, folders (walked), manifest CSVs, dicomweb: series "
                   "(as mrc batch)")
    q.add_argument("--reader", action="append", default=None, metavar="NAME",
                   help="add a reader (repeat for several)")
    q.add_argument("--batch", default=None, metavar="DIR",
                   help="take the run files of an mrc batch results folder as they are")
    q.add_argument("--pixel-mm", type=float, default=None,
                   help="pixel spacing for runs whose files have none")
    q.add_argument("--no-prepare", action="store_true",
                   help="only register the runs (prepare them later: mrc study prepare)")
    preparing(q)
    q.set_defaults(func=_run(_cmd_add))

    q = cmds.add_parser("prepare", help="run every method on the cases not prepared yet")
    common(q)
    preparing(q)
    q.set_defaults(func=_run(_cmd_prepare))

    q = cmds.add_parser("status", help="cases, run files and every reader's progress")
    common(q)
    q.set_defaults(func=_run(_cmd_status))

    q = cmds.add_parser("export", help="every grade, unblinded: grades.csv (and .parquet)")
    common(q)
    q.add_argument("--out", required=True, metavar="DIR", help="output folder")
    q.set_defaults(func=_run(_cmd_export, (*_DATABASE, "pandas")))

    q = cmds.add_parser("report", help="statistics, figures and the export: report.md and "
                        "report.html (one page, figures embedded)")
    common(q)
    q.add_argument("--out", required=True, metavar="DIR", help="output folder")
    q.set_defaults(func=_run(_cmd_report, _STATISTICS))
    return p
