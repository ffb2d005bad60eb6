"""Helpers shared by the experiment runners (private)."""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator

__all__ = ["engine_log_quiet"]


@contextlib.contextmanager
def engine_log_quiet(quiet: bool = True) -> Iterator[None]:
    """Silence the engine's warnings (``mrc`` logger below ERROR) inside the block.

    The per-fit warnings (unmodelled corners...) would drown an experiment's progress
    lines; what matters of them ends up in the scores. The level is restored on exit.
    """
    engine_log = logging.getLogger("mrc")
    old_level = engine_log.level
    if quiet:
        engine_log.setLevel(logging.ERROR)
    try:
        yield
    finally:
        engine_log.setLevel(old_level)
