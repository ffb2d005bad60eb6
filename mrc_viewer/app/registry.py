"""The app's open sessions and its run slots.

:class:`SessionRegistry` closes sessions (their folder removed, their memory released;
saved reviews kept in ``recordings/``) when the tab goes or after an idle time;
:class:`RunQueue` says where a run stands when all run slots are taken.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import threading
import time
from collections.abc import Callable
from pathlib import Path

from mrc.errors import InputError
from mrc.io.paths import atomic_write
from mrc_viewer.app.session import GRADIO_DIR, REVIEWS_KEPT_DIR, SESSIONS_DIR, Session, new_session

__all__ = [
    "DEFAULT_MAX_RUNS", "DEFAULT_SESSION_TTL_S", "RunQueue", "SessionRegistry",
    "release_session",
]

log = logging.getLogger("mrc.app")


DEFAULT_SESSION_TTL_S = 3600.0
DEFAULT_MAX_RUNS = 2


def release_session(session: Session, reason: str) -> None:
    """Close ``session``: drop its arrays and remove its folder (reviews are kept).

    Reviews saved in the session folder are moved to
    ``<root>/recordings/reviews-of-closed-sessions/`` first: a clinician's grading is never
    removed. Called by :class:`SessionRegistry`; a running session is closed by its run
    when the run ends.
    """
    session.closed = reason
    if session.prefit is not None:
        session.prefit.cancel()
    session.prefit = None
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
