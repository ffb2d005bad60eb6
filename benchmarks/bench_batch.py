"""Throughput of ``mrc batch`` on 1 and 2 Dask workers, and the scheduler's overhead.

Run on demand (not part of the tests)::

    .venv/bin/python benchmarks/bench_batch.py                    # 20 phantom runs, mrc
    .venv/bin/python benchmarks/bench_batch.py --runs 40 --workers 1 2 4 --frames 40

Writes ``--runs`` phantom folders (512x512, ``--frames`` frames, ``--contrast`` of them
contrasted), then for each worker count runs :func:`mrc.batch.run_batch` over them into a
fresh results folder (each task: load the folder, run ``--method``, save ``OUT.npz``, score
against the truth, write its row). Reported per worker count:

- ``start s``: starting the ``LocalCluster`` (once per batch, not per task);
- ``run s``: from the first submission to the last result (the batch minus start-up,
  hashing and the final table);
- ``runs/min``: throughput over ``run s``, and the speed-up over the first worker count;
- ``task s``: median of the tasks' own times on their workers; ``cpu s`` the median CPU
  time of a task (its worker process, all threads): ``task s / cpu s`` well above 1 means
  the tasks waited for a core (a machine shared with other work);
- ``overhead``: ``(workers x run s - sum of task times) / tasks``, per task and as a share
  of the median task: what the scheduler, the transfers and the idle tail cost.

Then the bare round trip of the scheduler: ``--noop`` empty tasks on the same cluster,
their time per task (submit to result, all in flight), as a share of the median task.
``--cv-threads`` fixes OpenCV's threads per task (default: the cores shared out among the
workers, as ``mrc batch`` does); ``--noop 0`` skips the round trip.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

from mrc.batch import discover_runs, open_client, run_batch
from mrc.batch.cluster import cpu_count
from mrc.config import DEFAULT_PRESET, MRCConfig
from mrc.phantom import make_phantom, write_phantom


def _noop(i: int) -> int:
    return i


def noop_round_trip(workers: int, n: int) -> float:
    """Seconds per empty task, ``n`` in flight, on a local cluster of ``workers``."""
    with open_client(workers=workers) as client:
        client.gather(client.map(_noop, range(50), pure=False))  # warm
        t0 = time.perf_counter()
        client.gather(client.map(_noop, range(n), pure=False))
        return (time.perf_counter() - t0) / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--contrast", type=int, default=12)
    ap.add_argument("--method", default="mrc")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--cv-threads", type=int, default=None)
    ap.add_argument("--noop", type=int, default=500)
    ap.add_argument("--data", default=None,
                    help="keep the phantom folders here and reuse them (default: a temp folder)")
    args = ap.parse_args()

    print(f"machine: {platform.processor() or platform.machine()}, {cpu_count()} cores usable, "
          f"load average {os.getloadavg()[0]:.2f} at start")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        data = Path(args.data) if args.data else root / "in"
        for seed in range(args.runs):
            folder = data / f"seed{seed:03d}-{args.frames}-{args.contrast}"
            if not (folder / "truth.npz").is_file():
                ph = make_phantom(seed=seed, n_frames=args.frames, n_contrast=args.contrast)
                write_phantom(ph, folder)
        runs = discover_runs([data])[: args.runs]
        config = MRCConfig.preset(DEFAULT_PRESET)
        print(f"{len(runs)} phantom runs of {args.frames} frames ({args.contrast} contrasted), "
              f"512x512, method {args.method} ({DEFAULT_PRESET})")
        print(f"{'workers':>7} {'start s':>8} {'run s':>7} {'runs/min':>9} {'speed-up':>8} "
              f"{'task s':>7} {'cpu s':>6} {'overhead/task':>14} {'load':>5}")
        base = None
        medians = []
        for w in args.workers:
            out = root / f"out-{w}"
            t0 = time.perf_counter()
            res = run_batch(runs, [args.method], out, config=config, preset=DEFAULT_PRESET,
                            workers=w, progress=False, cv_threads=args.cv_threads,
                            flush_s=1e9)
            wall = time.perf_counter() - t0
            bad = [r for r in res.rows if r["status"] != "ok"]
            if bad:
                raise SystemExit(f"{len(bad)} tasks failed: {bad[0]['error']}")
            task = [float(r["wall_s"]) for r in res.rows]
            cpu = statistics.median(float(r["cpu_s"]) for r in res.rows)
            run_s = wall - res.cluster_s - res.hash_s
            tput = len(runs) / run_s * 60
            base = base or tput
            med = statistics.median(task)
            medians.append(med)
            over = (w * run_s - sum(task)) / len(task)
            print(f"{w:>7} {res.cluster_s:>8.1f} {run_s:>7.1f} {tput:>9.1f} {tput / base:>7.2f}x "
                  f"{med:>7.2f} {cpu:>6.2f} {over:>6.2f} s {100 * over / med:>4.1f}% "
                  f"{os.getloadavg()[0]:>5.2f}")
        for w in args.workers if args.noop else ():
            per = noop_round_trip(w, args.noop)
            print(f"scheduler round trip, {w} workers: {1e3 * per:.2f} ms per empty task "
                  f"({100 * per / statistics.median(medians):.3f}% of the median task)")


if __name__ == "__main__":
    main()
