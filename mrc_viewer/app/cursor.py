"""The viewer's time cursor and the frames a clinician flags.

The cursor is never an input: it only names the frame the deliberate buttons ("use this
frame as the reference", "flag this frame") act on.

Convention: frame indices are positions in the whole sequence.
"""

from __future__ import annotations

import numpy as np

from mrc.errors import InputError
from mrc_viewer.app.editing import set_reference
from mrc_viewer.app.session import Session

__all__ = [
    "frame_of_time", "set_cursor", "toggle_flag", "toggle_flag_at_cursor",
    "use_cursor_as_reference",
]


def frame_of_time(session: Session, value: float) -> int:
    """Frame index of a viewer time on the current timeline (``frame`` or ``time``, s)."""
    if session.timeline == "time" and session.seq is not None:
        ts = session.seq.timestamps_ms()
        if ts is not None:
            return int(np.argmin(np.abs(np.asarray(ts, np.float64) / 1e3 - float(value))))
    return round(float(value))


def set_cursor(session: Session, frame: int) -> int | None:
    """The viewer's time cursor moved to ``frame`` (clamped; None without a sequence).

    The cursor is never an input: it only names the frame the deliberate buttons ("use
    this frame as the reference", "flag this frame") act on, and their labels show it.
    """
    if not session.loaded:
        session.cursor = None
        return None
    session.cursor = int(np.clip(round(float(frame)), 0, session.n_frames - 1))
    return session.cursor


def use_cursor_as_reference(session: Session) -> str:
    """The deliberate act: the frame under the viewer's cursor becomes the reference."""
    session.require_loaded()
    frame = session.cursor
    if frame is None:
        raise InputError("reference: move the viewer's time cursor to a contrasted frame "
                         "first (click or scrub the timeline), then press the button")
    cf = session.contrast_frames
    if frame not in cf:
        raise InputError(f"reference: frame {frame} is not a contrasted frame "
                         f"({cf[0]}-{cf[-1]}); the reference stays {session.reference}")
    if frame == session.reference:
        return f"reference frame {frame} kept  \n" + session.status()
    return set_reference(session, frame)


def toggle_flag_at_cursor(session: Session) -> list[int]:
    """The deliberate act: flag (or unflag) the frame under the viewer's cursor."""
    session.require_loaded()
    if session.run is None:
        raise InputError("flag: run a method first; a flag marks a frame whose roadmap is off")
    if session.cursor is None:
        raise InputError("flag: move the viewer's time cursor to the frame first")
    return toggle_flag(session, session.cursor)


def toggle_flag(session: Session, frame: int) -> list[int]:
    """Mark frame ``frame`` "roadmap off" (or unmark it); returns the flagged frames."""
    session.require_loaded()
    frame = round(float(frame))
    if not 0 <= frame < session.n_frames:
        raise InputError(f"flag: frame {frame} is out of range 0..{session.n_frames - 1}")
    session.flags.symmetric_difference_update({frame})
    return sorted(session.flags)
