"""Start ``mrc-viewer app`` in a subprocess on a free loopback port (shared by app tests)."""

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
            deadline = time.monotonic() + start_timeout_s
            while True:
                try:
                    urllib.request.urlopen(url, timeout=2).close()
                    break
                except OSError:
                    if proc.poll() is not None or time.monotonic() > deadline:
                        why = log_path.read_text()[-3000:] if log_tail else f"see {log_path}"
                        pytest.fail(f"the app did not start: {why}")
                    time.sleep(0.5)
            yield url
        finally:
            proc.terminate()
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
