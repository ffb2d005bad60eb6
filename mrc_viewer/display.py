"""Window/level and roadmap overlays for display: shared by the app and the exports.

Everything here is a pure function of numpy arrays: the inputs are never modified, and the
display window never changes what the engine tracks (the engine maps its frames to 8 bits
with its own :class:`mrc.engine.window.IntensityWindow`; nothing here feeds back into it).

Window/level follows DICOM's linear VOI function (PS3.3 C.11.2.1.2), as
:func:`mrc.io.sequence.to_display_uint8` does (this module calls it): ``center`` and ``width``
are in the grey levels of the frames at full bit depth (uint8, uint16 or float), one
window for the whole sequence.

Named presets (:data:`PRESETS`, :func:`preset_window`):

``default``
    The window the review recordings show (:meth:`mrc.io.Sequence.display_frames`): the
    file's own VOI window when it has one, else ``auto``.
``auto``
    The 0.5 and 99.5 percentiles of the whole sequence (robust to a few hot or dead pixels).
``full``
    Nothing clipped: the dtype range for uint8 (0-255), the finite data range otherwise;
    the same span as the engine's tracking window (``IntensityWindow.from_frames``).
``contrast``
    The 5 and 95 percentiles of the pixels inside the field of view (the collimator's
    outside and burnt-in text left out; :func:`mrc.fov.detect_field_of_view` unless the
    sequence brings its own): a steeper ramp for faint vessels, guidewires and catheters
    (the darkest and brightest 5 % of the exposed pixels saturate).
``vessels``
    The 0.5 and 60 percentiles of the same pixels: the grey levels go to the dark, dense
    end where contrasted vessels and devices lie; the brightest 40 % (lung) saturate to
    white.
``file``
    The file's VOI window (DICOM WindowCenter/WindowWidth); an error when it has none.

Overlays (:func:`render_overlay`) draw one frame's roadmap on the windowed image in the
recordings' colours (:data:`mrc_viewer.record.entities.CLASSES`): class 1 (orange-red) for a
confident roadmap, class 4 (violet) with a violet "low confidence" badge for a
low-confidence one, and for a lost frame **no roadmap** and a red "NO ROADMAP (tracking
lost)" badge.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from mrc.errors import InputError
from mrc.io.sequence import DISPLAY_PERCENTILES, sample_percentiles, to_display_uint8
from mrc.summary import LOST_TEXT
from mrc_viewer.palette import CLASSES, ClassId

__all__ = [
    "LOST_COLOR",
    "LOW_CONFIDENCE_COLOR",
    "PRESETS",
    "ROADMAP_COLOR",
    "STYLES",
    "parse_window",
    "preset_window",
    "render_overlay",
    "tile_horizontal",
    "window_level",
]

_COLOURS = {cid: rgba[:3] for cid, _, rgba in CLASSES}
#: RGB of a confident roadmap (class 1 of the recordings).
ROADMAP_COLOR: tuple[int, int, int] = _COLOURS[ClassId.ROADMAP]
#: RGB of a low-confidence roadmap and its badge (class 4 of the recordings, violet).
LOW_CONFIDENCE_COLOR: tuple[int, int, int] = _COLOURS[ClassId.LOW_CONFIDENCE_ROADMAP]
#: RGB of the "tracking lost" badge (the recordings' red ``lost`` box).
LOST_COLOR: tuple[int, int, int] = (255, 40, 40)

#: Preset name -> what it means (see the module docstring).
PRESETS: dict[str, str] = {
    "default": "the file's VOI window when it has one, else auto (as the recordings)",
    "auto": "0.5-99.5 percentiles of the sequence",
    "full": "nothing clipped: dtype range for uint8, data range otherwise",
    "contrast": "5-95 percentiles of the exposed pixels: steeper, for faint vessels, devices",
    "vessels": "0.5-60 percentiles of the exposed pixels: levels spent on the dark end",
    "file": "the file's own VOI window (DICOM WindowCenter/WindowWidth)",
}
_PERCENTILES = {"auto": DISPLAY_PERCENTILES, "contrast": (5.0, 95.0), "vessels": (0.5, 60.0)}

#: Overlay styles of :func:`render_overlay`.
STYLES = ("outline", "fill")


def _check_frames(frames: object, name: str = "frames") -> np.ndarray:
    arr = np.asarray(frames)
    if arr.ndim not in (2, 3) or arr.size == 0:
        raise InputError(
            f"{name}: expected a frame (H, W) or a sequence (T, H, W), got shape {arr.shape}"
        )
    if arr.dtype.kind not in "uif":
        raise InputError(
            f"{name}: expected grey levels (uint8, uint16, int or float), got dtype {arr.dtype}"
        )
    return arr


def window_level(
    frames: np.ndarray, center: float, width: float, *, invert: bool = False
) -> np.ndarray:
    """Map frames at full bit depth to uint8 with one window (DICOM linear VOI).

    Parameters
    ----------
    frames : ndarray, shape (H, W) or (T, H, W)
        uint8, uint16, any integer or float grey levels; never modified. NaN maps to black.
    center, width : float
        DICOM WindowCenter/WindowWidth in the frames' grey levels: ``center - 0.5 -
        (width - 1) / 2`` maps to 0 and ``center - 0.5 + (width - 1) / 2`` to 255;
        ``width >= 1``.
    invert : bool
        Negative display (``255 - value``): vessels bright on a dark background.

    Returns
    -------
    ndarray, same shape as `frames`, uint8
        A new array (also for uint8 input).

    Raises
    ------
    mrc.errors.InputError
        A shape other than (H, W) or (T, H, W), a non-numeric dtype, or a window that is
        not finite or narrower than one grey level.

    Examples
    --------
    >>> import numpy as np
    >>> window_level(np.array([[0, 50, 100]], np.uint16), 50.5, 101.0).tolist()
    [[0, 128, 255]]
    >>> window_level(np.array([[0, 50, 100]], np.uint16), 50.5, 101.0, invert=True).tolist()
    [[255, 127, 0]]
    """
    arr = _check_frames(frames)
    center, width = float(center), float(width)
    if not (math.isfinite(center) and math.isfinite(width)):
        raise InputError(f"window: expected a finite center and width, got ({center}, {width})")
    if width < 1.0:
        raise InputError(
            f"window: width must be at least 1 grey level (DICOM window width), got {width:g}; "
            "for float frames with values under 1 use a preset (auto, full, ...)"
        )
    stack = arr if arr.ndim == 3 else arr[None]
    out = to_display_uint8(stack, (center, width))
    if invert:
        np.subtract(255, out, out=out)
    return out if arr.ndim == 3 else out[0]


def _window_of_range(lo: float, hi: float) -> tuple[float, float]:
    """(center, width) mapping ``lo`` to 0 and ``hi`` to 255 exactly."""
    if not hi > lo:
        hi = lo + 1.0
    return (lo + hi) / 2.0 + 0.5, hi - lo + 1.0


def _percentiles(
    frames: np.ndarray, pct: tuple[float, float], fov_mask: np.ndarray | None = None
) -> tuple[float, float]:
    """The same subsample as to_display_uint8's robust window, so "auto" is its window."""
    return sample_percentiles(frames, pct, fov_mask)


def preset_window(
    frames: np.ndarray,
    preset: str,
    *,
    file_window: tuple[float, float] | None = None,
    fov_mask: np.ndarray | None = None,
) -> tuple[float, float]:
    """The ``(center, width)`` of a named preset for a whole sequence.

    Parameters
    ----------
    frames : ndarray, shape (T, H, W) or (H, W)
        The sequence at full bit depth (the window is computed over all of it, so every
        frame gets the same one); never modified.
    preset : str
        One of :data:`PRESETS`: ``default``, ``auto``, ``full``, ``contrast``, ``vessels``,
        ``file``.
    file_window : tuple of (float, float) or None
        The file's VOI window (:attr:`mrc.io.Sequence.window`), used by ``default`` and
        ``file``.
    fov_mask : ndarray, shape (H, W), bool, or None
        The exposed field of view (:attr:`mrc.io.Sequence.fov_mask`), used by ``contrast``
        and ``vessels``; None: detected (:func:`mrc.fov.detect_field_of_view`).

    Returns
    -------
    center, width : float
        For :func:`window_level`.

    Examples
    --------
    >>> import numpy as np
    >>> ramp = np.arange(256, dtype=np.uint8).reshape(1, 16, 16)
    >>> preset_window(ramp, "full")
    (128.0, 256.0)
    """
    arr = _check_frames(frames)
    if preset not in PRESETS:
        raise InputError(
            f"window: unknown preset {preset!r}; expected one of {', '.join(PRESETS)} "
            "or CENTER,WIDTH"
        )
    if preset in ("default", "file") and file_window is not None:
        return float(file_window[0]), float(file_window[1])
    if preset == "file":
        raise InputError(
            "window: the sequence has no window of its own (no DICOM WindowCenter/"
            "WindowWidth); use auto, full, contrast, vessels or CENTER,WIDTH"
        )
    if preset == "full":
        if arr.dtype == np.uint8:
            return _window_of_range(0.0, 255.0)
        finite = arr[np.isfinite(arr)] if arr.dtype.kind == "f" else arr
        if finite.size == 0:
            return _window_of_range(0.0, 1.0)
        return _window_of_range(float(finite.min()), float(finite.max()))
    pct = _PERCENTILES["auto" if preset == "default" else preset]
    fov = None
    if preset in ("contrast", "vessels"):
        if fov_mask is None:
            from mrc.fov import detect_field_of_view

            fov = detect_field_of_view(arr)
        else:
            fov = np.asarray(fov_mask, bool)
            if fov.shape != arr.shape[-2:]:
                raise InputError(
                    f"fov_mask: expected shape {arr.shape[-2:]} (the frames' (H, W)), got "
                    f"{fov.shape}"
                )
    return _window_of_range(*_percentiles(arr, pct, fov))


def parse_window(text: str) -> str | tuple[float, float]:
    """A preset name, or ``"CENTER,WIDTH"`` as two floats (the ``--window`` flag).

    Examples
    --------
    >>> parse_window("auto"), parse_window("2048,4096")
    ('auto', (2048.0, 4096.0))
    """
    text = text.strip()
    if text in PRESETS:
        return text
    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        center, width = float(parts[0]), float(parts[1])
    except ValueError:
        raise InputError(
            f"window: expected a preset ({', '.join(PRESETS)}) or CENTER,WIDTH, got {text!r}"
        ) from None
    if not (math.isfinite(center) and math.isfinite(width)) or width < 1.0:
        raise InputError(
            f"window: expected a finite CENTER and a WIDTH of at least 1, got {text!r}"
        )
    return center, width


def _outline(mask: np.ndarray, thickness: int) -> np.ndarray:
    m = mask.astype(np.uint8)
    kernel = np.ones((3, 3), np.uint8)
    inner = cv2.erode(m, kernel, iterations=thickness, borderType=cv2.BORDER_CONSTANT,
                      borderValue=0)
    return mask & ~inner.astype(bool)


def _text_scale(width: int) -> tuple[float, int]:
    scale = max(0.35, min(1.2, width / 900.0))
    return scale, max(1, round(scale * 1.6))


def _wrap(text: str, width_px: int, scale: float, thick: int) -> list[str]:
    """Greedy word wrap of `text` to lines at most `width_px` wide (a long word stays)."""
    lines: list[str] = []
    for word in text.split(" "):
        trial = f"{lines[-1]} {word}" if lines else word
        fits = cv2.getTextSize(trial, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)[0][0] <= width_px
        if lines and fits:
            lines[-1] = trial
        else:
            lines.append(word)
    return lines


def _put_label(img: np.ndarray, text: str, org: tuple[int, int], color: tuple[int, int, int],
               *, bottom: bool = False, wrap: bool = False) -> None:
    """ASCII text on a dark box from ``org`` (its top-left, or bottom-left with `bottom`).

    With `wrap`, text wider than the image is wrapped onto more lines (else it is cut at
    the image's edge).
    """
    text = text.encode("ascii", "replace").decode("ascii")
    h, w = img.shape[:2]
    scale, thick = _text_scale(w)
    x, y = org
    lines = _wrap(text, max(1, w - x - 12), scale, thick) if wrap else [text]
    (_, th), base = cv2.getTextSize("Ag", cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
    step = th + base + 4
    tw = max(cv2.getTextSize(t, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)[0][0] for t in lines)
    if bottom:
        y = y - step * len(lines)
    x2, y2 = min(w - 1, x + tw + 6), min(h - 1, y + step * len(lines))
    cv2.rectangle(img, (x, y), (x2, y2), (0, 0, 0), cv2.FILLED)
    for k, line in enumerate(lines):
        cv2.putText(img, line, (x + 3, y + k * step + th + 2), cv2.FONT_HERSHEY_SIMPLEX, scale,
                    color, thick, cv2.LINE_AA)


def _badge(img: np.ndarray, text: str, color: tuple[int, int, int], inset: int) -> None:
    h, w = img.shape[:2]
    _, thick = _text_scale(w)
    cv2.rectangle(img, (inset, inset), (w - 1 - inset, h - 1 - inset), color, thick + 1)
    _put_label(img, text, (inset + thick + 2, h - 1 - inset - thick - 2), color, bottom=True,
               wrap=True)


def render_overlay(
    frame_u8: np.ndarray,
    roadmap_mask: np.ndarray,
    *,
    style: str = "outline",
    opacity: float = 0.5,
    low_confidence: bool = False,
    lost: bool = False,
    color: tuple[int, int, int] = ROADMAP_COLOR,
    frame_index: int | None = None,
    method: str = "",
    reason: str = "",
    thickness: int = 2,
) -> np.ndarray:
    """Draw one frame's roadmap on its windowed image, as the recordings do.

    Parameters
    ----------
    frame_u8 : ndarray, shape (H, W), uint8
        The windowed frame (:func:`window_level`); never modified.
    roadmap_mask : ndarray, shape (H, W), bool
        The predicted roadmap (``RunResult.masks[t]``); ignored on a lost frame.
    style : {"outline", "fill"}
        ``outline``: the roadmap's border, `thickness` pixels wide; ``fill``: every pixel.
    opacity : float
        In [0, 1]: how much of the roadmap colour is blended over the image.
    low_confidence : bool
        Draw the roadmap in the violet of class 4 (:data:`LOW_CONFIDENCE_COLOR`), whatever
        `color` says, framed by a violet badge "low confidence[: reason]".
    lost : bool
        Tracking lost: **no roadmap** is drawn, only a red frame and a "NO ROADMAP
        (tracking lost)[: reason]" badge (:data:`mrc.summary.LOST_TEXT`, in
        :data:`LOST_COLOR`, as the burned-in DICOM SC has it); a lost frame is never shown
        as a roadmap.
    color : tuple of 3 int
        RGB of a confident roadmap; default class 1 of the recordings.
    frame_index : int or None
        With `method`, the label in the top-left corner (``frame 12 | mrc``); None and
        ``""``: no label.
    method : str
    reason : str
        Why the frame is lost or low-confidence (``RunResult.confidence_reason``).
    thickness : int
        Outline width, pixels (>= 1).

    Returns
    -------
    ndarray, shape (H, W, 3), uint8
        RGB image.

    Raises
    ------
    mrc.errors.InputError
        `frame_u8` not (H, W) uint8, `roadmap_mask` of another shape, an unknown `style`,
        `opacity` outside [0, 1], `thickness` < 1.

    Examples
    --------
    >>> import numpy as np
    >>> img = np.zeros((8, 8), np.uint8)
    >>> m = np.zeros((8, 8), bool); m[2:6, 2:6] = True
    >>> out = render_overlay(img, m, style="fill", opacity=1.0)
    >>> out[3, 3].tolist(), out[0, 0].tolist()
    ([255, 80, 40], [0, 0, 0])
    """
    frame = np.asarray(frame_u8)
    if frame.ndim != 2 or frame.dtype != np.uint8:
        raise InputError(
            f"frame_u8: expected a windowed (H, W) uint8 frame, got shape {frame.shape} "
            f"{frame.dtype}; window it first with window_level"
        )
    mask = np.asarray(roadmap_mask)
    if mask.shape != frame.shape:
        raise InputError(
            f"roadmap_mask: expected shape {frame.shape} (the frame's), got {mask.shape}"
        )
    if style not in STYLES:
        raise InputError(f"style: expected one of {', '.join(STYLES)}, got {style!r}")
    try:
        alpha = float(opacity)
    except (TypeError, ValueError):
        alpha = math.nan
    if not 0.0 <= alpha <= 1.0:
        raise InputError(f"opacity: expected a number in [0, 1], got {opacity!r}")
    if int(thickness) < 1:
        raise InputError(f"thickness: expected at least 1 pixel, got {thickness!r}")
    out = np.repeat(frame[:, :, None], 3, axis=2)
    if not lost:
        mask = mask.astype(bool, copy=False)
        drawn = mask if style == "fill" else _outline(mask, int(thickness))
        rgb = np.asarray(LOW_CONFIDENCE_COLOR if low_confidence else color, np.float32)
        a = np.float32(alpha)
        px = out[drawn].astype(np.float32)
        out[drawn] = np.rint((1 - a) * px + a * rgb).astype(np.uint8)
    if lost:
        _badge(out, f"{LOST_TEXT}: {reason}" if reason else LOST_TEXT, LOST_COLOR, 0)
    elif low_confidence:
        _badge(out, f"low confidence: {reason}" if reason else "low confidence",
               LOW_CONFIDENCE_COLOR, 2)
    label = " | ".join(s for s in (
        None if frame_index is None else f"frame {int(frame_index)}", method or None) if s)
    if label:
        _put_label(out, label, (4, 4), (255, 255, 255))
    return out


def tile_horizontal(images: Sequence[np.ndarray], *, gap: int = 4) -> np.ndarray:
    """Images of one height side by side, left to right, `gap` grey pixels between.

    Parameters
    ----------
    images : sequence of ndarray, shape (H, W_i, 3), uint8
    gap : int

    Returns
    -------
    ndarray, shape (H, sum(W_i) + gap * (n - 1), 3), uint8
    """
    if not images:
        raise InputError("images: expected at least one image to tile, got none")
    h = images[0].shape[0]
    for i, im in enumerate(images):
        if im.ndim != 3 or im.shape[0] != h or im.shape[2] != 3:
            raise InputError(
                f"images[{i}]: expected shape ({h}, W, 3) like images[0], got {im.shape}"
            )
    if len(images) == 1:
        return images[0]
    parts: list[np.ndarray] = []
    spacer = np.full((h, gap, 3), 96, np.uint8)  # grey: visible against a black collimator
    for i, im in enumerate(images):
        if i and gap:
            parts.append(spacer)
        parts.append(im)
    return np.concatenate(parts, axis=1)
