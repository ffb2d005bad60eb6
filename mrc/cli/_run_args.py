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
from mrc.inputs import (
    MASK_FUSION_FRAMES,
    RunInputs,
    build_config,
    input_paths,
    resolve_run_inputs,
)
from mrc.methods import AUTO_METHOD
from mrc.run import confidence_policy
from mrc.summary import frame_counts

__all__ = [
    "CONFIDENCE_FLAGS",
    "add_run_args",
    "alarm_text",
    "cardiac_mode",
    "confidence_from_args",
    "confidence_text",
    "config_from_args",
    "inputs_from_args",
    "run_input_paths",
]


#: The parameters of :func:`mrc.run.confidence_policy` and the flags that give them.
CONFIDENCE_FLAGS = {"confidence_threshold_mm": "--confidence-threshold-mm",
                    "probability": "--confidence-probability",
                    "hold_frames": "--confidence-hold"}


def fusion_frames(text: str) -> int:
    """``--mask-fuse``: a count of frames, 0 or more."""
    try:
        n = int(text)
    except ValueError:
        n = -1
    if n < 0:
        raise argparse.ArgumentTypeError(
            f"expected a number of frames, 0 or more (0: the reference's segmentation "
            f"alone), got {text!r}")
    return n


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
        "--confidence-probability",
        type=float,
        default=None,
        metavar="P",
        help="p of the alarm: a frame is low-confidence when its error is above the "
        "threshold with probability P or more, 0 < P < 1 (default 0.2)",
    )
    p.add_argument(
        "--confidence-hold",
        type=int,
        default=None,
        metavar="N",
        help="a flag holds the next N frames unless the expected error falls to half the "
        "threshold (default 8, a heartbeat at 7.5 frames/s; 0: no hold)",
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
        "--mask-fuse", type=fusion_frames, default=MASK_FUSION_FRAMES, metavar="N",
        help="with an automatic mask: add the branches seen in at least 2 of N other "
        f"contrasted frames, carried to the reference (the whole tree; default "
        f"{MASK_FUSION_FRAMES}; 0: the reference's segmentation alone)",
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

    ``--confidence-threshold-mm`` (X), ``--confidence-probability`` (p) and
    ``--confidence-hold`` (the sticky alarm) go to :func:`mrc.run.confidence_policy`,
    which checks them; a bad value is refused naming its flag. Refuses each of them
    together with ``--no-confidence``, and the threshold for a sequence without pixel
    spacing (its expected error is in pixels).
    """
    from mrc.cli._flags import flag_names

    threshold = getattr(args, "confidence_threshold_mm", None)
    values = {"confidence_threshold_mm": threshold,
              "probability": getattr(args, "confidence_probability", None),
              "hold_frames": getattr(args, "confidence_hold", None)}
    with flag_names(CONFIDENCE_FLAGS):
        if not getattr(args, "confidence", True):
            given = [name for name, value in values.items() if value is not None]
            if given:
                raise InputError(
                    f"{given[0]}: cannot be used with --no-confidence; drop one of the two",
                    param=given[0],
                )
        policy = confidence_policy(
            getattr(args, "confidence", True), threshold_mm=threshold,
            probability=values["probability"], hold_frames=values["hold_frames"],
        )
    if threshold is not None and pixel_spacing_mm is None:
        raise InputError(
            f"--confidence-threshold-mm: the sequence has no pixel spacing, so the expected "
            f"error is in pixels (threshold {policy.threshold_px:g} px); give --pixel-mm or "
            "leave the threshold out"
        )
    return policy


def alarm_text(policy: ConfidencePolicy | None, pixel_spacing_mm: float | None) -> str:
    """The alarm's rule in words, as the CLIs print it before a run's summary.

    Examples
    --------
    >>> print(alarm_text(ConfidencePolicy(), 0.3))  # doctest: +NORMALIZE_WHITESPACE
    a roadmap is flagged when its error is above 1 mm with probability 20% or more (also
    a fallback tier without an expected error of its own, or a signal beyond the
    calibrated range); a flag holds 8 frames unless the expected error falls to 0.5 mm
    >>> alarm_text(ConfidencePolicy(flag_fallback=True), 0.3)[79:117]
    '(also every fallback tier, or a signal'
    >>> alarm_text(ConfidencePolicy(probability=0.1, hold_frames=0), None)[:70]
    'a roadmap is flagged when its error is above 3 px with probability 10%'
    >>> alarm_text(ConfidencePolicy(probability=0.125), 0.3)[50:76]
    'with probability 12.5% or '
    >>> alarm_text(None, 0.3)
    'off: no expected error, only fallback frames are flagged'
    """
    if policy is None:
        return "off: no expected error, only fallback frames are flagged"
    x, unit = ((policy.threshold_px, "px") if pixel_spacing_mm is None
               else (policy.threshold_mm, "mm"))
    beyond = ", or a signal beyond the calibrated range" if policy.flag_beyond_range else ""
    tier = ("every fallback tier" if policy.flag_fallback
            else "a fallback tier without an expected error of its own")
    text = (f"a roadmap is flagged when its error is above {x:g} {unit} with probability "
            f"{100 * policy.probability:g}% or more (also {tier}{beyond}); ")
    if not policy.hold_frames:
        return text + "no hold"
    text += f"a flag holds {policy.hold_frames} frames"
    if policy.release_fraction > 0:
        text += f" unless the expected error falls to {policy.release_fraction * x:g} {unit}"
    return text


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
        mask_fusion=getattr(args, "mask_fuse", MASK_FUSION_FRAMES),
    )


def cardiac_mode(args: argparse.Namespace) -> str:
    """The cardiac-phase mode of a run: as given, else auto for the methods that use it."""
    given = getattr(args, "cardiac_phase", None)
    if given is not None:
        return given
    methods = args.method if isinstance(args.method, list) else [args.method]
    names = {m.strip() for item in methods for m in str(item).split(",")}
    return "auto" if names & {AUTO_METHOD, "gated"} else "off"
