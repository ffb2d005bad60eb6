"""Gradio updates of the page's components from a session (shared by controller and layout).

:data:`LOADED` names the controls that depend on the loaded sequence, in the order of
:func:`loaded_updates`.
"""

from __future__ import annotations

import gradio as gr

from mrc_viewer.app.editing import editor_value, mask_overlay
from mrc_viewer.app.session import Session
from mrc_viewer.app.summary import next_alarm_line, run_summary

__all__ = [
    "LAYER_CHOICES", "LOADED", "NO_CURSOR", "alarm_updates", "cursor_labels", "layer_choices",
    "loaded_updates", "mask_updates", "range_values", "review_updates", "threshold_updates",
    "view_updates",
]


NO_CURSOR = "move the viewer's time cursor to a frame first"
LOADED = ("ref_slider", "cf_first", "cf_last", "thr", "min_size", "overlay", "editor",
          "flags_box", "use_cursor_btn", "flag_btn", "layout", "layers", "style", "opacity",
          "window",
          "center", "width", "invert", "reviewer", "grade", "comment", "summary", "dicom_btn",
          "stow_box", "threshold_mm", "probability", "hold", "alarm_text")

#: The layer check boxes of the View panel, by :class:`~mrc_viewer.record.entities.Layers`
#: field.
LAYER_CHOICES = {"corners": "corners", "flows": "flows", "gof_rejected": "GOF-rejected",
                 "training": "training corners", "truth": "true vessels (phantom)"}


def threshold_updates(s: Session) -> tuple:
    """The automatic mask's threshold slider (range of the response) and minimum size."""
    resp = s.response
    lo, hi = (float(resp.image.min()), float(resp.image.max())) if resp else (0.0, 1.0)
    threshold = s.threshold if s.threshold is not None else (resp.threshold if resp else 0.5)
    return (gr.update(minimum=lo, maximum=hi, value=threshold, step=(hi - lo) / 200 or 0.001),
            gr.update(value=s.min_size))


def layer_choices(s: Session) -> list[str]:
    """The layer check boxes offered: "true vessels (phantom)" only for an input that has
    them (a phantom); a real run has no true vessels to show."""
    return [label for name, label in LAYER_CHOICES.items()
            if name != "truth" or s.truth is not None]


def view_updates(s: Session) -> tuple:
    """The View panel at the session's settings (what the viewer and the exports use)."""
    v = s.view
    offered = layer_choices(s)
    shown = [label for name, label in LAYER_CHOICES.items()
             if getattr(v.layers, name) and label in offered]
    return (gr.update(value=v.layout), gr.update(choices=offered, value=shown),
            gr.update(value=v.layers.style),
            gr.update(value=v.layers.opacity), gr.update(value=v.preset),
            gr.update(value=v.center), gr.update(value=v.width), gr.update(value=v.invert))


def review_updates(s: Session) -> tuple:
    """The review form as last saved for this input (the reviewer's name stays across
    inputs; a form never saved keeps what is typed in it)."""
    r = s.review
    return (gr.update(value=s.reviewer) if s.reviewer else gr.skip(),
            gr.update(value=r.get("grade", 3)), gr.update(value=r.get("comment", "")))


def alarm_updates(s: Session) -> tuple:
    """The alarm controls at the session's settings (X in mm, empty for the default; p in
    per cent; the hold in frames) and the line that says the alarm the next run uses."""
    a = s.alarm
    return (gr.update(value=a.threshold_mm), gr.update(value=round(a.probability * 100, 6)),
            gr.update(value=a.hold_frames), gr.update(value=next_alarm_line(s.alarm, s.seq)))


def loaded_updates(s: Session, *, summary: str | None = None) -> tuple:
    """Values of the controls that depend on the loaded sequence (in ``LOADED`` order):
    the reference and mask controls, the View panel, the review form, the summary
    (``summary``, else the last run's, or "No run yet."), the DICOM export (shown for
    a DICOM input only) and the alarm controls (kept across inputs)."""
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
        *view_updates(s),
        *review_updates(s),
        run_summary(s) if summary is None else summary,
        # a DICOM export references the input's DICOM frames: offered for DICOM inputs only
        gr.update(visible=s.has_dicom_source), gr.update(visible=s.has_dicom_source),
        *alarm_updates(s),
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
