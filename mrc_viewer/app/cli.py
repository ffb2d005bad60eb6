"""``mrc-viewer app``: the clinician's browser app, served on this machine.

``mrc-viewer`` (no arguments) or ``mrc-viewer app [INPUT] [--port N] [--host H]
[--no-browser] [--workdir DIR] [--max-upload-mb MB] [--session-ttl-min MIN]
[--max-runs N] [--pacs-url URL]`` serves the page of :func:`mrc_viewer.app.layout.build_app`
on http://127.0.0.1 only (unless ``--host`` says otherwise) with the Rerun web viewer
embedded (``gradio_rerun``).
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

import gradio as gr

from mrc.errors import MRCError
from mrc_viewer.app.layout import build_app
from mrc_viewer.app.registry import DEFAULT_MAX_RUNS, DEFAULT_SESSION_TTL_S
from mrc_viewer.app.uploads import DEFAULT_MAX_UPLOAD_BYTES, resolve_user_path

__all__ = ["PROG", "build_parser", "main", "serve"]
PROG = "mrc-viewer app"


def build_parser() -> argparse.ArgumentParser:
    """Arguments of ``mrc-viewer app``."""
    p = argparse.ArgumentParser(prog=PROG, description="the MRC clinician app (in a browser)")
    p.add_argument("input", nargs="?", default=None,
                   help="sequence to open first (inside the working folder), or 'demo'")
    p.add_argument("--port", type=int, default=7860, help="port (default 7860)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to serve on (default 127.0.0.1: this machine only)")
    p.add_argument("--no-browser", action="store_true", help="do not open a browser tab")
    p.add_argument("--workdir", default=".",
                   help="the app's working folder: sessions, uploads and recordings/ go "
                   "there, and typed paths must be inside it (default: the current folder)")
    p.add_argument("--max-upload-mb", type=float, default=DEFAULT_MAX_UPLOAD_BYTES / 1024**2,
                   help="largest upload in MiB (default 2048)")
    p.add_argument("--session-ttl-min", type=float, default=DEFAULT_SESSION_TTL_S / 60,
                   help="a session idle this long (minutes) is closed and its folder "
                   "removed; reviews are kept in recordings/ (default 60)")
    p.add_argument("--max-runs", type=int, default=DEFAULT_MAX_RUNS,
                   help="runs at once; further runs wait in a queue (default 2)")
    p.add_argument("--pacs-url", default="",
                   help="DICOMweb server of the 'Open from PACS' panel (default: "
                   "MRC_DICOMWEB_URL)")
    return p


def serve(app: gr.Blocks, *, host: str = "127.0.0.1", port: int = 7860,
          open_browser: bool = False, block: bool = True) -> gr.Blocks:
    """Start the sweeper and the server of a :func:`build_app` Blocks."""
    app.mrc_controller.registry.start()
    app.launch(server_name=host, server_port=port, inbrowser=open_browser,
               prevent_thread_lock=not block, **app.mrc_launch_kwargs)
    return app


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``mrc-viewer app``; returns the exit code."""
    args = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    if not 0 < args.port < 65536:
        print(f"{PROG}: error: --port: expected 1..65535, got {args.port}", file=sys.stderr)
        return 2
    for flag, value in (("--session-ttl-min", args.session_ttl_min),
                        ("--max-runs", args.max_runs), ("--max-upload-mb", args.max_upload_mb)):
        if not value > 0:
            print(f"{PROG}: error: {flag}: expected a number > 0, got {value}",
                  file=sys.stderr)
            return 2
    root = Path(args.workdir)
    if not root.is_dir():
        print(f"{PROG}: error: --workdir: {root} is not a folder", file=sys.stderr)
        return 1
    if args.input and args.input != "demo":
        try:
            resolve_user_path(root, args.input)
        except MRCError as exc:
            print(f"{PROG}: error: {exc}", file=sys.stderr)
            return 1
    max_bytes = int(args.max_upload_mb * 1024**2)
    logging.basicConfig(level=logging.INFO, format=f"{PROG}: %(message)s")
    app = build_app(root, max_upload_bytes=max_bytes, initial_input=args.input,
                    session_ttl_s=args.session_ttl_min * 60, max_runs=args.max_runs,
                    pacs_url=args.pacs_url)
    app.queue(default_concurrency_limit=2)
    serve(app, host=args.host, port=args.port, open_browser=not args.no_browser)
    return 0
