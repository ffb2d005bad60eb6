"""``mrc-viewer study``: a reader's page, and review files into a study (docs/STUDY.md).

``mrc-viewer study serve STUDY --reader NAME`` serves one reader's blinded page on
127.0.0.1 (``--host`` to change it); ``mrc-viewer study import-reviews STUDY FILE...``
reads the app's review files (:func:`mrc_viewer.review.load_review`) into the study.
Errors end as one line, ``mrc-viewer: error: ...``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from mrc._extras import require
from mrc.cli import report_error
from mrc.errors import MRCError

__all__ = ["build_parser", "main"]

PROG = "mrc-viewer"


def build_parser() -> argparse.ArgumentParser:
    """The ``mrc-viewer study`` argument parser."""
    p = argparse.ArgumentParser(prog=f"{PROG} study",
                                description="reader studies: a reader's page, review imports")
    sub = p.add_subparsers(dest="command", required=True)
    q = sub.add_parser("serve", help="serve one reader's blinded page")
    q.add_argument("study", metavar="STUDY", help="the study folder (mrc study create)")
    q.add_argument("--reader", required=True, metavar="NAME",
                   help="the reader (added with mrc study add --reader)")
    q.add_argument("--db", default=None, metavar="URL", help="the database, if not the study's")
    q.add_argument("--port", type=int, default=7870, help="port (default 7870)")
    q.add_argument("--host", default="127.0.0.1",
                   help="address to serve on (default 127.0.0.1: this machine only)")
    q.add_argument("--no-browser", action="store_true", help="do not open a browser tab")
    q = sub.add_parser("import-reviews", help="grades of review files into a study")
    q.add_argument("study", metavar="STUDY")
    q.add_argument("files", nargs="+", metavar="FILE", help="review files (.json or .csv)")
    q.add_argument("--db", default=None, metavar="URL")
    return p


def _serve(args: argparse.Namespace) -> int:
    for module in ("gradio", "sqlalchemy", "alembic"):
        require("app" if module == "gradio" else "study", module)
    from mrc.study.store import Study
    from mrc_viewer.study.page import build_reader_page, launch_kwargs
    from mrc_viewer.study.reader import ReaderPage

    if not 0 < args.port < 65536:
        print(f"{PROG}: error: --port: expected 1..65535, got {args.port}", file=sys.stderr)
        return 2
    study = Study.open(args.study, db=args.db)
    page = ReaderPage(study, args.reader)
    demo = build_reader_page(page, len(study.info()["methods"]))
    print(f"{PROG}: reader {args.reader!r} of {study.info()['name']!r}: "
          f"http://{args.host}:{args.port}/", flush=True)
    demo.launch(server_name=args.host, server_port=args.port, inbrowser=not args.no_browser,
                **launch_kwargs())
    return 0


def _import(args: argparse.Namespace) -> int:
    require("study", "sqlalchemy")
    from mrc.study.store import Study
    from mrc_viewer.review import load_review

    reviews = [r for path in args.files for r in load_review(path)]
    with Study.open(args.study, db=args.db) as study:
        n = study.import_reviews(reviews)
    print(f"{PROG}: imported {n} reviews from {len(args.files)} files")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``mrc-viewer study``; returns the exit code."""
    args = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        return _serve(args) if args.command == "serve" else _import(args)
    except (MRCError, OSError) as exc:
        return report_error(PROG, exc)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
