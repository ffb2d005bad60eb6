"""Input guards of the engine and the baselines: one place for every shape check.

Each guard raises :class:`~mrc.errors.InputError` naming the parameter, the shape (or
values) expected and the ones found. :func:`check_shape` is the primitive; the others say
what an image stack, an image, a point set, a pair of training flows and a vessel mask
are. :func:`check_fit_inputs` validates what every method's ``fit`` receives.

Convention: images are ``(H, W)`` arrays indexed ``[row, col]``, stacks ``(k, H, W)``;
points and flows are ``(N, 2)`` in ``(x, y)`` pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mrc.config import MRCConfig
from mrc.engine.window import IntensityWindow
from mrc.errors import InputError

__all__ = [
    "FitInputs",
    "check_fit_inputs",
    "check_image",
    "check_live_frame",
    "check_nonvascular_flow",
    "check_pixel_spacing",
    "check_points",
    "check_shape",
    "check_stack",
    "check_training_flows",
    "check_vessel_mask",
]

#: Smallest frame side the corner detector and the Lucas-Kanade pyramid can work with.
MIN_FRAME_SIDE = 32


def check_shape(
    value: object, name: str, expected: tuple[int | None, ...], *, layout: str, why: str = ""
) -> np.ndarray:
    """``value`` as an array of shape ``expected`` (``None``: any size), or InputError.

    Parameters
    ----------
    value : array_like
    name : str
        The parameter, for the message.
    expected : tuple of int or None
        One entry a dimension.
    layout : str
        How the message spells the expected shape, e.g. ``"(k, H, W)"``.
    why : str
        Appended to the expected shape, e.g. ``" (the reference size)"``.

    Examples
    --------
    >>> check_shape(np.zeros((3, 2)), "points", (None, 2), layout="(N, 2)").shape
    (3, 2)
    >>> check_shape(np.zeros(3), "points", (None, 2), layout="(N, 2)")
    Traceback (most recent call last):
    ...
    mrc.errors.InputError: points: expected shape (N, 2), got shape (3,)
    """
    arr = np.asarray(value)
    fits = arr.ndim == len(expected) and all(
        e is None or s == e for s, e in zip(arr.shape, expected, strict=True)
    )
    if not fits:
        raise InputError(f"{name}: expected shape {layout}{why}, got shape {arr.shape}", param=name)
    return arr


def check_stack(frames: np.ndarray, name: str = "contrast_frames") -> None:
    """Validate an image stack ``(k, H, W)`` of finite grey levels, or raise InputError."""
    if not isinstance(frames, np.ndarray):
        raise InputError(
            f"{name}: expected a numpy array (k, H, W), got {type(frames).__name__}",
            param=name,
        )
    check_shape(frames, name, (None, None, None), layout="(k, H, W)")
    if frames.dtype == bool or frames.dtype.kind not in "uif":
        raise InputError(
            f"{name}: expected integer or float grey levels, got dtype {frames.dtype}",
            param=name,
        )
    if min(frames.shape[1:]) < MIN_FRAME_SIDE:
        raise InputError(
            f"{name}: frames of {frames.shape[1:]} pixels are too small "
            f"(need >= {MIN_FRAME_SIDE}x{MIN_FRAME_SIDE})",
            param=name,
        )
    if frames.dtype.kind == "f" and not np.isfinite(frames).all():
        raise InputError(f"{name}: contains NaN or infinite values", param=name)


def check_image(
    image: np.ndarray,
    name: str,
    shape: tuple[int, ...] | None = None,
    *,
    dtype: type | None = None,
    why: str = " (the reference size)",
) -> np.ndarray:
    """``image`` as an ``(H, W)`` array (of ``shape`` and ``dtype`` when given), or InputError."""
    if dtype is not None and (not isinstance(image, np.ndarray) or image.dtype != dtype):
        found = getattr(image, "dtype", type(image).__name__)
        raise InputError(
            f"{name}: expected an (H, W) {np.dtype(dtype).name} image, got dtype {found}",
            param=name,
        )
    if shape is None:
        return check_shape(image, name, (None, None), layout="(H, W)")
    return check_shape(image, name, tuple(shape), layout=str(tuple(shape)), why=why)


def check_points(points: np.ndarray, name: str, n: int | None = None) -> np.ndarray:
    """``points`` as an ``(N, 2)`` float64 array (``N == n`` when given), or InputError."""
    layout = "(N, 2)" if n is None else f"({n}, 2)"
    return check_shape(points, name, (n, 2), layout=layout).astype(np.float64, copy=False)


def check_live_frame(
    frame: np.ndarray, shape: tuple[int, ...], window: IntensityWindow
) -> np.ndarray:
    """Validate a live frame against the reference size; windowed to uint8, contiguous."""
    frame = check_image(frame, "frame", tuple(shape))
    return np.ascontiguousarray(window.apply(frame))


def check_nonvascular_flow(
    flow: np.ndarray, tracked: np.ndarray | None, n: int
) -> tuple[np.ndarray, np.ndarray]:
    """Given live flows ``(n, 2)`` as float64 and their status ``(n,)`` (all True if None)."""
    flow = check_points(flow, "nonvascular_flow", n)
    if tracked is None:
        return flow, np.ones(n, bool)
    return flow, check_shape(tracked, "nonvascular_tracked", (n,), layout=f"({n},)").astype(bool)


def check_training_flows(
    vascular_flows: np.ndarray, nonvascular_flows: np.ndarray, where: str
) -> tuple[np.ndarray, np.ndarray]:
    """Training flows ``(k, N_v, 2)`` and ``(k, N_n, 2)`` with one ``k``, as float64.

    ``where`` names the function for the message. At least 3 frames are needed to
    estimate any relation between the two.
    """
    v = np.asarray(vascular_flows, dtype=np.float64)
    n = np.asarray(nonvascular_flows, dtype=np.float64)
    k = v.shape[0] if v.ndim == 3 else None
    try:
        check_shape(v, "vascular_flows", (None, None, 2), layout="(k, Nv, 2)")
        check_shape(n, "nonvascular_flows", (k, None, 2), layout=f"({k}, Nn, 2)")
    except InputError:
        raise InputError(
            f"{where}: expected vascular flows (k, Nv, 2) and non-vascular flows "
            f"(k, Nn, 2) with the same k, got {v.shape} and {n.shape}"
        ) from None
    if v.shape[0] < 3:
        raise InputError(
            f"{where}: need at least 3 contrasted frames (the training frames) to estimate "
            f"any relation, got {v.shape[0]}"
        )
    return v, n


def check_vessel_mask(mask: np.ndarray, shape: tuple[int, ...], name: str = "mask") -> np.ndarray:
    """Validate a vessel mask of the frame size and return it as bool, or raise InputError."""
    mask = check_image(mask, name, tuple(shape), why=" (the frame size)")
    if mask.dtype != bool:
        values = np.unique(mask)
        if not np.isin(values, (0, 1, 255)).all():
            raise InputError(
                f"{name}: expected a binary mask (bool, 0/1 or 0/255), found values {values[:6]}",
                param=name,
            )
        mask = mask > 0
    if not mask.any():
        raise InputError(
            f"{name}: the vessel mask is empty; draw or segment the vessels first",
            param=name,
        )
    return mask


@dataclass(frozen=True)
class FitInputs:
    """Validated inputs of a method's ``fit``: 8-bit frames and bool masks."""

    config: MRCConfig
    frames8: np.ndarray
    reference: int
    reference8: np.ndarray
    mask: np.ndarray
    fov_mask: np.ndarray | None
    window: IntensityWindow


def check_pixel_spacing(value, name: str = "pixel_spacing_mm") -> float | None:
    """``value`` as a float pixel spacing in mm (None stays None), or an InputError.

    Examples
    --------
    >>> check_pixel_spacing(0.3), check_pixel_spacing(None)
    (0.3, None)
    """
    if value is not None and not (
        isinstance(value, (int, float)) and np.isfinite(value) and value > 0
    ):
        raise InputError(
            f"{name}: expected None or a positive number of mm, got {value!r}",
            param=name,
        )
    return None if value is None else float(value)


def check_fit_inputs(
    contrast_frames: np.ndarray,
    reference: int,
    mask: np.ndarray,
    config: MRCConfig | None,
    fov_mask: np.ndarray | None,
    window: IntensityWindow | None,
) -> FitInputs:
    """Validate the inputs of a method's ``fit`` (MRC and every baseline)."""
    config = config or MRCConfig.default()
    if not isinstance(config, MRCConfig):
        raise InputError(
            f"config: expected an MRCConfig, got {type(config).__name__}",
            param="config",
        )
    check_stack(contrast_frames)
    k = contrast_frames.shape[0]
    if isinstance(reference, bool) or not isinstance(reference, (int, np.integer)):
        raise InputError(
            f"reference: expected an int frame index, got {reference!r}",
            param="reference",
        )
    if not 0 <= reference < k:
        raise InputError(
            f"reference: index {reference} is out of range for {k} contrasted frames "
            f"(expected 0..{k - 1})",
            param="reference",
        )
    if k < 3:
        raise InputError(
            f"contrast_frames: need at least 3 contrasted frames, got {k}",
            param="contrast_frames",
        )
    shape = contrast_frames.shape[1:]
    vessel = check_vessel_mask(mask, shape)
    fov = None if fov_mask is None else check_vessel_mask(fov_mask, shape, "fov_mask")
    window = window or IntensityWindow.from_frames(contrast_frames)
    frames8 = np.ascontiguousarray(window.apply(contrast_frames))
    return FitInputs(
        config=config,
        frames8=frames8,
        reference=int(reference),
        reference8=np.ascontiguousarray(frames8[reference]),
        mask=vessel,
        fov_mask=fov,
        window=window,
    )
