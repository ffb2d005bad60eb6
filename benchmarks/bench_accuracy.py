"""Accuracy of MRC's ``paper`` preset against the ``robust`` preset and the static roadmap.

Backs the claim in ``docs/RESULTS.md`` that the robust preset's improvements (forward-backward
check, locality weighting; not in the paper) are measured: every phantom seed is run with
the three methods and scored on its live frames (MD in mm, pooled over the frames with a
roadmap; R over every live frame).

Usage: ``python benchmarks/bench_accuracy.py [--seeds 0-9] [--realistic-seeds 0-4]
[--frames 60] [--jobs 2]``. Prints per-sequence MD/R side by side, their means and medians
over the sequences, and the robust/paper and paper/static ratios.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from mrc.cli._flags import flag_names
from mrc.errors import MRCError
from mrc.experiments.suite import parse_seeds, phantom_specs, run_evaluations

LABELS = ("mrc", "mrc-robust", "static")


def _mean_md(res) -> float:
    md = res.md[np.isfinite(res.md)]
    return float(md.mean()) if res.ok and md.size else float("nan")


def _mean_r(res) -> float:
    return float(res.r.mean()) if res.ok and res.r.size else float("nan")


def _row(name: str, md: list[float], r: list[float]) -> str:
    ratio_rp = md[1] / md[0] if md[0] else float("nan")
    ratio_ps = md[0] / md[2] if md[2] else float("nan")
    return (f"{name:>8s} | " + " ".join(f"{v:8.3f}" for v in md) + f" | {ratio_rp:8.2f} "
            f"{ratio_ps:8.2f} | " + " ".join(f"{v:8.3f}" for v in r))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", default="0-9", help="synthetic phantom seeds")
    p.add_argument("--realistic-seeds", default="0-4", help="realistic phantom seeds")
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--contrast", type=int, default=14)
    p.add_argument("--jobs", type=int, default=max(1, min(2, os.cpu_count() or 1)))
    args = p.parse_args(argv)
    try:
        with flag_names({"n_contrast": "--contrast", "jobs": "--jobs"}):
            specs = phantom_specs(parse_seeds(args.seeds, "--seeds"),
                                  parse_seeds(args.realistic_seeds, "--realistic-seeds"),
                                  n_frames=args.frames, n_contrast=args.contrast)
            done = run_evaluations(specs, LABELS, jobs=args.jobs, progress=False)
    except MRCError as exc:
        print(f"bench_accuracy: error: {exc}", file=sys.stderr)
        return 1
    short = ("paper", "robust", "static")
    header = (f"{'sequence':>8s} | " + " ".join(f"{'MD ' + s:>8s}" for s in short)
              + f" | {'rob/pap':>8s} {'pap/sta':>8s} | "
              + " ".join(f"{'R ' + s:>8s}" for s in short))
    print(f"MD [mm] and R on the live frames; {args.frames} frames, {args.contrast} contrasted; "
          f"paper = mrc (paper preset), robust = mrc-robust, static = static roadmap")
    for kind in ("synthetic", "realistic"):
        block = [(info, {r.label: r for r in results}) for info, results in done
                 if info.kind == kind]
        if not block:
            continue
        print(f"\n{kind} phantoms\n{header}\n" + "-" * len(header))
        md = np.array([[_mean_md(res[lab]) for lab in LABELS] for _, res in block])
        r = np.array([[_mean_r(res[lab]) for lab in LABELS] for _, res in block])
        for (info, _), md_row, r_row in zip(block, md, r, strict=True):
            print(_row(info.name, list(md_row), list(r_row)))
        print("-" * len(header))
        print(_row("mean", list(np.nanmean(md, 0)), list(np.nanmean(r, 0))))
        print(_row("median", list(np.nanmedian(md, 0)), list(np.nanmedian(r, 0))))
        better = int(np.sum(md[:, 1] < md[:, 0]))
        print(f"robust has the lower MD on {better}/{len(block)} {kind} sequences; "
              f"robust/paper MD ratio per sequence: median "
              f"{np.nanmedian(md[:, 1] / md[:, 0]):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
