"""Gradio updates of the page's components from a session (shared by controller and layout).

:data:`LOADED` names the controls that depend on the loaded sequence, in the order of
:func:`loaded_updates`.
"""

from __future__ import annotations

import gradio as gr

from mrc_viewer.app.editing import editor_value, mask_overlay
from mrc_viewer.app.session import Session

__all__ = [
    "LOADED", "NO_CURSOR", "cursor_labels", "loaded_updates", "mask_updates", "range_values",
    "threshold_updates",
]


NO_CURSOR = "move the viewer's time cursor to a frame first"
LOADED = ("ref_slider", "cf_first", "cf_last", "thr", "min_size", "overlay", "editor",
           "flags_box", "use_cursor_btn", "flag_btn")


def threshold_updates(s: Session) -> tuple:
    """The automatic mask's threshold slider (range of the response) and minimum size."""
    resp = s.response
    lo, hi = (float(resp.image.min()), float(resp.image.max())) if resp else (0.0, 1.0)
    threshold = s.threshold if s.threshold is not None else (resp.threshold if resp else 0.5)
    return (gr.update(minimum=lo, maximum=hi, value=threshold, step=(hi - lo) / 200 or 0.001),
            gr.update(value=s.min_size))


def loaded_updates(s: Session) -> tuple:
    """Values of the controls that depend on the loaded sequence (in ``LOADED`` order)."""
    last = max(s.n_frames - 1, 1)
    return (
        gr.update(maximum=last, value=s.reference),
        gr.update(maximum=last, value=s.contrast_frames[0]),
        gr.update(maximum=last, value=s.contrast_frames[-1]),
        *threshold_updates(s),
        mask_overlay(s),
        editor_value(s),
        ", ".join(map(str, sorted(s.flags))) or "none",
        *cursor_labels(s),
    )


def range_values(s: Session) -> tuple:
    """The first/last contrasted frame sliders at the session's training range."""
    cf = s.contrast_frames
    return gr.update(value=cf[0]), gr.update(value=cf[-1])


def cursor_labels(s: Session) -> tuple:
    """The labels of the two buttons that act on the frame under the viewer's cursor."""
    if s.cursor is None:
        return (gr.update(value=f"Use the frame under the cursor as the reference "
                                f"({NO_CURSOR})"),
                gr.update(value=f"Flag the frame under the cursor ({NO_CURSOR})"))
    return (gr.update(value=f"Use frame {s.cursor} as the reference"),
            gr.update(value=f"Flag / unflag frame {s.cursor} 'roadmap off'"))


def mask_updates(s: Session, *, editor: bool = True) -> tuple:
    """The overlay image and (unless ``editor`` is False) the mask editor."""
    return (mask_overlay(s), editor_value(s) if editor else gr.skip())
