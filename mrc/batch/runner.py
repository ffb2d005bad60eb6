"""Running tasks on Dask: an embedded ``LocalCluster`` or an existing scheduler.

:func:`open_client` gives a :class:`distributed.Client`: on ``scheduler`` (or the
``MRC_DASK_SCHEDULER`` environment variable), else on a ``LocalCluster`` of worker
processes sized to the machine, bound to 127.0.0.1, its dashboard off unless asked for
(then on 127.0.0.1 too). :func:`stream` submits one task per item and yields the results
as they finish. A worker process killed mid-task is restarted by its nanny and the task
rescheduled, up to ``allowed_failures`` times (``distributed.scheduler.allowed-failures``);
a task that raises is retried ``retries`` times.

:func:`run_batch` is ``mrc batch``: one task per (run, method) (:mod:`mrc.batch.task`),
finished tasks skipped, rows streamed into the table (:mod:`mrc.batch.table`) with a
line per task and a progress bar (:mod:`mrc._progress`) on stderr.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mrc._extras import require
from mrc._progress import progress as show_progress
from mrc._progress import silenced
from mrc.batch.discover import RunSpec
from mrc.batch.task import (
    BatchTask,
    FileHasher,
    base_row,
    error_text,
    finished_row,
    run_task,
    task_key,
    write_row,
)
from mrc.config import MRCConfig
from mrc.errors import InputError

__all__ = [
    "SCHEDULER_ENV",
    "BatchResult",
    "check_dashboard",
    "cpu_count",
    "make_tasks",
    "open_client",
    "resolve_scheduler",
    "run_batch",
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
            f"{where}: expected an address such as tcp://HOST:8786, got {address!r}"
        )
    return address


def check_dashboard() -> None:
    """Refuse the dashboard where Dask cannot serve it (bokeh not installed)."""
    import importlib.util

    if importlib.util.find_spec("bokeh") is None:
        raise InputError(
            "dashboard: Dask's dashboard needs bokeh, which is not installed; install it "
            "(pip install 'bokeh>=3.1') or leave the dashboard out"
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
                "local cluster"
            ) from exc
        try:
            yield client
        finally:
            client.close()
        return
    n = cpu_count() if workers is None else workers
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise InputError(f"workers: expected a positive int, got {workers!r}")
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


def make_tasks(
    runs: Sequence[RunSpec],
    methods: Sequence[str],
    config: MRCConfig,
    out_dir: str | os.PathLike,
    *,
    preset: str,
    cv_threads: int = 1,
    hasher: FileHasher | None = None,
    real_protocol: bool = False,
) -> list[BatchTask]:
    """One task per (run, method), keyed by content hash (runs first, then methods)."""
    hasher = FileHasher() if hasher is None else hasher
    tasks = []
    for run in runs:
        digest = hasher.path(run.path)
        mask_digest = None
        if run.mask is not None and run.mask != "auto":
            mask_digest = hasher.path(run.mask) or None
        for method in methods:
            key = task_key(digest, mask_digest, run, method, config,
                           real_protocol=real_protocol)
            tasks.append(BatchTask(key=key, run=run, method=method, preset=preset,
                                   config=config, out_dir=str(Path(out_dir).absolute()),
                                   input_sha256=digest, cv_threads=cv_threads,
                                   real_protocol=real_protocol))
    return tasks


@dataclass(frozen=True)
class BatchResult:
    """What a batch did.

    ``rows`` are the table's rows in task order; ``skipped`` the tasks found finished,
    ``ran`` those run now; ``wall_s`` the whole batch, ``cluster_s`` starting the cluster
    (or connecting), ``hash_s`` hashing the inputs, ``workers`` the workers that ran it.
    """

    rows: tuple[dict[str, Any], ...]
    skipped: int
    ran: int
    wall_s: float
    cluster_s: float
    hash_s: float
    workers: int
    files: tuple[Path, ...]

    @property
    def n_failed(self) -> int:
        """Rows whose status is ``failed``."""
        return sum(r["status"] == "failed" for r in self.rows)

    @property
    def task_s(self) -> float:
        """Sum of the tasks' own times (on their workers) of the tasks run now."""
        return sum(float(r["wall_s"] or 0.0) for r in self.rows if r.get("_ran"))


def _progress_line(k: int, n: int, row: dict[str, Any], elapsed: float) -> str:
    head = f"[{k}/{n}] {row['run']} {row['method']}"
    eta = elapsed / k * (n - k) if k else 0.0
    tail = f"({row['wall_s']:.1f} s; {elapsed:.0f} s elapsed, ~{eta:.0f} s left)"
    if row["status"] != "ok":
        return f"{head}: {row['status']}: {row['error']} {tail}"
    if not row["n_live"]:
        return (f"{head}: all {row['n_frames']} frames contrasted, no live frame, "
                f"{row['n_lost']} of {row['n_frames']} frames lost, learning "
                f"{row['learning_s']:.2f} s {tail}")
    score = ""
    if row.get("scoring") and row["scoring"].startswith(("phantom", "real")):
        score = f", MD {row['md_mean']:.3f} {row['unit']}, R {row['r_mean']:.3f}"
    return (f"{head}: {row['n_live']} live frames, {row['n_lost']} of {row['n_frames']} "
            f"frames lost{score}, "
            f"learning {row['learning_s']:.2f} s, {row['ms_per_frame_median']:.1f} ms/frame "
            f"{tail}")


def run_batch(
    runs: Sequence[RunSpec],
    methods: Sequence[str],
    out_dir: str | os.PathLike,
    *,
    config: MRCConfig,
    preset: str,
    scheduler: str | None = None,
    workers: int | None = None,
    dashboard: bool | str = False,
    retries: int = 1,
    allowed_failures: int = 3,
    progress: bool = True,
    flush_s: float = 2.0,
    cv_threads: int | None = None,
    real_protocol: bool = False,
    fn: Callable[[BatchTask], dict[str, Any]] = run_task,
) -> BatchResult:
    """Run every method on every run on Dask; skip finished tasks; write the table.

    Parameters
    ----------
    runs : sequence of RunSpec
        From :func:`mrc.batch.discover.discover_runs`.
    methods : sequence of str
        Keys of :data:`mrc.methods.METHODS`.
    out_dir : path-like
        The results folder (``results.parquet``, ``results.csv``, ``runs/``, ``rows/``,
        ``batch.log``); must be reachable at the same path by every worker.
    config : MRCConfig
    preset : str
        The preset name ``config`` came from (written in the table).
    scheduler, workers, dashboard, allowed_failures
        See :func:`open_client`.
    retries : int
        Times a task that raised (outside :func:`~mrc.batch.task.run_task`'s own
        handling: e.g. its row could not be written) is run again.
    progress : bool
        One line per finished task on stderr, and the progress of the tasks
        (:func:`mrc._progress.progress`: a bar on a terminal, plain lines elsewhere).
    flush_s : float
        The table is rewritten at most this often while tasks finish (and at the end).
    cv_threads : int, optional
        OpenCV threads per task (default: the local cores shared out among the workers;
        1 on a remote cluster).
    real_protocol : bool
        Score the runs without phantom truth by the real-run protocol of ``mrc
        evaluate-real`` (its own training on the first contrasted frames: slower).
    fn : callable
        The function a worker runs on a task (default :func:`~mrc.batch.task.run_task`;
        tests wrap it).

    Returns
    -------
    BatchResult
    """
    from mrc.batch.table import write_table
    from mrc.methods import METHODS

    if not runs:
        raise InputError("INPUTS: no runs to process")
    methods = tuple(dict.fromkeys(methods))
    unknown = [m for m in methods if m not in METHODS]
    if not methods or unknown:
        raise InputError(
            f"method: unknown method {unknown[0] if unknown else ''!r}; expected some of "
            f"{', '.join(METHODS)}"
        )
    scheduler = resolve_scheduler(scheduler)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    n_workers = cpu_count() if workers is None else workers
    if cv_threads is None:
        cv_threads = max(1, cpu_count() // max(1, n_workers)) if scheduler is None else 1
    hasher = FileHasher(out / ".hash-cache.json")
    tasks = make_tasks(runs, methods, config, out, preset=preset, cv_threads=cv_threads,
                       hasher=hasher, real_protocol=real_protocol)
    hasher.save()
    hash_s = time.perf_counter() - t0
    keys = [t.key for t in tasks]
    if len(set(keys)) != len(keys):
        raise InputError("INPUTS: the same run is given twice under one name; give it once")
    rows: list[dict[str, Any] | None] = [finished_row(out, k) for k in keys]
    todo = [i for i, r in enumerate(rows) if r is None]
    skipped = len(tasks) - len(todo)
    log = open(out / "batch.log", "a", encoding="utf-8")  # closed in the finally below
    log.write(f"# batch of {len(tasks)} tasks ({len(runs)} runs x {len(methods)} methods), "
              f"{skipped} finished before\n")
    if progress:
        print(f"mrc batch: {len(runs)} runs x {len(methods)} methods = {len(tasks)} tasks, "
              f"{skipped} already finished, {len(todo)} to run", file=sys.stderr, flush=True)
    files: list[Path] = []
    cluster_s = 0.0
    used_workers = 0
    try:
        if todo:
            t_cluster = time.perf_counter()
            with open_client(scheduler, workers=workers, dashboard=dashboard,
                             allowed_failures=allowed_failures) as client:
                used_workers = len(client.scheduler_info(n_workers=-1)["workers"])
                client.run(_warm_worker)
                cluster_s = time.perf_counter() - t_cluster
                if dashboard and progress:
                    print(f"mrc batch: dashboard at {client.dashboard_link}", file=sys.stderr)
                t_run = time.perf_counter()
                last_flush = time.perf_counter()
                items = [tasks[i] for i in todo]
                done = 0
                with show_progress(len(todo), "mrc batch", unit="task",
                                   enabled=progress) as bar:
                    for j, result, error in stream(client, functools.partial(_silenced, fn),
                                                   items,
                                                   keys=[f"mrc-batch-{t.key}" for t in items],
                                                   retries=retries):
                        task = items[j]
                        row = result if error is None else _failed_row(task, error)
                        if error is not None:
                            write_row(out, row)
                        row["_ran"] = True
                        rows[todo[j]] = row
                        done += 1
                        line = _progress_line(done, len(todo), row,
                                              time.perf_counter() - t_run)
                        log.write(line + "\n")
                        log.flush()
                        if progress:
                            bar.note(line)
                        bar.advance()
                        if time.perf_counter() - last_flush > flush_s:
                            write_table([r for r in rows if r is not None], out)
                            last_flush = time.perf_counter()
        final = [r for r in rows if r is not None]
        files = write_table(final, out)
    except BaseException:
        # Interrupted or stopped: what finished is in the table (and in rows/ for resume).
        with contextlib.suppress(Exception):
            write_table([r for r in rows if r is not None], out)
        raise
    finally:
        log.close()
    return BatchResult(
        rows=tuple(final), skipped=skipped, ran=len(todo), wall_s=time.perf_counter() - t0,
        cluster_s=cluster_s, hash_s=hash_s, workers=used_workers, files=tuple(files),
    )


def _silenced(fn: Callable[[Any], Any], item: Any) -> Any:
    """``fn(item)`` without its own progress display (a worker's stderr is the terminal
    of the client's bar, or a log)."""
    with silenced():
        return fn(item)


def _warm_worker() -> None:
    """Import the engine in a worker once, before its first task (not inside a task's
    time: the start-up of a worker is the cluster's, ``BatchResult.cluster_s``)."""
    import mrc.inputs
    import mrc.io
    import mrc.pipeline  # noqa: F401


def _failed_row(task: BatchTask, error: BaseException) -> dict[str, Any]:
    """The row of a task that never returned one (its workers died, or it kept raising)."""
    row = base_row(task)
    name = type(error).__name__
    text = (f"the workers running this task died {name}: {error}" if name == "KilledWorker"
            else error_text(error))
    row.update(status="failed", error=" ".join(text.split()), out="", log="")
    return row
