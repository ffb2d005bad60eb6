"""Keep native decoders' own messages (OpenCV, libjpeg in gdcm, FFmpeg) off the terminal.

OpenCV prints ``[ERROR:0@...] global loadsave.cpp ...`` and FFmpeg or libjpeg print their
warnings straight to the C ``stderr`` when a file is damaged, above the one-line error
that :mod:`mrc.io` raises. :func:`quiet_stderr` points file descriptor 2 at a temporary
file while a decoder runs and logs what was written, redacted, at DEBUG on ``mrc.io``.

The redirection is process-wide for its (short) duration: a message another thread writes
to ``stderr`` meanwhile is logged at DEBUG instead of shown, and decoders in other threads
wait for it to end (:data:`QUIET_LOCK`).
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import threading
from collections.abc import Iterator

from mrc.io._common import LOGGER, _redact

__all__: list[str] = []

# Held while fd 2 is redirected: a second thread waits rather than redirect on top (its
# restore would leave fd 2 pointing at the first thread's deleted file).
QUIET_LOCK = threading.RLock()
_MAX_KEPT = 4096  # bytes of decoder chatter kept for the debug log


@contextlib.contextmanager
def quiet_stderr(source: object, extra: list[str] | None = None) -> Iterator[None]:
    """Redirect fd 2 to a temporary file while the block runs; log it at DEBUG.

    Parameters
    ----------
    source : path or str
        Named in the debug lines.
    extra : list of str, optional
        More lines (e.g. collected log records) to log with them.
    """
    with QUIET_LOCK:
        saved_fd = None
        capture = None
        try:
            sys.stderr.flush()
            capture = tempfile.TemporaryFile()
            saved_fd = os.dup(2)
            os.dup2(capture.fileno(), 2)
        except (OSError, ValueError, AttributeError):  # no usable fd 2 (embedded)
            if capture is not None:
                capture.close()
            saved_fd, capture = None, None
        try:
            yield
        finally:
            lines = list(extra or [])
            if saved_fd is not None and capture is not None:
                os.dup2(saved_fd, 2)
                os.close(saved_fd)
                capture.seek(0)
                text = capture.read(_MAX_KEPT).decode("utf-8", "replace")
                capture.close()
                lines.extend(ln for ln in text.splitlines() if ln.strip())
            for line in dict.fromkeys(_redact(ln) for ln in lines):
                LOGGER.debug("%s: decoder: %s", source, line)
