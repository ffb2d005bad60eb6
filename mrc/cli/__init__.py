"""The ``mrc`` command: phantom generation, compensation and evaluation.

Every user mistake ends as one line on stderr, ``mrc: error: ...``, and exit code 2 for a
bad command line or 1 for a bad input or output (an output path is checked before any
work starts), 130 when interrupted; no traceback (docs/HARDENING.md).
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence as SequenceABC
from pathlib import Path

import numpy as np

from mrc import __version__
from mrc._extras import require_command
from mrc.cli._flags import bounded  # the range check of flags, shared with mrc-viewer
from mrc.cli._run_args import (  # the run flags, shared with mrc-viewer run
    add_run_args,
    alarm_text,
    confidence_from_args,
    confidence_text,
    config_from_args,
    inputs_from_args,
    run_input_paths,
)
from mrc.confidence import ConfidencePolicy
from mrc.errors import MRCError
from mrc.frames import parse_frame_range
from mrc.inputs import save_mask, truth_beside
from mrc.io.paths import (
    check_output_file,
    check_output_folder,
    display_text,
    write_csv_atomic,
)
from mrc.io.runs import load_run, save_run
from mrc.methods import resolve_method
from mrc.metrics import score_run, summarize
from mrc.run import run_sequence
from mrc.summary import frame_counts

__all__ = [
    "add_run_args",
    "alarm_text",
    "bounded",
    "confidence_from_args",
    "confidence_text",
    "config_from_args",
    "inputs_from_args",
    "main",
    "printable_streams",
    "report_error",
    "run_input_paths",
]


log = logging.getLogger("mrc")


def _background_frames(args: argparse.Namespace) -> tuple[np.ndarray, np.ndarray | None]:
    """Real frames without contrast for ``mrc phantom --background``, as uint8 (K, H, W)."""
    from mrc.io import load_mask
    from mrc.io.sequence import to_display_uint8
    from mrc.sources import open_sequence

    seq = open_sequence(args.background)
    n = seq.frames.shape[0]
    idx = (
        parse_frame_range(args.background_frames, n, name="--background-frames")
        if args.background_frames
        else tuple(range(n))
    )
    frames = seq.frames[list(idx)]
    if frames.dtype != np.uint8:
        frames = to_display_uint8(frames)
    fov = load_mask(args.background_fov, frames.shape[1:]) if args.background_fov else None
    return frames, fov


def _cmd_phantom(args: argparse.Namespace) -> int:
    from mrc.phantom import check_phantom_folder, make_phantom, write_phantom

    # Before any work: a writable place that is no input, and a folder the writer may use.
    check_output_folder(
        args.out_dir, inputs=[args.background, args.background_fov], name="OUT_DIR"
    )
    check_phantom_folder(args.out_dir)
    background = background_fov = None
    size = args.size
    if args.background:
        background, background_fov = _background_frames(args)
        if size is None:
            size = int(background.shape[-1])
    ph = make_phantom(
        seed=args.seed,
        size=512 if size is None else size,
        realistic=args.realistic,
        n_frames=args.frames,
        n_contrast=args.contrast,
        background=background,
        background_fov=background_fov,
        heart_rate_bpm=args.heart_rate,
    )
    out = write_phantom(ph, args.out_dir)
    print(
        f"wrote {ph.frames.shape[0]} frames of {ph.frames.shape[1]}x{ph.frames.shape[2]} to {out} "
        f"(reference {ph.reference}, contrasted {ph.contrast_frames[0]}-{ph.contrast_frames[-1]}, "
        f"{ph.pixel_spacing_mm:.3f} mm/px)"
    )
    return 0


def _cmd_compensate(args: argparse.Namespace) -> int:
    from mrc.sources import open_sequence

    reads = run_input_paths(args)
    if args.out:  # before any work: a bad --out must not cost a whole run
        check_output_file(args.out, inputs=reads, name="--out")
    seq = open_sequence(args.input, pixel_mm=args.pixel_mm)
    config = config_from_args(args)
    out = Path(args.out) if args.out else Path(f"{seq.name}-{args.method}.npz")
    mask_path = out.with_name(f"{out.stem}-mask.png")
    if not args.out:
        check_output_file(out, inputs=reads, name="--out")
    if args.mask == "auto" or (args.mask is None and seq.mask is None):
        # An automatic mask will be saved beside the output: its file is checked now too.
        check_output_file(mask_path, inputs=reads, name="the automatic mask file")
    inputs = inputs_from_args(seq, args)
    for note in inputs.notes:
        print(f"{seq.name}: {note}")
    method, why = resolve_method(args.method, inputs.cardiac)
    print(f"{seq.name}: method {why}")
    truth = truth_beside(args.input)  # a damaged truth.npz fails before the run, not after
    policy = confidence_from_args(args, seq.pixel_spacing_mm)
    run = run_sequence(
        seq.frames,
        reference=inputs.reference,
        contrast_frames=inputs.contrast_frames,
        mask=inputs.mask,
        method=method,
        cardiac_phase=inputs.cardiac_phase,
        config=config,
        fov_mask=inputs.fov_mask,
        pixel_spacing_mm=seq.pixel_spacing_mm,
        confidence=policy if policy is not None else False,
    )
    save_run(out, run, pixel_spacing_mm=seq.pixel_spacing_mm, confidence=policy)
    if inputs.mask_is_auto:  # written only once the run has succeeded
        save_mask(mask_path, inputs.mask)
        print(f"{seq.name}: saved the automatic vessel mask to {mask_path} (edit it, pass --mask)")
    live = run.live_frames
    if len(live):
        line = f"{seq.name}: {method} on {len(live)} live frames"
        timed = live
    else:
        line = (
            f"{seq.name}: {method}: all {len(run.lost)} frames are contrasted, no live frame"
        )
        timed = np.arange(len(run.lost))
    line += (
        f", learning {run.learning_time_s:.3f} s, "
        f"{np.median(run.ms_per_frame[timed]):.1f} ms/frame (median), "
        f"{frame_counts(run).lost_text()}"
    )
    line += confidence_text(run)
    if run.model_fallback:
        print(f"{seq.name}: warning: the model fell back ({run.model_fallback}): {run.model_note}")
    elif run.model_note:  # the gated method following MRC's own prediction, and why
        print(f"{seq.name}: {method}: {run.model_note}")
    if truth is not None and len(live):
        scores = score_run(
            run.masks, truth.masks, live, pixel_spacing_mm=seq.pixel_spacing_mm, lost=run.lost
        )
        summary = summarize(scores)
        line += f"; {summary.line()}"
    print(f"{seq.name}: alarm: {alarm_text(policy, seq.pixel_spacing_mm)}")
    print(line)
    advice = run.refresh_advice(
        ConfidencePolicy.refresh_after_frames if policy is None else policy.refresh_after_frames
    )
    if advice:
        print(f"{seq.name}: warning: {advice}")
    print(f"wrote {out}")
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from mrc.phantom import load_truth

    csv_path = Path(args.csv) if args.csv else Path(args.run).with_suffix(".csv")
    check_output_file(csv_path, inputs=[args.run, args.truth_dir], name="--csv")
    run, spacing = load_run(args.run)
    truth = load_truth(args.truth_dir)
    if spacing is None:
        spacing = truth.pixel_spacing_mm
    frames = np.arange(run.masks.shape[0]) if args.all_frames else run.live_frames
    scores = score_run(run.masks, truth.masks, frames, pixel_spacing_mm=spacing, lost=run.lost)
    unit = scores[0].unit
    contrast = set(run.contrast_frames)
    expected = run.expected_error_px * (spacing if unit == "mm" else 1.0)
    rows = [
        {
            "frame": s.frame,
            "phase": "contrast" if s.frame in contrast else "live",
            "lost": bool(run.lost[s.frame]),
            "low_confidence": bool(run.low_confidence[s.frame]),
            f"md_{unit}": s.md,
            "r": s.r,
            f"expected_error_{unit}": float(expected[s.frame]),
            "confidence_reason": str(run.confidence_reason[s.frame]),
        }
        for s in scores
    ]
    if args.verbose:
        for row in rows:
            print(
                f"frame {row['frame']:4d}  {row['phase']:8s}  "
                f"MD {row[f'md_{unit}']:.3f} {unit}  R {row['r']:.3f}"
            )
    summary = summarize(scores)
    print(f"{display_text(Path(args.run).name)} ({run.method}): {summary.line()}")
    write_csv_atomic(csv_path, list(rows[0]), rows, name="--csv")
    print(f"wrote {csv_path}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The ``mrc`` argument parser."""
    parser = argparse.ArgumentParser(
        prog="mrc", description="Motion-Related Compensation of vascular roadmaps (Yang et al.)"
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="more output")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("phantom", help="write a phantom sequence with ground truth")
    p.add_argument("out_dir")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--size", type=int, default=None, choices=(512, 1024),
        help="frame size (default 512, or the background's)",
    )
    p.add_argument(
        "--realistic", action="store_true", help="real hepatic tree and breathing (TACE case)"
    )
    p.add_argument(
        "--heart-rate", type=float, default=None, metavar="BPM",
        help="a beating phantom: the vessels beat with the heart at BPM on top of breathing "
        "(R waves in meta.json); default: breathing only",
    )
    p.add_argument(
        "--background",
        default=None,
        help="a real run whose frames without contrast become the moving anatomy",
    )
    p.add_argument(
        "--background-frames", default=None, help="its frames before contrast, e.g. 0-12"
    )
    p.add_argument(
        "--background-fov", default=None, help="PNG: where the patient is seen unshadowed"
    )
    p.add_argument("--frames", type=int, default=60, help="number of frames")
    p.add_argument("--contrast", type=int, default=14, help="number of contrasted frames")
    p.set_defaults(func=_cmd_phantom)

    p = sub.add_parser("compensate", help="run a method over a sequence")
    add_run_args(p)
    p.add_argument("--out", default=None, help="output .npz (default NAME-METHOD.npz)")
    p.set_defaults(func=_cmd_compensate)

    p = sub.add_parser("evaluate", help="score a run against a phantom's truth")
    p.add_argument("run", help="RUN.npz written by 'mrc compensate'")
    p.add_argument("truth_dir", help="phantom folder with truth.npz")
    p.add_argument("--csv", default=None, help="per-frame CSV (default RUN.csv)")
    p.add_argument("--all-frames", action="store_true", help="score the contrasted frames too")
    p.set_defaults(func=_cmd_evaluate)

    from mrc.cli.batch import add_batch_parser
    from mrc.cli.evaluate_real import add_evaluate_real_parser
    from mrc.cli.pacs import add_pacs_parsers
    from mrc.cli.study import add_study_parser
    from mrc.cli.suite import add_suite_parser

    add_suite_parser(sub)
    add_evaluate_real_parser(sub)
    add_batch_parser(sub)
    add_pacs_parsers(sub)
    add_study_parser(sub)
    return parser


def printable_streams() -> None:
    """Let stdout print any file name: undecodable bytes are shown escaped, never fatal."""
    for stream in (sys.stdout, sys.stderr):
        reconfigure = getattr(stream, "reconfigure", None)
        if reconfigure is not None:
            try:
                reconfigure(errors="backslashreplace")
            except (ValueError, OSError):  # detached or closed stream: leave it
                pass


def report_error(prog: str, exc: BaseException) -> int:
    """One line on stderr for an error the user can act on; the exit code.

    :class:`MRCError` (bad input or output) and the environment's own failures
    (:class:`OSError` such as a full disk, :class:`MemoryError`) give 1.
    """
    if isinstance(exc, MRCError):
        text = str(exc)
    elif isinstance(exc, MemoryError):
        text = ("not enough memory; load a shorter or smaller sequence, or close other "
                "programs (MRC_MEMORY_LIMIT refuses such inputs up front)")
    else:
        from mrc.io.paths import os_error_message

        text = os_error_message(exc) if isinstance(exc, OSError) else str(exc)
    print(f"{prog}: error: {display_text(' '.join(text.split()))}", file=sys.stderr)
    return 1


def main(argv: SequenceABC[str] | None = None) -> int:
    """Entry point of ``mrc``; returns the exit code."""
    printable_streams()
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING, format="mrc: %(message)s"
    )
    try:
        require_command(args.command)  # a missing extra stops before any work
        return int(args.func(args))
    except (MRCError, OSError, MemoryError) as exc:
        return report_error("mrc", exc)
    except KeyboardInterrupt:
        print("mrc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
