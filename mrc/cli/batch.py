"""``mrc batch``: any method over an archive of runs (issue 16; being written)."""

from __future__ import annotations

import argparse

__all__ = ["add_batch_parser"]


def add_batch_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``mrc batch`` (not yet: this module is being written)."""
