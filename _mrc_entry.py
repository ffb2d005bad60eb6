"""The ``mrc`` and ``mrc-viewer`` console scripts: Ctrl-C anywhere is one line and exit 130.

A console script imports its entry point's module before it calls it, so a Ctrl-C during
those start-up imports (numpy, OpenCV, pydicom, Rerun: a second or more) would print a
Python traceback. This module is top-level and imports nothing heavy: it imports the real
``main`` inside the ``try``, so an interrupt there ends like one during the work
(``<prog>: interrupted`` on stderr, exit code 130; docs/HARDENING.md).
"""

from __future__ import annotations

import sys

__all__ = ["mrc", "mrc_viewer"]

_INTERRUPTED = 130


def _interrupted(prog: str) -> int:
    try:
        print(f"{prog}: interrupted", file=sys.stderr)
    except (KeyboardInterrupt, OSError):  # a second Ctrl-C, or stderr gone
        pass
    return _INTERRUPTED


def mrc() -> int:
    """``mrc``: :func:`mrc.cli.main`."""
    try:
        from mrc.cli import main

        return main()
    except KeyboardInterrupt:
        return _interrupted("mrc")


def mrc_viewer() -> int:
    """``mrc-viewer``: :func:`mrc_viewer.cli.main`."""
    try:
        from mrc_viewer.cli import main

        return main()
    except KeyboardInterrupt:
        return _interrupted("mrc-viewer")
