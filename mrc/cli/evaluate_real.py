"""``mrc evaluate-real``: the command line of :mod:`mrc.experiments.real`."""

from __future__ import annotations

import argparse
from typing import Any

from mrc.cli._flags import flag_map, flag_names
from mrc.cli._run_args import fusion_frames
from mrc.config import DEFAULT_PRESET, PRESETS, MRCConfig
from mrc.errors import InputError
from mrc.experiments.real import evaluate_real, save_overlay, write_csv
from mrc.io.paths import check_output_files
from mrc.methods import parse_labels

__all__ = ["add_evaluate_real_parser"]

# The library's parameter names and the flags that set them.
_FLAGS = flag_map("train", "test", "reference", "contrast_frames", methods="--method")


def _cmd_evaluate_real(args: argparse.Namespace) -> int:
    from mrc.frames import parse_frame_range
    from mrc.sources import open_sequence

    # Before any work: a bad --csv/--image fails before the sequence is read.
    check_output_files({"--csv": args.csv, "--image": args.image}, inputs=[args.input])

    seq = open_sequence(args.input, pixel_mm=args.pixel_mm)
    n = seq.frames.shape[0]
    train = None if args.train is None else parse_frame_range(args.train, n, name="--train")
    test = None if args.test is None else parse_frame_range(args.test, n, name="--test")
    contrast = (
        None
        if args.contrast_frames in (None, "auto")
        else parse_frame_range(args.contrast_frames, n, name="--contrast-frames")
    )
    reference = None
    if args.reference not in (None, "auto"):
        try:
            reference = int(args.reference)
        except ValueError:
            raise InputError(
                f"--reference: expected a frame index or 'auto', got {args.reference!r}"
            ) from None
    with flag_names(_FLAGS):
        ev = evaluate_real(
            seq,
            train=train,
            test=test,
            methods=parse_labels(args.method, expand_all=True),
            config=MRCConfig.preset(args.preset),
            reference=reference,
            contrast_frames=contrast,
            keep_masks=args.image is not None,
            progress=bool(getattr(args, "verbose", False)),
            cardiac=args.cardiac_phase,
            mask_fusion=args.mask_fuse,
        )
    for line in ev.lines():
        print(line)
    if args.csv:
        print(f"wrote {write_csv(args.csv, ev)}")
    if args.image:
        shown = [lab for lab in ("mrc", "static") if (r := ev.get(lab)) is not None and r.ok]
        print(f"wrote {save_overlay(args.image, seq.frames, ev, labels=shown)}")
    return 0


def add_evaluate_real_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``evaluate-real`` to the ``mrc`` sub-commands; returns its parser."""
    p = subparsers.add_parser(
        "evaluate-real",
        help="score methods on a real run without ground truth (later contrasted frames)",
        description=(
            "Train on the first part of the contrast phase, predict the later contrasted "
            "frames and score each roadmap (MD, R) against the vessels segmented "
            "automatically in that frame (not a ground truth); the static roadmap is the "
            "yardstick. MD is in pixels when the run has no pixel spacing."
        ),
    )
    p.add_argument("input", help="sequence: DICOM file or folder, video, images, .npy/.npz")
    p.add_argument(
        "--train",
        default=None,
        help="training frames, A-B inclusive (default: first 40%% of the phase)",
    )
    p.add_argument(
        "--test", default=None, help="scored frames, C-D inclusive (default: the rest of the phase)"
    )
    p.add_argument(
        "--method",
        default="mrc,static",
        help="comma-separated methods (mrc, gated, static, wssd, crd, gpr, dense, "
        "mrc-robust...) or 'all' (default: mrc,static)",
    )
    p.add_argument(
        "--cardiac-phase", default="auto", choices=("auto", "dicom", "image", "off"),
        help="the cardiac phase given to the gated method: the file's R waves or ECG, else "
        "the images (auto, default), the file's only, the images' only, or none",
    )
    p.add_argument(
        "--preset",
        default=DEFAULT_PRESET,
        choices=sorted(PRESETS),
        help=f"parameter preset of the registered methods (default {DEFAULT_PRESET})",
    )
    p.add_argument("--reference", default=None, help="reference frame (a training frame) or auto")
    p.add_argument(
        "--contrast-frames",
        default=None,
        help="the contrast phase, A-B, or 'auto' (default: detected)",
    )
    p.add_argument(
        "--pixel-mm",
        type=float,
        default=None,
        help="pixel spacing when the file has none (else MD in px)",
    )
    p.add_argument(
        "--mask-fuse", type=fusion_frames, default=0, metavar="N",
        help="fuse the reference mask over N other training frames, as mrc compensate's "
        "automatic mask is (default 0: the reference's own segmentation)",
    )
    p.add_argument("--csv", default=None, help="per-frame CSV (OUT.csv)")
    p.add_argument(
        "--image", default=None, help="PNG of one test frame: segmentation, MRC and static roadmaps"
    )
    p.set_defaults(func=_cmd_evaluate_real)
    return p
