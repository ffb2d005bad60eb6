"""Start ``mrc-viewer app`` in a subprocess on a free loopback port (shared by app tests).

The polling and stopping helpers serve the reader-page tests and
``benchmarks/bench_app_soak.py`` too.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import pytest


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until_serving(
    url: str, proc: subprocess.Popen, timeout_s: float, *, poll_s: float = 0.5
) -> bool:
    """Poll ``url`` until it answers (True), or until ``proc`` exits or ``timeout_s`` passes
    (False)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            urllib.request.urlopen(url, timeout=2).close()
            return True
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                return False
            time.sleep(poll_s)


def stop_process(proc: subprocess.Popen, timeout_s: float = 15.0) -> None:
    """Terminate ``proc`` if it still runs, kill it after ``timeout_s``, and reap it."""
    if proc.poll() is None:
        proc.terminate()
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


@contextmanager
def running_app(
    workdir: Path,
    log_path: Path,
    *,
    extra_args: Sequence[str] = (),
    cwd: Path | None = None,
    start_timeout_s: float = 60.0,
    log_tail: bool = False,
) -> Iterator[str]:
    """Run the app with ``--workdir workdir`` until the block ends; yields its URL.

    The server's output goes to ``log_path``; the process is always reaped. A server that
    does not answer within ``start_timeout_s`` fails the test with its log (the tail when
    ``log_tail``, else the log's path).
    """
    port = free_port()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with open(log_path, "w") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "mrc_viewer.cli", "app", "--workdir", str(workdir),
             "--port", str(port), "--no-browser", *extra_args],
            cwd=cwd or workdir, stdout=log, stderr=subprocess.STDOUT, env=env)
        url = f"http://127.0.0.1:{port}/"
        try:
            if not wait_until_serving(url, proc, start_timeout_s):
                why = log_path.read_text()[-3000:] if log_tail else f"see {log_path}"
                pytest.fail(f"the app did not start: {why}")
            yield url
        finally:
            stop_process(proc)
