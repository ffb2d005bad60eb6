"""``mrc evaluate-suite``: the command line of :mod:`mrc.experiments.suite` and its report."""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

from mrc.batch.cluster import resolve_scheduler
from mrc.cli._flags import flag_map, flag_names
from mrc.errors import InputError
from mrc.experiments.report import read_scores, write_reports
from mrc.experiments.suite import (
    discover_folders,
    parse_seeds,
    parse_stress,
    phantom_specs,
    run_suite,
    stress_specs,
)
from mrc.io.paths import check_output_folder
from mrc.methods import DEFAULT_METHODS, VARIANTS, parse_labels

__all__ = ["add_suite_parser"]

# The library's parameter names and the flags that set them.
_FLAGS = flag_map("methods", "size", "jobs", "stress", "stress_severity", "scheduler",
                  n_contrast="--contrast", path="--scores")


def _default_jobs() -> int:
    return max(1, min(2, os.cpu_count() or 1))


def _command_line(args: argparse.Namespace, seeds, realistic, methods, frames, contrast) -> str:
    parts = ["mrc", "evaluate-suite", *args.folders]
    parts += ["--seeds", ",".join(map(str, seeds)) if seeds else "none"]
    parts += ["--realistic-seeds", ",".join(map(str, realistic)) if realistic else "none"]
    if args.beating_seeds is not None:
        beating = parse_seeds(args.beating_seeds, "--beating-seeds")
        parts += ["--beating-seeds", ",".join(map(str, beating)) if beating else "none"]
    parts += ["--methods", ",".join(methods), "--frames", str(frames), "--contrast",
              str(contrast), "--size", str(args.size), "--out", str(args.out), "--jobs",
              str(args.jobs)]
    if not args.ablation:
        parts.append("--no-ablation")
    if args.scheduler:
        parts += ["--scheduler", str(args.scheduler)]
    if args.scores:
        parts += ["--scores", str(args.scores)]
    if args.stress:
        parts += ["--stress", ",".join(parse_stress(args.stress))]
        if args.stress_severity != 1.0:
            parts += ["--stress-severity", f"{args.stress_severity:g}"]
    return " ".join(_compact_ranges(p) for p in parts)


def _compact_ranges(text: str) -> str:
    """``"0,1,2,3"`` -> ``"0-3"`` (leaves anything else alone)."""
    try:
        nums = [int(v) for v in text.split(",")]
    except ValueError:
        return text
    if len(nums) > 2 and nums == list(range(nums[0], nums[-1] + 1)):
        return f"{nums[0]}-{nums[-1]}"
    return text


def _sequence_texts(args: argparse.Namespace) -> tuple[int, int, str, str]:
    """Frames, contrasted frames and the seed texts: explicit flags, else the defaults of
    a full or a ``--quick`` run (no phantom seeds by default when FOLDER is given)."""
    full, quick = (60, 14, "0-4", "0-2"), (30, 12, "0", "0")
    frames, contrast, seeds, real = quick if args.quick else full
    if args.folders:
        seeds = real = "none"
    return (
        args.frames if args.frames is not None else frames,
        args.contrast if args.contrast is not None else contrast,
        args.seeds if args.seeds is not None else seeds,
        args.realistic_seeds if args.realistic_seeds is not None else real,
    )


def _cmd_evaluate_suite(args: argparse.Namespace) -> int:
    check_output_folder(args.out, inputs=args.folders, name="--out")
    frames, contrast, seeds_text, real_text = _sequence_texts(args)
    seeds = parse_seeds(seeds_text, "--seeds")
    realistic = parse_seeds(real_text, "--realistic-seeds")
    if isinstance(args.jobs, int) and args.jobs < 1:
        raise InputError(f"--jobs: expected a positive int, got {args.jobs}")
    with flag_names(_FLAGS):
        scheduler = resolve_scheduler(args.scheduler)
    with flag_names(_FLAGS):
        methods = parse_labels(args.methods, known=VARIANTS)
        specs = discover_folders(args.folders) if args.folders else []
        beating = parse_seeds(args.beating_seeds, "--beating-seeds")
        specs += phantom_specs(seeds, realistic, size=args.size, n_frames=frames,
                               n_contrast=contrast, beating_seeds=beating)
        if not specs:
            raise InputError("no sequences to evaluate (give FOLDER, --seeds, "
                             "--realistic-seeds or --beating-seeds)")
        kinds = parse_stress(args.stress)
        n_stressed = len(stress_specs(specs, kinds, severity=args.stress_severity))
        # Read the grades before the long run so a bad sheet fails fast.
        names = {s.name for s in specs}
        scores = read_scores(args.scores, names, methods) if args.scores else None
    command = _command_line(args, seeds, realistic, methods, frames, contrast)
    print(f"mrc evaluate-suite: {len(specs)} sequences x {len(methods)} methods"
          f"{' + ablation' if args.ablation else ''}"
          f"{f' + {n_stressed} failure-case sequences' if n_stressed else ''}, "
          f"{f'on {scheduler}' if scheduler else f'{args.jobs} jobs'}",
          file=sys.stderr, flush=True)
    with flag_names(_FLAGS):
        result = run_suite(specs, methods, ablation=args.ablation, jobs=args.jobs,
                           stress=kinds, stress_severity=args.stress_severity,
                           scheduler=scheduler)
    written = write_reports(result, args.out, command=command, scores=scores)
    for path in written:
        print(f"wrote {path}")
    print(f"suite took {result.wall_s:.0f} s")
    return 0


def add_suite_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``evaluate-suite`` on the ``mrc`` subparsers (``set_defaults(func=...)``).

    The command's function takes the parsed namespace and returns an exit code; user
    mistakes raise :class:`~mrc.errors.MRCError` for the CLI to print as one line.
    """
    p = subparsers.add_parser(
        "evaluate-suite",
        help="run every method on a set of sequences and write the paper's tables",
        description="Run MRC and the baselines on phantom seeds (default) or phantom-format "
        "folders, and write the paper's result tables (Markdown, CSV) and box plots (PNG).",
    )
    p.add_argument("folders", nargs="*", metavar="FOLDER",
                   help="phantom-format sequence folder(s) with truth.npz, or folders of them")
    p.add_argument("--seeds", default=None,
                   help="synthetic phantom seeds, A-B or A,B,C or 'none' (default 0-4; none "
                   "when FOLDER is given)")
    p.add_argument("--realistic-seeds", default=None,
                   help="realistic phantom seeds (default 0-2; none when FOLDER is given)")
    p.add_argument("--beating-seeds", default=None,
                   help="beating phantom seeds (synthetic, 72 bpm on top of the breathing, "
                   "R waves in the metadata; default none): rows beat-S")
    p.add_argument("--methods", default=",".join(DEFAULT_METHODS),
                   help=f"rows of the tables, from {', '.join(VARIANTS)} "
                   f"(default {','.join(DEFAULT_METHODS)})")
    p.add_argument("--no-ablation", dest="ablation", action="store_false",
                   help="skip the extra rows of the ablation table (Table VI)")
    p.add_argument("--frames", type=int, default=None, help="phantom frames (default 60)")
    p.add_argument("--contrast", type=int, default=None,
                   help="phantom contrasted frames (default 14)")
    p.add_argument("--size", type=int, default=512, choices=(512, 1024), help="phantom size")
    p.add_argument("--out", default="docs",
                   help="output folder: RESULTS.md, figures/*.png, results/*.csv")
    p.add_argument("--jobs", type=int, default=_default_jobs(),
                   help="sequences run in parallel: Dask worker processes of a local cluster "
                   "(default min(2, cpu count); 1 runs them in this process)")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:8786",
                   help="run the sequences on an existing Dask cluster (default "
                   "$MRC_DASK_SCHEDULER when --jobs > 1, else a local cluster)")
    p.add_argument("--scores", default=None,
                   help="clinicians' grades CSV: sequence,method,reviewer,grade[,comment]")
    p.add_argument("--stress", default=None,
                   help="also run each sequence with failure cases injected into the second "
                   "half of its live frames (shift, noise, deeper, a comma list, or all), by "
                   "the methods with an expected error, to score the low-confidence alarm "
                   "(default: none)")
    p.add_argument("--stress-severity", type=float, default=1.0,
                   help="scale of the failure cases (default 1)")
    p.add_argument("--quick", action="store_true",
                   help="smoke run: seeds 0 and realistic 0, 30 frames (explicit flags win)")
    p.set_defaults(func=_cmd_evaluate_suite)
    return p
