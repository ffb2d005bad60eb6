"""The engine's log (the ``mrc`` logger) quieted or captured for a while (private).

:func:`engine_log_quiet` keeps the per-fit warnings out of an experiment's progress lines;
:func:`capture_engine_log` collects what a batch task logged, for its log file.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator

__all__ = ["ENGINE_LOGGER", "capture_engine_log", "engine_log_quiet"]

#: The logger every engine module logs to (``mrc``, ``mrc.io``, ``mrc.pacs``... below it).
ENGINE_LOGGER = "mrc"


@contextlib.contextmanager
def engine_log_quiet(quiet: bool = True) -> Iterator[None]:
    """Silence the engine's warnings (``mrc`` logger below ERROR) inside the block.

    The per-fit warnings (unmodelled corners...) would drown an experiment's progress
    lines; what matters of them ends up in the scores. The level is restored on exit.
    """
    engine_log = logging.getLogger(ENGINE_LOGGER)
    old_level = engine_log.level
    if quiet:
        engine_log.setLevel(logging.ERROR)
    try:
        yield
    finally:
        engine_log.setLevel(old_level)


class _Lines(logging.Handler):
    def __init__(self, level: int) -> None:
        super().__init__(level)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(f"{record.levelname.lower()}: {record.getMessage()}")


@contextlib.contextmanager
def capture_engine_log(level: int = logging.INFO) -> Iterator[list[str]]:
    """Collect the engine's log records of `level` and above inside the block.

    Yields the list the lines go to (``"warning: <message>"``); the logger's level is set
    to `level` inside the block and restored, with its handlers, on exit.

    Examples
    --------
    >>> with capture_engine_log() as lines:
    ...     logging.getLogger("mrc.io").warning("odd spacing")
    >>> lines
    ['warning: odd spacing']
    """
    logger = logging.getLogger(ENGINE_LOGGER)
    handler = _Lines(level)
    old_level = logger.level
    logger.addHandler(handler)
    logger.setLevel(level)
    try:
        yield handler.lines
    finally:
        logger.removeHandler(handler)
        logger.setLevel(old_level)
