"""The Gradio callbacks of the app (:class:`AppController`).

Each callback finds the tab's :class:`~mrc_viewer.app.session.Session`, calls a plain
session function (loading, editing, live, view, cursor, summary, outputs), turns an
:class:`~mrc.errors.MRCError` into a one-line warning and returns the page's updates
(:mod:`mrc_viewer.app.updates`). The layout (:mod:`mrc_viewer.app.layout`) wires them.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gradio as gr
from gradio_rerun.events import SelectionChange, TimelineChange, TimeUpdate

from mrc.errors import InputError, MRCError
from mrc.inputs import build_config
from mrc.methods import AUTO_METHOD
from mrc_viewer.app.cursor import (
    frame_of_time,
    set_cursor,
    toggle_flag_at_cursor,
    use_cursor_as_reference,
)
from mrc_viewer.app.editing import (
    apply_painting,
    set_contrast_range,
    set_reference,
    suggest_mask,
    toggle_component,
    undo_mask,
    upload_mask,
)
from mrc_viewer.app.live import preview_recording, reattach_recording, run_detached
from mrc_viewer.app.loading import (
    load_demo,
    load_input,
    load_pacs,
    load_uploads,
    search_pacs,
    series_label,
)
from mrc_viewer.app.outputs import (
    download_copies,
    export_dicom_objects,
    export_media,
    export_session,
    save_session_review,
)
from mrc_viewer.app.registry import RunQueue, SessionRegistry
from mrc_viewer.app.session import AlarmSettings, Session, describe_error
from mrc_viewer.app.summary import frame_verdict, run_summary
from mrc_viewer.app.updates import (
    LOADED,
    alarm_updates,
    cursor_labels,
    loaded_updates,
    mask_updates,
    range_values,
    threshold_updates,
)
from mrc_viewer.app.uploads import (
    DEFAULT_MAX_UPLOAD_BYTES,
    MASK_SUFFIXES,
    check_upload_name,
    discard_uploads,
    resolve_user_path,
)
from mrc_viewer.app.view import mask_stream, set_layers, set_window, view_stream

__all__ = ["AppController", "run_state", "viewer_mask_edit"]

#: Said before an edit made in the viewer's reference view after a run.
NEXT_RUN_NOTE = ("**this edit is for the next run:** the viewer's reference view shows the "
                 "mask the last run used; the overlay in tab 3 shows the mask now")

log = logging.getLogger("mrc.app")


def run_state(i: int, n: int) -> str:
    """The run's progress in words: learning (``i`` 0), then frame ``i`` of ``n``.

    Examples
    --------
    >>> run_state(0, 40), run_state(7, 40)
    ('learning on the contrasted frames', 'predicting and streaming frame 7 of 40')
    """
    if i <= 0:
        return "learning on the contrasted frames"
    return f"predicting and streaming frame {i} of {n}"


def viewer_mask_edit(session: Session, x: float, y: float) -> str:
    """A click on the viewer's reference view: :func:`toggle_component` at ``(x, y)``; after
    a run the text says first that the edit is the next run's (the view shows the mask the
    run used, not the one edited)."""
    text = toggle_component(session, x, y)
    return f"{NEXT_RUN_NOTE}  \n{text}" if session.run is not None else text


@dataclass
class AppController:
    """The Gradio callbacks of one app: each finds the tab's session and calls
    the session functions of :mod:`mrc_viewer.app`.

    Parameters
    ----------
    root : Path
        The app's working folder (resolved).
    registry : SessionRegistry
        Open sessions; closed on tab close (:meth:`on_unload`) and idle expiry.
    runs : RunQueue
        Runs at once (the layout gives the run event the same concurrency limit).
    max_upload_bytes : int
    blocks : gr.Blocks or None
        Set by :func:`build_app`; its streams of finished runs are released
        (:meth:`release_streams`).
    """

    root: Path
    registry: SessionRegistry
    runs: RunQueue
    max_upload_bytes: int = DEFAULT_MAX_UPLOAD_BYTES
    blocks: Any = None
    pacs_url: str = ""

    # ------------------------------------------------------------ plumbing

    def session(self, state: Session | None, request: gr.Request | None = None, *,
                reopen: bool = False) -> Session:
        """The tab's session: ``state``, or a new one when there is none.

        A closed (expired) session stays, so the action says "this session was closed:
        load the sequence again"; a load (``reopen``) starts a new one.
        """
        if state is None or (reopen and state.closed):
            state = self.registry.new(getattr(request, "session_hash", None))
        state.touch()
        return state

    @staticmethod
    def warn(exc: BaseException) -> str:
        """A warning toast and the status line for ``exc`` (never a traceback)."""
        msg = describe_error(exc)
        if not isinstance(exc, MRCError):
            log.exception("app callback failed")
        gr.Warning(msg)
        return f"**Error:** {msg}"

    def release_streams(self, request: gr.Request | None) -> int:
        """Forget the finished viewer streams of the tab; returns how many went.

        Gradio (6.33) keeps every chunk a streaming event yielded, per tab and run, until
        the tab closes (``Blocks.pending_streams``): 10-20 MB a run. A stream that ended
        has been handed to the viewer; a new stream of the same tab replaces it, so it is
        dropped when the next one starts.
        """
        key = getattr(request, "session_hash", None)
        runs = getattr(self.blocks, "pending_streams", {}).get(key) if key else None
        if not runs:
            return 0
        done = [run for run, streams in list(runs.items())
                if all(getattr(s, "ended", False) for s in streams.values())]
        for run in done:
            runs.pop(run, None)
        return len(done)

    # ------------------------------------------------------------ load

    def _finish_load(self, s: Session, load: Callable[[], str]):
        """Load, then the page's controls at the new input; a load that fails changes no
        control, the viewer keeps what it shows and the status says which input is still
        loaded (the session kept it whole)."""
        try:
            text = load()
        except Exception as exc:  # the loader's one-line message, never a traceback
            s.preview_due = False
            kept = (f"still loaded, unchanged: **{s.seq.name}** ({s.n_frames} frames)"
                    if s.loaded else "no sequence loaded")
            return (s, f"{self.warn(exc)}  \n{kept}", *[gr.skip()] * len(LOADED))
        s.preview_due = True
        return (s, text, *loaded_updates(s))

    def on_demo(self, state, request: gr.Request, progress=gr.Progress()):
        s = self.session(state, request, reopen=True)
        return self._finish_load(s, lambda: load_demo(s, progress=progress))

    def on_upload(self, state, files, request: gr.Request, progress=gr.Progress()):
        s = self.session(state, request, reopen=True)
        if not files:
            return (s, gr.skip(), *[gr.skip()] * len(LOADED))
        # the component may still list an earlier upload, whose file moved into the
        # session when it was loaded: only files still in Gradio's cache are this upload
        paths = [p for p in (getattr(f, "name", f) for f in files) if Path(p).is_file()]
        if not paths:
            return (s, gr.skip(), *[gr.skip()] * len(LOADED))

        def load() -> str:
            try:
                return load_uploads(s, paths, max_bytes=self.max_upload_bytes,
                                    progress=progress)
            finally:  # moved into the session when accepted; deleted when refused
                discard_uploads(self.root, paths)

        return self._finish_load(s, load)

    def on_path(self, state, text, request: gr.Request, progress=gr.Progress()):
        s = self.session(state, request, reopen=True)

        def load() -> str:
            if (text or "").strip() == "demo":
                return load_demo(s, progress=progress)
            return load_input(s, resolve_user_path(self.root, text), progress=progress,
                              max_bytes=self.max_upload_bytes)

        return self._finish_load(s, load)

    def on_initial(self, state, text, request: gr.Request, progress=gr.Progress()):
        """The app's INPUT argument, loaded into a session that has no sequence yet."""
        if state is not None and state.loaded:
            return (state, gr.skip(), *[gr.skip()] * len(LOADED))
        return self.on_path(state, text, request, progress)

    def on_pacs_search(self, state, url, patient_id, study_date, request: gr.Request):
        """Search the DICOMweb server: the XA/RF series, listed without identifiers."""
        s = self.session(state, request)
        try:
            rows = search_pacs(url, patient_id=patient_id, study_date=study_date)
        except Exception as exc:
            return s, self.warn(exc), gr.update(choices=[], value=None)
        s.pacs_rows = {series_label(r) + f" · #{i + 1}": r.spec for i, r in enumerate(rows)}
        choices = list(s.pacs_rows)
        text = (f"PACS: {len(rows)} XA/RF series found (identifiers hidden)" if rows else
                "PACS: no XA/RF series matches; widen the search")
        return s, text, gr.update(choices=choices, value=choices[0] if choices else None)

    def on_pacs_open(self, state, label, request: gr.Request, progress=gr.Progress()):
        s = self.session(state, request, reopen=True)
        spec = getattr(s, "pacs_rows", {}).get(label or "")
        if not spec:
            exc = InputError("PACS: search the server and pick a series first")
            return (s, self.warn(exc), *[gr.skip()] * len(LOADED))
        return self._finish_load(s, lambda: load_pacs(s, spec, progress=progress))

    def stream_initial(self, state, request: gr.Request):
        """The preview of the INPUT argument, unless the viewer already shows this session."""
        if state is None or not state.loaded or state.view.recording_id:
            return
        yield from self.stream_preview(state, request)

    def stream_preview(self, state, request: gr.Request):
        """The loaded sequence into the viewer, once after each successful load (a failed
        load leaves the viewer as it is)."""
        if state is None or not state.loaded or not state.preview_due:
            return
        state.preview_due = False
        self.release_streams(request)
        yield from preview_recording(state)

    # ------------------------------------------------------------ reference

    def on_reference(self, state, frame, request: gr.Request):
        s = self.session(state, request)
        if not s.loaded or int(frame) == s.reference:
            return (s, gr.skip(), gr.skip(), gr.skip(), gr.skip())
        try:
            text = set_reference(s, frame)
        except Exception as exc:
            return (s, self.warn(exc), gr.update(value=s.reference), gr.skip(), gr.skip())
        return (s, text, gr.skip(), *mask_updates(s))

    def on_range(self, state, first, last, request: gr.Request):
        s = self.session(state, request)
        if not s.loaded:
            return (s, *[gr.skip()] * 6)
        try:
            text = set_contrast_range(s, first, last)
        except Exception as exc:  # the sliders show the range that holds
            return (s, self.warn(exc), *range_values(s), gr.skip(), gr.skip(), gr.skip())
        return (s, text, *range_values(s), gr.update(value=s.reference), *mask_updates(s))

    def on_time(self, state, evt: TimeUpdate, request: gr.Request):
        """The viewer's time cursor moved: it names the frame the buttons act on.

        No viewer event is ever an input (playing, scrubbing, the viewer placing its
        cursor on a recording it opens, late events while it catches up): the reference
        changes by the slider or the "use frame N" button, a flag by the "flag frame N"
        button, and each button's label shows the frame it will act on. Events of an
        earlier recording (its id differs) are dropped.
        """
        s = self.session(state, request)
        skip = (s, gr.skip(), gr.skip(), gr.skip())
        if not s.loaded or s.gate.accept(getattr(evt.payload, "recording_id", None)) == (
                "from an earlier recording"):
            return skip
        frame = set_cursor(s, frame_of_time(s, float(evt.payload.time)))
        # after a run the status line gives the frame's expected error; before, the status
        # of the loaded sequence stays
        status = gr.skip() if s.running or s.run is None else frame_verdict(s, frame)
        return (s, status, *cursor_labels(s))

    def on_use_cursor(self, state, request: gr.Request):
        s = self.session(state, request)
        try:
            text = use_cursor_as_reference(s)
        except Exception as exc:
            return (s, self.warn(exc), gr.skip(), gr.skip(), gr.skip())
        return (s, text, gr.update(value=s.reference), *mask_updates(s))

    def on_flag_cursor(self, state, request: gr.Request):
        s = self.session(state, request)
        try:
            flags = toggle_flag_at_cursor(s)
        except Exception as exc:
            return (s, self.warn(exc), gr.skip())
        verb = "flagged" if s.cursor in s.flags else "unflagged"
        return (s, f"frame {s.cursor} {verb} 'roadmap off'",
                ", ".join(map(str, flags)) or "none")

    def on_timeline(self, state, evt: TimelineChange, request: gr.Request):
        s = self.session(state, request)
        s.timeline = evt.payload.timeline
        return s

    def on_play(self, state, request: gr.Request):
        s = self.session(state, request)
        s.playing = True
        return s

    def on_pause(self, state, request: gr.Request):
        s = self.session(state, request)
        s.playing = False
        return s

    # ------------------------------------------------------------ mask

    def _mask_call(self, s: Session, fn: Callable[[Session], str], *,
                   editor: bool = True):
        try:
            text = fn(s)
        except Exception as exc:
            return (s, self.warn(exc), gr.skip(), gr.skip())
        return (s, text, *mask_updates(s, editor=editor))

    def on_suggest(self, state, threshold, min_size, request: gr.Request):
        s = self.session(state, request)
        return self._mask_call(s, lambda ss: suggest_mask(ss, threshold=threshold,
                                                          min_size=min_size))

    def on_overlay_click(self, state, evt: gr.SelectData, request: gr.Request):
        s = self.session(state, request)
        x, y = evt.index[0], evt.index[1]
        return self._mask_call(s, lambda ss: toggle_component(ss, x, y))

    def on_viewer_select(self, state, evt: SelectionChange, request: gr.Request):
        s = self.session(state, request)
        for item in evt.payload.items:
            path = getattr(item, "entity_path", "") or ""
            pos = getattr(item, "position", None)
            if path.startswith("/reference") and pos is not None and not s.running:
                return self._mask_call(s, lambda ss, p=pos: viewer_mask_edit(ss, p[0], p[1]))
        return (s, gr.skip(), gr.skip(), gr.skip())

    @staticmethod
    def sync_threshold(state):
        """The threshold slider and the minimum size at the session's values (a new
        reference has its own response, hence its own range and Otsu threshold)."""
        if state is None or not state.loaded:
            return gr.skip(), gr.skip()
        return threshold_updates(state)

    def on_undo_mask(self, state, request: gr.Request):
        s = self.session(state, request)
        return self._mask_call(s, undo_mask)

    def stream_mask(self, state, request: gr.Request):
        """The edited mask into the viewer's reference view (a preview only)."""
        if state is None or not state.loaded or state.running:
            return
        yield from mask_stream(state)

    def on_paint(self, state, value, request: gr.Request):
        # the editor is not an output here: updating it would reload its layer and lose
        # strokes made while the event runs
        s = self.session(state, request)
        return self._mask_call(s, lambda ss: apply_painting(ss, value))[:3]

    def on_apply_paint(self, state, value, request: gr.Request):
        s = self.session(state, request)
        return self._mask_call(s, lambda ss: apply_painting(ss, value, force=True))[:3]

    def on_mask_file(self, state, file, request: gr.Request):
        s = self.session(state, request)
        path = getattr(file, "name", file)

        def upload(ss: Session) -> str:
            try:
                if path:
                    check_upload_name(Path(path).name, suffixes=MASK_SUFFIXES)
                return upload_mask(ss, path)
            finally:
                if path:
                    discard_uploads(self.root, [path])

        return self._mask_call(s, upload)

    # ------------------------------------------------------------ run

    def on_run_requested(self, state, request: gr.Request):
        """Before the queued run: its place in the queue, shown when it has to wait."""
        s = self.session(state, request)
        s.last_error = ""
        message = self.runs.busy_message(self.runs.request(s.session_id))
        return s, message or gr.skip()

    def on_alarm(self, state, threshold_mm, probability_pct, hold_frames,
                 request: gr.Request):
        """The alarm controls changed: the next run's :class:`AlarmSettings`, described
        under them; values that do not hold are refused with a message and the controls go
        back to the settings that hold."""
        s = self.session(state, request)
        try:
            s.alarm = AlarmSettings.from_controls(threshold_mm, probability_pct, hold_frames)
        except Exception as exc:
            return (s, self.warn(exc), *alarm_updates(s))
        return (s, gr.skip(), *[gr.skip()] * 3, alarm_updates(s)[-1])

    def on_run(self, state, method, preset, rho, n_vascular, n_nonvascular, gof,
               threshold_mm=None, probability_pct=None, hold_frames=None, compare=(),
               request: gr.Request = None, progress=gr.Progress()):
        """Run with the settings on the page: the alarm controls as shown become the
        session's (:class:`AlarmSettings`; an empty X box, or 0, is the default X)."""
        s = self.session(state, request)
        self.runs.started(s.session_id)
        handed_over = False
        try:
            s.alarm = AlarmSettings.from_controls(threshold_mm, probability_pct, hold_frames)
            cfg = build_config(preset, rho_th=rho, vascular_corners=n_vascular,
                               nonvascular_corners=n_nonvascular, gof=gof)
            self.release_streams(request)
            handed_over = True  # from here the run's thread ends its slot in the queue
            yield from run_detached(
                s, method or AUTO_METHOD, cfg,
                on_progress=lambda i, n: progress(i / n, desc=run_state(i, n)),
                on_done=lambda: self.runs.finished(s.session_id),
                alarm=s.alarm, compare=tuple(compare or ()))
        except Exception as exc:
            s.last_error = self.warn(exc)
        finally:
            if not handed_over:
                self.runs.finished(s.session_id)

    def after_run(self, state, request: gr.Request):
        s = self.session(state, request)
        if s.last_error:
            return s, s.last_error, gr.skip()
        if s.run is None:
            return s, gr.skip(), gr.skip()
        return (s, f"**done on the server**: {s.n_frames} frames at {s.run.fps:.1f} frames/s, "
                f"recorded {s.run.recording.name} ({s.run.n_bytes / 1e6:.1f} MB); the viewer "
                "may still be drawing the last frames (it catches up)", run_summary(s))

    @staticmethod
    def on_preset(preset):
        cfg = build_config(preset)
        return cfg.rho_th, cfg.max_vascular_corners, cfg.max_nonvascular_corners, cfg.gof

    # ------------------------------------------------------------ view

    def on_layers(self, state, layout, shown, style, opacity, request: gr.Request):
        """Layout, layer toggles, roadmap style and opacity: a new blueprint, no data
        changed."""
        s = self.session(state, request)
        try:
            set_layers(
                s, layout=layout, corners="corners" in shown, flows="flows" in shown,
                gof_rejected="GOF-rejected" in shown, training="training corners" in shown,
                truth="true vessels (phantom)" in shown, style=style, opacity=float(opacity))
        except Exception as exc:
            self.warn(exc)
            return
        if s.running:
            return  # the run's stream ends with the blueprint of its start; the next toggle
        yield from view_stream(s, images=False)

    def on_window(self, state, preset, center, width, invert, request: gr.Request):
        """Window/level of the displayed frames (the data keep their full bit depth)."""
        s = self.session(state, request)
        if not s.loaded or s.running:
            return
        try:
            text = set_window(s, preset, center, width, invert=bool(invert))
        except Exception as exc:
            self.warn(exc)
            return
        gr.Info(text)
        yield from view_stream(s, images=True)

    # ------------------------------------------------------------ review

    def on_save(self, state, reviewer, grade, comment, request: gr.Request):
        s = self.session(state, request)
        try:
            js, cs = save_session_review(s, reviewer, grade, comment)
        except Exception as exc:
            return s, self.warn(exc)
        s.reviewer = reviewer.strip()
        s.review = {"grade": grade, "comment": comment or ""}  # a reload shows it again
        return s, f"review saved: {js.name} and {cs.name}"

    def on_export(self, state, reviewer, request: gr.Request):
        s = self.session(state, request)
        try:
            files = export_session(s, reviewer)
            offered = download_copies(s, files)
        except Exception as exc:
            return s, self.warn(exc), gr.skip()
        return (s, "exported to recordings/: " + ", ".join(f.name for f in files),
                [str(f) for f in offered])

    def on_export_dicom(self, state, reviewer, stow, url, request: gr.Request):
        s = self.session(state, request)
        try:
            result = export_dicom_objects(s, reviewer, stow_url=url if stow else None)
        except Exception as exc:
            return s, self.warn(exc), gr.skip()
        return (s, "DICOM: " + "; ".join(result.notes),
                [str(f) for f in download_copies(s, list(result.paths))])

    def on_export_media(self, state, request: gr.Request):
        s = self.session(state, request)
        try:
            files = export_media(s)
            mp4 = [f for f in files if f.suffix == ".mp4"]
            offered = download_copies(s, mp4)
        except Exception as exc:
            return s, self.warn(exc), gr.skip()
        n_png = sum(f.suffix == ".png" for f in files)
        folder = next((f.parent.name for f in files if f.suffix == ".png"), "")
        return (s, f"exported to recordings/: {', '.join(f.name for f in mp4)} and {n_png} "
                f"PNG frames in {folder}/", [str(f) for f in offered])

    # ------------------------------------------------------------ session end

    def on_attach(self, saved_id, request: gr.Request):
        """Page load: reattach to this browser's session (a reload, a second tab) or start one.

        The session id lives in the browser's storage (``gr.BrowserState``, encrypted by
        the server); a session that expired or belongs to an earlier server is not found
        and a new one starts. Returns the session, the id to store, the status line, the
        loaded controls and the summary.
        """
        key = getattr(request, "session_hash", None)
        s = self.registry.get(saved_id, key)
        if s is None:
            s = self.registry.new(key)
            note = ("a new session" + (" (the previous one of this browser has expired)"
                                       if saved_id else ""))
            return (s, s.session_id, f"No sequence loaded ({note}).",
                    *[gr.skip()] * len(LOADED))
        log.info("session %s reattached", s.session_id[:8])
        if not s.loaded:
            return (s, s.session_id, "No sequence loaded (session reattached).",
                    *[gr.skip()] * len(LOADED))
        status = s.status()
        summary = None
        if s.running:
            status = ("**Reattached:** a run is in progress on the server; the viewer "
                      "shows its recording when it ends.  \n" + status)
            summary = "A run is in progress on the server; its summary follows when it ends."
        return (s, s.session_id, status, *loaded_updates(s, summary=summary))

    def after_attach(self, state, request: gr.Request):
        """Once the reattached viewer has the last run: the status and the summary."""
        if state is None or not state.loaded or state.closed:
            return gr.skip(), gr.skip()
        return state.status(), run_summary(state)

    def stream_attached(self, state, request: gr.Request):
        """The viewer of a reattached tab: the last run (after a run in progress), or the
        sequence; before any load, the page's own text (what to load)."""
        if state is None:
            return
        self.release_streams(request)
        yield from reattach_recording(state)

    def on_unload(self, request: gr.Request):
        """The tab was closed or reloaded: its session stays until its idle expiry, so a
        reload or another tab of the same browser reattaches to it (a run goes on)."""
        key = getattr(request, "session_hash", None)
        log.debug("tab %s closed; its session is kept until it expires", (key or "")[:8])

    def on_state_deleted(self, state) -> None:
        """Gradio dropped a tab's state: the session stays (the registry's idle expiry
        closes it), since another tab or a reload may hold it."""
