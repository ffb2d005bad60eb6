"""Run one function in several threads at once (shared by the concurrency tests and
``benchmarks/bench_app_soak.py``)."""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable


def run_in_threads(
    target: Callable[..., object],
    arg_tuples: Iterable[tuple],
    *,
    timeout_s: float | None = None,
) -> None:
    """Call ``target(*args)`` in one thread per ``args``, all started before any is waited for.

    Each thread is joined with ``timeout_s`` (None: until it ends). ``target`` records its
    own results and errors: an exception in a thread does not reach the caller.
    """
    threads = [threading.Thread(target=target, args=args) for args in arg_tuples]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=timeout_s)
