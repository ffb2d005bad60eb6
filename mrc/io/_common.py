"""Shared helpers of :mod:`mrc.io`: one-line errors, redaction, natural sort, warnings."""

from __future__ import annotations

import contextlib
import logging
import re
import warnings
from collections.abc import Iterator
from pathlib import Path

from mrc.errors import SequenceError

__all__: list[str] = []

LOGGER = logging.getLogger("mrc.io")

_QUOTED = re.compile(r"'[^']*'|\"[^\"]*\"")
_DIGITS = re.compile(r"(\d+)")


def _redact(text: str) -> str:
    """First line of `text`, quoted values replaced by ``'…'`` (they may hold identifiers)."""
    lines = str(text).strip().splitlines() or [""]
    first = _QUOTED.sub("'…'", lines[0])
    return first[:200]


def _describe(exc: BaseException) -> str:
    """A safe one-line description of a third-party exception."""
    msg = _redact(str(exc))
    return f"{type(exc).__name__}: {msg}" if msg else type(exc).__name__


def _error(path: Path | str, problem: str, remedy: str = "") -> SequenceError:
    """Build a one-line :class:`SequenceError` naming `path`, the problem and a remedy."""
    text = f"{path}: {problem}"
    if remedy:
        text += f"; {remedy}"
    return SequenceError(" ".join(text.split()))


def _natural_key(name: str) -> list[object]:
    """Sort key for natural order: ``frame_2`` before ``frame_10``."""
    return [int(tok) if tok.isdigit() else tok.lower() for tok in _DIGITS.split(name)]


class _DropPydicomRecords(logging.Filter):
    """Drop pydicom's own log records while we read (they may quote element values)."""

    def filter(self, record: logging.LogRecord) -> bool:
        return False


@contextlib.contextmanager
def _quiet_pydicom(path: Path | str) -> Iterator[None]:
    """Catch pydicom's warnings and log records; re-log them redacted on ``mrc.io``.

    pydicom warns (and logs, through ``warn_and_log``) on malformed input, quoting the
    offending value, which may be a patient name or a UID. Inside this context the
    warnings are recorded and logged as one redacted line each at DEBUG, with an INFO
    summary, so the project-wide ``filterwarnings = error`` does not turn them into
    failures and no identifier reaches the log.
    """
    pyd_logger = logging.getLogger("pydicom")
    flt = _DropPydicomRecords()
    pyd_logger.addFilter(flt)
    caught: list[warnings.WarningMessage] = []
    try:
        with warnings.catch_warnings(record=True) as rec:
            warnings.simplefilter("always")
            try:
                yield
            finally:
                caught = list(rec or [])
    finally:
        pyd_logger.removeFilter(flt)
        seen: set[str] = set()
        for w in caught:
            msg = _redact(str(w.message))
            if msg not in seen:
                seen.add(msg)
                LOGGER.debug("%s: %s: %s", path, w.category.__name__, msg)
        if seen:
            LOGGER.info(
                "%s: the DICOM reader reported %d problem(s) with the file (values redacted)",
                path,
                len(seen),
            )
