"""Learning before Run: the run's methods fitted in the background while the user checks
the loaded sequence, its reference and its mask.

A run learns on the contrasted frames before its first roadmap (2-3 s on a real cine); the
app starts that learning as soon as the inputs settle (:func:`schedule_fit`: after a load,
a reference, training range or mask change, a change of the run controls), with the
method the Run button would run (:class:`~mrc_viewer.app.session.RunSettings`, the
automatic choice resolved as a run resolves it) and exactly the inputs a run would give
:func:`mrc.run.fit_method` (:func:`run_fit_spec`). The fit is keyed by everything it
depends on (:attr:`FitSpec.key`: the frames' identity, the reference, the contrasted
frames, digests of the vessel mask, the field of view and the cardiac phase, the
configuration); Run with the same key takes the fitted methods (:func:`take_fit`:
``RunLoop(fitted=...)``), waiting for a fit still in progress rather than starting a
second one; with another key the stale fit is dropped and the run fits as before. A load
drops the previous input's fit, in flight or done.

One worker thread per process (:class:`FitWorker`) fits one job at a time, never in a
Gradio or server thread; a newer job of a session replaces its older one not yet started
(a started one stops before its next contrasted frame,
:mod:`mrc.engine.cancel`, and is thrown away), and a job waits ``settle_s`` after it
was asked for (edits come in bursts; a load comes alone and starts at once) unless a run
waits for it. The worker reads only the job's own copies of the inputs, never the
session. An exception of the fit is kept and raised by the run that takes it, where a fit
of its own would have raised it. The engine's log records of the fit are kept too, and
logged into that run's recording.

BLAS: the engine's learning limits BLAS to one thread for its duration
(:mod:`mrc.engine._blas`, a process-wide setting saved and restored by each fit); two fits
at once in two threads (a background fit and another session's run) could restore each
other's setting at the wrong time. :func:`pin_blas_threads` sets one thread for the whole
server process, so every such save and restore is of the same value.
"""

from __future__ import annotations

import hashlib
import logging
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from mrc.config import MRCConfig
from mrc.engine.cancel import FitCancelled, cancellable
from mrc.errors import InputError
from mrc.methods import AUTO_METHOD, resolve_method
from mrc.run import fit_method
from mrc_viewer.app.session import Session
from mrc_viewer.record.recorder import Prefitted, engine_log

__all__ = ["FIT_SETTLE_S", "FitJob", "FitSpec", "FitWorker", "keep_run_fits",
           "pin_blas_threads", "resolve_run_methods", "run_cardiac_phase", "run_fit_spec",
           "schedule_fit", "take_fit", "worker"]

log = logging.getLogger("mrc.app")

#: Seconds a background fit waits after it was asked for, so that a burst of edits (brush
#: strokes, slider moves) starts one fit, not one per edit; a run waiting for it starts it
#: at once.
FIT_SETTLE_S = 1.0


def resolve_run_methods(session: Session, method: str, compare: Sequence[str]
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


def run_cardiac_phase(session: Session, uses_heart: bool) -> np.ndarray | None:
    """The cardiac phase a run gives its methods: the loaded sequence's when the run uses
    it and the sequence beats, else None."""
    heart = session.cardiac if uses_heart else None
    return heart.phase if heart is not None and heart.has_heartbeat else None


def _digest(array: np.ndarray | None) -> str:
    if array is None:
        return ""
    a = np.ascontiguousarray(array)
    data = np.packbits(a).tobytes() if a.dtype == bool else a.tobytes()
    return hashlib.sha1(data + str((a.shape, a.dtype.str)).encode()).hexdigest()


@dataclass(frozen=True, eq=False)
class FitSpec:
    """What :func:`mrc.run.fit_method` is given for ``methods``, as a run would give it.

    ``frames`` is the loaded sequence's own array (held, so its identity stays valid);
    ``mask`` a copy of the session's. :attr:`key` is everything the fit depends on except
    the method.
    """

    frames: np.ndarray
    reference: int
    contrast_frames: tuple[int, ...]
    mask: np.ndarray
    config: MRCConfig
    fov_mask: np.ndarray | None
    cardiac_phase: np.ndarray | None
    methods: tuple[str, ...]
    key: tuple = field(init=False)

    def __post_init__(self) -> None:
        key = (id(self.frames), self.frames.shape, int(self.reference),
               tuple(self.contrast_frames), _digest(self.mask), self.config,
               _digest(self.fov_mask), _digest(self.cardiac_phase))
        object.__setattr__(self, "key", key)


def run_fit_spec(session: Session, method: str, compare: Sequence[str],
                 config: MRCConfig) -> FitSpec:
    """The inputs a run of ``method`` (``"auto"`` resolved) and ``compare`` with ``config``
    would fit on now (raises as the run would for a phase it needs and lacks)."""
    method, compare, _note, uses_heart = resolve_run_methods(session, method, compare)
    if session.mask is None or not session.mask.any():
        raise InputError("mask: the vessel mask is empty; suggest, paint or upload one")
    return FitSpec(frames=session.seq.frames, reference=session.reference,
                   contrast_frames=tuple(session.contrast_frames), mask=session.mask.copy(),
                   config=config, fov_mask=session.fov_mask,
                   cardiac_phase=run_cardiac_phase(session, uses_heart),
                   methods=(method, *compare))


class _ThreadRecords(logging.Handler):
    """Keeps the records (INFO and above) emitted in one thread."""

    def __init__(self, records: list[logging.LogRecord]) -> None:
        super().__init__(logging.INFO)
        self.thread = threading.get_ident()
        self.records = records

    def emit(self, record: logging.LogRecord) -> None:
        if record.thread == self.thread:
            self.records.append(record)


class FitJob:
    """One background fit of a :class:`FitSpec`: waiting, fitting, done or cancelled.

    :meth:`result` waits for it (and hurries it: no settling once a run waits) and gives
    the fitted methods with their log records, raises the fit's exception, or gives None
    for a job cancelled before it ended.
    """

    def __init__(self, spec: FitSpec, owner: str = "", *, settle_s: float = FIT_SETTLE_S,
                 worker: FitWorker | None = None, fitted: dict | None = None,
                 records: Sequence[logging.LogRecord] = ()) -> None:
        self.spec, self.owner = spec, owner
        self.not_before = time.monotonic() + settle_s
        self.urgent = self.started = self.cancelled = False
        self.done = threading.Event()
        self.fitted: dict = dict(fitted or {})  # methods fitted already are not fitted again
        self.records: list[logging.LogRecord] = list(records)  # and their log records
        self.error: BaseException | None = None
        self.fit_s = 0.0
        self._worker = worker

    @classmethod
    def finished(cls, spec: FitSpec, fitted: dict) -> FitJob:
        """A job already done: the methods a run fitted itself, kept for the next run."""
        job = cls(spec, settle_s=0.0)
        job.started, job.fitted = True, dict(fitted)
        job.done.set()
        return job

    def covers(self, spec: FitSpec) -> bool:
        """:meth:`matches` ``spec`` and fits (or fitted) every one of its methods."""
        return self.matches(spec) and set(spec.methods) <= set(self.spec.methods)

    @property
    def state(self) -> str:
        """``"waiting"``, ``"learning"``, ``"ready"``, ``"failed"`` or ``"cancelled"``."""
        if self.cancelled:
            return "cancelled"
        if self.done.is_set():
            return "failed" if self.error is not None else "ready"
        return "learning" if self.started else "waiting"

    def matches(self, spec: FitSpec) -> bool:
        """Fitted (or being fitted) on the inputs of ``spec``, and not cancelled."""
        return not self.cancelled and self.spec.key == spec.key

    def cancel(self) -> None:
        """Drop the job: not started, it never runs; done, its methods are released; in
        progress, it stops before its next contrasted frame
        (:func:`mrc.engine.cancel.cancellable`) and its result is thrown away."""
        self.cancelled = True
        if not self.started:
            self.done.set()
        if self.done.is_set():
            self.fitted, self.records = {}, []
        if self._worker is not None:
            self._worker.wake()

    def result(self) -> Prefitted | None:
        """The fitted methods and their log records, once the fit has ended (waits)."""
        self.urgent = True
        if self._worker is not None:
            self._worker.wake()
        self.done.wait()
        if self.cancelled:
            return None
        if self.error is not None:
            raise self.error
        return dict(self.fitted), tuple(self.records)

    def run(self) -> None:
        """Fit every method of the spec in turn, in this thread (the worker's)."""
        spec, t0 = self.spec, time.perf_counter()
        handler = _ThreadRecords(self.records)
        try:
            with engine_log(handler), cancellable(lambda: self.cancelled):
                for name in spec.methods:
                    if self.cancelled:
                        break
                    if name in self.fitted:
                        continue
                    self.fitted[name] = fit_method(
                        name, spec.frames, reference=spec.reference,
                        contrast_frames=spec.contrast_frames, mask=spec.mask,
                        config=spec.config, fov_mask=spec.fov_mask,
                        cardiac_phase=spec.cardiac_phase)
        except FitCancelled:
            pass  # dropped while fitting: nothing to keep, nothing to report
        except Exception as exc:  # the run that takes the job raises it
            self.error = exc
            log.debug("background fit of %s failed: %s", spec.methods, exc)
        finally:
            self.fit_s = time.perf_counter() - t0
            if self.cancelled:
                self.fitted, self.records = {}, []
            self.done.set()


class FitWorker:
    """The one thread that runs background fits, one at a time, oldest first (a job a run
    waits for first); started on the first job."""

    def __init__(self, settle_s: float = FIT_SETTLE_S) -> None:
        self.settle_s = settle_s
        self._cond = threading.Condition()
        self._jobs: list[FitJob] = []
        self._thread: threading.Thread | None = None

    def submit(self, spec: FitSpec, owner: str, *, settle_s: float | None = None,
               fitted: dict | None = None, records: Sequence[logging.LogRecord] = ()
               ) -> FitJob:
        """Queue a fit of ``spec`` for ``owner`` (a session id), to start ``settle_s``
        from now (default: the worker's), with the methods of ``fitted`` already fitted
        (and their log ``records``); the owner's jobs not yet started are cancelled."""
        job = FitJob(spec, owner, settle_s=self.settle_s if settle_s is None else settle_s,
                     worker=self, fitted=fitted, records=records)
        with self._cond:
            for old in self._jobs:
                if old.owner == owner:
                    old.cancel()
            self._jobs.append(job)
            if self._thread is None:
                self._thread = threading.Thread(target=self._loop, daemon=True,
                                                name="mrc-background-fit")
                self._thread.start()
            self._cond.notify_all()
        return job

    def wake(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def _next(self) -> FitJob:
        with self._cond:
            while True:
                self._jobs = [j for j in self._jobs if not j.cancelled]
                urgent = [j for j in self._jobs if j.urgent]
                job = (urgent or self._jobs or [None])[0]
                if job is None:
                    self._cond.wait()
                    continue
                delay = job.not_before - time.monotonic()
                if job.urgent or delay <= 0:
                    self._jobs.remove(job)
                    job.started = True
                    return job
                self._cond.wait(delay)

    def _loop(self) -> None:
        while True:
            self._next().run()


_WORKER: FitWorker | None = None
_WORKER_LOCK = threading.Lock()
_SESSION_LOCK = threading.Lock()  # a session's ``prefit`` is read and replaced under it


def worker() -> FitWorker:
    """The process's :class:`FitWorker`."""
    global _WORKER
    with _WORKER_LOCK:
        if _WORKER is None:
            _WORKER = FitWorker()
        return _WORKER


def schedule_fit(session: Session | None, *, settle_s: float | None = None
                 ) -> FitJob | None:
    """Start (after ``settle_s``, by default :data:`FIT_SETTLE_S`; 0 after a load, which
    comes alone) the fit a Run with the session's
    :class:`~mrc_viewer.app.session.RunSettings` would do now, unless the session already
    has it (done, in progress or waiting); a fit of other inputs is dropped. Nothing while
    a run is in progress (its end schedules again) or when no run could start (no
    sequence or mask, a phase it needs and lacks). Returns the session's job."""
    if session is None or not session.loaded or session.running or session.closed:
        return None
    settings = session.run_settings
    try:
        spec = run_fit_spec(session, settings.method, settings.compare, settings.config)
    except InputError:
        return None
    with _SESSION_LOCK:
        job = session.prefit
        if job is not None and job.covers(spec):
            return job
        kept, records = None, ()  # a method added beside (same inputs): keep the others
        if job is not None and job.matches(spec) and job.state == "ready":
            kept, records = job.fitted, tuple(job.records)
        if job is not None:
            job.cancel()
        session.prefit = worker().submit(spec, session.session_id, settle_s=settle_s,
                                         fitted=kept, records=records)
        return session.prefit


def take_fit(session: Session, spec: FitSpec) -> FitJob | None:
    """The session's fit for a run on ``spec``, or None (a fit of other inputs is dropped:
    the run fits as it would without one)."""
    with _SESSION_LOCK:
        job = session.prefit
        if job is not None and job.matches(spec):
            return job
        if job is not None:
            job.cancel()
        session.prefit = None
        return None


def keep_run_fits(session: Session, spec: FitSpec, fitted: dict, taken: FitJob | None
                  ) -> None:
    """After a run on ``spec``: the methods it fitted become the session's fit for the
    next run on the same inputs, unless the session asked for another meanwhile."""
    with _SESSION_LOCK:
        if session.prefit is taken and (taken is None
                                        or set(spec.methods) - set(taken.fitted)):
            session.prefit = FitJob.finished(spec, fitted)


def pin_blas_threads() -> None:
    """One BLAS thread for the whole process (the module's note on BLAS); kept until the
    process ends."""
    from threadpoolctl import threadpool_limits

    global _BLAS_PIN
    _BLAS_PIN = threadpool_limits(limits=1, user_api="blas")


_BLAS_PIN = None
