"""The run flags shared by ``mrc compensate`` and ``mrc-viewer run`` (private to the CLIs).

:func:`add_run_args` adds them to a parser; the ``*_from_args`` helpers turn the parsed
flags into the library's plain values (:func:`mrc.inputs.build_config`,
:func:`mrc.run.confidence_policy`, :func:`mrc.inputs.resolve_run_inputs`). ``mrc batch``
reads its configuration through :func:`config_from_args` too.
"""

from __future__ import annotations

import argparse

from mrc.cardiac import CARDIAC_MODES
from mrc.confidence import ConfidencePolicy
from mrc.config import DEFAULT_PRESET, PRESETS, MRCConfig
from mrc.errors import InputError
from mrc.inputs import RunInputs, build_config, input_paths, resolve_run_inputs
from mrc.methods import AUTO_METHOD
from mrc.run import confidence_policy
from mrc.summary import frame_counts

__all__ = [
    "add_run_args",
    "cardiac_mode",
    "confidence_from_args",
    "confidence_text",
    "config_from_args",
    "inputs_from_args",
    "run_input_paths",
]


def _add_method_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--method", default=AUTO_METHOD,
        help="auto (default: gated when the run beats with the heart, else mrc), mrc, gated "
        "or a baseline",
    )
    p.add_argument(
        "--cardiac-phase", default=None, choices=CARDIAC_MODES,
        help="where the cardiac phase comes from: auto (the file's R waves or ECG, else the "
        "images), dicom, image or off (default: auto for --method auto/gated, else off)",
    )
    p.add_argument(
        "--preset", default=DEFAULT_PRESET, choices=sorted(PRESETS),
        help=f"parameter preset (default {DEFAULT_PRESET}; 'paper' is the method as published)",
    )
    p.add_argument("--rho-th", type=float, default=None, help="Pearson threshold (paper: 0.9)")
    p.add_argument("--gof", dest="gof", action="store_true", default=None, help="use GOF (paper)")
    p.add_argument("--no-gof", dest="gof", action="store_false", help="the paper's ablation")
    p.add_argument(
        "--no-fallback",
        dest="fallback",
        action="store_false",
        default=None,
        help="no low-confidence fallback where the paper's model gives no roadmap (strict)",
    )
    p.add_argument("--vascular-corners", type=int, default=None, help="corner budget in the mask")
    p.add_argument("--nonvascular-corners", type=int, default=None, help="corner budget outside")
    p.add_argument(
        "--confidence-threshold-mm",
        type=float,
        default=None,
        metavar="MM",
        help="a frame is low-confidence when its expected error passes MM (default 1 mm; "
        "needs a pixel spacing, else the threshold is 3 px)",
    )
    p.add_argument(
        "--no-confidence",
        dest="confidence",
        action="store_false",
        default=True,
        help="no expected error per frame (only fallback frames are low-confidence)",
    )


def add_run_args(p: argparse.ArgumentParser) -> None:
    """Arguments shared by ``mrc compensate`` and ``mrc-viewer run``."""
    p.add_argument(
        "input",
        help="sequence: DICOM file or folder, video, image folder, .npy/.npz, phantom folder",
    )
    p.add_argument("--reference", default=None, help="reference frame index, or 'auto'")
    p.add_argument("--mask", default=None, help="vessel mask PNG of the reference frame, or 'auto'")
    p.add_argument(
        "--contrast-frames", default=None, help="contrasted frames, A-B inclusive, or 'auto'"
    )
    p.add_argument("--fov", default=None, help="field-of-view mask PNG, 'auto' or 'none'")
    p.add_argument(
        "--mask-fuse", type=int, default=None, metavar="N",
        help="with an automatic mask: add the branches seen in at least 2 of N other "
        "contrasted frames, carried to the reference (the whole tree; default: off)",
    )
    p.add_argument(
        "--pixel-mm", type=float, default=None, help="pixel spacing when the file has none"
    )
    _add_method_args(p)


def config_from_args(args: argparse.Namespace) -> MRCConfig:
    """The configuration a command line asks for."""
    return build_config(
        args.preset,
        rho_th=args.rho_th,
        gof=args.gof,
        fallback=getattr(args, "fallback", None),
        vascular_corners=args.vascular_corners,
        nonvascular_corners=args.nonvascular_corners,
    )


def confidence_from_args(
    args: argparse.Namespace, pixel_spacing_mm: float | None
) -> ConfidencePolicy | None:
    """The confidence policy the flags ask for (None with ``--no-confidence``).

    Refuses ``--confidence-threshold-mm`` together with ``--no-confidence``, and for a
    sequence without pixel spacing (its expected error is in pixels).
    """
    from mrc.cli._flags import flag_names

    threshold = getattr(args, "confidence_threshold_mm", None)
    with flag_names({"confidence_threshold_mm": "--confidence-threshold-mm"}):
        if threshold is not None and not getattr(args, "confidence", True):
            raise InputError(
                "confidence_threshold_mm: cannot be used with --no-confidence; drop one of "
                "the two",
                param="confidence_threshold_mm",
            )
        policy = confidence_policy(getattr(args, "confidence", True), threshold_mm=threshold)
    if threshold is not None and pixel_spacing_mm is None:
        raise InputError(
            f"--confidence-threshold-mm: the sequence has no pixel spacing, so the expected "
            f"error is in pixels (threshold {policy.threshold_px:g} px); give --pixel-mm or "
            "leave the threshold out"
        )
    return policy


def confidence_text(run) -> str:
    """``", N low-confidence (L live, C contrasted; J by the expected error only, F
    fallback: ...)"`` over every frame (:func:`mrc.summary.frame_counts`), or ""."""
    text = frame_counts(run).low_confidence_text()
    return f", {text}" if text else ""


def run_input_paths(args: argparse.Namespace) -> list[str]:
    """The files and folders a run reads (input, mask and field-of-view files given)."""
    return input_paths(args.input, mask=args.mask, fov=args.fov)


def inputs_from_args(seq, args: argparse.Namespace) -> RunInputs:
    """:func:`mrc.inputs.resolve_run_inputs` with the values of the run flags (a single
    image is refused first, naming the input: :func:`mrc.io.check_run_frames`)."""
    from mrc.io import check_run_frames

    check_run_frames(seq)
    return resolve_run_inputs(
        seq,
        reference=args.reference,
        contrast_frames=args.contrast_frames,
        mask=args.mask,
        fov=args.fov,
        cardiac=cardiac_mode(args),
        mask_fusion=getattr(args, "mask_fuse", None),
    )


def cardiac_mode(args: argparse.Namespace) -> str:
    """The cardiac-phase mode of a run: as given, else auto for the methods that use it."""
    given = getattr(args, "cardiac_phase", None)
    if given is not None:
        return given
    methods = args.method if isinstance(args.method, list) else [args.method]
    names = {m.strip() for item in methods for m in str(item).split(",")}
    return "auto" if names & {AUTO_METHOD, "gated"} else "off"
