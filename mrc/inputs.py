"""What a run is given: the policy for automatic choices and the configuration.

One place for what the command line, ``mrc-viewer run`` and the browser app share: the
reference frame, the contrasted frames, the vessel mask and the field of view (given,
from a phantom folder, or chosen automatically, each choice noted), the configuration
from plain values, the phantom truth beside an input, and saving a mask. No argparse here:
errors name the parameters (``reference``, ``contrast_frames``, ``mask``, ``fov``).
"""

from __future__ import annotations

from collections.abc import Sequence as SequenceABC
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from mrc.config import DEFAULT_PRESET, MRCConfig
from mrc.errors import InputError
from mrc.frames import format_frame_ranges, parse_frame_range
from mrc.io.paths import atomic_write

if TYPE_CHECKING:
    from mrc.io import Sequence

__all__ = [
    "MASK_FUSION_FRAMES",
    "RunInputs",
    "build_config",
    "input_paths",
    "resolve_contrast_frames",
    "resolve_field_of_view",
    "resolve_reference",
    "resolve_run_inputs",
    "save_mask",
    "segment_frame",
    "truth_beside",
]


def build_config(
    preset: str = DEFAULT_PRESET,
    *,
    rho_th: float | None = None,
    gof: bool | None = None,
    fallback: bool | None = None,
    vascular_corners: int | None = None,
    nonvascular_corners: int | None = None,
) -> MRCConfig:
    """A preset with the given values changed (``None`` keeps the preset's).

    Examples
    --------
    >>> build_config("paper", rho_th=0.8).rho_th
    0.8
    """
    cfg = MRCConfig.preset(preset)
    changes: dict[str, Any] = {}
    if rho_th is not None:
        changes["rho_th"] = float(rho_th)
    if gof is not None:
        changes["gof"] = bool(gof)
    if fallback is not None:
        changes["fallback"] = bool(fallback)
    if vascular_corners is not None:
        changes["max_vascular_corners"] = int(vascular_corners)
    if nonvascular_corners is not None:
        changes["max_nonvascular_corners"] = int(nonvascular_corners)
    return cfg.replace(**changes) if changes else cfg


def input_paths(
    path: str | Path,
    *,
    mask: str | Path | np.ndarray | None = None,
    fov: str | Path | np.ndarray | None = None,
) -> list[str]:
    """The files and folders a run reads: the sequence and any mask or FOV file given.

    What :func:`mrc.io.check_output_file` must keep every output away from (``"auto"``,
    ``"none"``, arrays and None read nothing).

    Examples
    --------
    >>> input_paths("cine.dcm", mask="auto", fov="fov.png")
    ['cine.dcm', 'fov.png']
    """
    out = [str(path)]
    for value in (mask, fov):
        if isinstance(value, str | Path) and str(value) not in ("auto", "none"):
            out.append(str(value))
    return out


def truth_beside(path: str | Path):
    """The phantom truth of a phantom folder (``truth.npz`` inside), else None."""
    from mrc.phantom import is_phantom_folder, load_truth

    p = Path(path)
    if is_phantom_folder(p) and (p / "truth.npz").is_file():
        return load_truth(p)
    return None


@dataclass(frozen=True)
class RunInputs:
    """What a run needs besides the frames, and how each was chosen.

    ``phase`` is the detected contrast phase (:class:`mrc.auto.ContrastPhase`) when it was
    detected (automatic contrasted frames, or ``score_contrast``), else None;
    ``contrast_score`` and ``contrast_threshold`` are its score and threshold.
    ``response`` is the vessel response (:class:`mrc.auto.VesselResponse`) of the reference
    an automatic mask was segmented from, and ``mask_min_size`` the smallest component it
    kept (None when the mask was given or the sequence's own); ``mask_fused`` the
    :class:`mrc.auto.FusedMask` an automatic mask was fused into (None when it was not).
    """

    reference: int
    contrast_frames: tuple[int, ...]
    mask: np.ndarray
    fov_mask: np.ndarray | None
    notes: tuple[str, ...]
    mask_is_auto: bool
    contrast_score: np.ndarray | None = None
    contrast_threshold: float | None = None
    cardiac: Any = None
    phase: Any = None
    response: Any = None
    mask_min_size: int | None = None
    mask_fused: Any = None

    @property
    def cardiac_phase(self) -> np.ndarray | None:
        """The phase of every frame (T,) when the run has a heartbeat, else None."""
        heart = self.cardiac
        return heart.phase if heart is not None and heart.has_heartbeat else None


#: How many other contrasted frames an automatic mask is fused over by default
#: (:func:`mrc.auto.fuse_filled_phase`): the branches that fill before or after the
#: reference join its tree. docs/CARDIAC.md, "The whole tree in the mask".
MASK_FUSION_FRAMES = 8


def resolve_run_inputs(
    seq: Sequence,
    *,
    reference: int | str | None = None,
    contrast_frames: str | SequenceABC[int] | None = None,
    mask: str | Path | np.ndarray | None = None,
    fov: str | Path | np.ndarray | None = None,
    cardiac: str = "off",
    mask_fusion: int | None = MASK_FUSION_FRAMES,
    score_contrast: bool = False,
) -> RunInputs:
    """Reference, contrasted frames, mask and field of view: given, from the sequence, or auto.

    A given value wins; ``None`` takes the sequence's own (a phantom folder has all of them)
    and chooses automatically what it lacks; ``"auto"`` always chooses automatically
    (:mod:`mrc.auto`, :mod:`mrc.fov`). Every automatic choice is listed in ``notes``.

    Parameters
    ----------
    seq : mrc.io.Sequence
    reference : int, str or None
        A frame index (an int or its text) or ``"auto"``.
    contrast_frames : str, sequence of int, or None
        ``"A-B"``, ``"A,B,C"``, indices, or ``"auto"``.
    mask : str, Path, ndarray (H, W) bool, or None
        A mask PNG, an array, or ``"auto"``.
    fov : str, Path, ndarray (H, W) bool, or None
        A mask PNG, an array, ``"auto"`` or ``"none"`` (no field of view).
    cardiac : {"off", "auto", "dicom", "image"}
        The cardiac phase of every frame (:func:`mrc.cardiac.cardiac_phase` ``mode``),
        noted, with a warning when the contrasted frames do not cover a heart cycle;
        ``"off"`` (default) leaves ``RunInputs.cardiac`` None.
    mask_fusion : int or None
        For an automatic mask only: also segment this many other contrasted frames and add
        the branches seen in at least two of them, carried to the reference
        (:func:`mrc.auto.fuse_filled_phase`; default :data:`MASK_FUSION_FRAMES`); 0 or
        None segments the reference alone, and so does a run without a frame free of
        contrast (its mask is the vesselness alone: every dark tube), with a note.
    score_contrast : bool
        Also detect the contrast phase when the contrasted frames are given or the
        sequence's own (noted beside them; ``RunInputs.phase``): the app shows the score.
        The automatic reference then uses that score.

    Returns
    -------
    RunInputs
    """
    notes: list[str] = []
    fov_mask, note = resolve_field_of_view(seq.frames, fov, own=seq.fov_mask)
    notes += [note] if note else []
    contrast, phase, note = resolve_contrast_frames(
        seq.frames, contrast_frames, own=seq.contrast_frames, fov_mask=fov_mask,
        score_contrast=score_contrast,
    )
    notes += [note] if note else []
    energy = None if phase is None else phase.energy
    reference, note = resolve_reference(
        seq.frames, reference, contrast, own=seq.reference, energy=energy, fov_mask=fov_mask
    )
    notes += [note] if note else []

    mask_is_auto = _is_auto(mask) and (
        (isinstance(mask, str) and mask == "auto") or seq.mask is None
    )
    response = min_size = fused = None
    if mask_is_auto:
        from mrc import auto

        mask, response, min_size = segment_frame(seq.frames, reference, contrast,
                                                 fov_mask=fov_mask)
        matched = (
            f" minus frame {response.matched_frame}" if response.matched_frame is not None else ""
        )
        notes.append(
            f"vessel mask segmented automatically from the {response.kind} image{matched} "
            f"({int(mask.sum())} pixels, {mask.mean():.1%} of the image)"
        )
        if mask_fusion:
            fused = auto.fuse_filled_phase(
                seq.frames, reference, contrast, mask, fov_mask=fov_mask, n_frames=mask_fusion
            )
            mask = fused.mask
            notes.append(fused.note)
            fused = fused if fused.frames else None  # not fused: no frame could vote
        warning = auto.mask_area_note(mask, fov_mask)
        if warning:
            notes.append(f"warning: {warning}")
    elif mask is None:
        mask = seq.mask
    else:
        mask = _load_mask(mask, seq.frames.shape[1:], "mask")

    heart = None
    if cardiac != "off":
        from mrc.cardiac import cardiac_phase, cycle_note

        heart = cardiac_phase(seq, mode=cardiac, fov_mask=fov_mask)
        notes.append(heart.note)
        covered = cycle_note(heart, contrast)
        if covered:
            notes.append(f"warning: {covered}")

    return RunInputs(
        reference=reference,
        contrast_frames=tuple(contrast),
        mask=mask,
        fov_mask=fov_mask,
        notes=tuple(notes),
        mask_is_auto=mask_is_auto,
        contrast_score=energy,
        contrast_threshold=None if phase is None else phase.threshold,
        cardiac=heart,
        phase=phase,
        response=response,
        mask_min_size=min_size,
        mask_fused=fused,
    )


def resolve_field_of_view(
    frames: np.ndarray,
    fov: str | Path | np.ndarray | None = None,
    *,
    own: np.ndarray | None = None,
) -> tuple[np.ndarray | None, str]:
    """The field of view of a run: given, the sequence's own, or detected; and its note.

    One step of :func:`resolve_run_inputs`, also taken by ``mrc evaluate-real``.

    Parameters
    ----------
    frames : ndarray, shape (T, H, W)
    fov : str, Path, ndarray (H, W) bool, or None
        A mask PNG, an array, ``"auto"`` (detect) or ``"none"`` (no field of view); None
        takes `own`, else detects.
    own : ndarray, shape (H, W), bool, optional
        The sequence's own field of view (a phantom folder's).

    Returns
    -------
    fov_mask : ndarray, shape (H, W), bool, or None
        None: no field of view (``"none"``, or a detection that found the whole image).
    note : str
        ``"field of view detected (74% of the image)"`` when detected, else ``""``.
    """
    if isinstance(fov, str) and fov == "none":
        return None, ""
    if fov is None and own is not None:
        return own, ""
    if _is_auto(fov):
        from mrc.fov import detect_field_of_view

        detected = detect_field_of_view(frames)
        if detected.all():
            return None, ""
        return detected, f"field of view detected ({detected.mean():.0%} of the image)"
    return _load_mask(fov, frames.shape[1:], "fov"), ""


def resolve_contrast_frames(
    frames: np.ndarray,
    contrast_frames: str | SequenceABC[int] | None = None,
    *,
    own: SequenceABC[int] | None = None,
    fov_mask: np.ndarray | None = None,
    score_contrast: bool = False,
) -> tuple[tuple[int, ...], Any, str]:
    """The contrasted frames of a run: given, the sequence's own, or detected; and the note.

    One step of :func:`resolve_run_inputs`, also taken by ``mrc evaluate-real`` (for its
    contrast phase, which it then splits into training and test frames).

    Parameters
    ----------
    frames : ndarray, shape (T, H, W)
    contrast_frames : str, sequence of int, or None
        ``"A-B"``, ``"A,B,C"``, indices, or ``"auto"``; None takes `own`, else detects.
    own : sequence of int, optional
        The sequence's own contrasted frames (a phantom folder's).
    fov_mask : ndarray, shape (H, W), bool, optional
        Where the contrast is scored (:func:`mrc.auto.detect_contrast_phase`).
    score_contrast : bool
        Detect the contrast phase even when the frames are given or `own` (noted beside
        them).

    Returns
    -------
    contrast_frames : tuple of int
        Those given, sorted; the sequence's own as they are; the detected ones.
    phase : mrc.auto.ContrastPhase or None
        The detected phase (None when nothing was detected).
    note : str
        What was detected (``""`` when nothing was).
    """
    from mrc import auto

    phase = None
    contrast_auto = _is_auto(contrast_frames) and (contrast_frames == "auto" or own is None)
    if contrast_auto or score_contrast:
        phase = auto.detect_contrast_phase(frames, fov_mask=fov_mask)
    if contrast_auto:
        contrast = phase.frames
        return contrast, phase, (
            f"contrast frames {contrast[0]}-{contrast[-1]} detected automatically ({phase.note})"
        )
    if contrast_frames is None:
        contrast = tuple(int(i) for i in own)
        origin = "from the phantom folder"
    elif isinstance(contrast_frames, str):
        contrast = parse_frame_range(contrast_frames, frames.shape[0], name="contrast_frames")
        origin = "as given"
    else:
        contrast, origin = tuple(sorted({int(i) for i in contrast_frames})), "given"
    if phase is None:
        return contrast, None, ""
    return contrast, phase, (
        f"contrast frames {format_frame_ranges(contrast)} {origin} (detected "
        f"automatically: {phase.frames[0]}-{phase.frames[-1]}, {phase.note})"
    )


def resolve_reference(
    frames: np.ndarray,
    reference: int | str | None,
    contrast_frames: SequenceABC[int],
    *,
    own: int | None = None,
    energy: np.ndarray | None = None,
    fov_mask: np.ndarray | None = None,
) -> tuple[int, str]:
    """The reference frame of a run: given, the sequence's own, or picked; and the note.

    One step of :func:`resolve_run_inputs`, also taken by ``mrc evaluate-real`` (which
    picks among its training frames).

    Parameters
    ----------
    frames : ndarray, shape (T, H, W)
    reference : int, str or None
        A frame index (an int or its text) or ``"auto"``; None takes `own`, else picks.
    contrast_frames : sequence of int
        The frames the automatic reference is picked among
        (:func:`mrc.auto.pick_reference`).
    own : int, optional
        The sequence's own reference (a phantom folder's).
    energy : ndarray, shape (T,), optional
        The contrast score of every frame (``ContrastPhase.energy``), when detected.
    fov_mask : ndarray, shape (H, W), bool, optional
        The field of view the pick looks inside.

    Returns
    -------
    reference : int
    note : str
        ``"reference frame 39 picked automatically"`` when picked, else ``""``.

    Raises
    ------
    InputError
        `reference` is neither a frame index nor ``"auto"`` (``param="reference"``).
    """
    if _is_auto(reference) and (reference == "auto" or own is None):
        from mrc import auto

        picked = auto.pick_reference(frames, contrast_frames, energy=energy, fov_mask=fov_mask)
        return picked, f"reference frame {picked} picked automatically"
    if reference is None:
        return int(own), ""
    try:
        return int(reference), ""
    except ValueError:
        raise InputError(
            f"reference: expected a frame index or 'auto', got {reference!r}",
            param="reference",
        ) from None


def segment_frame(
    frames: np.ndarray,
    frame: int,
    contrast_frames: SequenceABC[int],
    *,
    fov_mask: np.ndarray | None = None,
) -> tuple[np.ndarray, Any, int]:
    """The automatic vessel mask of one frame: the vessel response, segmented.

    :func:`mrc.auto.vessel_response` of `frame` (gated by its subtraction from a frame
    outside `contrast_frames`), then :func:`mrc.auto.segment_vessels` keeping components
    of at least :func:`mrc.auto.default_min_size` pixels. The automatic mask of
    :func:`resolve_run_inputs` (of the reference), and the truth of ``mrc evaluate-real``
    (of each test frame).

    Parameters
    ----------
    frames : ndarray, shape (T, H, W)
    frame : int
    contrast_frames : sequence of int
        The contrasted frames (the others can be subtracted).
    fov_mask : ndarray, shape (H, W), bool, optional

    Returns
    -------
    mask : ndarray, shape (H, W), bool
    response : mrc.auto.VesselResponse
    min_size : int
        The smallest component kept, pixels.

    Raises
    ------
    InputError
        Nothing segmented (:func:`mrc.auto.segment_vessels`).
    """
    from mrc import auto

    response = auto.vessel_response(frames, frame, contrast_frames, fov_mask=fov_mask)
    min_size = auto.default_min_size(frames.shape)
    return auto.segment_vessels(response, min_size=min_size), response, min_size


def _is_auto(value: object) -> bool:
    return value is None or (isinstance(value, str) and value == "auto")


def _load_mask(value: str | Path | np.ndarray, shape: tuple[int, ...], name: str) -> np.ndarray:
    from mrc.io import load_mask

    if isinstance(value, np.ndarray):
        from mrc.engine.checks import check_vessel_mask

        if name == "mask":
            return check_vessel_mask(value, tuple(shape), name=name)
        if value.shape != tuple(shape) or value.dtype != bool:
            raise InputError(
                f"{name}: expected a bool array of shape {tuple(shape)}, got "
                f"{value.dtype} {value.shape}",
                param=name,
            )
        return value
    return load_mask(value, shape)


def save_mask(path: str | Path, mask: np.ndarray) -> Path:
    """Write a vessel mask as an 8-bit PNG (0/255), atomically.

    Raises :class:`mrc.io.OutputError` (one line) when the file cannot be written.
    """
    import cv2

    def write(tmp: Path) -> None:
        ok, buf = cv2.imencode(".png", mask.astype(np.uint8) * 255)
        if not ok:
            raise InputError(f"{path}: could not encode the mask as PNG")
        tmp.write_bytes(buf.tobytes())

    return atomic_write(path, write, name="mask file")


