"""What the app's viewer shows, changed without touching a run's inputs or results.

The layers of the live views (corners, flows, GOF-rejected points, training corners, the
phantom's true vessels; the roadmap filled at an opacity or as its outline) are blueprint
visibility: a toggle sends a new blueprint into the recording the viewer shows, and no
logged data is deleted or changed. Window/level (a preset or a centre and width, and
invert) changes only the 8-bit frames the viewer displays (``Session.display``): the
sequence keeps its full bit depth and the engine tracks exactly what it tracked before
(:mod:`mrc_viewer.display`). The re-windowed frames are logged again into the shown
recording at the same frame times, so the viewer shows the newest rows; the ``.rrd`` file
on disk keeps the window the run was recorded with.

Convention: frame indices are positions in the whole sequence.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator

import numpy as np
import rerun as rr

from mrc.errors import InputError
from mrc_viewer.app.live import LAYOUTS, run_blueprint, stream_into_shown
from mrc_viewer.app.session import Session
from mrc_viewer.display import PRESETS as WINDOW_PRESETS
from mrc_viewer.display import preset_window, window_level
from mrc_viewer.record.entities import LIVE_IMAGE, REFERENCE_IMAGE, Layers
from mrc_viewer.record.preview import log_preview_mask, send_preview_blueprint
from mrc_viewer.record.sinks import send_blueprint

__all__ = ["mask_stream", "set_layers", "set_window", "view_stream"]


def _window(session: Session) -> tuple[float, float]:
    """The (centre, width) of the session's window."""
    v = session.view
    if v.preset == "custom":
        return v.center, v.width
    return preset_window(session.seq.frames, v.preset, file_window=session.seq.window)


def _windowed(session: Session, window: tuple[float, float]) -> np.ndarray:
    """The sequence's frames through ``window``, (T, H, W) uint8."""
    v = session.view
    if v.preset == "default" and not v.invert:
        return session.seq.display_frames()
    return window_level(session.seq.frames, *window, invert=v.invert)


def set_window(session: Session, preset: str, center: float | None = None,
               width: float | None = None, *, invert: bool = False) -> str:
    """Choose the display window; returns the status line. The data are not touched.

    ``preset`` is one of :data:`mrc_viewer.display.PRESETS` or ``"custom"`` (then
    ``center`` and ``width``, ``width >= 1``, in the sequence's grey levels).
    """
    session.require_loaded()
    if preset != "custom" and preset not in WINDOW_PRESETS:
        raise InputError(f"window: unknown preset {preset!r}; expected one of "
                         f"{', '.join(WINDOW_PRESETS)} or custom")
    if preset == "custom":
        if center is None or width is None or not np.isfinite([center, width]).all() or (
                width < 1):
            raise InputError(f"window: a custom window needs a finite centre and a width of "
                             f"at least 1, got centre {center}, width {width}")
        center, width = float(center), float(width)
    else:
        center = width = None
    old = dataclasses.replace(session.view)
    session.view.preset, session.view.center, session.view.width = preset, center, width
    session.view.invert = bool(invert)
    try:
        c, w = _window(session)
        session.display = _windowed(session, (c, w))
    except Exception:
        session.view = old
        raise
    return (f"display window {preset}: centre {c:g}, width {w:g}"
            f"{', inverted' if invert else ''} (the frames the engine tracks are unchanged)")


def set_layers(session: Session, *, layout: str | None = None, **values) -> Layers:
    """Change the layers shown (fields of :class:`~mrc_viewer.record.entities.Layers`)
    and, when given, the run's ``layout`` (:data:`mrc_viewer.app.live.LAYOUTS`)."""
    if layout is not None:
        if layout not in LAYOUTS:
            raise InputError(f"layout: expected one of {', '.join(LAYOUTS)}, got {layout!r}")
        session.view.layout = layout
    try:
        session.view.layers = Layers(**{**session.view.layers.__dict__, **values})
    except (TypeError, ValueError) as exc:
        raise InputError(f"layers: {exc}") from None
    return session.view.layers


def view_stream(session: Session, *, images: bool, chunk_frames: int = 16
                ) -> Iterator[bytes]:
    """Bytes for the viewer: the shown recording's new blueprint and (``images``) frames.

    The bytes belong to the recording the viewer shows (same application and recording
    id), so the viewer merges them into it: nothing logged before is removed. Nothing is
    yielded when the viewer shows no recording of this session.
    """
    v = session.view
    if not v.recording_id or not session.loaded:
        return

    def log(rec: rr.RecordingStream) -> Iterator[bool]:
        if v.kind == "run" and session.run is not None:
            send_blueprint(rec, run_blueprint(session))
        elif v.kind == "preview":
            send_preview_blueprint(rec, session.seq.frames.shape[1:], fps=session.fps,
                                   contrast_frames=session.contrast_frames)
        if not images:
            return
        import cv2

        buf = cv2.imencode(".png", session.display[session.reference])[1]
        rec.log(REFERENCE_IMAGE, rr.EncodedImage(contents=buf.tobytes(),
                                                 media_type="image/png"), static=True)
        times = session.seq.timestamps_ms()
        for i in range(session.n_frames):
            rec.set_time("frame", sequence=i)
            if v.kind == "run" and times is not None:
                rec.set_time("time", duration=float(times[i]) / 1e3)
            rec.log(LIVE_IMAGE, rr.Image(session.display[i]).compress(jpeg_quality=85))
            yield (i + 1) % chunk_frames == 0

    yield from stream_into_shown(session, log)


def mask_stream(session: Session) -> Iterator[bytes]:
    """The session's current vessel mask into the shown preview's reference view.

    Only a preview (the sequence before a run) is updated: the reference view of a run
    shows the mask that run used, which a later edit does not change.
    """
    v = session.view
    if v.kind != "preview" or not v.recording_id or session.mask is None:
        return

    def log(rec: rr.RecordingStream) -> Iterator[bool]:
        log_preview_mask(rec, session.mask)
        yield from ()

    yield from stream_into_shown(session, log)
