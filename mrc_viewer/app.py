"""The clinician's browser app: load a sequence, pick reference and mask, run MRC, score it.

``mrc-viewer`` (no arguments) or ``mrc-viewer app [INPUT] [--port N] [--host H]
[--no-browser] [--workdir DIR] [--max-upload-mb MB] [--session-ttl-min MIN]
[--max-runs N]`` serves a Gradio page on http://127.0.0.1 only (unless ``--host`` says
otherwise) with the Rerun web viewer embedded (``gradio_rerun``).

The work is done by plain functions of a per-tab :class:`~mrc_viewer.app_session.Session`
(:mod:`mrc_viewer.app_session`). This module lays them out (:func:`build_app`, a few short
layout functions) and connects them through :class:`AppController`, whose methods are the
Gradio callbacks: they find the tab's session, call the session function, turn an
:class:`~mrc.errors.MRCError` into a one-line warning and return the page's updates.

Isolation: the file route serves no folder of the working folder (``allowed_paths`` is
empty); a download is a copy in the session's own folder inside Gradio's upload folder
(``mrc-sessions/.gradio/mrc-<session id>/``), and :class:`UploadGuard` refuses an upload
(size, type, file name) before Gradio stores a byte of it. Gradio reads
``GRADIO_TEMP_DIR`` when the Blocks and the server are made, so :func:`build_app` points
it into the working folder first.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gradio as gr
from gradio_rerun import Rerun
from gradio_rerun.events import SelectionChange, TimelineChange, TimeUpdate

from mrc.config import DEFAULT_PRESET, PRESETS
from mrc.methods import AUTO_METHOD
from mrc_viewer import app_session as cb
from mrc_viewer import app_view

__all__ = ["AppController", "UploadGuard", "build_app", "build_parser", "main"]

log = logging.getLogger("mrc.app")

PROG = "mrc-viewer app"
_NO_CURSOR = "move the viewer's time cursor to a frame first"
_MULTIPART_SLACK = 1 << 20  # multipart headers around the files of one upload request


def build_parser() -> argparse.ArgumentParser:
    """Arguments of ``mrc-viewer app``."""
    p = argparse.ArgumentParser(prog=PROG, description="the MRC clinician app (in a browser)")
    p.add_argument("input", nargs="?", default=None,
                   help="sequence to open first (inside the working folder), or 'demo'")
    p.add_argument("--port", type=int, default=7860, help="port (default 7860)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to serve on (default 127.0.0.1: this machine only)")
    p.add_argument("--no-browser", action="store_true", help="do not open a browser tab")
    p.add_argument("--workdir", default=".",
                   help="the app's working folder: sessions, uploads and recordings/ go "
                   "there, and typed paths must be inside it (default: the current folder)")
    p.add_argument("--max-upload-mb", type=float, default=cb.DEFAULT_MAX_UPLOAD_BYTES / 1024**2,
                   help="largest upload in MiB (default 2048)")
    p.add_argument("--session-ttl-min", type=float, default=cb.DEFAULT_SESSION_TTL_S / 60,
                   help="a session idle this long (minutes) is closed and its folder "
                   "removed; reviews are kept in recordings/ (default 60)")
    p.add_argument("--max-runs", type=int, default=cb.DEFAULT_MAX_RUNS,
                   help="runs at once; further runs wait in a queue (default 2)")
    p.add_argument("--pacs-url", default="",
                   help="DICOMweb server of the 'Open from PACS' panel (default: "
                   "MRC_DICOMWEB_URL)")
    return p


def _prepare_workdir(root: Path) -> Path:
    root = root.resolve()
    (root / cb.SESSIONS_DIR / cb.GRADIO_DIR).mkdir(parents=True, exist_ok=True)
    os.environ["GRADIO_TEMP_DIR"] = str(root / cb.SESSIONS_DIR / cb.GRADIO_DIR)
    os.environ.setdefault("GRADIO_ANALYTICS_ENABLED", "False")
    os.environ.setdefault("GRADIO_TELEMETRY_ENABLED", "False")
    return root


# ---------------------------------------------------------------------------- uploads


class UploadGuard:
    """ASGI middleware: an upload is checked before Gradio stores a byte of it.

    On ``POST .../upload`` (Gradio's upload route) a declared ``Content-Length`` over the
    limit is refused at once (413); the multipart body is read part by part and a file
    name refused by :func:`~mrc_viewer.app_session.check_upload_name` (NUL, control
    characters, a path, a type the app does not read) or a body growing over the limit
    stops the upload (400 or 413): the part is never handed to Gradio, and files Gradio
    already stored from earlier parts of the same request are deleted.

    Parameters
    ----------
    app : ASGI application
    max_bytes : int
        Largest upload, all files of one request together.
    upload_dir : path
        Gradio's upload folder (where it stores parts as ``tmp*`` files).
    """

    def __init__(self, app, *, max_bytes: int, upload_dir: str | os.PathLike) -> None:
        self.app = app
        self.max_bytes = int(max_bytes)
        self.upload_dir = Path(upload_dir)

    async def __call__(self, scope, receive, send) -> None:
        if (scope["type"] != "http" or scope.get("method") != "POST"
                or not scope.get("path", "").endswith("/upload")):
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        declared = headers.get(b"content-length", b"")
        if declared.isdigit() and int(declared) > self.max_bytes + _MULTIPART_SLACK:
            await _plain_response(send, 413, _too_large(int(declared), self.max_bytes))
            return
        scanner = _PartScanner(headers.get(b"content-type", b""), self.max_bytes)
        started = time.time()

        async def guarded_receive():
            message = await receive()
            if message["type"] == "http.request" and scanner.refusal is None:
                scanner.feed(message.get("body", b""))
            return {"type": "http.disconnect"} if scanner.refusal else message

        async def guarded_send(message) -> None:
            if scanner.refusal is None:
                await send(message)

        try:
            await self.app(scope, guarded_receive, guarded_send)
        except Exception:
            if scanner.refusal is None:
                raise
        if scanner.refusal is not None:
            n = _delete_stored_parts(self.upload_dir, scanner.part_sizes, started)
            log.warning("upload refused (%s); %d stored part(s) deleted", scanner.refusal[1], n)
            await _plain_response(send, *scanner.refusal)


def _too_large(n_bytes: int, max_bytes: int) -> str:
    try:
        cb.check_upload_size(n_bytes, max_bytes)
    except cb.InputError as exc:
        return str(exc)
    return "upload: too large"


class _PartScanner:
    """Reads the part headers of a multipart body as it streams; sets ``refusal``."""

    def __init__(self, content_type: bytes, max_bytes: int) -> None:
        from python_multipart.multipart import MultipartParser, parse_options_header

        self.refusal: tuple[int, str] | None = None
        self.part_sizes: list[int] = []
        self.max_bytes = max_bytes
        self._total = 0
        self._field = self._value = b""
        self._disposition = b""
        self._parse_options = parse_options_header
        _, params = parse_options_header(content_type)
        boundary = params.get(b"boundary")
        self._parser = None if not boundary else MultipartParser(boundary, {
            "on_part_begin": self._on_part_begin,
            "on_part_data": self._on_part_data,
            "on_header_field": self._on_header_field,
            "on_header_value": self._on_header_value,
            "on_header_end": self._on_header_end,
            "on_headers_finished": self._on_headers_finished,
        })

    def feed(self, body: bytes) -> None:
        self._total += len(body)
        if self._total > self.max_bytes + _MULTIPART_SLACK:
            self.refusal = (413, _too_large(self._total, self.max_bytes))
            return  # this chunk is not parsed: the sizes are those handed on
        if self._parser is None or not body:
            return
        forwarded = list(self.part_sizes)  # what Gradio has been given of each part
        try:
            self._parser.write(body)
        except cb.InputError as exc:
            self.refusal = (400, str(exc))
            self.part_sizes = forwarded  # this chunk is not handed on
        except Exception:  # a malformed body: Gradio answers it (400)
            self._parser = None

    def _on_part_begin(self) -> None:
        self._disposition = b""
        self.part_sizes.append(0)

    def _on_part_data(self, data: bytes, start: int, end: int) -> None:
        self.part_sizes[-1] += end - start

    def _on_header_field(self, data: bytes, start: int, end: int) -> None:
        self._field += data[start:end]

    def _on_header_value(self, data: bytes, start: int, end: int) -> None:
        self._value += data[start:end]

    def _on_header_end(self) -> None:
        if self._field.lower() == b"content-disposition":
            self._disposition = self._value
        self._field = self._value = b""

    def _on_headers_finished(self) -> None:
        _, options = self._parse_options(self._disposition)
        if b"filename" in options:
            raw = options[b"filename"]
            try:
                name = raw.decode("utf-8")
            except UnicodeDecodeError:
                name = raw.decode("latin-1")
            cb.check_upload_name(name, suffixes=cb.UPLOAD_SUFFIXES)


def _delete_stored_parts(upload_dir: Path, sizes: Sequence[int], since: float) -> int:
    """Gradio's ``tmp*`` files of this request: made since ``since``, of a part's size."""
    wanted = {n for n in sizes if n > 0}  # a part refused at its name never reached Gradio
    n = 0
    for entry in os.scandir(upload_dir) if upload_dir.is_dir() else ():
        try:
            st = entry.stat()
        except OSError:
            continue
        if (entry.is_file() and entry.name.startswith("tmp") and st.st_mtime >= since - 1
                and st.st_size in wanted):
            Path(entry.path).unlink(missing_ok=True)
            n += 1
    return n


async def _plain_response(send, status: int, text: str) -> None:
    body = text.encode("utf-8")
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"text/plain; charset=utf-8"),
                            (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})


# ---------------------------------------------------------------------------- callbacks


@dataclass
class AppController:
    """The Gradio callbacks of one app: each finds the tab's session and calls
    :mod:`mrc_viewer.app_session`.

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
    registry: cb.SessionRegistry
    runs: cb.RunQueue
    max_upload_bytes: int = cb.DEFAULT_MAX_UPLOAD_BYTES
    blocks: Any = None
    pacs_url: str = ""

    # ------------------------------------------------------------ plumbing

    def session(self, state: cb.Session | None, request: gr.Request | None = None, *,
                reopen: bool = False) -> cb.Session:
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
        msg = cb.describe_error(exc)
        if not isinstance(exc, cb.MRCError):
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

    def _finish_load(self, s: cb.Session, load: Callable[[], str]):
        try:
            text = load()
        except Exception as exc:  # the loader's one-line message, never a traceback
            return (s, self.warn(exc), *[gr.skip()] * len(_LOADED))
        return (s, text, *loaded_updates(s))

    def on_demo(self, state, request: gr.Request, progress=gr.Progress()):
        s = self.session(state, request, reopen=True)
        return self._finish_load(s, lambda: cb.load_demo(s, progress=progress))

    def on_upload(self, state, files, request: gr.Request, progress=gr.Progress()):
        s = self.session(state, request, reopen=True)
        if not files:
            return (s, gr.skip(), *[gr.skip()] * len(_LOADED))
        # the component may still list an earlier upload, whose file moved into the
        # session when it was loaded: only files still in Gradio's cache are this upload
        paths = [p for p in (getattr(f, "name", f) for f in files) if Path(p).is_file()]
        if not paths:
            return (s, gr.skip(), *[gr.skip()] * len(_LOADED))

        def load() -> str:
            try:
                return cb.load_uploads(s, paths, max_bytes=self.max_upload_bytes,
                                       progress=progress)
            finally:  # moved into the session when accepted; deleted when refused
                cb.discard_uploads(self.root, paths)

        return self._finish_load(s, load)

    def on_path(self, state, text, request: gr.Request, progress=gr.Progress()):
        s = self.session(state, request, reopen=True)

        def load() -> str:
            if (text or "").strip() == "demo":
                return cb.load_demo(s, progress=progress)
            return cb.load_input(s, cb.resolve_user_path(self.root, text), progress=progress)

        return self._finish_load(s, load)

    def on_initial(self, state, text, request: gr.Request, progress=gr.Progress()):
        """The app's INPUT argument, loaded into a session that has no sequence yet."""
        if state is not None and state.loaded:
            return (state, gr.skip(), *[gr.skip()] * len(_LOADED))
        return self.on_path(state, text, request, progress)

    def on_pacs_search(self, state, url, patient_id, study_date, request: gr.Request):
        """Search the DICOMweb server: the XA/RF series, listed without identifiers."""
        s = self.session(state, request)
        try:
            rows = cb.search_pacs(url, patient_id=patient_id, study_date=study_date)
        except Exception as exc:
            return s, self.warn(exc), gr.update(choices=[], value=None)
        s.pacs_rows = {cb.series_label(r) + f" · #{i + 1}": r.spec for i, r in enumerate(rows)}
        choices = list(s.pacs_rows)
        text = (f"PACS: {len(rows)} XA/RF series found (identifiers hidden)" if rows else
                "PACS: no XA/RF series matches; widen the search")
        return s, text, gr.update(choices=choices, value=choices[0] if choices else None)

    def on_pacs_open(self, state, label, request: gr.Request, progress=gr.Progress()):
        s = self.session(state, request, reopen=True)
        spec = getattr(s, "pacs_rows", {}).get(label or "")
        if not spec:
            exc = cb.InputError("PACS: search the server and pick a series first")
            return (s, self.warn(exc), *[gr.skip()] * len(_LOADED))
        return self._finish_load(s, lambda: cb.load_pacs(s, spec, progress=progress))

    def stream_initial(self, state, request: gr.Request):
        """The preview of the INPUT argument, unless the viewer already shows this session."""
        if state is None or not state.loaded or state.view.recording_id:
            return
        yield from self.stream_preview(state, request)

    def stream_preview(self, state, request: gr.Request):
        if state is None or not state.loaded:
            return
        self.release_streams(request)
        yield from cb.preview_recording(state)

    # ------------------------------------------------------------ reference

    def on_reference(self, state, frame, request: gr.Request):
        s = self.session(state, request)
        if not s.loaded or int(frame) == s.reference:
            return (s, gr.skip(), gr.skip(), gr.skip(), gr.skip())
        try:
            text = cb.set_reference(s, frame)
        except Exception as exc:
            return (s, self.warn(exc), gr.update(value=s.reference), gr.skip(), gr.skip())
        return (s, text, gr.skip(), *mask_updates(s))

    def on_range(self, state, first, last, request: gr.Request):
        s = self.session(state, request)
        if not s.loaded:
            return (s, *[gr.skip()] * 6)
        try:
            text = cb.set_contrast_range(s, first, last)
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
        frame = cb.set_cursor(s, cb.frame_of_time(s, float(evt.payload.time)))
        # after a run the status line gives the frame's expected error; before, the status
        # of the loaded sequence stays
        status = gr.skip() if s.running or s.run is None else cb.frame_verdict(s, frame)
        return (s, status, *cursor_labels(s))

    def on_use_cursor(self, state, request: gr.Request):
        s = self.session(state, request)
        try:
            text = cb.use_cursor_as_reference(s)
        except Exception as exc:
            return (s, self.warn(exc), gr.skip(), gr.skip(), gr.skip())
        return (s, text, gr.update(value=s.reference), *mask_updates(s))

    def on_flag_cursor(self, state, request: gr.Request):
        s = self.session(state, request)
        try:
            flags = cb.toggle_flag_at_cursor(s)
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

    def _mask_call(self, s: cb.Session, fn: Callable[[cb.Session], str], *,
                   editor: bool = True):
        try:
            text = fn(s)
        except Exception as exc:
            return (s, self.warn(exc), gr.skip(), gr.skip())
        return (s, text, *mask_updates(s, editor=editor))

    def on_suggest(self, state, threshold, min_size, request: gr.Request):
        s = self.session(state, request)
        return self._mask_call(s, lambda ss: cb.suggest_mask(ss, threshold=threshold,
                                                             min_size=min_size))

    def on_overlay_click(self, state, evt: gr.SelectData, request: gr.Request):
        s = self.session(state, request)
        x, y = evt.index[0], evt.index[1]
        return self._mask_call(s, lambda ss: cb.toggle_component(ss, x, y))

    def on_viewer_select(self, state, evt: SelectionChange, request: gr.Request):
        s = self.session(state, request)
        for item in evt.payload.items:
            path = getattr(item, "entity_path", "") or ""
            pos = getattr(item, "position", None)
            if path.startswith("/reference") and pos is not None and not s.running:
                return self._mask_call(s, lambda ss, p=pos: cb.toggle_component(ss, p[0], p[1]))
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
        return self._mask_call(s, cb.undo_mask)

    def stream_mask(self, state, request: gr.Request):
        """The edited mask into the viewer's reference view (a preview only)."""
        if state is None or not state.loaded or state.running:
            return
        yield from app_view.mask_stream(state)

    def on_paint(self, state, value, request: gr.Request):
        # the editor is not an output here: updating it would reload its layer and lose
        # strokes made while the event runs
        s = self.session(state, request)
        return self._mask_call(s, lambda ss: cb.apply_painting(ss, value))[:3]

    def on_apply_paint(self, state, value, request: gr.Request):
        s = self.session(state, request)
        return self._mask_call(s, lambda ss: cb.apply_painting(ss, value, force=True))[:3]

    def on_mask_file(self, state, file, request: gr.Request):
        s = self.session(state, request)
        path = getattr(file, "name", file)

        def upload(ss: cb.Session) -> str:
            try:
                if path:
                    cb.check_upload_name(Path(path).name, suffixes=cb.MASK_SUFFIXES)
                return cb.upload_mask(ss, path)
            finally:
                if path:
                    cb.discard_uploads(self.root, [path])

        return self._mask_call(s, upload)

    # ------------------------------------------------------------ run

    def on_run_requested(self, state, request: gr.Request):
        """Before the queued run: its place in the queue, shown when it has to wait."""
        s = self.session(state, request)
        s.last_error = ""
        message = self.runs.busy_message(self.runs.request(s.session_id))
        return s, message or gr.skip()

    def on_run(self, state, method, preset, rho, n_vascular, n_nonvascular, gof,
               threshold_mm=None, compare=(), request: gr.Request = None,
               progress=gr.Progress()):
        # an empty number box may arrive as 0: both mean the policy's default threshold
        s = self.session(state, request)
        self.runs.started(s.session_id)
        handed_over = False
        try:
            cfg = cb.build_config(preset, rho_th=rho, vascular_corners=n_vascular,
                                  nonvascular_corners=n_nonvascular, gof=gof)
            self.release_streams(request)
            handed_over = True  # from here the run's thread ends its slot in the queue
            yield from cb.run_detached(
                s, method or AUTO_METHOD, cfg,
                on_progress=lambda i, n: progress(i / n, desc=f"frame {i}/{n}"),
                on_done=lambda: self.runs.finished(s.session_id),
                confidence_threshold_mm=float(threshold_mm) if threshold_mm else None,
                compare=tuple(compare or ()))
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
        return (s, f"recorded {s.run.recording.name} ({s.run.n_bytes / 1e6:.1f} MB)",
                cb.run_summary(s))

    @staticmethod
    def on_preset(preset):
        cfg = cb.build_config(preset)
        return cfg.rho_th, cfg.max_vascular_corners, cfg.max_nonvascular_corners, cfg.gof

    # ------------------------------------------------------------ view

    def on_layers(self, state, shown, style, opacity, request: gr.Request):
        """Layer toggles, roadmap style and opacity: a new blueprint, no data changed."""
        s = self.session(state, request)
        try:
            app_view.set_layers(
                s, corners="corners" in shown, flows="flows" in shown,
                gof_rejected="GOF-rejected" in shown, training="training corners" in shown,
                truth="true vessels (phantom)" in shown, style=style, opacity=float(opacity))
        except Exception as exc:
            self.warn(exc)
            return
        if s.running:
            return  # the run's stream ends with the blueprint of its start; the next toggle
        yield from app_view.view_stream(s, images=False)

    def on_window(self, state, preset, center, width, invert, request: gr.Request):
        """Window/level of the displayed frames (the data keep their full bit depth)."""
        s = self.session(state, request)
        if not s.loaded or s.running:
            return
        try:
            text = app_view.set_window(s, preset, center, width, invert=bool(invert))
        except Exception as exc:
            self.warn(exc)
            return
        gr.Info(text)
        yield from app_view.view_stream(s, images=True)

    # ------------------------------------------------------------ review

    def on_save(self, state, reviewer, grade, comment, request: gr.Request):
        s = self.session(state, request)
        try:
            js, cs = cb.save_session_review(s, reviewer, grade, comment)
        except Exception as exc:
            return s, self.warn(exc)
        return s, f"review saved: {js.name} and {cs.name}"

    def on_export(self, state, reviewer, request: gr.Request):
        s = self.session(state, request)
        try:
            files = cb.export_session(s, reviewer)
            offered = cb.download_copies(s, files)
        except Exception as exc:
            return s, self.warn(exc), gr.skip()
        return (s, "exported to recordings/: " + ", ".join(f.name for f in files),
                [str(f) for f in offered])

    def on_export_dicom(self, state, reviewer, stow, url, request: gr.Request):
        s = self.session(state, request)
        try:
            result = cb.export_dicom_objects(s, reviewer, stow_url=url if stow else None)
        except Exception as exc:
            return s, self.warn(exc), gr.skip()
        return (s, "DICOM: " + "; ".join(result.notes),
                [str(f) for f in cb.download_copies(s, list(result.paths))])

    def on_export_media(self, state, request: gr.Request):
        s = self.session(state, request)
        try:
            files = cb.export_media(s)
            mp4 = [f for f in files if f.suffix == ".mp4"]
            offered = cb.download_copies(s, mp4)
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
                    *[gr.skip()] * len(_LOADED), gr.skip())
        log.info("session %s reattached", s.session_id[:8])
        if not s.loaded:
            return (s, s.session_id, "No sequence loaded (session reattached).",
                    *[gr.skip()] * len(_LOADED), gr.skip())
        status = s.status()
        summary = cb.run_summary(s)
        if s.running:
            status = ("**Reattached:** a run is in progress on the server; the viewer "
                      "shows its recording when it ends.  \n" + status)
            summary = "A run is in progress on the server; its summary follows when it ends."
        return (s, s.session_id, status, *loaded_updates(s), summary)

    def after_attach(self, state, request: gr.Request):
        """Once the reattached viewer has the last run: the status and the summary."""
        if state is None or not state.loaded or state.closed:
            return gr.skip(), gr.skip()
        return state.status(), cb.run_summary(state)

    def stream_attached(self, state, request: gr.Request):
        """The viewer of a reattached tab: the last run (after a run in progress), or the
        sequence."""
        if state is None or not state.loaded:
            return
        self.release_streams(request)
        yield from cb.reattach_recording(state)

    def on_unload(self, request: gr.Request):
        """The tab was closed or reloaded: its session stays until its idle expiry, so a
        reload or another tab of the same browser reattaches to it (a run goes on)."""
        key = getattr(request, "session_hash", None)
        log.debug("tab %s closed; its session is kept until it expires", (key or "")[:8])

    def on_state_deleted(self, state) -> None:
        """Gradio dropped a tab's state: the session stays (the registry's idle expiry
        closes it), since another tab or a reload may hold it."""


# ---------------------------------------------------------------------------- page updates


_LOADED = ("ref_slider", "cf_first", "cf_last", "thr", "min_size", "overlay", "editor",
           "flags_box", "use_cursor_btn", "flag_btn")


def threshold_updates(s: cb.Session) -> tuple:
    """The automatic mask's threshold slider (range of the response) and minimum size."""
    resp = s.response
    lo, hi = (float(resp.image.min()), float(resp.image.max())) if resp else (0.0, 1.0)
    threshold = s.threshold if s.threshold is not None else (resp.threshold if resp else 0.5)
    return (gr.update(minimum=lo, maximum=hi, value=threshold, step=(hi - lo) / 200 or 0.001),
            gr.update(value=s.min_size))


def loaded_updates(s: cb.Session) -> tuple:
    """Values of the controls that depend on the loaded sequence (in ``_LOADED`` order)."""
    last = max(s.n_frames - 1, 1)
    return (
        gr.update(maximum=last, value=s.reference),
        gr.update(maximum=last, value=s.contrast_frames[0]),
        gr.update(maximum=last, value=s.contrast_frames[-1]),
        *threshold_updates(s),
        cb.mask_overlay(s),
        cb.editor_value(s),
        ", ".join(map(str, sorted(s.flags))) or "none",
        *cursor_labels(s),
    )


def range_values(s: cb.Session) -> tuple:
    """The first/last contrasted frame sliders at the session's training range."""
    cf = s.contrast_frames
    return gr.update(value=cf[0]), gr.update(value=cf[-1])


def cursor_labels(s: cb.Session) -> tuple:
    """The labels of the two buttons that act on the frame under the viewer's cursor."""
    if s.cursor is None:
        return (gr.update(value=f"Use the frame under the cursor as the reference "
                                f"({_NO_CURSOR})"),
                gr.update(value=f"Flag the frame under the cursor ({_NO_CURSOR})"))
    return (gr.update(value=f"Use frame {s.cursor} as the reference"),
            gr.update(value=f"Flag / unflag frame {s.cursor} 'roadmap off'"))


def mask_updates(s: cb.Session, *, editor: bool = True) -> tuple:
    """The overlay image and (unless ``editor`` is False) the mask editor."""
    return (cb.mask_overlay(s), cb.editor_value(s) if editor else gr.skip())


# ---------------------------------------------------------------------------- layout


class _Page(dict):
    """The page's components by name (``page.status`` or ``page["status"]``)."""

    __getattr__ = dict.__getitem__


def _load_tab(page: _Page) -> None:
    with gr.Tab("1 · Load"):
        page["demo_btn"] = gr.Button("Load the demo phantom", variant="primary",
                                     elem_id="load-demo")
        page["upload"] = gr.File(label="or upload a cine (DICOM, video, PNG/TIFF frames, "
                                 ".npy/.npz; several files = one folder)",
                                 file_count="multiple", elem_id="upload")
        with gr.Row():
            page["path_box"] = gr.Textbox(label="or a file/folder in the working folder",
                                          placeholder="e.g. data/run1.dcm", scale=4)
            page["path_btn"] = gr.Button("Open", scale=1)
        with gr.Accordion("or open from a PACS (DICOMweb)", open=False):
            page["pacs_url"] = gr.Textbox(page.get("pacs_default", ""),
                                          label="DICOMweb server", elem_id="pacs-url",
                                          placeholder="http://127.0.0.1:8042/dicom-web")
            with gr.Row():
                page["pacs_patient"] = gr.Textbox(label="patient ID (optional)")
                page["pacs_date"] = gr.Textbox(label="study date (YYYYMMDD or a range)")
            page["pacs_search"] = gr.Button("Search", elem_id="pacs-search")
            page["pacs_series"] = gr.Dropdown([], label="series (identifiers hidden)",
                                              elem_id="pacs-series")
            page["pacs_open"] = gr.Button("Open the series", elem_id="pacs-open")


def _reference_tab(page: _Page) -> None:
    with gr.Tab("2 · Reference"):
        page["ref_slider"] = gr.Slider(0, 1, step=1, value=0, label="reference frame",
                                       elem_id="ref-slider")
        with gr.Row():
            page["cf_first"] = gr.Slider(0, 1, step=1, value=0, label="first contrasted frame")
            page["cf_last"] = gr.Slider(0, 1, step=1, value=1, label="last contrasted frame")
        page["use_cursor_btn"] = gr.Button(
            f"Use the frame under the cursor as the reference ({_NO_CURSOR})",
            elem_id="use-cursor-reference")
        gr.Markdown("Playing, scrubbing or clicking the viewer's timeline changes nothing: "
                    "it only moves the cursor that this button acts on.")


def _mask_tab(page: _Page) -> None:
    with gr.Tab("3 · Mask"):
        with gr.Row():
            page["thr"] = gr.Slider(0, 1, value=0.5, label="threshold (automatic mask)")
            page["min_size"] = gr.Number(value=100, precision=0, minimum=0,
                                         label="minimum component size, pixels")
        page["suggest_btn"] = gr.Button("Suggest the mask again")
        page["overlay"] = gr.Image(label="mask over the reference frame: click a vessel to "
                                   "add or drop it", interactive=False, type="numpy",
                                   elem_id="mask-overlay", height=420)
        page["editor"] = gr.ImageEditor(
            label="paint (brush) or erase (eraser) the mask; it is saved on every stroke",
            type="numpy", image_mode="RGBA", format="png", sources=(), transforms=(),
            elem_id="mask-editor",
            brush=gr.Brush(colors=["#ff3c28"], color_mode="fixed", default_size=6),
            eraser=gr.Eraser(default_size=10),
            layers=gr.LayerOptions(allow_additional_layers=False, layers=["mask"]),
            canvas_size=(512, 512), height=460,
        )
        with gr.Row():
            page["apply_btn"] = gr.Button("Use the painted mask", elem_id="apply-paint")
            page["undo_btn"] = gr.Button("Undo the last mask change", elem_id="undo-mask")
        page["mask_file"] = gr.File(label="or upload a mask PNG (nonzero = vessel)",
                                    file_types=sorted(cb.MASK_SUFFIXES))


def _run_tab(page: _Page) -> None:
    with gr.Tab("4 · Run"):
        page["method"] = gr.Dropdown(
            cb.method_choices(), value=AUTO_METHOD, label="method", elem_id="method",
            info="automatic: gated (a roadmap library over the heart cycle) when the "
                 "sequence beats with the heart, MRC otherwise; the summary says which and why")
        page["compare"] = gr.CheckboxGroup(
            cb.available_methods(), value=[],
            label="side by side with (same inputs, same timeline; the method above is graded)",
            elem_id="compare")
        page["preset"] = gr.Radio(
            sorted(PRESETS), value=DEFAULT_PRESET, label="preset",
            info="robust: the default (best measured); paper: the method exactly as published",
        )
        page["rho"] = gr.Slider(0.0, 0.99, value=0.9, step=0.01,
                                label="rho_th (Pearson threshold, paper 0.9)")
        with gr.Row():
            page["nv"] = gr.Number(value=300, precision=0, minimum=1,
                                   label="vascular corners (paper 300)")
            page["nn"] = gr.Number(value=500, precision=0, minimum=1,
                                   label="non-vascular corners (paper 500)")
        page["gof"] = gr.Checkbox(value=True, label="Gaussian outlier filter (paper: on)")
        page["threshold_mm"] = gr.Number(
            value=None, minimum=0, step=0.1, elem_id="confidence-threshold",
            label="low-confidence alarm: expected error over, mm (empty or 0: 1 mm; needs "
                  "the pixel spacing)")
        page["run_btn"] = gr.Button("Run", variant="primary", elem_id="run")
        page["summary"] = gr.Markdown("No run yet.", elem_id="run-summary")


def _review_tab(page: _Page) -> None:
    with gr.Tab("5 · Score & export"):
        page["reviewer"] = gr.Textbox(label="reviewer", elem_id="reviewer")
        page["grade"] = gr.Slider(0, 5, step=0.5, value=3, label="grade 0-5 (Table III)",
                                  elem_id="grade")
        page["comment"] = gr.Textbox(label="comment (optional)", lines=2)
        page["flag_btn"] = gr.Button(f"Flag the frame under the cursor ({_NO_CURSOR})",
                                     elem_id="flag-cursor")
        page["flags_box"] = gr.Textbox(label="frames flagged 'roadmap off' (move the viewer's "
                                       "cursor to a frame, press the button above)",
                                       value="none", interactive=False, elem_id="flags")
        page["save_btn"] = gr.Button("Save the review", elem_id="save-review")
        page["export_btn"] = gr.Button("Export recording, mask and review", elem_id="export")
        with gr.Row():
            page["dicom_btn"] = gr.Button("Export DICOM (SEG, burned-in SC, review SR)",
                                          elem_id="export-dicom")
            page["stow_box"] = gr.Checkbox(value=False, label="and store them on the PACS "
                                           "(STOW-RS, the server of tab 1)")
        page["media_btn"] = gr.Button("Export the overlay as PNG frames and an MP4 cine "
                                      "(window and roadmap style as shown)",
                                      elem_id="export-media")
        page["exported"] = gr.File(label="exported files", file_count="multiple",
                                   interactive=False, elem_id="exported")


_RENDER_CHECK_JS = """
() => {
  let name = "";
  try {
    const gl = document.createElement("canvas").getContext("webgl2")
      || document.createElement("canvas").getContext("webgl");
    if (!gl) { name = "none"; }
    else {
      const ext = gl.getExtension("WEBGL_debug_renderer_info");
      name = ext ? gl.getParameter(ext.UNMASKED_RENDERER_WEBGL) : gl.getParameter(gl.RENDERER);
    }
  } catch (e) { name = "none"; }
  if (name === "none" || /swiftshader|llvmpipe|softpipe|software|basic render/i.test(name)) {
    return "**Note:** this browser renders the viewer in software (" + (name || "no GPU") +
      "): playback runs slower than the acquisition frame rate; the results are the same. " +
      "Turn on hardware acceleration in the browser, or open the exported MP4.";
  }
  return "";
}
"""
"""The page's own check of the browser's renderer (no server round trip)."""

_LAYER_CHOICES = ("corners", "flows", "GOF-rejected", "training corners",
                  "true vessels (phantom)")


def _viewer_column(page: _Page) -> None:
    page["viewer"] = Rerun(streaming=True, height=760, elem_id="viewer",
                           panel_states={"blueprint": "collapsed", "selection": "collapsed",
                                         "time": "expanded"})
    page["status"] = gr.Markdown("No sequence loaded.", elem_id="status")
    page["render_note"] = gr.Markdown("", elem_id="render-note")
    with gr.Accordion("View: layers, roadmap style, window/level (display only)", open=True):
        with gr.Row():
            page["layers"] = gr.CheckboxGroup(
                list(_LAYER_CHOICES), value=["true vessels (phantom)"], label="show",
                elem_id="layers")
            page["style"] = gr.Radio(["fill", "outline"], value="fill", label="roadmap",
                                     elem_id="roadmap-style")
            page["opacity"] = gr.Slider(0.05, 1.0, value=0.5, step=0.05,
                                        label="roadmap opacity", elem_id="opacity")
        with gr.Row():
            page["window"] = gr.Dropdown([*app_view.WINDOW_PRESETS, "custom"],
                                         value="default", label="window/level preset",
                                         elem_id="window-preset")
            page["center"] = gr.Number(value=None, label="centre (custom)", elem_id="w-center")
            page["width"] = gr.Number(value=None, label="width (custom)", elem_id="w-width")
            page["invert"] = gr.Checkbox(value=False, label="invert", elem_id="invert")


_INTRO = ("## MRC · vascular respiratory motion compensation (dynamic roadmaps)\n"
          "1 load a sequence · 2 check the reference frame and the contrasted frames · "
          "3 check the vessel mask · 4 run · 5 grade it and export. "
          "Served on this machine only; files stay in the app's working folder.")


def _layout(page: _Page) -> None:
    gr.Markdown(_INTRO)
    with gr.Row():
        with gr.Column(scale=2, min_width=420):
            _load_tab(page)
            _reference_tab(page)
            _mask_tab(page)
            _run_tab(page)
            _review_tab(page)
        with gr.Column(scale=3):
            _viewer_column(page)


# ---------------------------------------------------------------------------- events


def _wire_load(p: _Page, ctl: AppController, initial_input: str | None) -> None:
    loaded = dict(outputs=[p.state, p.status, *(p[k] for k in _LOADED)])
    preview = dict(fn=ctl.stream_preview, inputs=[p.state], outputs=[p.viewer])
    p.demo_btn.click(ctl.on_demo, [p.state], **loaded).then(**preview)
    (p.upload.upload(ctl.on_upload, [p.state, p.upload], **loaded)
     .then(lambda: gr.update(value=None), None, [p.upload], queue=False)  # ready for the next
     .then(**preview))
    p.path_btn.click(ctl.on_path, [p.state, p.path_box], **loaded).then(**preview)
    p.path_box.submit(ctl.on_path, [p.state, p.path_box], **loaded).then(**preview)
    p.pacs_search.click(ctl.on_pacs_search, [p.state, p.pacs_url, p.pacs_patient, p.pacs_date],
                        [p.state, p.status, p.pacs_series])
    p.pacs_open.click(ctl.on_pacs_open, [p.state, p.pacs_series], **loaded).then(**preview)
    p.demo.load(None, None, [p.render_note], js=_RENDER_CHECK_JS)
    attached = (p.demo.load(ctl.on_attach, [p.saved_id],
                            [p.state, p.saved_id, p.status, *(p[k] for k in _LOADED),
                             p.summary])
                .then(ctl.stream_attached, [p.state], [p.viewer])
                .then(ctl.after_attach, [p.state], [p.status, p.summary]))
    if initial_input:
        start = gr.Textbox(initial_input, visible=False)
        (attached.then(ctl.on_initial, [p.state, start], **loaded)
         .then(ctl.stream_initial, [p.state], [p.viewer]))


def _wire_reference(p: _Page, ctl: AppController) -> None:
    always = dict(trigger_mode="always_last")
    sync = dict(fn=ctl.sync_threshold, inputs=[p.state], outputs=[p.thr, p.min_size])
    p.ref_slider.change(ctl.on_reference, [p.state, p.ref_slider],
                        [p.state, p.status, p.ref_slider, p.overlay, p.editor],
                        **always).then(**sync)
    for slider in (p.cf_first, p.cf_last):
        slider.release(ctl.on_range, [p.state, p.cf_first, p.cf_last],
                       [p.state, p.status, p.cf_first, p.cf_last, p.ref_slider, p.overlay,
                        p.editor], **always).then(**sync)
    p.viewer.time_update(ctl.on_time, [p.state],
                         [p.state, p.status, p.use_cursor_btn, p.flag_btn], **always)
    p.use_cursor_btn.click(ctl.on_use_cursor, [p.state],
                           [p.state, p.status, p.ref_slider, p.overlay, p.editor]).then(**sync)
    p.flag_btn.click(ctl.on_flag_cursor, [p.state], [p.state, p.status, p.flags_box])
    p.viewer.timeline_change(ctl.on_timeline, [p.state], [p.state], **always)
    p.viewer.play(ctl.on_play, [p.state], [p.state], **always)
    p.viewer.pause(ctl.on_pause, [p.state], [p.state], **always)


def _wire_mask(p: _Page, ctl: AppController) -> None:
    mask_out = [p.state, p.status, p.overlay, p.editor]
    suggest = [p.state, p.thr, p.min_size]
    refresh = dict(fn=ctl.stream_mask, inputs=[p.state], outputs=[p.viewer])
    sync = dict(fn=ctl.sync_threshold, inputs=[p.state], outputs=[p.thr, p.min_size])
    p.suggest_btn.click(ctl.on_suggest, suggest, mask_out).then(**sync).then(**refresh)
    p.thr.release(ctl.on_suggest, suggest, mask_out, trigger_mode="always_last").then(**refresh)
    p.min_size.submit(ctl.on_suggest, suggest, mask_out).then(**refresh)
    p.overlay.select(ctl.on_overlay_click, [p.state], mask_out).then(**refresh)
    p.viewer.selection_change(ctl.on_viewer_select, [p.state], mask_out,
                              trigger_mode="always_last").then(**refresh)
    paint_out = [p.state, p.status, p.overlay]
    p.editor.input(ctl.on_paint, [p.state, p.editor], paint_out, trigger_mode="always_last",
                   show_progress="hidden").then(**refresh)
    p.apply_btn.click(ctl.on_apply_paint, [p.state, p.editor], paint_out).then(**refresh)
    p.mask_file.upload(ctl.on_mask_file, [p.state, p.mask_file], mask_out).then(**refresh)
    p.undo_btn.click(ctl.on_undo_mask, [p.state], mask_out).then(**sync).then(**refresh)


def _wire_run(p: _Page, ctl: AppController) -> None:
    settings = [p.method, p.preset, p.rho, p.nv, p.nn, p.gof, p.threshold_mm, p.compare]
    (p.run_btn.click(ctl.on_run_requested, [p.state], [p.state, p.status], queue=False)
     .then(ctl.on_run, [p.state, *settings], [p.viewer], concurrency_limit=ctl.runs.limit,
           concurrency_id="run")
     .then(ctl.after_run, [p.state], [p.state, p.status, p.summary]))
    p.preset.change(ctl.on_preset, [p.preset], [p.rho, p.nv, p.nn, p.gof])


def _wire_view(p: _Page, ctl: AppController) -> None:
    layers = dict(fn=ctl.on_layers, inputs=[p.state, p.layers, p.style, p.opacity],
                  outputs=[p.viewer], trigger_mode="always_last")
    p.layers.input(**layers)
    p.style.input(**layers)
    p.opacity.release(**layers)
    window = dict(fn=ctl.on_window, inputs=[p.state, p.window, p.center, p.width, p.invert],
                  outputs=[p.viewer], trigger_mode="always_last")
    p.window.input(**window)
    p.invert.input(**window)
    p.center.submit(**window)
    p.width.submit(**window)


def _wire_review(p: _Page, ctl: AppController) -> None:
    p.save_btn.click(ctl.on_save, [p.state, p.reviewer, p.grade, p.comment],
                     [p.state, p.status])
    p.export_btn.click(ctl.on_export, [p.state, p.reviewer], [p.state, p.status, p.exported])
    p.dicom_btn.click(ctl.on_export_dicom, [p.state, p.reviewer, p.stow_box, p.pacs_url],
                      [p.state, p.status, p.exported])
    p.media_btn.click(ctl.on_export_media, [p.state], [p.state, p.status, p.exported])


def build_app(root: str | os.PathLike = ".", *,
              max_upload_bytes: int = cb.DEFAULT_MAX_UPLOAD_BYTES,
              initial_input: str | None = None,
              session_ttl_s: float = cb.DEFAULT_SESSION_TTL_S,
              max_runs: int = cb.DEFAULT_MAX_RUNS, pacs_url: str = "") -> gr.Blocks:
    """The Gradio Blocks of the app, serving sessions under ``root``.

    ``session_ttl_s``: a session idle this long is closed (folder removed, reviews kept);
    ``max_runs``: runs at once, the others wait in Gradio's queue; ``pacs_url``: the
    DICOMweb server the "Open from PACS" panel shows (default ``MRC_DICOMWEB_URL``). The
    returned Blocks carries ``mrc_root``, ``mrc_controller`` and ``mrc_launch_kwargs`` (what
    :meth:`gradio.Blocks.launch` needs for the isolation: no allowed paths, the upload
    guard, the upload size limit).
    """
    root = _prepare_workdir(Path(root))
    runs = cb.RunQueue(max_runs)
    registry = cb.SessionRegistry(root, ttl_s=session_ttl_s,
                                  on_close=lambda s: runs.finished(s.session_id))
    ctl = AppController(root=root, registry=registry, runs=runs,
                        max_upload_bytes=int(max_upload_bytes))
    page = _Page()
    if not pacs_url:
        from mrc.pacs.dicomweb import configured_server

        pacs_url = configured_server() or ""
    ctl.pacs_url = page["pacs_default"] = pacs_url
    # Gradio's cache (uploads, images and files sent to the page) is emptied of files
    # older than the session time-to-live, as often as the sweeper runs
    cache_every = int(max(60.0, min(session_ttl_s / 4, 3600.0)))
    with gr.Blocks(title="MRC: dynamic roadmaps",
                   delete_cache=(cache_every, int(session_ttl_s))) as demo:
        page["demo"] = demo
        page["state"] = gr.State(None, delete_callback=ctl.on_state_deleted)
        page["saved_id"] = gr.BrowserState(None, storage_key="mrc-session")
        _layout(page)
        _wire_load(page, ctl, initial_input)
        _wire_reference(page, ctl)
        _wire_mask(page, ctl)
        _wire_run(page, ctl)
        _wire_view(page, ctl)
        _wire_review(page, ctl)
        demo.unload(ctl.on_unload)
    ctl.blocks = demo
    demo.mrc_root = root
    demo.mrc_controller = ctl
    demo.mrc_launch_kwargs = _launch_kwargs(root, int(max_upload_bytes))
    return demo


def _launch_kwargs(root: Path, max_upload_bytes: int) -> dict:
    from starlette.middleware import Middleware

    from mrc_viewer._privacy import csp_middleware

    upload_dir = root / cb.SESSIONS_DIR / cb.GRADIO_DIR
    return dict(
        max_file_size=max_upload_bytes, allowed_paths=[], show_error=False, footer_links=[],
        app_kwargs={"middleware": [Middleware(UploadGuard, max_bytes=max_upload_bytes,
                                              upload_dir=upload_dir), csp_middleware()]},
    )


def serve(app: gr.Blocks, *, host: str = "127.0.0.1", port: int = 7860,
          open_browser: bool = False, block: bool = True) -> gr.Blocks:
    """Start the sweeper and the server of a :func:`build_app` Blocks."""
    app.mrc_controller.registry.start()
    app.launch(server_name=host, server_port=port, inbrowser=open_browser,
               prevent_thread_lock=not block, **app.mrc_launch_kwargs)
    return app


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``mrc-viewer app``; returns the exit code."""
    args = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    if not 0 < args.port < 65536:
        print(f"{PROG}: error: --port: expected 1..65535, got {args.port}", file=sys.stderr)
        return 2
    for flag, value in (("--session-ttl-min", args.session_ttl_min),
                        ("--max-runs", args.max_runs), ("--max-upload-mb", args.max_upload_mb)):
        if not value > 0:
            print(f"{PROG}: error: {flag}: expected a number > 0, got {value}",
                  file=sys.stderr)
            return 2
    root = Path(args.workdir)
    if not root.is_dir():
        print(f"{PROG}: error: --workdir: {root} is not a folder", file=sys.stderr)
        return 1
    if args.input and args.input != "demo":
        try:
            cb.resolve_user_path(root, args.input)
        except cb.MRCError as exc:
            print(f"{PROG}: error: {exc}", file=sys.stderr)
            return 1
    max_bytes = int(args.max_upload_mb * 1024**2)
    logging.basicConfig(level=logging.INFO, format=f"{PROG}: %(message)s")
    app = build_app(root, max_upload_bytes=max_bytes, initial_input=args.input,
                    session_ttl_s=args.session_ttl_min * 60, max_runs=args.max_runs,
                    pacs_url=args.pacs_url)
    app.queue(default_concurrency_limit=2)
    serve(app, host=args.host, port=args.port, open_browser=not args.no_browser)
    return 0


if __name__ == "__main__":
    sys.exit(main())
