"""Dask plumbing: an embedded ``LocalCluster`` or an existing scheduler, tasks streamed.

:func:`open_client` gives a :class:`distributed.Client`: on ``scheduler`` (or the
``MRC_DASK_SCHEDULER`` environment variable), else on a ``LocalCluster`` of worker
processes sized to the machine, bound to 127.0.0.1, its dashboard off unless asked for
(then on 127.0.0.1 too). :func:`stream` submits one task per item and yields the results
as they finish. A worker process killed mid-task is restarted by its nanny and the task
rescheduled, up to ``allowed_failures`` times (``distributed.scheduler.allowed-failures``);
a task that raises is retried ``retries`` times.

Generic: it knows nothing of runs or methods. ``mrc batch`` (:mod:`mrc.batch.runner`) and
``mrc evaluate-suite`` (:mod:`mrc.experiments.suite`) both run on it, the way distributed
keeps ``deploy/`` (clusters) apart from ``client.py``.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from mrc._extras import require
from mrc.errors import InputError

__all__ = [
    "SCHEDULER_ENV",
    "check_dashboard",
    "cpu_count",
    "open_client",
    "resolve_scheduler",
    "stream",
]

#: Environment variable naming an existing scheduler (``tcp://HOST:8786``).
SCHEDULER_ENV = "MRC_DASK_SCHEDULER"
_SCHEMES = ("tcp://", "tls://", "ucx://", "ws://", "wss://", "inproc://")


def cpu_count() -> int:
    """The cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def resolve_scheduler(scheduler: str | None) -> str | None:
    """The scheduler address given, else ``$MRC_DASK_SCHEDULER``, else None (local).

    Examples
    --------
    >>> resolve_scheduler("tcp://10.0.0.5:8786")
    'tcp://10.0.0.5:8786'
    """
    address = scheduler if scheduler else os.environ.get(SCHEDULER_ENV, "").strip() or None
    if address is None:
        return None
    if not address.startswith(_SCHEMES) or address.split("://", 1)[1] == "":
        where = "scheduler" if scheduler else SCHEDULER_ENV
        raise InputError(
            f"{where}: expected an address such as tcp://HOST:8786, got {address!r}",
            param=where,
        )
    return address


def check_dashboard() -> None:
    """Refuse the dashboard where Dask cannot serve it (bokeh not installed)."""
    import importlib.util

    if importlib.util.find_spec("bokeh") is None:
        raise InputError(
            "dashboard: Dask's dashboard needs bokeh, which is not installed; install it "
            "(pip install 'bokeh>=3.1') or leave the dashboard out",
            param="dashboard",
        )


@contextlib.contextmanager
def open_client(
    scheduler: str | None = None,
    *,
    workers: int | None = None,
    threads_per_worker: int = 1,
    dashboard: bool | str = False,
    allowed_failures: int = 3,
    timeout_s: float = 20.0,
) -> Iterator[Any]:
    """A Dask client, on an existing scheduler or an embedded ``LocalCluster``.

    Parameters
    ----------
    scheduler : str, optional
        ``tcp://HOST:8786``; default ``$MRC_DASK_SCHEDULER``, else a local cluster.
    workers : int, optional
        Worker processes of the local cluster (default: the cores this process may use).
    threads_per_worker : int
        Task threads per worker process (1: one task per process, the engine's OpenCV
        calls then use the process's share of the cores).
    dashboard : bool or str
        Serve the local cluster's dashboard: True for 127.0.0.1:8787, or ``HOST:PORT``.
    allowed_failures : int
        Times a task may be running on a worker that dies before it is given up
        (``KilledWorker``); local cluster only (a remote scheduler has its own setting).
    timeout_s : float
        How long to wait for a remote scheduler.

    Yields
    ------
    distributed.Client
    """
    dask = require("batch", "dask")
    distributed = require("batch", "distributed")
    Client, LocalCluster = distributed.Client, distributed.LocalCluster

    address = resolve_scheduler(scheduler)
    if address is not None:
        try:
            client = Client(address, timeout=timeout_s)
        except (OSError, TimeoutError) as exc:
            raise InputError(
                f"scheduler: cannot reach {address} ({type(exc).__name__}); start one with "
                "'dask scheduler' and 'dask worker ADDRESS', or leave --scheduler out for a "
                "local cluster",
                param="scheduler",
            ) from exc
        try:
            yield client
        finally:
            client.close()
        return
    n = cpu_count() if workers is None else workers
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise InputError(f"workers: expected a positive int, got {workers!r}", param="workers")
    if dashboard:
        check_dashboard()
    # The scheduler always serves HTTP (health, metrics): on 127.0.0.1, on a free port
    # unless the dashboard is asked for.
    if dashboard is True:
        dashboard_address = "127.0.0.1:8787"
    elif dashboard:
        dashboard_address = str(dashboard)
    else:
        dashboard_address = "127.0.0.1:0"
    config = {
        "distributed.scheduler.allowed-failures": int(allowed_failures),
        # The engine's tasks hold the GIL in OpenCV/numpy for seconds: not a problem.
        "distributed.admin.tick.limit": "60s",
        "distributed.worker.daemon": False,
    }
    with dask.config.set(config), _quiet_dask():
        cluster = LocalCluster(
            n_workers=n, threads_per_worker=threads_per_worker, processes=True,
            host="127.0.0.1", dashboard_address=dashboard_address,
            scheduler_kwargs={"dashboard": bool(dashboard)}, silence_logs=logging.ERROR,
        )
        try:
            client = Client(cluster)
        except BaseException:
            cluster.close()
            raise
        try:
            yield client
        finally:
            client.close()
            cluster.close()


@contextlib.contextmanager
def _quiet_dask() -> Iterator[None]:
    """Dask's own INFO lines (workers starting, closing) off the terminal while it runs."""
    loggers = [logging.getLogger(n) for n in ("distributed", "tornado", "bokeh")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    try:
        yield
    finally:
        for lg, level in zip(loggers, levels, strict=True):
            lg.setLevel(level)


def stream(
    client: Any,
    fn: Callable[[Any], Any],
    items: Sequence[Any],
    *,
    keys: Sequence[str] | None = None,
    retries: int = 0,
) -> Iterator[tuple[int, Any, BaseException | None]]:
    """Run ``fn(item)`` on the cluster, one task per item; yield them as they finish.

    Yields
    ------
    index : int
        Position of the item in ``items``.
    result : object
        ``fn(item)``, or None when it failed.
    error : BaseException or None
        What the task raised (after its retries), or ``KilledWorker`` when its workers
        kept dying.
    """
    as_completed = require("batch", "distributed").as_completed

    futures = {}
    for i, item in enumerate(items):
        fut = client.submit(fn, item, key=None if keys is None else keys[i], pure=False,
                            retries=retries)
        futures[fut] = i
    for fut in as_completed(list(futures)):
        i = futures[fut]
        try:
            result, error = fut.result(), None
        except Exception as exc:  # handed to the caller
            result, error = None, exc
        fut.release()
        yield i, result, error
