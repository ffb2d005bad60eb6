"""The clinician app's state and callbacks, as plain Python (no Gradio, no browser).

One :class:`Session` per browser tab, each with its own working folder under
``<app folder>/mrc-sessions/<id>/`` (``id``: 32 random hex digits, never shown to another
session). Every callback takes the session and plain values, changes the session, and
returns what the page shows; user mistakes raise :class:`mrc.errors.MRCError` with a
one-line message (the layout in :mod:`mrc_viewer.app` shows it as a warning). Nothing
painted is lost: every mask edit is saved atomically to ``mask.png`` in the session folder,
and the previous mask to ``mask-history/``.

Around the sessions: :class:`SessionRegistry` closes sessions (their folder removed, their
memory released; saved reviews kept in ``recordings/``) when the tab goes or after an idle
time; :class:`RunQueue` says where a run stands when all run slots are taken;
:class:`ViewerEventGate` tells a click on the viewer's timeline from the viewer's own time
changes; :func:`check_upload_name` and :func:`check_upload_size` vet an upload before it is
stored.

Convention: images ``[row, col]``; clicked positions ``(x, y)`` pixels, origin top-left.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import shutil
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from rerun import bindings as _rr_bindings
from scipy import ndimage

from mrc import auto
from mrc.cardiac import CardiacPhase, cardiac_phase, cycle_note
from mrc.config import MRCConfig
from mrc.errors import InputError, MRCError, SequenceError
from mrc.inputs import build_config, save_mask, truth_beside
from mrc.io import check_mask, load_mask, load_sequence
from mrc.io.images import IMAGE_EXTENSIONS, VIDEO_EXTENSIONS
from mrc.io.paths import display_text
from mrc.methods import AUTO_METHOD, resolve_method
from mrc.pipeline import METHODS, atomic_write, confidence_policy, validate_run_spec
from mrc_viewer.app_view import ViewSettings, shown
from mrc_viewer.recording import RunRecorder, RunSummary
from mrc_viewer.review import Review, review_paths, save_review
from mrc_viewer.sinks import APPLICATION_ID, abort_partial, finish_partial, partial_path

__all__ = [
    "DEFAULT_MAX_RUNS",
    "DEFAULT_MAX_UPLOAD_BYTES",
    "DEFAULT_SESSION_TTL_S",
    "MASK_SUFFIXES",
    "UPLOAD_SUFFIXES",
    "RunOutcome",
    "RunQueue",
    "Session",
    "SessionRegistry",
    "ViewerEventGate",
    "apply_painting",
    "available_methods",
    "build_config",
    "check_upload_name",
    "check_upload_size",
    "confidence_line",
    "describe_error",
    "discard_uploads",
    "download_copies",
    "editor_value",
    "export_dicom_objects",
    "export_media",
    "export_session",
    "frame_of_time",
    "frame_verdict",
    "load_demo",
    "load_input",
    "load_pacs",
    "load_uploads",
    "mask_overlay",
    "method_choices",
    "new_session",
    "preview_recording",
    "reattach_recording",
    "release_session",
    "resolve_user_path",
    "run_detached",
    "run_live",
    "save_session_review",
    "search_pacs",
    "series_label",
    "set_contrast_range",
    "set_cursor",
    "set_reference",
    "suggest_mask",
    "toggle_component",
    "toggle_flag",
    "toggle_flag_at_cursor",
    "undo_mask",
    "upload_mask",
    "use_cursor_as_reference",
]

log = logging.getLogger("mrc.app")

DEFAULT_MAX_UPLOAD_BYTES = 2 * 1024**3
DEFAULT_SESSION_TTL_S = 3600.0
DEFAULT_MAX_RUNS = 2
SESSIONS_DIR = "mrc-sessions"
GRADIO_DIR = ".gradio"  # Gradio's upload and output cache, inside SESSIONS_DIR
REVIEWS_KEPT_DIR = "reviews-of-closed-sessions"  # under recordings/
_MASK_RGBA = (255, 60, 40, 255)
_DICOM_SUFFIXES = frozenset({".dcm", ".dicom", ".dic", ".ima"})
UPLOAD_SUFFIXES = frozenset(
    _DICOM_SUFFIXES | {".npy", ".npz"} | IMAGE_EXTENSIONS | VIDEO_EXTENSIONS | {""})
"""File name endings an upload may have ("" is a DICOM file without an extension)."""
MASK_SUFFIXES = frozenset({".png", ".tif", ".tiff"})
"""File name endings a mask upload may have."""


@dataclass
class RunOutcome:
    """What one run in the app produced.

    ``expected_error`` (T,) is each frame's expected error in ``confidence_unit`` (mm, px
    without pixel spacing; NaN where undefined: lost frames, the expected error off);
    ``low_confidence`` (T,) the run loop's alarm (a fallback tier, or the expected error
    over the threshold) with its ``confidence_reason``; ``live`` (T,) the frames the
    method predicted. ``mask_file`` is the vessel mask the run used, saved as PNG when it
    started: the export copies this file. ``warnings`` are the engine's warnings during
    the run (shown in the summary); ``recording_id`` the Rerun recording it streamed.
    ``method`` is the method the run used: for the automatic choice, the one it resolved to
    (:func:`mrc.methods.resolve_method`), and ``method_note`` says which and why (``""``
    for a method chosen by name).
    """

    method: str
    recording: Path
    masks: np.ndarray
    lost: np.ndarray
    summary: RunSummary
    fps: float
    n_bytes: int
    expected_error: np.ndarray | None = None
    low_confidence: np.ndarray | None = None
    confidence_reason: np.ndarray | None = None
    live: np.ndarray | None = None
    mask_file: Path | None = None
    warnings: tuple[str, ...] = ()
    recording_id: str = ""
    compared: tuple[str, ...] = ()
    results: dict[str, Any] = field(default_factory=dict)  # method -> mrc.run.RunResult
    method_note: str = ""

    @property
    def methods(self) -> tuple[str, ...]:
        """Every method of the run, the graded one first (side by side in the viewer)."""
        return (self.method, *self.compared)

    @property
    def confidence(self):
        """The method's :class:`~mrc_viewer.recording.MethodSummary` (counts, threshold)."""
        return self.summary.methods[0]

    @property
    def accuracy(self):
        """MD and R of the live frames (phantom only), or None."""
        return self.summary.methods[0].accuracy


@dataclass
class ViewerEventGate:
    """Tells a click on the viewer's timeline from the viewer's own time changes.

    The embedded viewer reports a ``time_update`` when the user clicks its timeline, but
    also when it opens a recording (the cursor is placed) and while it catches up with
    streamed data, sometimes seconds late. A recording streamed into the viewer opens a new
    generation (:meth:`begin`, :meth:`end`). An event is taken as a click only when it
    comes from the recording of the current generation, that recording is no longer
    streaming, the viewer has already reported it once (its first event places the
    cursor), and no other event of it arrived within ``settle_s`` (the viewer catching up
    sends bursts; each event pushes the settling time on).
    """

    settle_s: float = 2.0
    generation: int = 0
    recording_id: str = ""
    streaming: bool = False
    seen: bool = False
    quiet_until: float = 0.0

    def begin(self, recording_id: str) -> int:
        """A new recording streams into the viewer; returns its generation."""
        self.generation += 1
        self.recording_id = recording_id
        self.streaming, self.seen, self.quiet_until = True, False, float("inf")
        return self.generation

    def end(self, generation: int, *, now: float | None = None) -> None:
        """The stream of ``generation`` is complete (an older generation changes nothing)."""
        if generation == self.generation:
            self.streaming = False
            self.quiet_until = (time.monotonic() if now is None else now) + self.settle_s

    def accept(self, recording_id: str | None, *, now: float | None = None) -> str:
        """Why an event of ``recording_id`` is not a click, or "" when it is one."""
        now = time.monotonic() if now is None else now
        if recording_id and self.recording_id and recording_id != self.recording_id:
            return "from an earlier recording"
        if self.streaming:
            self.seen = True
            return "while the recording streams in"
        if not self.seen:
            self.seen = True
            self.quiet_until = max(self.quiet_until, now + self.settle_s)
            return "the viewer opening the recording"
        if now < self.quiet_until:
            self.quiet_until = now + self.settle_s
            return "the viewer catching up"
        return ""


@dataclass
class Session:
    """State of one browser tab."""

    root: Path
    workdir: Path
    session_id: str = ""
    seq: Any = None
    display: np.ndarray | None = None
    truth: Any = None
    phase: auto.ContrastPhase | None = None
    cardiac: CardiacPhase | None = None  # of the loaded sequence (mode auto)
    cardiac_error: str = ""  # why it could not be estimated ("" when it was)
    contrast_frames: tuple[int, ...] = ()
    reference: int = 0
    fov_mask: np.ndarray | None = None
    response: auto.VesselResponse | None = None
    threshold: float | None = None
    min_size: int = 100
    mask: np.ndarray | None = None
    mask_source: str = ""
    mask_edits: int = 0
    mask_undo: list = field(default_factory=list)  # (mask, source) before each change
    editor_sent: list[bytes] = field(default_factory=list)  # masks given to the editor
    notes: list[str] = field(default_factory=list)
    run: RunOutcome | None = None
    flags: set[int] = field(default_factory=set)
    running: bool = False
    playing: bool = False
    timeline: str = "frame"
    gate: ViewerEventGate = field(default_factory=ViewerEventGate)
    cursor: int | None = None  # the frame under the viewer's time cursor (never an input)
    source: str = ""  # what the sequence was loaded from (a path, or a dicomweb: address)
    pacs_rows: dict[str, str] = field(default_factory=dict)  # listed series: label -> spec
    view: ViewSettings = field(default_factory=ViewSettings)  # display only
    last_error: str = ""
    last_used: float = field(default_factory=time.time)
    closed: str = ""  # why the session was closed ("" while it is open)

    @property
    def loaded(self) -> bool:
        return self.seq is not None

    @property
    def n_frames(self) -> int:
        return 0 if self.seq is None else int(self.seq.frames.shape[0])

    @property
    def mask_path(self) -> Path:
        return self.workdir / "mask.png"

    @property
    def downloads(self) -> Path:
        """This session's files for the browser (inside Gradio's upload folder)."""
        return self.root / SESSIONS_DIR / GRADIO_DIR / f"mrc-{self.session_id}"

    def touch(self) -> None:
        """Mark the session used now (idle expiry counts from here)."""
        self.last_used = time.time()

    def require_loaded(self) -> None:
        if self.closed:
            raise InputError(f"this session was closed ({self.closed}): load the sequence "
                             "again to start a new one")
        if self.seq is None:
            raise InputError("no sequence loaded: load a file, a folder or the demo first")

    def status(self) -> str:
        """A short markdown description of the session."""
        if self.seq is None:
            return "No sequence loaded."
        t, h, w = self.seq.frames.shape
        fps = self.fps
        cf = self.contrast_frames
        lines = [
            f"**{self.seq.name}**: {t} frames of {w}x{h}"
            + (f" at {fps:.1f} frames/s" if fps else " (frame rate unknown)"),
            f"contrasted (training) frames {cf[0]}-{cf[-1]}; reference frame {self.reference}"
            if cf else "no contrasted frames",
        ]
        if self.phase is not None:
            lines.append(_score_line(self.phase, cf))
        lines.extend(self.cardiac_notes(markdown=True))
        if self.mask is not None:
            lines.append(f"vessel mask: {int(self.mask.sum())} pixels ({self.mask_source}), "
                         f"{self.mask.mean():.1%} of the image")
            warning = auto.mask_area_note(self.mask, self.fov_mask)
            if warning:
                lines.append(f"**warning:** {warning}")
        return "  \n".join(lines)

    def cardiac_notes(self, *, markdown: bool = False) -> list[str]:
        """The cardiac phase's note and, when the contrasted frames leave part of the heart
        cycle without a roadmap, the warning (:func:`mrc.cardiac.cycle_note`)."""
        if self.cardiac is None:
            return [self.cardiac_error] if self.cardiac_error else []
        notes = [self.cardiac.note]
        gap = cycle_note(self.cardiac, self.contrast_frames) if self.contrast_frames else ""
        if gap:
            notes.append(f"{'**warning:**' if markdown else 'warning:'} {gap}")
        return notes

    @property
    def fps(self) -> float | None:
        ft = None if self.seq is None else self.seq.frame_time_ms
        if ft is None:
            return None
        ft = float(np.median(ft)) if isinstance(ft, np.ndarray) else float(ft)
        return 1000.0 / ft if ft > 0 else None


def _score_line(phase: auto.ContrastPhase, chosen: tuple[int, ...]) -> str:
    """The per-frame contrast score as a one-line sparkline, chosen frames marked."""
    bars = " ▁▂▃▄▅▆▇█"
    score = np.asarray(phase.energy, float)
    top = float(score.max()) or 1.0
    chosen_set = set(chosen)
    spark = "".join(bars[min(8, int(8 * v / top + 0.5))] for v in score)
    marks = "".join("^" if i in chosen_set else "·" for i in range(score.size))
    return (f"contrast score per frame (why these frames; threshold {phase.threshold:.3g}):"
            f"  \n`{spark}`  \n`{marks}`")


def new_session(root: str | os.PathLike) -> Session:
    """A fresh session with its own working folder ``root/mrc-sessions/<id>/``.

    ``id`` is 32 random hex digits (``uuid4``): the folder name cannot be guessed from
    another session.
    """
    root = Path(root).resolve()
    session_id = uuid.uuid4().hex
    workdir = root / SESSIONS_DIR / session_id
    workdir.mkdir(parents=True)
    return Session(root=root, workdir=workdir, session_id=session_id)


def release_session(session: Session, reason: str) -> None:
    """Close ``session``: drop its arrays and remove its folder (reviews are kept).

    Reviews saved in the session folder are moved to
    ``<root>/recordings/reviews-of-closed-sessions/`` first: a clinician's grading is never
    removed. Called by :class:`SessionRegistry`; a running session is closed by its run
    when the run ends.
    """
    session.closed = reason
    session.seq = session.display = session.truth = session.phase = None
    session.fov_mask = session.response = session.mask = session.run = None
    session.editor_sent, session.mask_undo = [], []
    _keep_reviews(session.workdir, session.root / "recordings" / REVIEWS_KEPT_DIR)
    for folder in (session.workdir, session.downloads):
        _remove_tree(folder)


def _keep_reviews(folder: Path, dest: Path) -> None:
    for src in sorted(folder.glob("*.review-*")) if folder.is_dir() else ():
        target = dest / f"{folder.name}-{src.name}"
        try:
            atomic_write(target, lambda tmp, src=src: shutil.copyfile(src, tmp))
        except OSError as exc:  # the folder stays: nothing graded is lost
            raise InputError(f"{src}: could not keep the review in {dest} ({exc}); the "
                             "session folder is left in place") from exc


def _remove_tree(folder: Path) -> None:
    if folder.is_dir():
        shutil.rmtree(folder, onerror=lambda _f, p, exc: log.warning(
            "could not remove %s: %s", p, exc[1]))


class SessionRegistry:
    """The open sessions of the app, closed when the tab goes or after ``ttl_s`` idle.

    :meth:`sweep` (at start-up and every ``ttl_s / 4``, at most 60 s, by :meth:`start`)
    closes sessions idle for longer than ``ttl_s`` and removes session folders no open
    session owns (left by an earlier server) once they are older than ``ttl_s``, and
    Gradio's temporary upload files abandoned for longer than ``ttl_s``. A session is
    closed with :func:`release_session`; one whose run is in progress is closed when the
    run ends.

    Parameters
    ----------
    root : path
        The app's working folder.
    ttl_s : float
        Idle time (seconds since a callback last used the session) after which a session
        is closed; > 0.
    on_close : callable or None
        Called with each session as it is closed (e.g. to take it out of a run queue).
    """

    def __init__(self, root: str | os.PathLike, *, ttl_s: float = DEFAULT_SESSION_TTL_S,
                 on_close: Callable[[Session], None] | None = None) -> None:
        if not ttl_s > 0:
            raise InputError(f"session_ttl_s: expected a time > 0 seconds, got {ttl_s}")
        self.root = Path(root).resolve()
        self.ttl_s = float(ttl_s)
        self.on_close = on_close
        self._sessions: dict[str, Session] = {}  # by session id
        self._by_key: dict[str, str] = {}  # browser key (Gradio session hash) -> id
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def sessions_dir(self) -> Path:
        return self.root / SESSIONS_DIR

    def new(self, key: str | None = None) -> Session:
        """A new session, owned by the browser ``key`` (a tab) when given."""
        session = new_session(self.root)
        with self._lock:
            self._sessions[session.session_id] = session
            if key:
                self._by_key[key] = session.session_id
        return session

    def open_sessions(self) -> list[Session]:
        with self._lock:
            return list(self._sessions.values())

    def get(self, session_id: str | None, key: str | None = None) -> Session | None:
        """The open session ``session_id`` (a reload or a second tab reattaching), now also
        owned by the browser ``key``; None when there is none (closed, expired, unknown)."""
        if not isinstance(session_id, str) or not session_id:
            return None
        with self._lock:
            session = self._sessions.get(session_id)
            if session is not None and key:
                self._by_key[key] = session_id
        if session is None or session.closed:
            return None
        session.touch()
        return session

    def close(self, session: Session | None, reason: str) -> None:
        """Close ``session`` now, or when its run ends if one is in progress."""
        if session is None or session.closed:
            return
        with self._lock:
            self._sessions.pop(session.session_id, None)
            for key in [k for k, v in self._by_key.items() if v == session.session_id]:
                del self._by_key[key]
        if self.on_close is not None:
            self.on_close(session)
        if session.running:
            session.closed = f"pending: {reason}"  # the run closes it (run_live)
            return
        release_session(session, reason)
        log.info("session %s closed (%s)", session.session_id[:8], reason)

    def close_key(self, key: str, reason: str) -> None:
        """Close the session of the browser ``key`` (its tab was closed)."""
        with self._lock:
            sid = self._by_key.get(key)
            session = self._sessions.get(sid) if sid else None
        self.close(session, reason)

    def sweep(self, *, now: float | None = None) -> list[Path]:
        """Close idle sessions, remove stale folders; returns what was removed."""
        now = time.time() if now is None else now
        removed = []
        for session in self.open_sessions():
            if not session.running and now - session.last_used > self.ttl_s:
                self.close(session, f"idle for more than {self.ttl_s / 60:.0f} min")
                removed.append(session.workdir)
        with self._lock:
            live = set(self._sessions)
        if self.sessions_dir.is_dir():
            for folder in self.sessions_dir.iterdir():
                if (folder.name in live or folder.name.startswith(".") or not folder.is_dir()
                        or now - _newest_mtime(folder) <= self.ttl_s):
                    continue
                _keep_reviews(folder, self.root / "recordings" / REVIEWS_KEPT_DIR)
                _remove_tree(folder)
                removed.append(folder)
        removed += self._sweep_gradio(live, now)
        return removed

    def _sweep_gradio(self, live: set[str], now: float) -> list[Path]:
        """Abandoned download folders and upload files in Gradio's folder."""
        gradio = self.sessions_dir / GRADIO_DIR
        removed = []
        for entry in gradio.iterdir() if gradio.is_dir() else ():
            if entry.name.startswith("mrc-"):
                stale = entry.name[4:] not in live
            else:  # Gradio's own: uploads (refused ones included) and cached outputs
                stale = now - _newest_mtime(entry) > self.ttl_s
            if stale:
                if entry.is_dir():
                    _remove_tree(entry)
                else:
                    entry.unlink(missing_ok=True)
                removed.append(entry)
        return removed

    def start(self) -> None:
        """Sweep now, then every ``ttl_s / 4`` (at most 60 s) in a daemon thread."""
        self.sweep()
        if self._thread is None:
            self._thread = threading.Thread(target=self._sweep_forever, name="mrc-sweeper",
                                            daemon=True)
            self._thread.start()

    def stop(self) -> None:
        """Stop the sweeper thread."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None

    def _sweep_forever(self) -> None:
        while not self._stop.wait(min(self.ttl_s / 4, 60.0)):
            try:
                self.sweep()
            except Exception:  # the sweeper must outlive one bad folder
                log.exception("session sweep failed")


def _newest_mtime(path: Path) -> float:
    newest = path.stat().st_mtime
    if path.is_dir():
        for p in path.rglob("*"):
            with contextlib.suppress(OSError):
                newest = max(newest, p.stat().st_mtime)
    return newest


class RunQueue:
    """At most ``limit`` runs at once; where a waiting run stands.

    The layout lets Gradio's queue hold the runs over the limit (a concurrency limit on
    the run event); this class keeps the same order so the page can say "position k".

    Parameters
    ----------
    limit : int
        Runs at once, >= 1.
    """

    def __init__(self, limit: int = DEFAULT_MAX_RUNS) -> None:
        if isinstance(limit, bool) or not isinstance(limit, int) or limit < 1:
            raise InputError(f"max_runs: expected an integer >= 1, got {limit!r}")
        self.limit = limit
        self._running: list[str] = []
        self._waiting: list[str] = []
        self._lock = threading.Lock()

    def request(self, key: str) -> int:
        """``key`` asks for a run: 0 if it starts at once, else its position k >= 1."""
        with self._lock:
            if key not in self._waiting and key not in self._running:
                self._waiting.append(key)
            return self._position(key)

    def _position(self, key: str) -> int:
        if key not in self._waiting:
            return 0
        free = self.limit - len(self._running)
        return max(0, self._waiting.index(key) + 1 - free)

    def position(self, key: str) -> int:
        with self._lock:
            return self._position(key)

    def started(self, key: str) -> None:
        with self._lock:
            if key in self._waiting:
                self._waiting.remove(key)
            if key not in self._running:
                self._running.append(key)

    def finished(self, key: str) -> None:
        """``key``'s run ended (or it will not run: its tab was closed)."""
        with self._lock:
            for group in (self._waiting, self._running):
                if key in group:
                    group.remove(key)

    @property
    def running(self) -> int:
        return len(self._running)

    def busy_message(self, position: int) -> str:
        """The page's line for a run at ``position`` (0: it starts now)."""
        if position <= 0:
            return ""
        return (f"**Busy:** {self.running} runs in progress (at most {self.limit} at once); "
                f"your run is position {position} in the queue and starts when one ends.")


_CONTROL = re.compile(r"[\x00-\x1f\x7f]")


def check_upload_name(name: str, *, suffixes: frozenset[str] = UPLOAD_SUFFIXES) -> str:
    """The file name of an upload, refused when unsafe or of a type the app cannot read.

    Refused: an empty name, a NUL byte or another control character, a path (``/``,
    ``\\``, ``..``) and endings not in ``suffixes``. Returns the name unchanged (it is made
    safe for the disk when stored: leading dots and other characters replaced).
    """
    shown = repr(name)[:80]
    if not name or not name.strip():
        raise InputError("upload: the file has no name; give it one (e.g. run1.dcm)")
    if _CONTROL.search(name):
        raise InputError(f"upload: the file name {shown} holds a NUL byte or a control "
                         "character; rename the file")
    if "/" in name or "\\" in name or name in (".", ".."):
        raise InputError(f"upload: the file name {shown} is a path; upload the file "
                         "itself, under a plain name")
    suffix = Path(name).suffix.lower()
    if suffix not in suffixes:
        kinds = ", ".join(sorted(x for x in suffixes if x))
        raise InputError(f"upload: {shown} is not a type the app reads (got "
                         f"{suffix!r}; expected {kinds} or a DICOM file without extension)")
    return name


def check_upload_size(total: int, max_bytes: int) -> None:
    """Refuse an upload of ``total`` bytes over ``max_bytes``."""
    if total > max_bytes:
        raise InputError(f"upload: {total / 2**20:.0f} MiB is over the limit of "
                         f"{max_bytes / 2**20:.0f} MiB (the app's upload limit): copy the "
                         "file into the app's working folder and open it by its path")


def resolve_user_path(root: str | os.PathLike, text: str) -> Path:
    """A path typed by the user, resolved inside the app's working folder ``root``.

    Relative paths are taken from ``root``; anything that resolves outside it (``..``,
    absolute paths elsewhere, symbolic links leading out) is refused, and so are the
    sessions' folders (``mrc-sessions/``, other sessions' files) and a NUL byte or another
    control character.
    """
    text = (text or "").strip()
    if not text:
        raise InputError("path: type a file or folder inside the app's working folder")
    if _CONTROL.search(text):
        raise InputError(f"path: {repr(text)[:80]} holds a NUL byte or a control character "
                         "(pasted from elsewhere?); type the path again")
    root = Path(root).resolve()
    candidate = Path(text).expanduser()
    resolved = (candidate if candidate.is_absolute() else root / candidate).resolve()
    if resolved != root and root not in resolved.parents:
        raise InputError(
            f"path: {text!r} is outside the app's working folder {root}; "
            "copy the file there or upload it"
        )
    sessions = root / SESSIONS_DIR
    if resolved == sessions or sessions in resolved.parents:
        raise InputError(f"path: {text!r} is inside {SESSIONS_DIR}/, the sessions' own "
                         "folders; open your input from elsewhere in the working folder")
    if not resolved.exists():
        raise SequenceError(f"{text}: no such file or folder in the app's working folder")
    return resolved


# ---------------------------------------------------------------------------- loading


def _set_sequence(session: Session, seq, truth, progress: Callable | None) -> str:
    frames = seq.frames
    if frames.ndim != 3 or frames.shape[0] < 3:
        raise SequenceError(f"{seq.name}: need at least 3 frames, got shape {frames.shape}")
    session.seq, session.truth, session.run = seq, truth, None
    session.flags = set()
    session.cursor = None
    session.mask, session.mask_undo = None, []  # the last sequence's mask is not undoable
    session.notes = []
    if progress:
        progress(0.3, desc="detecting the contrast phase")
    session.display = seq.display_frames()
    if seq.fov_mask is not None:
        session.fov_mask = seq.fov_mask
    else:
        from mrc.fov import detect_field_of_view

        fov = detect_field_of_view(frames)
        session.fov_mask = None if fov.all() else fov
    session.phase = auto.detect_contrast_phase(frames, fov_mask=session.fov_mask)
    _estimate_heart(session)
    if seq.contrast_frames is not None:
        session.contrast_frames = tuple(int(i) for i in seq.contrast_frames)
        session.notes.append(
            f"contrasted frames {session.contrast_frames[0]}-{session.contrast_frames[-1]} "
            f"from the phantom folder (detected: {session.phase.frames[0]}-"
            f"{session.phase.frames[-1]})")
    else:
        session.contrast_frames = tuple(session.phase.frames)
        session.notes.append(f"contrasted frames {session.contrast_frames[0]}-"
                             f"{session.contrast_frames[-1]} detected automatically: "
                             f"{session.phase.note}")
    if progress:
        progress(0.6, desc="picking the reference frame")
    if seq.reference is not None:
        session.reference = int(seq.reference)
        session.notes.append(f"reference frame {session.reference} from the phantom folder")
    else:
        session.reference = auto.pick_reference(frames, session.contrast_frames,
                                                energy=session.phase.energy)
        session.notes.append(f"reference frame {session.reference} picked near end-expiration")
    session.min_size = auto.default_min_size(frames.shape)
    if progress:
        progress(0.8, desc="suggesting the vessel mask")
    if seq.mask is not None:
        _compute_response(session)
        _set_mask(session, check_mask(seq.mask, frames.shape, source="mask.png"),
                  "from the phantom folder")
    else:
        suggest_mask(session)
    return session.status()


def _estimate_heart(session: Session) -> None:
    """The loaded sequence's cardiac phase (:func:`mrc.cardiac.cardiac_phase`, mode
    ``auto``: the file's heartbeat, else the image estimate), for the automatic method
    choice and the gated method; a sequence it cannot be estimated on still loads, and
    ``cardiac_error`` says why (a run that needs the phase is then refused with it)."""
    session.cardiac, session.cardiac_error = None, ""
    try:
        session.cardiac = cardiac_phase(session.seq, mode="auto", fov_mask=session.fov_mask)
    except MRCError as exc:
        session.cardiac_error = f"cardiac phase not estimated: {describe_error(exc)}"


def load_input(session: Session, path: str | os.PathLike, *, progress: Callable | None = None
               ) -> str:
    """Load any input :func:`mrc.io.load_sequence` takes and suggest reference and mask."""
    path = Path(path)
    if progress:
        progress(0.05, desc=f"reading {path.name}")
    seq = load_sequence(path)
    text = _set_sequence(session, seq, truth_beside(path), progress)
    session.source = str(path)
    return text


def search_pacs(url: str, *, patient_id: str = "", study_date: str = "") -> list:
    """The XA/RF series of a DICOMweb server, identifiers hidden
    (:func:`mrc.pacs.dicomweb.find_series`); each row's ``spec`` opens it."""
    from mrc.pacs.dicomweb import find_series

    if not (url or "").strip():
        raise InputError("PACS: no server URL; type the DICOMweb root (e.g. "
                         "http://127.0.0.1:8042/dicom-web) or start the app with --pacs-url")
    return find_series(url.strip(), patient_id=(patient_id or "").strip() or None,
                       study_date=(study_date or "").strip() or None)


def series_label(row) -> str:
    """One line for a series of :func:`search_pacs` (no identifier in it)."""
    frames = f"{row.n_frames} frames" if row.n_frames else "frames unknown"
    number = f"series {row.series_number}" if row.series_number is not None else "series"
    return f"{row.modality} {number}, {frames}, {row.n_instances or '?'} instance(s)"


def load_pacs(session: Session, spec: str, *, progress: Callable | None = None) -> str:
    """Fetch a ``dicomweb:`` series into the session's own cache and load it.

    The cache is inside the session folder, so it goes with the session; identifiers are
    not kept (the derived objects of a DICOM export are then de-identified).
    """
    from mrc.pacs.dicomweb import load_dicomweb_sequence

    def fetched(i: int, n: int, nbytes: int) -> None:
        if progress:
            progress(0.05 + 0.25 * i / max(n, 1), desc=f"retrieving {i}/{n} ({nbytes >> 20} MiB)")

    seq = load_dicomweb_sequence(spec, cache_dir=session.workdir / "dicomweb-cache",
                                 progress=fetched)
    text = _set_sequence(session, seq, None, progress)
    session.source = spec
    return text


def load_demo(session: Session, *, n_frames: int = 40, n_contrast: int = 14, seed: int = 0,
              progress: Callable | None = None) -> str:
    """Generate the built-in phantom (no network) into the session folder and load it."""
    from mrc.phantom import make_phantom, write_phantom

    if progress:
        progress(0.0, desc="generating the demo phantom")
    folder = session.workdir / "demo-phantom"
    if not (folder / "meta.json").is_file():
        write_phantom(make_phantom(seed=seed, n_frames=n_frames, n_contrast=n_contrast), folder)
    return load_input(session, folder, progress=progress)


def _safe_name(name: str) -> str:
    base = re.sub(r"[^A-Za-z0-9._-]+", "_", Path(name).name).lstrip(".")
    return base or "upload"


def load_uploads(session: Session, files: Sequence[str | os.PathLike], *,
                 max_bytes: int = DEFAULT_MAX_UPLOAD_BYTES, progress: Callable | None = None,
                 names: Sequence[str] | None = None) -> str:
    """Move uploaded files into the session folder and load them.

    One file is loaded as is (DICOM, video, array, image); several are one image/DICOM
    folder. The names (``names``, the browser's, else the files' own) are checked by
    :func:`check_upload_name` and the total size against ``max_bytes`` first; refused
    files are left where they are (the layout deletes its temporary copies). Accepted
    files are moved (renamed: no copy of a large cine) into ``<session>/input/``.
    """
    files = [Path(f) for f in files or []]
    if not files:
        raise InputError("upload: no file given")
    names = [f.name for f in files] if names is None else list(names)
    if len(names) != len(files):
        raise InputError(f"upload: {len(files)} files but {len(names)} names")
    for name in names:
        check_upload_name(name)
    check_upload_size(sum(f.stat().st_size for f in files), max_bytes)
    dest = session.workdir / "input"
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir()
    targets = [dest / _safe_name(n) for n in names]
    if len(set(targets)) != len(targets):
        raise InputError("upload: two files have the same name; rename one")
    for f, target in zip(files, targets, strict=True):
        shutil.move(f, target)
    return load_input(session, dest if len(files) > 1 else targets[0], progress=progress)


# ---------------------------------------------------------------------------- reference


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
    _compute_response(session)
    if session.mask_source.startswith("automatic"):
        try:  # a new reference has its own response, hence its own Otsu threshold
            suggest_mask(session, min_size=session.min_size)
        except InputError as exc:
            session.notes.append(f"the mask of frame {frame} could not be suggested: {exc}")
    return session.status()


# ---------------------------------------------------------------------------- mask


def _compute_response(session: Session) -> None:
    session.response = auto.vessel_response(session.seq.frames, session.reference,
                                            session.contrast_frames, fov_mask=session.fov_mask)


_UNDO_DEPTH = 20


def _set_mask(session: Session, mask: np.ndarray, source: str, *, undoable: bool = True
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
    _set_mask(session, mask, source, undoable=False)
    return f"mask change undone ({len(session.mask_undo)} more can be)  \n" + session.status()


def suggest_mask(session: Session, *, threshold: float | None = None,
                 min_size: int | None = None) -> str:
    """The automatic vessel mask at ``threshold`` (Otsu's by default) and ``min_size``."""
    session.require_loaded()
    if session.response is None:
        _compute_response(session)
    if min_size is not None:
        session.min_size = max(0, int(min_size))
    session.threshold = session.response.threshold if threshold is None else float(threshold)
    mask = auto.segment_vessels(session.response, threshold=session.threshold,
                                min_size=session.min_size)
    _set_mask(session, mask, f"automatic, {session.response.kind} image, threshold "
              f"{session.threshold:.4g}, min size {session.min_size}")
    return session.status()


def toggle_component(session: Session, x: float, y: float) -> str:
    """Drop the mask component at ``(x, y)``, or add the vessel component found there."""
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
            _compute_response(session)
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
    _set_mask(session, mask, f"edited ({what} the component at {col}, {row})")
    return session.status()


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
    _set_mask(session, mask, "painted")
    session.editor_sent = [*session.editor_sent[-31:], _digest(mask)]
    return session.status()


def upload_mask(session: Session, path: str | os.PathLike) -> str:
    """A mask PNG (nonzero = vessel) of the frames' size."""
    session.require_loaded()
    mask = load_mask(path, session.seq.frames.shape)
    _set_mask(session, mask, f"uploaded ({Path(path).name})")
    return session.status()


# ---------------------------------------------------------------------------- viewer


class _LiveRecording:
    """A recording streamed to the viewer as bytes, and to ``dest`` when given.

    The file is written as ``<dest stem>.partial.rrd`` and renamed to ``dest`` by
    :meth:`finish`; :meth:`abort` removes it. Each recording opens a generation of the
    session's :class:`ViewerEventGate`. :meth:`release` must end every use: rerun-sdk
    0.39 keeps two threads and about 1 MB per recording stream until
    ``flush_and_cleanup_orphaned_recordings`` runs after the last reference is gone.
    """

    def __init__(self, session: Session, name: str, *, dest: Path | None = None) -> None:
        recording_id = uuid.uuid4().hex
        self.recording_id = recording_id
        self.rec: rr.RecordingStream | None = rr.RecordingStream(
            APPLICATION_ID, recording_id=recording_id)
        self.stream = self.rec.binary_stream()
        self.dest = dest
        self.tmp = None if dest is None else partial_path(dest)
        if self.tmp is not None:
            self.rec.set_sinks(rr.FileSink(str(self.tmp)), self.stream)
        self.rec.send_recording_name(name)
        self.n_bytes = 0
        self._gate = session.gate
        self._generation = session.gate.begin(recording_id)

    def read(self) -> bytes:
        """The bytes logged since the last read (may be empty)."""
        data = self.stream.read() or b""
        self.n_bytes += len(data)
        return data

    def finish(self) -> bytes:
        """Flush and close the recording, rename the file into place; the last bytes.

        The close-and-rename is :func:`mrc_viewer.sinks.finish_partial` (a full disk is
        one OutputError and the partial file is removed).
        """
        if self.tmp is not None:
            finish_partial(self.rec, self.dest)
        else:
            self.rec.flush()
            self.rec.disconnect()
        return self.read()

    def abort(self) -> None:
        """Close the recording and remove its partial file."""
        if self.rec is not None and self.tmp is not None:
            abort_partial(self.rec, self.dest)
        elif self.rec is not None:
            self.rec.disconnect()
        elif self.tmp is not None:
            self.tmp.unlink(missing_ok=True)

    def release(self) -> None:
        """Drop the recording and free what rerun keeps of it; the viewer may settle."""
        self.rec = self.stream = None  # (the recorder holding it is dropped first)
        _rr_bindings.flush_and_cleanup_orphaned_recordings()
        self._gate.end(self._generation)


def _send_blueprint(rec: rr.RecordingStream, blueprint: rrb.Blueprint) -> None:
    """``rec.send_blueprint(blueprint)`` (active and default), without its leak.

    rerun-sdk 0.39's ``send_blueprint`` logs the blueprint into a temporary blueprint
    stream that it never disconnects: two threads and about 1 MB stay per call. This is
    the same sequence of calls (``rerun.blueprint.api.create_in_memory_blueprint``) with
    the temporary stream disconnected.
    """
    app_id = rec.get_application_id()
    bp_stream = rr.RecordingStream._from_native(_rr_bindings.new_blueprint(
        application_id=app_id, make_default=False, make_thread_default=False,
        default_enabled=True))
    try:
        bp_stream.set_time("blueprint", sequence=0)
        blueprint.to_blueprint()._log_to_stream(bp_stream)
        storage = bp_stream.memory_recording().storage
        _rr_bindings.send_blueprint(storage, True, True, recording=rec.to_native())
    finally:
        bp_stream.disconnect()


def reattach_recording(session: Session, *, poll_s: float = 0.5,
                       max_wait_s: float = 3600.0) -> Iterator[bytes]:
    """What the viewer of a reattached tab (a reload, a second tab) should show.

    The last run's recording (its file, as written), once a run in progress has ended
    (the run goes on on the server while no tab shows it); else the loaded sequence
    (:func:`preview_recording`); nothing when no sequence is loaded.
    """
    waited = 0.0
    while session.running and waited < max_wait_s:
        time.sleep(poll_s)
        waited += poll_s
    if session.closed or not session.loaded:
        return
    run = session.run
    if run is not None and run.recording.is_file():
        session.gate.begin(run.recording_id)
        session.gate.end(session.gate.generation)
        shown(session, run.recording_id, "run")
        yield run.recording.read_bytes()
        return
    yield from preview_recording(session)


def preview_recording(session: Session, *, chunk_frames: int = 10) -> Iterator[bytes]:
    """The loaded sequence for the viewer, at its frame rate, with the contrast energy.

    Entities: ``/live/image`` per frame, ``/reference/image`` and ``/reference/vessel_mask``
    (click a vessel there to keep or drop it), ``/contrast/energy``, ``/contrast/threshold``
    and ``/contrast/contrasted`` (1 on the training frames) as time series. Only the
    ``frame`` timeline: a click on it is a frame index.
    """
    session.require_loaded()
    live = _LiveRecording(session, f"{session.seq.name} · sequence")
    shown(session, live.recording_id, "preview")
    try:
        _log_preview_setup(session, live.rec)
        for i in range(session.n_frames):
            live.rec.set_time("frame", sequence=i)
            live.rec.log("/live/image",
                         rr.Image(session.display[i]).compress(jpeg_quality=85))
            if (i + 1) % chunk_frames == 0 and (data := live.read()):
                yield data
        if data := live.finish():
            yield data
    except BaseException:
        live.abort()
        raise
    finally:
        live.release()


def _log_preview_blueprint(session: Session, rec: rr.RecordingStream) -> None:
    """The preview's blueprint: the sequence, the reference with its mask, the contrast."""
    cf = session.contrast_frames
    h, w = session.seq.frames.shape[1:]
    bounds = rrb.VisualBounds2D(x_range=[-0.5, w - 0.5], y_range=[-0.5, h - 0.5])
    bp = rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(origin="/live", name="sequence", visual_bounds=bounds),
            rrb.Vertical(
                rrb.Spatial2DView(origin="/reference", name="reference + mask (click a vessel)",
                                  visual_bounds=bounds),
                rrb.TimeSeriesView(origin="/contrast", name="contrast energy"),
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="frame", fps=session.fps or 15.0, play_state="paused",
                      loop_mode="off",
                      time_selection=rrb.components.AbsoluteTimeRange(min=cf[0], max=cf[-1])
                      if cf else None),
        collapse_panels=False,
    )
    _send_blueprint(rec, bp)


def _log_preview_setup(session: Session, rec: rr.RecordingStream) -> None:
    """Blueprint, reference image and mask, and the contrast series of the preview."""
    from mrc_viewer.entities import REFERENCE_IMAGE, REFERENCE_MASK, annotation_context

    _log_preview_blueprint(session, rec)
    rec.log("/", annotation_context(), static=True)
    buf = cv2.imencode(".png", session.display[session.reference])[1]
    rec.log(REFERENCE_IMAGE, rr.EncodedImage(contents=buf.tobytes(), media_type="image/png"),
            static=True)
    if session.mask is not None:
        rec.log(REFERENCE_MASK, rr.SegmentationImage(np.where(session.mask, 3, 0).astype(
            np.uint8)), static=True)
    n = session.n_frames
    idx = [rr.TimeColumn("frame", sequence=np.arange(n))]
    energy = session.phase.energy
    rec.log("/contrast/energy", rr.SeriesLines(names="vesselness energy"), static=True)
    rec.log("/contrast/threshold", rr.SeriesLines(names="contrast threshold"), static=True)
    rec.log("/contrast/contrasted", rr.SeriesPoints(names="training frame"), static=True)
    rec.send_columns("/contrast/energy", indexes=idx,
                     columns=rr.Scalars.columns(scalars=np.asarray(energy, np.float64)))
    rec.send_columns("/contrast/threshold", indexes=idx, columns=rr.Scalars.columns(
        scalars=np.full(n, float(session.phase.threshold))))
    flag = np.zeros(n)
    flag[list(session.contrast_frames)] = float(np.max(energy))
    rec.send_columns("/contrast/contrasted", indexes=idx,
                     columns=rr.Scalars.columns(scalars=np.where(flag > 0, flag, np.nan)))


# ---------------------------------------------------------------------------- run


def available_methods() -> list[str]:
    """Names of the registered methods, ``mrc`` first (the registry's order)."""
    return list(METHODS)


#: The label of the automatic choice in the method drop-down.
AUTO_LABEL = "Automatic (gated when the run beats, else MRC)"


def method_choices() -> list[tuple[str, str]]:
    """The method drop-down's ``(label, value)`` pairs: the automatic choice first (the
    default, :func:`mrc.methods.resolve_method`), then every registered method."""
    return [(AUTO_LABEL, AUTO_METHOD), *((m, m) for m in available_methods())]


def _resolve_run_method(session: Session, method: str, compare: Sequence[str]
                        ) -> tuple[str, tuple[str, ...], str, bool]:
    """The method a run uses, the methods beside it, the line saying which and why (for
    the automatic choice; ``""`` for a method chosen by name), and whether the run uses
    the cardiac phase (the automatic choice or the gated method, as ``mrc-viewer run``)."""
    session.require_loaded()
    uses_heart = method == AUTO_METHOD or "gated" in (method, *compare)
    if uses_heart and session.cardiac is None and session.cardiac_error:
        raise InputError(f"method: {session.cardiac_error}; the automatic choice and the "
                         "gated method need it: choose another method")
    note = ""
    if method == AUTO_METHOD:
        method, why = resolve_method(AUTO_METHOD, session.cardiac)
        note = f"method {why}"
    compare = tuple(m for m in dict.fromkeys(compare or ()) if m != method)
    return method, compare, note, uses_heart


def _recording_name(seq_name: str, method: str) -> str:
    return re.sub(r"[^A-Za-z0-9._+-]+", "_", f"{seq_name}-{method}")


def run_live(session: Session, method: str = AUTO_METHOD, config: MRCConfig | None = None,
             *, chunk_frames: int = 1, on_progress: Callable[[int, int], None] | None = None,
             confidence_threshold_mm: float | None = None,
             compare: Sequence[str] = ()) -> Iterator[bytes]:
    """Learn on the contrasted frames, compensate every frame, stream the recording.

    ``method``: a registered method, or ``"auto"`` (the default): ``gated`` when the
    loaded sequence beats with the heart (``session.cardiac``), ``mrc`` otherwise
    (:func:`mrc.methods.resolve_method`); the run, its recording's name and
    ``session.run.method`` are the resolved method's, and ``session.run.method_note``
    says which and why. ``compare``: further methods run on the same inputs in the same
    loop and shown side by side with ``method`` (one live view each, on the shared
    timeline); ``method`` is the one graded. The automatic choice and the gated method
    get the cardiac phase (logged as ``/sequence/cardiac_phase``, its note among the
    recording's notes); a method chosen by name other than ``gated`` runs without it.

    Yields encoded Rerun bytes (for the embedded viewer) as frames are computed; the same
    recording is written to ``<session>/<sequence>-<method>.rrd`` (``.partial.rrd`` until
    it is complete). Entities are those of ``mrc-viewer run`` (:class:`RecordingLogger`).
    The run loop gets the sequence's pixel spacing and the default confidence policy
    (:func:`mrc.pipeline.confidence_policy`; ``confidence_threshold_mm`` replaces its 1 mm
    threshold), so each frame's expected error and alarm reach the recording and
    ``session.run``. The vessel mask the run uses is saved beside the recording
    (``<sequence>-<method>.run-mask.png``) when it starts: the export copies that file.
    When the generator is done, ``session.run`` holds the :class:`RunOutcome`; the
    recording stream is released whatever happens, and a session closed during the run
    is released when it ends.
    """
    method, compare, method_note, uses_heart = _resolve_run_method(session, method, compare)
    for m in (method, *compare):
        _check_run(session, m)
    confidence_policy(True, threshold_mm=confidence_threshold_mm,
                      has_spacing=session.seq.pixel_spacing_mm is not None)  # fail first
    label = "+".join((method, *compare))
    dest = session.workdir / f"{_recording_name(session.seq.name, label)}.rrd"
    mask_file = dest.with_name(f"{dest.name[:-4]}.run-mask.png")
    mask_partial = dest.with_name(f"{dest.name[:-4]}.run-mask.partial.png")
    mask = session.mask.copy()
    save_mask(mask_partial, mask)
    live = _LiveRecording(session, f"{session.seq.name} · {label}", dest=dest)
    shown(session, live.recording_id, "run")
    session.running = True
    recorder = None
    try:
        recorder = _run_recorder(session, [method, *compare], config, live.rec, mask,
                                 confidence_threshold_mm, uses_heart=uses_heart,
                                 method_note=method_note)
        fps = yield from _stream_steps(recorder, live, session.n_frames, chunk_frames,
                                       on_progress)
        if data := live.finish():
            yield data
        result = recorder.loop.result(method)
        os.replace(mask_partial, mask_file)
        spacing = session.seq.pixel_spacing_mm
        error = result.expected_error_px * (1.0 if spacing is None else float(spacing))
        live_frames = np.zeros(len(result.lost), bool)
        live_frames[result.live_frames] = True
        session.run = RunOutcome(method=method, recording=dest, masks=result.masks,
                                 lost=result.lost, summary=recorder.summary, fps=fps,
                                 n_bytes=live.n_bytes, expected_error=error,
                                 low_confidence=result.low_confidence,
                                 confidence_reason=result.confidence_reason,
                                 live=live_frames, mask_file=mask_file,
                                 warnings=tuple(dict.fromkeys(recorder.warnings)),
                                 recording_id=live.recording_id, compared=compare,
                                 results={m: recorder.loop.result(m)
                                          for m in (method, *compare)},
                                 method_note=method_note)
        session.flags = set()
    except BaseException:
        live.abort()
        with contextlib.suppress(OSError):
            mask_partial.unlink()
        raise
    finally:
        recorder = None
        live.release()
        session.running = False
        if session.closed.startswith("pending: "):
            release_session(session, session.closed.removeprefix("pending: "))


def run_detached(session: Session, method: str = AUTO_METHOD, config: MRCConfig | None = None,
                 *, on_progress: Callable[[int, int], None] | None = None,
                 on_done: Callable[[], None] | None = None, **kwargs) -> Iterator[bytes]:
    """:func:`run_live` in a thread of its own, its bytes yielded here.

    The run does not depend on the page: when the generator is closed (the tab was
    reloaded or closed, Gradio cancelled the event) the run goes on to its end, writes its
    recording and sets ``session.run``; a reattached tab then shows it. ``on_progress`` is
    called here (in the caller's thread), ``on_done`` in the run's thread when the run has
    ended, whatever the outcome. Errors of the run are raised here while it is attached.
    """
    import queue

    messages: queue.Queue = queue.Queue()
    attached = threading.Event()
    attached.set()

    def progress(i: int, n: int) -> None:
        if attached.is_set():
            messages.put(("progress", (i, n)))

    def work() -> None:
        try:
            for chunk in run_live(session, method, config, on_progress=progress, **kwargs):
                if attached.is_set():
                    messages.put(("data", chunk))
            messages.put(("done", None))
        except BaseException as exc:
            if not attached.is_set():
                log.warning("run of %s in a detached session failed: %s", method, exc)
            messages.put(("error", exc))
        finally:
            session.running = False
            if on_done is not None:
                on_done()

    session.running = True  # before the thread starts: a reattach waits for it
    threading.Thread(target=work, daemon=True,
                     name=f"mrc-run-{session.session_id[:8]}").start()
    try:
        while True:
            kind, value = messages.get()
            if kind == "data":
                yield value
            elif kind == "progress":
                if on_progress is not None:
                    on_progress(*value)
            elif kind == "done":
                return
            else:
                raise value
    finally:
        attached.clear()


def _check_run(session: Session, method: str) -> None:
    session.require_loaded()
    if method not in available_methods():
        raise InputError(f"method: unknown {method!r}; expected {AUTO_METHOD!r} or one of "
                         f"{', '.join(available_methods())}")
    if session.mask is None or not session.mask.any():
        raise InputError("mask: the vessel mask is empty; suggest, paint or upload one")


def _run_recorder(session: Session, methods: Sequence[str], config: MRCConfig | None,
                  rec: rr.RecordingStream, mask: np.ndarray,
                  confidence_threshold_mm: float | None = None, *, uses_heart: bool = False,
                  method_note: str = "") -> RunRecorder:
    """The run loop of ``methods`` on the session's inputs and ``mask``, logged to ``rec``
    (with the cardiac phase and its notes when ``uses_heart``)."""
    phase = session.phase
    heart = session.cardiac if uses_heart else None
    notes = [*session.notes, *(session.cardiac_notes() if uses_heart else ())]
    if method_note:
        notes.append(method_note)
    recorder = RunRecorder(
        session.seq, reference=session.reference, contrast_frames=session.contrast_frames,
        mask=mask, fov_mask=session.fov_mask, method=list(methods), config=config,
        confidence=True, confidence_threshold_mm=confidence_threshold_mm,
        recording=rec, truth=session.truth,
        notes=[*notes, f"vessel mask: {session.mask_source}"],
        cardiac_phase=heart.phase if heart is not None and heart.has_heartbeat else None,
        contrast_score=None if phase is None else phase.energy,
        contrast_threshold=None if phase is None else phase.threshold,
        display=session.display,
    )
    bp = recorder.logger.blueprint(session.view.layers)
    if session.fps:
        bp.time_panel = rrb.TimePanel(timeline="frame", fps=session.fps)
    _send_blueprint(rec, bp)  # first in the stream, as the recorder would send it
    recorder.send_blueprint = False
    return recorder


def _stream_steps(recorder: RunRecorder, live: _LiveRecording, n_frames: int,
                  chunk_frames: int, on_progress: Callable[[int, int], None] | None
                  ) -> Iterator[bytes]:
    """Drive the recorder, yielding the bytes logged; returns the frames/s of the loop."""
    t_start = t_end = time.perf_counter()
    for i in recorder.steps():
        if i is None:  # fitted: the reference and the training are in the stream
            t_start = time.perf_counter()
        else:
            t_end = time.perf_counter()
            if on_progress:
                on_progress(i + 1, n_frames)
        if (i is None or (i + 1) % chunk_frames == 0) and (data := live.read()):
            yield data
    return n_frames / max(t_end - t_start, 1e-9)


def run_summary(session: Session) -> str:
    """Markdown summary of the last run (MD and R when the truth is known)."""
    run = session.run
    if run is None:
        return "No run yet."
    s = run.summary.methods[0]
    lines = [
        f"**{run.method}** on **{session.seq.name}**: learning {s.learning_time_s:.2f} s, "
        f"{s.median_ms:.1f} ms/frame (median, live frames), {run.fps:.1f} frames/s in the app "
        f"(acquisition {session.fps or float('nan'):.1f} frames/s), {s.lost_text()}",
    ]
    if run.method_note:
        lines.append(display_text(run.method_note))
    acc = run.accuracy
    if acc is not None:
        lines.append(f"MD {acc.md_mean:.3f} {acc.unit} (median {acc.md_median:.3f}), "
                     f"R {acc.r_mean:.3f} (median {acc.r_median:.3f}) over the live frames")
    else:
        lines.append("MD and R need ground truth (phantom); none for this sequence")
    lines.append(confidence_line(run))
    if s.refresh_advice:
        lines.append(f"**{s.refresh_advice}**")
    for other in run.summary.methods[1:]:
        acc = other.accuracy
        lines.append(f"side by side: **{other.method}**, {other.lost_text()}, "
                     f"{other.n_low_confidence} low-confidence"
                     + (f", MD {acc.md_mean:.3f} {acc.unit}, R {acc.r_mean:.3f}"
                        if acc is not None else ""))
    if run.live is not None:
        lines.append(f"training (contrasted) frames {_ranges(np.flatnonzero(~run.live))}; "
                     f"live frames {_ranges(np.flatnonzero(run.live))}; no roadmap (lost): "
                     f"{_ranges(np.flatnonzero(run.lost)) or 'none'}")
    for text in run.warnings:
        lines.append(f"**engine warning:** {display_text(text)}")
    return "  \n".join(lines)


def _ranges(frames: Sequence[int]) -> str:
    """``[0, 1, 2, 5, 7, 8]`` -> ``"0-2, 5, 7-8"``."""
    out: list[str] = []
    for f in map(int, frames):
        if out and out[-1][1] == f - 1:
            out[-1][1] = f
        else:
            out.append([f, f])
    return ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in out)


def confidence_line(run: RunOutcome) -> str:
    """How many frames are low-confidence (every frame, split live / contrasted and
    fallback / expected error, :func:`mrc.summary.frame_counts`: MRC's fallbacks and the
    gated method's tiers ``shift``/``phase``/``image`` are fallback), the threshold (or
    that the expected error was off), and the fallback frames by tier when there are any."""
    s = run.confidence
    c = s.counts
    if s.threshold is None:
        over = "no expected error (this method has none, or it was off)"
    else:
        median = (f"median {s.expected_error_median:.2f} {s.confidence_unit}"
                  if np.isfinite(s.expected_error_median)
                  else "none defined on the live frames")
        over = f"expected error > {s.threshold:g} {s.confidence_unit}, {median}"
    phases = ("" if c is None else f"{c.n_low_confidence_live} live, "
              f"{c.n_low_confidence_contrast} contrasted; ")
    n = "" if c is None else f" of {c.n_frames} frames"
    tiers = "" if c is None or not c.tiers else (
        "; by tier: " + ", ".join(f"{k} {t}" for t, k in c.tiers))
    return (f"low confidence: **{s.n_low_confidence}{n}** "
            f"({phases}{s.n_fallback} fallback, {s.n_expected_error} {over}){tiers}")


def frame_verdict(session: Session, frame: int) -> str:
    """One line on ``frame`` of the last run: training, lost, or its expected error and
    whether the alarm flagged it (with the reason)."""
    run = session.run
    if run is None or run.expected_error is None or not 0 <= frame < len(run.lost):
        return f"frame {frame}"
    unit = run.confidence.confidence_unit
    if run.live is not None and not run.live[frame]:
        return f"frame {frame}: contrasted (training) frame"
    if run.lost[frame]:
        return f"frame {frame}: **no roadmap (lost)**"
    err = float(run.expected_error[frame])
    text = (f"frame {frame}: expected error {err:.2f} {unit}" if np.isfinite(err)
            else f"frame {frame}: no expected error")
    if run.low_confidence[frame]:
        return f"{text} · **LOW CONFIDENCE** ({run.confidence_reason[frame]})"
    return text


# ---------------------------------------------------------------------------- review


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


def save_session_review(session: Session, reviewer: str, grade: float, comment: str = ""
                        ) -> tuple[Path, Path]:
    """Write the review of the last run beside its recording (JSON and CSV, atomically)."""
    session.require_loaded()
    if session.run is None:
        raise InputError("review: run a method before grading it")
    if not (reviewer or "").strip():
        raise InputError("reviewer: the name is empty; type your name (or initials) above "
                         "the grade, then save")
    run = session.run
    flagged = sorted(session.flags)
    errors, lows, alarm = [], [], []
    if run.expected_error is not None:
        errors = [float(run.expected_error[f]) for f in flagged]
        lows = [bool(run.low_confidence[f]) for f in flagged]
        alarm = np.flatnonzero(run.low_confidence).tolist()
    review = Review(reviewer=reviewer or "", sequence=session.seq.name,
                    method=run.method, grade=grade, comment=comment or "",
                    flagged_frames=flagged, recording=run.recording.name,
                    flagged_expected_error=errors, flagged_low_confidence=lows,
                    low_confidence_frames=alarm,
                    expected_error_unit=run.confidence.confidence_unit,
                    confidence_threshold=run.confidence.threshold)
    return save_review(review, *review_paths(session.run.recording, review.reviewer))


def export_media(session: Session, *, png: bool = True, mp4: bool = True,
                 out_dir: str | Path | None = None) -> list[Path]:
    """The last run's overlays a colleague opens without Rerun: PNG frames and an MP4.

    Drawn with the session's display window and roadmap style and opacity
    (:mod:`mrc_viewer.exports`; every method of the run side by side), into
    ``recordings/<sequence>-<methods>-<UTC time>-frames/`` and ``...-<UTC time>.mp4``,
    each written whole or not at all. Returns the MP4 and the PNG files.
    """
    from mrc_viewer.exports import export_mp4, export_png_frames, prepare_export

    session.require_loaded()
    run = session.run
    if run is None or not run.results:
        raise InputError("export: run a method first")
    if not (png or mp4):
        raise InputError("export: choose PNG frames, an MP4 cine or both")
    out = Path(out_dir) if out_dir is not None else session.root / "recordings"
    out.mkdir(parents=True, exist_ok=True)
    v = session.view
    window = (v.center, v.width) if v.preset == "custom" else v.preset
    plan = prepare_export([run.results[m] for m in run.methods], session.seq,
                          window=window, invert=v.invert, style=v.layers.style,
                          opacity=v.layers.opacity)
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    base = f"{_recording_name(session.seq.name, '+'.join(run.methods))}-{stamp}"
    written: list[Path] = []
    if mp4:
        written.append(export_mp4(plan, None, out / f"{base}.mp4", fps=session.fps))
    if png:
        written += export_png_frames(plan, None, out / f"{base}-frames")
    return written


def export_dicom_objects(session: Session, reviewer: str = "", *,
                         stow_url: str | None = None, out_dir: str | Path | None = None):
    """The last run's roadmap as DICOM: a Segmentation, a burned-in Secondary Capture and,
    when ``reviewer`` saved one, the review as a Structured Report, de-identified
    (:func:`mrc.pacs.dicom_out.export_masks`), into ``recordings/<...>-dicom/``; stored on
    ``stow_url`` (STOW-RS) when given. Needs a DICOM source (a file, a folder or a PACS
    series). Returns the :class:`~mrc.pacs.dicom_out.ExportResult`.
    """
    from mrc.pacs.dicom_out import export_masks
    from mrc_viewer.review import load_review

    session.require_loaded()
    run = session.run
    if run is None:
        raise InputError("export: run a method first")
    review = None
    if (reviewer or "").strip():
        paths = review_paths(run.recording, reviewer.strip())
        if paths[0].is_file():
            review = load_review(paths[0])[0]
    out = Path(out_dir) if out_dir is not None else session.root / "recordings"
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    folder = out / f"{_recording_name(session.seq.name, run.method)}-{stamp}-dicom"
    out.mkdir(parents=True, exist_ok=True)
    result = run.results.get(run.method)
    return export_masks(run.masks, session.source, folder,
                        pixel_spacing_mm=session.seq.pixel_spacing_mm, keep_identifiers=False,
                        review=review, secondary_capture=True,
                        stow_url=(stow_url or "").strip() or None, lost=run.lost,
                        contrast_frames=(() if run.live is None
                                         else np.flatnonzero(~run.live).tolist()),
                        low_confidence=run.low_confidence,
                        fallback=None if result is None else result.fallback)


def export_session(session: Session, reviewer: str = "", *, out_dir: str | Path | None = None
                   ) -> list[Path]:
    """Copy the recording, the mask PNG the run used and the review (if saved) into
    ``recordings/`` (a mask edited after the run is not the run's: it is not exported).

    ``out_dir`` defaults to ``<app folder>/recordings``; every file is written atomically
    and named ``<sequence>-<method>-<UTC time>``.
    """
    session.require_loaded()
    if session.run is None:
        raise InputError("export: run a method first")
    out = Path(out_dir) if out_dir is not None else session.root / "recordings"
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    base = f"{_recording_name(session.seq.name, session.run.method)}-{stamp}"
    written = []

    def copier(src: Path) -> Callable[[Path], None]:
        return lambda tmp: shutil.copyfile(src, tmp)

    written.append(atomic_write(out / f"{base}.rrd", copier(session.run.recording)))
    mask_file = session.run.mask_file
    if mask_file is None or not mask_file.is_file():
        raise InputError("export: the vessel mask of the last run is gone from the session "
                         "folder; run the method again, then export")
    written.append(atomic_write(out / f"{base}-mask.png", copier(mask_file)))  # byte for byte
    for src in sorted(session.run.recording.parent.glob(
            f"{session.run.recording.name[:-4]}.review-*")):
        suffix = src.name.split(".review-", 1)[1]
        written.append(atomic_write(out / f"{base}.review-{suffix}", copier(src)))
    return written


def download_copies(session: Session, files: Sequence[Path]) -> list[Path]:
    """Copies of ``files`` in the session's own download folder, for the browser.

    The app's file route serves nothing of the working folder itself; a file the page
    offers for download is copied to ``<root>/mrc-sessions/.gradio/mrc-<session id>/``,
    named by the session's secret id and removed with the session.
    """
    out = []
    for src in files:
        dest = session.downloads / Path(src).name
        out.append(atomic_write(dest, lambda tmp, src=src: shutil.copyfile(src, tmp)))
    return out


def discard_uploads(root: str | os.PathLike, paths: Sequence[str | os.PathLike]) -> int:
    """Delete Gradio's temporary copies of uploads; returns how many files went.

    Only files inside ``<root>/mrc-sessions/.gradio/`` are touched; the folder Gradio made
    for a file goes too once empty.
    """
    gradio = (Path(root).resolve() / SESSIONS_DIR / GRADIO_DIR).resolve()
    n = 0
    for p in paths:
        path = Path(p).resolve()
        if gradio not in path.parents:
            continue
        if path.is_file():
            path.unlink()
            n += 1
        with contextlib.suppress(OSError):  # not empty, or already gone
            if path.parent != gradio:
                path.parent.rmdir()
    return n


_ABS_PATH = re.compile(r"(?<![\w.~])/[^\s:'\"]+")


def describe_error(exc: BaseException) -> str:
    """One line for the page: the MRCError message, or the exception's type and text.

    No server path reaches the page: an absolute path is shown by its last part (the
    file or folder name the user knows).
    """
    text = str(exc) if isinstance(exc, MRCError) else (
        f"unexpected error ({type(exc).__name__}: {exc}); see the app's terminal")
    return _ABS_PATH.sub(lambda m: Path(m[0]).name or m[0], text)
