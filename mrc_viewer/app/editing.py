"""Choosing the training range, the reference frame and the vessel mask of a session.

Nothing painted is lost: every mask edit is saved atomically to ``mask.png`` in the session
folder, and the previous mask to ``mask-history/`` (undo keeps the last 20).

Convention: images ``[row, col]``; clicked positions ``(x, y)`` pixels, origin top-left.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage

from mrc import auto
from mrc.errors import InputError
from mrc.inputs import save_mask
from mrc.io import load_mask
from mrc.run import validate_run_spec
from mrc_viewer.app.session import Session

__all__ = [
    "apply_painting", "automatic_mask_source", "compute_response", "editor_value",
    "mask_overlay", "set_contrast_range", "set_mask", "set_reference", "suggest_mask",
    "toggle_component", "undo_mask", "upload_mask",
]


_MASK_RGBA = (255, 60, 40, 255)


def set_contrast_range(session: Session, first: int, last: int) -> str:
    """Contrasted (training) frames ``first..last`` inclusive; keeps the reference inside."""
    session.require_loaded()
    first, last = int(first), int(last)
    if first > last:
        raise InputError(f"contrast frames: the first contrasted frame ({first}) is after the "
                         f"last ({last}); the training range stays {session.contrast_frames[0]}-"
                         f"{session.contrast_frames[-1]}: move the last slider first")
    cf = tuple(range(max(first, 0), min(last, session.n_frames - 1) + 1))
    if len(cf) < 3:
        raise InputError(f"contrast frames: need at least 3 contrasted frames, got {len(cf)}")
    session.contrast_frames = cf
    if session.reference not in cf:
        set_reference(session, min(cf, key=lambda i: abs(i - session.reference)))
    return session.status()


def set_reference(session: Session, frame: int) -> str:
    """Use ``frame`` as the reference; the automatic mask follows, an edited one is kept."""
    session.require_loaded()
    frame = round(float(frame))
    validate_run_spec(session.n_frames, frame, session.contrast_frames)
    if frame == session.reference:
        return session.status()
    session.reference = frame
    compute_response(session)
    if session.mask_source.startswith("automatic"):
        try:  # a new reference has its own response, hence its own Otsu threshold
            suggest_mask(session, min_size=session.min_size)
        except InputError as exc:
            session.notes.append(f"the mask of frame {frame} could not be suggested: {exc}")
    return session.status()


def compute_response(session: Session) -> None:
    session.response = auto.vessel_response(session.seq.frames, session.reference,
                                            session.contrast_frames, fov_mask=session.fov_mask)


_UNDO_DEPTH = 20


def set_mask(session: Session, mask: np.ndarray, source: str, *, undoable: bool = True
              ) -> None:
    """Make ``mask`` the session's mask, saved atomically; the previous one (whatever made
    it: a phantom's own, a suggestion, an edit) goes to ``mask-history/`` and onto the
    undo stack."""
    mask = np.asarray(mask, bool)
    if session.mask is not None and undoable:
        history = session.workdir / "mask-history"
        save_mask(history / f"mask-{session.mask_edits:04d}.png", session.mask)
        session.mask_undo.append((session.mask, session.mask_source))
        del session.mask_undo[:-_UNDO_DEPTH]
    session.mask = mask
    session.mask_source = source
    session.mask_edits += 1
    save_mask(session.mask_path, mask)


def undo_mask(session: Session) -> str:
    """Go back to the mask before the last change (up to 20 changes); the status line."""
    session.require_loaded()
    if not session.mask_undo:
        raise InputError("mask: nothing to undo (the mask has not changed since the load)")
    mask, source = session.mask_undo.pop()
    set_mask(session, mask, source, undoable=False)
    return f"mask change undone ({len(session.mask_undo)} more can be)  \n" + session.status()


def suggest_mask(session: Session, *, threshold: float | None = None,
                 min_size: int | None = None) -> str:
    """The automatic vessel mask at ``threshold`` (Otsu's by default) and ``min_size``."""
    session.require_loaded()
    if session.response is None:
        compute_response(session)
    if min_size is not None:
        session.min_size = max(0, int(min_size))
    session.threshold = session.response.threshold if threshold is None else float(threshold)
    mask = auto.segment_vessels(session.response, threshold=session.threshold,
                                min_size=session.min_size)
    set_mask(session, mask, automatic_mask_source(session.response, session.threshold,
                                                  session.min_size))
    return session.status()


def automatic_mask_source(response: auto.VesselResponse, threshold: float, min_size: int
                          ) -> str:
    """How an automatic mask was made (``Session.mask_source``; it starts with
    ``"automatic"``, so a new reference suggests its own)."""
    return (f"automatic, {response.kind} image, threshold {threshold:.4g}, "
            f"min size {min_size}")


def toggle_component(session: Session, x: float, y: float) -> str:
    """Drop the mask component at ``(x, y)``, or add the vessel component found there.

    The status line starts with what happened (the component, the pixels it changed); a
    click whose vessel is already in the mask says so, changes nothing and is no undo step.
    """
    session.require_loaded()
    if session.mask is None:
        raise InputError("mask: suggest or upload a mask first")
    h, w = session.mask.shape
    col, row = round(float(x)), round(float(y))
    if not (0 <= col < w and 0 <= row < h):
        raise InputError(f"position ({x:.0f}, {y:.0f}) is outside the {w}x{h} image")
    mask = session.mask.copy()
    if mask[row, col]:
        labels, _ = ndimage.label(mask)
        mask[labels == labels[row, col]] = False
        what = "dropped"
    else:
        if session.response is None:
            compute_response(session)
        thr = session.response.threshold if session.threshold is None else session.threshold
        # the components the automatic mask is made of (seeds grown by hysteresis), so a
        # dropped component comes back whole
        try:
            cand = auto.segment_vessels(session.response, threshold=thr,
                                        min_size=session.min_size)
        except InputError:
            cand = np.zeros(mask.shape, bool)
        if not cand[row, col]:
            # a click beside a thin vessel: take the strongest response within 3 pixels
            r0, c0 = max(row - 3, 0), max(col - 3, 0)
            win = np.where(cand[r0:row + 4, c0:col + 4],
                           session.response.image[r0:row + 4, c0:col + 4], -np.inf)
            if not np.isfinite(win).any():
                raise InputError(f"no vessel at ({col}, {row}): paint it in the mask editor")
            dr, dc = np.unravel_index(int(np.argmax(win)), win.shape)
            row, col = r0 + int(dr), c0 + int(dc)
        labels, _ = ndimage.label(cand)
        mask |= labels == labels[row, col]
        what = "added"
    changed = int((mask != session.mask).sum())
    if not changed:  # the vessel found beside the click is already in the mask
        return (f"mask unchanged: the vessel nearest to ({round(float(x))}, "
                f"{round(float(y))}) is at ({col}, {row}) and already in the mask; click on "
                "it to drop it  \n" + session.status())
    set_mask(session, mask, f"edited ({what} the component at {col}, {row})")
    sign = "-" if what == "dropped" else "+"
    return (f"mask: {what} the component at ({col}, {row}), {sign}{changed} pixels  \n"
            + session.status())


def _rgb(image: np.ndarray) -> np.ndarray:
    return np.repeat(np.asarray(image, np.uint8)[..., None], 3, axis=2)


def mask_overlay(session: Session, alpha: float = 0.45) -> np.ndarray | None:
    """Reference frame (RGB uint8) with the mask in red, for the preview image."""
    if session.display is None or session.mask is None:
        return None
    img = _rgb(session.display[session.reference]).astype(np.float32)
    m = session.mask
    img[m] = (1 - alpha) * img[m] + alpha * np.array(_MASK_RGBA[:3], np.float32)
    edge = m & ~ndimage.binary_erosion(m)
    img[edge] = _MASK_RGBA[:3]
    return img.astype(np.uint8)


def editor_value(session: Session) -> dict | None:
    """Value of the mask editor: reference frame background, the mask as one layer."""
    if session.display is None or session.mask is None:
        return None
    h, w = session.mask.shape
    session.editor_sent = [*session.editor_sent[-31:], _digest(session.mask)]
    layer = np.zeros((h, w, 4), np.uint8)
    layer[session.mask] = _MASK_RGBA
    bg = np.dstack([_rgb(session.display[session.reference]), np.full((h, w), 255, np.uint8)])
    return {"background": bg, "layers": [layer], "composite": None}


def _digest(mask: np.ndarray) -> bytes:
    import hashlib

    return hashlib.sha1(np.packbits(np.asarray(mask, bool)).tobytes()).digest()


def apply_painting(session: Session, value: dict | None, *, force: bool = False) -> str:
    """The mask is every pixel painted (alpha >= 128) on any layer of the editor.

    The editor starts with the current mask as its layer, so the brush adds vessel and the
    eraser removes it. The editor also fires its input event with values it was given
    (sometimes late, after a click edit): unless ``force``, a value equal to one of the
    last 32 masks given to the editor is such an echo and is ignored.
    """
    session.require_loaded()
    if not value or not value.get("layers"):
        raise InputError("mask editor: nothing to apply (paint on the reference frame first)")
    h, w = session.seq.frames.shape[1:]
    mask = np.zeros((h, w), bool)
    for layer in value["layers"]:
        if layer is None:
            continue
        arr = np.asarray(layer)
        if arr.ndim != 3 or arr.shape[2] != 4:
            raise InputError(f"mask editor: expected RGBA layers, got shape {arr.shape}")
        if arr.shape[:2] != (h, w):
            arr = cv2.resize(arr, (w, h), interpolation=cv2.INTER_NEAREST)
        mask |= arr[..., 3] >= 128
    if session.mask is not None and np.array_equal(mask, session.mask):
        return session.status()
    if not force and _digest(mask) in session.editor_sent:
        # the editor echoes a value it was given (even late, after a click edit): no edit
        return session.status()
    set_mask(session, mask, "painted")
    session.editor_sent = [*session.editor_sent[-31:], _digest(mask)]
    return session.status()


def upload_mask(session: Session, path: str | os.PathLike) -> str:
    """A mask PNG (nonzero = vessel) of the frames' size."""
    session.require_loaded()
    mask = load_mask(path, session.seq.frames.shape)
    set_mask(session, mask, f"uploaded ({Path(path).name})")
    return session.status()
