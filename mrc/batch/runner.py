"""``mrc batch`` on Dask (the cluster and the task stream: :mod:`mrc.batch.cluster`).

:func:`run_batch` is ``mrc batch``: one task per (run, method) (:mod:`mrc.batch.task`),
finished tasks skipped, rows streamed into the table (:mod:`mrc.batch.table`) with a
line per task and a progress bar (:mod:`mrc._progress`) on stderr.
"""

from __future__ import annotations

import contextlib
import functools
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mrc._progress import progress as show_progress
from mrc._progress import silenced
from mrc.batch.cluster import cpu_count, open_client, resolve_scheduler, stream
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

__all__ = ["BatchResult", "make_tasks", "run_batch"]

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
    confidence: tuple[tuple[str, float], ...] = (),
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
                           real_protocol=real_protocol, confidence=confidence)
            tasks.append(BatchTask(key=key, run=run, method=method, preset=preset,
                                   config=config, out_dir=str(Path(out_dir).absolute()),
                                   input_sha256=digest, cv_threads=cv_threads,
                                   real_protocol=real_protocol, confidence=confidence))
    return tasks


def _confidence_items(values: dict[str, float] | None) -> tuple[tuple[str, float], ...]:
    """The alarm's given values, checked (:func:`mrc.run.confidence_policy`), as sorted
    pairs."""
    from mrc.run import confidence_policy

    given = {k: v for k, v in (values or {}).items() if v is not None}
    unknown = sorted(set(given) - {"threshold_mm", "probability", "hold_frames"})
    if unknown:
        raise InputError(f"confidence: unknown value(s) {', '.join(unknown)}; expected "
                         "threshold_mm, probability, hold_frames", param="confidence")
    confidence_policy(True, **given)
    return tuple(sorted(given.items()))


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
    confidence: dict[str, float] | None = None,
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
        See :func:`mrc.batch.cluster.open_client`.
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
    confidence : dict, optional
        The alarm's values (``threshold_mm``, ``probability``, ``hold_frames`` of
        :func:`mrc.run.confidence_policy`, checked there); None: the default policy. They
        are part of each task's key.
    fn : callable
        The function a worker runs on a task (default :func:`~mrc.batch.task.run_task`;
        tests wrap it).

    Returns
    -------
    BatchResult
    """
    from mrc.batch.table import write_table
    from mrc.methods import METHODS, parse_labels

    if not runs:
        raise InputError("INPUTS: no runs to process")
    methods = parse_labels(methods, known=METHODS, name="method")
    scheduler = resolve_scheduler(scheduler)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    n_workers = cpu_count() if workers is None else workers
    if cv_threads is None:
        cv_threads = max(1, cpu_count() // max(1, n_workers)) if scheduler is None else 1
    hasher = FileHasher(out / ".hash-cache.json")
    tasks = make_tasks(runs, methods, config, out, preset=preset, cv_threads=cv_threads,
                       hasher=hasher, real_protocol=real_protocol,
                       confidence=_confidence_items(confidence))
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
    import mrc.io.runs
    import mrc.run  # noqa: F401


def _failed_row(task: BatchTask, error: BaseException) -> dict[str, Any]:
    """The row of a task that never returned one (its workers died, or it kept raising)."""
    row = base_row(task)
    name = type(error).__name__
    text = (f"the workers running this task died {name}: {error}" if name == "KilledWorker"
            else error_text(error))
    row.update(status="failed", error=" ".join(text.split()), out="", log="")
    return row
