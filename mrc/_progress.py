"""Progress of long work on stderr: a tqdm bar on a terminal, plain lines elsewhere.

:func:`progress` gives a context manager counting steps of known number (tasks, files,
instances): on a terminal a tqdm bar with the count, the rate and the time left; when
stderr is not a terminal (a log file, CI), or ``MRC_PROGRESS=plain``, or ``CI`` is set,
plain lines ``DESC: k/N UNITs (P%), RATE, ELAPSED elapsed, ETA T``, at the start, at most
one every ``interval_s`` seconds and at the end; ``MRC_PROGRESS=off`` shows none. Nothing
is ever written to stdout: commands' stdout stays what scripts parse.

Work that runs inside other work (a task on a Dask worker loading its files) runs under
:func:`silenced`, so only the outer count is shown.

Examples
--------
>>> import io
>>> out = io.StringIO()
>>> with progress(2, "mrc demo", unit="file", stream=out, mode="plain") as bar:
...     bar.advance()
...     bar.advance()
>>> out.getvalue().splitlines()[0]
'mrc demo: 0/2 files'
>>> out.getvalue().splitlines()[-1].startswith("mrc demo: 2/2 files (100%)")
True
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any, TextIO

from mrc.errors import InputError

__all__ = ["ENV", "Progress", "progress", "progress_mode", "silenced", "write"]

#: Environment variable choosing the display: ``bar``, ``plain`` or ``off`` (default:
#: ``bar`` on a terminal, ``plain`` otherwise and whenever ``CI`` is set).
ENV = "MRC_PROGRESS"
_MODES = ("bar", "plain", "off")
_local = threading.local()


@contextlib.contextmanager
def silenced() -> Iterator[None]:
    """No progress display from this thread while inside (nested work, worker tasks)."""
    _local.depth = getattr(_local, "depth", 0) + 1
    try:
        yield
    finally:
        _local.depth -= 1


def progress_mode(stream: TextIO | None = None) -> str:
    """``"bar"``, ``"plain"`` or ``"off"``: what :func:`progress` shows on ``stream``.

    ``$MRC_PROGRESS`` when set; else ``plain`` when ``$CI`` is set or ``stream``
    (default stderr) is not a terminal; else ``bar``.

    Raises
    ------
    InputError
        ``MRC_PROGRESS`` is set to something else than bar, plain or off.
    """
    if getattr(_local, "depth", 0):
        return "off"
    chosen = os.environ.get(ENV, "").strip().lower()
    if chosen:
        if chosen not in _MODES:
            raise InputError(f"{ENV}: expected one of {', '.join(_MODES)}, got {chosen!r}; "
                             f"unset it for a bar on a terminal and plain lines elsewhere")
        return chosen
    if os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no"):
        return "plain"
    stream = sys.stderr if stream is None else stream
    try:
        tty = stream.isatty()
    except (AttributeError, ValueError):  # no isatty, or closed
        tty = False
    return "bar" if tty else "plain"


def write(text: str, *, stream: TextIO | None = None) -> None:
    """Print a line on stderr (or ``stream``) without breaking an active bar."""
    stream = sys.stderr if stream is None else stream
    tqdm = sys.modules.get("tqdm")
    if tqdm is not None and getattr(tqdm.tqdm, "_instances", None):
        tqdm.tqdm.write(text, file=stream)
    else:
        print(text, file=stream, flush=True)


def _clock_text(seconds: float) -> str:
    """``M:SS`` or ``H:MM:SS`` (tqdm's way)."""
    if not math.isfinite(seconds):
        return "?"
    s = round(max(0.0, seconds))
    h, rest = divmod(s, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class Progress:
    """Steps done out of ``total``; what :func:`progress` returns (this base shows nothing).

    Use it as a context manager; :meth:`advance` after each step, :meth:`note` for a line
    of its own (printed above the bar), :meth:`status` for a short text after the count.
    """

    def __init__(self, total: int, desc: str, *, unit: str, stream: TextIO) -> None:
        self.total = int(total)
        self.desc = desc
        self.unit = unit
        self.done = 0
        self.stream = stream

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        self.close(finished=exc_type is None)

    def advance(self, n: int = 1) -> None:
        """``n`` more steps done."""
        self.done += n

    def note(self, text: str) -> None:
        """A line of its own on the stream (shown whatever the mode, off included)."""
        write(text, stream=self.stream)

    def status(self, text: str) -> None:
        """A short text shown after the count (e.g. the bytes of the current file)."""

    def close(self, *, finished: bool = True) -> None:
        """End the display (``finished``: the work ended normally, not by an error)."""


class _Plain(Progress):
    """Plain lines: at the start, at most one per ``interval_s`` and at the end."""

    def __init__(self, total: int, desc: str, *, unit: str, stream: TextIO,
                 interval_s: float, clock: Callable[[], float]) -> None:
        super().__init__(total, desc, unit=unit, stream=stream)
        self._interval_s = float(interval_s)
        self._clock = clock
        self._lock = threading.Lock()
        self._text = ""
        self._t0 = clock()
        self._shown_at = self._t0
        self._shown = 0
        self._line()

    def _line(self) -> None:
        k, n, unit = self.done, self.total, self.unit
        line = f"{self.desc}: {k}/{n} {unit}s"
        elapsed = self._clock() - self._t0
        if k > 0:
            rate = k / elapsed if elapsed > 0 else float("inf")
            speed = (f"{rate:.2f} {unit}/s" if rate >= 1 else f"{1 / rate:.1f} s/{unit}")
            tail = "done" if k >= n else f"ETA {_clock_text((n - k) / rate)}"
            line += (f" ({100 * k / n:.0f}%), {speed}, {_clock_text(elapsed)} elapsed, "
                     f"{tail}")
        if self._text:
            line += f"; {self._text}"
        print(line, file=self.stream, flush=True)
        self._shown, self._shown_at = k, self._clock()

    def advance(self, n: int = 1) -> None:
        with self._lock:
            self.done += n
            if (self.done >= self.total
                    or self._clock() - self._shown_at >= self._interval_s):
                self._line()

    def status(self, text: str) -> None:
        self._text = text

    def close(self, *, finished: bool = True) -> None:
        with self._lock:
            if finished and self.done != self._shown:
                self._line()


class _Bar(Progress):
    """A tqdm bar (count, percentage, rate, elapsed and time left); log lines to the
    terminal meanwhile go above it (``logging_redirect_tqdm``), not through it."""

    def __init__(self, total: int, desc: str, *, unit: str, stream: TextIO) -> None:
        from tqdm import tqdm
        from tqdm.contrib.logging import logging_redirect_tqdm

        super().__init__(total, desc, unit=unit, stream=stream)
        self._logs = logging_redirect_tqdm()
        self._logs.__enter__()
        self._bar = tqdm(total=self.total, desc=desc, unit=unit, file=stream,
                         dynamic_ncols=True, leave=True)

    def advance(self, n: int = 1) -> None:
        self.done += n
        self._bar.update(n)

    def status(self, text: str) -> None:
        self._bar.set_postfix_str(text)

    def close(self, *, finished: bool = True) -> None:
        if not self._bar.disable:
            self._bar.close()  # sets disable
            self._logs.__exit__(None, None, None)


def progress(
    total: int,
    desc: str,
    *,
    unit: str = "item",
    enabled: bool = True,
    stream: TextIO | None = None,
    mode: str | None = None,
    interval_s: float = 5.0,
    clock: Callable[[], float] = time.monotonic,
) -> Progress:
    """The progress of ``total`` steps on stderr, as a context manager.

    Parameters
    ----------
    total : int
        Steps to do (nothing is shown for 0).
    desc : str
        What is counted, e.g. ``"mrc batch"``. Never a path or a name from the data (a
        log must not carry identifiers).
    unit : str
        One step, singular (``"task"``, ``"file"``).
    enabled : bool
        False: show nothing (``--quiet``); notes are still printed.
    stream : text file, optional
        Default ``sys.stderr`` (at the time of the call).
    mode : {"bar", "plain", "off"}, optional
        Default :func:`progress_mode` of ``stream``.
    interval_s : float
        Plain lines: at most one per this many seconds between the first and the last.
    clock : callable
        Seconds, monotonic (tests give their own).

    Returns
    -------
    Progress
    """
    stream = sys.stderr if stream is None else stream
    if mode is None:
        mode = progress_mode(stream) if enabled else "off"
    elif mode not in _MODES:
        raise InputError(f"mode: expected one of {', '.join(_MODES)}, got {mode!r}", param="mode")
    if isinstance(total, bool) or not isinstance(total, int) or total < 0:
        raise InputError(f"total: expected an int >= 0, got {total!r}", param="total")
    if not enabled or total == 0 or mode == "off":
        return Progress(total, desc, unit=unit, stream=stream)
    if mode == "plain":
        return _Plain(total, desc, unit=unit, stream=stream, interval_s=interval_s,
                      clock=clock)
    return _Bar(total, desc, unit=unit, stream=stream)
