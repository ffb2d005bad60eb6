"""One task of a batch: one method on one run, run by a worker from the run's path.

The worker loads the frames itself (nothing but the path travels through the scheduler),
resolves the reference, contrasted frames and mask (given or automatic,
:func:`mrc.inputs.resolve_run_inputs`), runs the method (:func:`mrc.run.run_sequence`),
saves ``OUT.npz`` (:func:`mrc.io.runs.save_run`) and its log, scores the roadmaps against
the phantom truth when there is one, and writes its row of results
(``rows/<key>.json``, atomically) before returning it. A task that fails returns (and
writes) a row with ``status`` ``"failed"`` and a one-line ``error``; a method that refuses
the run (:class:`~mrc.errors.UnsupportedMethodError`) gives ``"refused"``.

The key of a task is a content hash: the bytes of the input (every file of a folder), of
a given mask, the run's options, the method and the configuration's canonical form; a
re-run skips the keys that already have an ``"ok"`` or ``"refused"`` row.

Examples
--------
>>> from mrc.config import MRCConfig
>>> len(task_key("0" * 64, None, RunSpec("r", "/r", "file"), "static", MRCConfig()))
64
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mrc._logs import capture_engine_log
from mrc.batch.discover import RunSpec
from mrc.config import MRCConfig
from mrc.frames import format_frame_ranges, safe_name
from mrc.sources import is_dicomweb

__all__ = [
    "BatchTask",
    "FileHasher",
    "error_text",
    "finished_row",
    "read_row",
    "row_path",
    "run_task",
    "task_key",
    "write_row",
]

#: Bumped when a task's outputs change meaning, so old rows are not taken as finished.
TASK_VERSION = 2  # 2: n_lost and n_low_confidence count every frame (mrc.summary)
_CHUNK = 1 << 20


@dataclass(frozen=True)
class BatchTask:
    """What a worker needs to run one method on one run (small; no frames).

    Attributes
    ----------
    key : str
        Content hash (:func:`task_key`), 64 hex digits.
    run : RunSpec
    method : str
        Key of :data:`mrc.methods.METHODS`.
    preset : str
        The preset ``config`` was built from (for the table).
    config : MRCConfig
    out_dir : str
        The batch's output folder (shared by every worker).
    input_sha256 : str
        Content hash of the input ("" when it could not be read: the task then fails with
        the loader's message).
    cv_threads : int
        OpenCV threads in the worker (1 when several workers share the cores).
    real_protocol : bool
        Score a run without phantom truth by the real-run protocol of ``mrc
        evaluate-real`` (:func:`mrc.experiments.real.evaluate_real`: train on the first
        contrasted frames, score the later ones against their automatic segmentation).
    confidence : tuple of (str, float) pairs
        The alarm's values given for the batch (``threshold_mm``, ``probability``,
        ``hold_frames`` of :func:`mrc.run.confidence_policy`); empty: the default policy.
    """

    key: str
    run: RunSpec
    method: str
    preset: str
    config: MRCConfig
    out_dir: str
    input_sha256: str = ""
    cv_threads: int = 1
    real_protocol: bool = False
    confidence: tuple[tuple[str, float], ...] = ()

    @property
    def stem(self) -> str:
        """``runs/<run>/<method>-<key[:8]>`` relative to the output folder (no suffix).

        The key's prefix keeps the outputs of two configurations of one method apart, so
        a finished task's ``OUT.npz`` is never another configuration's.
        """
        return f"runs/{safe_name(self.run.name)}/{self.method}-{self.key[:8]}"


class FileHasher:
    """sha256 of files and folders, cached by (size, mtime) in a JSON file.

    A folder's hash covers the relative name, size and hash of each file in it (not
    hidden ones, not recursively: a run folder's frames are its direct files). The cache
    makes a re-run over a large archive cheap: only new or changed files are read.
    """

    def __init__(self, cache_path: str | os.PathLike | None = None) -> None:
        self.cache_path = None if cache_path is None else Path(cache_path)
        self._cache: dict[str, list[Any]] = {}
        self.bytes_read = 0
        if self.cache_path is not None and self.cache_path.is_file():
            try:
                loaded = json.loads(self.cache_path.read_text())
                self._cache = loaded if isinstance(loaded, dict) else {}
            except (OSError, ValueError):
                self._cache = {}

    def file(self, path: Path) -> str:
        """sha256 of a file's bytes (hex)."""
        st = path.stat()
        key = str(path.absolute())
        hit = self._cache.get(key)
        if hit and hit[0] == st.st_size and hit[1] == st.st_mtime_ns:
            return str(hit[2])
        h = hashlib.sha256()
        with open(path, "rb") as fh:
            while chunk := fh.read(_CHUNK):
                h.update(chunk)
        self.bytes_read += st.st_size
        digest = h.hexdigest()
        self._cache[key] = [st.st_size, st.st_mtime_ns, digest]
        return digest

    def path(self, path: str | os.PathLike) -> str:
        """sha256 of a file, or of a folder's files; "" when it cannot be read.

        A ``dicomweb:`` series is keyed by its address: DICOM UIDs name content that never
        changes (a changed series gets new UIDs).
        """
        if is_dicomweb(path):
            return hashlib.sha256(f"dicomweb\0{path}".encode()).hexdigest()
        p = Path(path)
        try:
            if p.is_file():
                return self.file(p)
            if p.is_dir():
                h = hashlib.sha256()
                for f in sorted(c for c in p.iterdir() if c.is_file()
                                and not c.name.startswith(".")):
                    h.update(f"{f.name}\0{f.stat().st_size}\0{self.file(f)}\n".encode())
                return h.hexdigest()
        except OSError:
            return ""
        return ""

    def save(self) -> None:
        """Write the cache (atomically; a failure to write it only costs a re-hash)."""
        if self.cache_path is None:
            return
        from mrc.io.paths import atomic_write

        try:
            atomic_write(self.cache_path, lambda tmp: tmp.write_text(json.dumps(self._cache)))
        except OSError:
            pass


def task_key(
    input_sha256: str,
    mask_sha256: str | None,
    run: RunSpec,
    method: str,
    config: MRCConfig,
    *,
    real_protocol: bool = False,
    confidence: tuple[tuple[str, float], ...] = (),
) -> str:
    """The content hash that identifies a task: input, mask, options, method, config (and
    the alarm's values when given: the default policy keeps the keys of before)."""
    doc = {
        "real_protocol": bool(real_protocol),
        "version": TASK_VERSION,
        "name": run.name,
        "input": input_sha256 or f"unreadable:{run.path}",
        "mask": mask_sha256 if mask_sha256 is not None else run.mask,
        "reference": run.reference,
        "contrast_frames": run.contrast_frames,
        "pixel_mm": run.pixel_mm,
        "method": method,
        "config": config.to_dict(),
    }
    if confidence:
        doc["confidence"] = dict(confidence)
    text = json.dumps(doc, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def error_text(exc: BaseException) -> str:
    """The one-line message of an error, as ``mrc.cli.report_error`` words it.

    Errors that are not the user's (a bug) keep their type name so they can be reported.
    """
    from mrc.errors import MRCError
    from mrc.io.paths import display_text, os_error_message

    if isinstance(exc, MRCError):
        text = str(exc)
    elif isinstance(exc, MemoryError):
        text = ("not enough memory; load a shorter or smaller sequence, or give the workers "
                "more memory (MRC_MEMORY_LIMIT refuses such inputs up front)")
    elif isinstance(exc, OSError):
        text = os_error_message(exc)
    else:
        text = f"internal error {type(exc).__name__}: {exc}"
    return display_text(" ".join(str(text).split()))


def row_path(out_dir: str | os.PathLike, key: str) -> Path:
    """Where the row of task ``key`` is kept (``rows/<key>.json``)."""
    return Path(out_dir) / "rows" / f"{key}.json"


def write_row(out_dir: str | os.PathLike, row: dict[str, Any]) -> Path:
    """Write a task's row atomically (a retried task replaces its row: no duplicates)."""
    from mrc.io.paths import atomic_write

    text = json.dumps(row, allow_nan=True, default=_plain)
    return atomic_write(row_path(out_dir, row["key"]), lambda tmp: tmp.write_text(text),
                        name="row")


def read_row(out_dir: str | os.PathLike, key: str) -> dict[str, Any] | None:
    """The row of task ``key``, or None (absent or unreadable: the task runs again)."""
    try:
        row = json.loads(row_path(out_dir, key).read_text())
    except (OSError, ValueError):
        return None
    return row if isinstance(row, dict) and row.get("key") == key else None


def finished_row(out_dir: str | os.PathLike, key: str) -> dict[str, Any] | None:
    """The row of a finished task (``ok`` or ``refused`` with its ``OUT.npz`` when ok)."""
    row = read_row(out_dir, key)
    if row is None or row.get("status") not in ("ok", "refused"):
        return None
    if row["status"] == "ok" and not (Path(out_dir) / row.get("out", "")).is_file():
        return None
    return row


def _plain(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON: {type(value).__name__}")


def _mean(values: np.ndarray) -> float:
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else float("nan")


def _median(values: np.ndarray) -> float:
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    return float(np.median(v)) if v.size else float("nan")


def base_row(task: BatchTask) -> dict[str, Any]:
    """The columns of a row known before the task runs (every other one None, or NaN for
    the float columns)."""
    from mrc.batch.table import COLUMNS

    row: dict[str, Any] = {name: float("nan") if kind == "float64" else None
                           for name, (kind, _) in COLUMNS.items()}
    row.update(
        key=task.key, run=task.run.name, path=task.run.path, kind=task.run.kind,
        method=task.method, preset=task.preset, input_sha256=task.input_sha256,
        config=json.dumps(task.config.to_dict(), sort_keys=True, default=str),
        out=f"{task.stem}.npz", log=f"{task.stem}.log",
    )
    return row


def run_task(task: BatchTask) -> dict[str, Any]:
    """Run one method on one run; write ``OUT.npz``, its log and its row; return the row.

    Never raises for a problem of the run (bad input, refusal, a bug in a method): the
    row says ``"failed"`` or ``"refused"`` with a one-line ``error``. Only a failure to
    write the row itself propagates (then Dask retries the task).
    """
    import cv2

    t0, c0 = time.perf_counter(), time.process_time()
    cv2.setNumThreads(int(task.cv_threads))
    row = base_row(task)
    row.update(worker=f"{socket.gethostname()}:{os.getpid()}",
               started_at=_dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"))
    out_dir = Path(task.out_dir)
    notes: list[str] = []
    with capture_engine_log() as logged:
        try:
            row.update(_run(task, out_dir, notes))
            row["status"] = "ok"
        except Exception as exc:  # one failed run must not stop the batch
            from mrc.errors import UnsupportedMethodError

            row["status"] = "refused" if isinstance(exc, UnsupportedMethodError) else "failed"
            row["error"] = error_text(exc)
            row["out"] = ""
    row["wall_s"] = time.perf_counter() - t0
    row["cpu_s"] = time.process_time() - c0
    row["finished_at"] = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    lines = [f"{task.run.name} {task.method} ({task.preset}): {row['status']}"]
    lines += [f"note: {n}" for n in notes] + logged
    if row["error"]:
        lines.append(f"error: {row['error']}")
    try:
        from mrc.io.paths import atomic_write

        text = "\n".join(lines) + "\n"
        atomic_write(out_dir / row["log"], lambda tmp: tmp.write_text(text), name="log")
    except OSError:
        row["log"] = ""
    write_row(out_dir, row)
    return row


def _run(task: BatchTask, out_dir: Path, notes: list[str]) -> dict[str, Any]:
    """The work of :func:`run_task`; returns the result columns."""
    from mrc.inputs import resolve_run_inputs, save_mask, truth_beside
    from mrc.io.runs import save_run
    from mrc.metrics import score_run, summarize
    from mrc.run import confidence_policy, run_sequence
    from mrc.sources import open_sequence
    from mrc.summary import frame_counts

    spec = task.run
    t_load = time.perf_counter()
    seq = open_sequence(spec.path, pixel_mm=spec.pixel_mm)
    load_s = time.perf_counter() - t_load
    # The gated method is given the run's cardiac phase (mrc.cardiac); others read none.
    inputs = resolve_run_inputs(seq, reference=spec.reference,
                                contrast_frames=spec.contrast_frames, mask=spec.mask,
                                cardiac="auto" if task.method == "gated" else "off")
    notes.extend(inputs.notes)
    truth = truth_beside(spec.path)
    policy = confidence_policy(True, has_spacing=seq.pixel_spacing_mm is not None,
                               **dict(task.confidence))
    run = run_sequence(
        seq.frames, reference=inputs.reference, contrast_frames=inputs.contrast_frames,
        mask=inputs.mask, method=task.method, config=task.config,
        fov_mask=inputs.fov_mask, pixel_spacing_mm=seq.pixel_spacing_mm, confidence=policy,
        cardiac_phase=inputs.cardiac_phase,
    )
    out = out_dir / f"{task.stem}.npz"
    save_run(out, run, pixel_spacing_mm=seq.pixel_spacing_mm, confidence=policy)
    if inputs.mask_is_auto:
        save_mask(out.with_name(f"{out.stem}-mask.png"), inputs.mask)
    live = run.live_frames
    spacing = seq.pixel_spacing_mm
    unit = "px" if spacing is None else "mm"
    expected = run.expected_error_px[live] * (1.0 if spacing is None else spacing)
    counts = frame_counts(run)
    cols: dict[str, Any] = {
        "n_frames": counts.n_frames,
        "n_live": counts.n_live,
        "n_lost": counts.n_lost,
        "n_lost_live": counts.n_lost_live,
        "n_lost_contrast": counts.n_lost_contrast,
        "n_low_confidence": counts.n_low_confidence,
        "height": int(seq.frames.shape[1]),
        "width": int(seq.frames.shape[2]),
        "reference": int(inputs.reference),
        "contrast_frames": format_frame_ranges(inputs.contrast_frames),
        "mask_auto": bool(inputs.mask_is_auto),
        "pixel_spacing_mm": float("nan") if spacing is None else float(spacing),
        "unit": unit,
        "load_s": load_s,
        "learning_s": float(run.learning_time_s),
        "ms_per_frame_median": _median(run.ms_per_frame[live]) if len(live) else float("nan"),
        "expected_error_mean": _mean(expected),
        "model_fallback": run.model_fallback,
        "truth": truth is not None,
    }
    if truth is not None and len(live):
        scores = score_run(run.masks, truth.masks, live, pixel_spacing_mm=spacing,
                           lost=run.lost)
        s = summarize(scores)
        cols.update(md_mean=float(s.md_mean), md_median=float(s.md_median),
                    r_mean=float(s.r_mean), r_median=float(s.r_median),
                    unit=scores[0].unit, scoring="phantom truth, live frames")
    elif truth is None and task.real_protocol:
        cols.update(_real_scores(seq, task, inputs, notes))
    return cols


def _real_scores(seq: Any, task: BatchTask, inputs: Any, notes: list[str]) -> dict[str, Any]:
    """MD and R of the real-run protocol (``mrc evaluate-real``), or a note why not."""
    from mrc.errors import MRCError
    from mrc.experiments.real import evaluate_real

    try:
        ev = evaluate_real(seq, methods=[task.method], config=task.config,
                           contrast_frames=inputs.contrast_frames, fov_mask=inputs.fov_mask)
    except MRCError as exc:
        notes.append(f"real-run protocol not applicable: {error_text(exc)}")
        return {"scoring": "none (real-run protocol not applicable)"}
    res = ev.get(task.method)
    if res is None or res.summary is None:
        why = "no result" if res is None else (res.reason or "no scored frame")
        notes.append(f"real-run protocol: {task.method}: {why}")
        return {"scoring": "none (real-run protocol: no score)"}
    s = res.summary
    notes.extend(ev.notes)
    return {
        "md_mean": float(s.md_mean), "md_median": float(s.md_median),
        "r_mean": float(s.r_mean), "r_median": float(s.r_median), "unit": ev.unit,
        "scoring": f"real-run protocol: train {format_frame_ranges(ev.train)}, "
                   f"test {format_frame_ranges(ev.scored)}",
    }
