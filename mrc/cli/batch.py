"""``mrc batch``: any method over an archive of runs, on a Dask cluster (docs/BATCH.md)."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from mrc.config import DEFAULT_PRESET, PRESETS
from mrc.errors import InputError

__all__ = ["add_batch_parser"]


def _positive(value: int | None, flag: str) -> None:
    if value is not None and value < 1:
        raise InputError(f"{flag}: expected a positive int, got {value}", param=flag)


def _cmd_batch(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from mrc.batch.cluster import check_dashboard, resolve_scheduler
    from mrc.batch.discover import discover_runs
    from mrc.batch.runner import run_batch
    from mrc.cli._run_args import CONFIDENCE_FLAGS, config_from_args
    from mrc.io.paths import check_output_folder
    from mrc.methods import METHODS, parse_labels

    out = check_output_folder(args.out, inputs=args.inputs, name="--out")
    methods = parse_labels(args.method, known=METHODS, name="--method")
    _positive(args.workers, "--workers")
    if args.retries < 0:
        raise InputError(f"--retries: expected 0 or more, got {args.retries}")
    if args.pixel_mm is not None and not args.pixel_mm > 0:
        raise InputError(f"--pixel-mm: expected a positive number of mm, got {args.pixel_mm}")
    from mrc.cli._flags import flag_names

    with flag_names({"scheduler": "--scheduler", "workers": "--workers"}):
        scheduler = resolve_scheduler(args.scheduler)
    if scheduler is not None and args.workers is not None:
        raise InputError("--workers: sizes the local cluster only; leave it out with "
                         "--scheduler (the cluster has its own workers)")
    if scheduler is not None and (args.dashboard or args.dashboard_address):
        raise InputError("--dashboard: serves the local cluster's dashboard only; an existing "
                         "cluster's is its scheduler's (dask scheduler --dashboard-address)")
    if args.dashboard or args.dashboard_address:
        with flag_names({"dashboard": "--dashboard"}):
            check_dashboard()
    config = config_from_args(args)
    confidence = {"threshold_mm": args.confidence_threshold_mm,
                  "probability": args.confidence_probability,
                  "hold_frames": args.confidence_hold}
    with flag_names(CONFIDENCE_FLAGS):
        from mrc.run import confidence_policy

        confidence_policy(True, **{k: v for k, v in confidence.items() if v is not None})
    runs = discover_runs(args.inputs, skip=[out])
    if args.pixel_mm is not None:
        runs = [r if r.pixel_mm is not None else replace(r, pixel_mm=args.pixel_mm)
                for r in runs]
    result = run_batch(
        runs, methods, out, config=config, preset=args.preset, scheduler=scheduler,
        workers=args.workers, dashboard=args.dashboard_address or args.dashboard,
        retries=args.retries, progress=not args.quiet, real_protocol=args.real_protocol,
        confidence=confidence,
    )
    n_ok = sum(r["status"] == "ok" for r in result.rows)
    n_refused = sum(r["status"] == "refused" for r in result.rows)
    print(f"mrc batch: {len(result.rows)} tasks: {n_ok} ok, {n_refused} refused, "
          f"{result.n_failed} failed ({result.skipped} finished before, {result.ran} run now "
          f"on {result.workers or 'no'} workers, {result.wall_s:.1f} s)")
    for path in result.files:
        print(f"wrote {path}")
    if result.n_failed:
        print(f"mrc: error: {result.n_failed} of {len(result.rows)} tasks failed; their rows in "
              f"{out / 'results.csv'} say why (fix the inputs and run the same command again: "
              "finished tasks are skipped)", file=sys.stderr)
        return 1
    return 0


def add_batch_parser(sub: Any) -> argparse.ArgumentParser:
    """Register ``mrc batch`` on the ``mrc`` subparsers (``set_defaults(func=...)``)."""
    p = sub.add_parser(
        "batch",
        help="run methods over many runs (files, folders, a manifest) on a Dask cluster",
        description="Run one or more methods over every run found in INPUTS, on an embedded "
        "Dask LocalCluster or an existing scheduler; one task per (run, method), finished "
        "tasks skipped on a re-run, failures recorded as rows. Writes OUT/results.parquet, "
        "OUT/results.csv, OUT/runs/RUN/METHOD-KEY.npz and .log, OUT/batch.log.",
    )
    p.add_argument("inputs", nargs="+", metavar="INPUT",
                   help="a run (DICOM, video, .npy/.npz, image), a folder (walked "
                   "recursively: DICOM XA/RF, video, frame folders, phantom folders) or a "
                   "manifest CSV (path[,reference,mask,contrast_frames,pixel_mm]) or a "
                   "dicomweb:URL/studies/S/series/R series")
    p.add_argument("--method", default="mrc",
                   help="comma list of methods (default mrc), e.g. mrc,static,wssd")
    p.add_argument("--out", required=True, help="results folder")
    p.add_argument("--preset", default=DEFAULT_PRESET, choices=sorted(PRESETS),
                   help=f"parameter preset (default {DEFAULT_PRESET})")
    p.add_argument("--rho-th", type=float, default=None, help="Pearson threshold")
    p.add_argument("--gof", dest="gof", action="store_true", default=None, help="use GOF")
    p.add_argument("--no-gof", dest="gof", action="store_false", help="the paper's ablation")
    p.add_argument("--no-fallback", dest="fallback", action="store_false", default=None,
                   help="no low-confidence fallback where the paper's model gives no roadmap")
    p.add_argument("--vascular-corners", type=int, default=None, help="corner budget in the mask")
    p.add_argument("--nonvascular-corners", type=int, default=None, help="corner budget outside")
    p.add_argument("--confidence-threshold-mm", type=float, default=None, metavar="MM",
                   help="the alarm's X: a frame is flagged when its error is above MM with "
                   "probability p (default 1 mm; a run without pixel spacing then fails)")
    p.add_argument("--confidence-probability", type=float, default=None, metavar="P",
                   help="the alarm's p, 0 < P < 1 (default 0.2)")
    p.add_argument("--confidence-hold", type=int, default=None, metavar="N",
                   help="a flag holds the next N frames (default 8; 0: no hold)")
    p.add_argument("--pixel-mm", type=float, default=None,
                   help="pixel spacing for runs whose files have none (a manifest's wins)")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:8786",
                   help="an existing Dask scheduler (default $MRC_DASK_SCHEDULER, else a "
                   "local cluster)")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes of the local cluster (default: one per core)")
    p.add_argument("--dashboard", action="store_true",
                   help="serve the local cluster's Dask dashboard on 127.0.0.1:8787")
    p.add_argument("--dashboard-address", default=None, metavar="HOST:PORT",
                   help="serve it there instead (implies --dashboard)")
    p.add_argument("--retries", type=int, default=1,
                   help="re-runs of a task that raised outside its own error handling "
                   "(default 1; a killed worker's task is rescheduled up to 3 times)")
    p.add_argument("--real-protocol", action="store_true",
                   help="score runs without phantom truth as 'mrc evaluate-real' does (train "
                   "on the first contrasted frames, score the later ones against their "
                   "automatic segmentation; slower)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=_cmd_batch)
    return p
