"""Where a recording goes: an ``.rrd`` written safely, or a live viewer.

A file recording is written to ``<stem>.partial.rrd`` beside the destination and renamed
into place only when the run succeeds, so the destination is never half-written. Rerun
writes chunks as it goes, so a run killed part way leaves a readable ``.partial.rrd`` with
the frames logged so far; a run that fails with an error removes it. The destination is
checked before the run (:func:`check_recording_path`).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import os
import re
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import rerun as rr
import rerun.blueprint as rrb
from rerun import bindings as _rr_bindings

from mrc.frames import safe_name
from mrc.io.paths import OutputError, check_output_file, display_text, write_error

__all__ = [
    "APPLICATION_ID", "abort_partial", "check_recording_path", "default_recording_path",
    "file_recording", "finish_partial", "partial_path", "send_blueprint",
]

APPLICATION_ID = "mrc"


def default_recording_path(
    sequence_name: str, methods: Sequence[str], *, now: _dt.datetime | None = None
) -> Path:
    """``recordings/<sequence>-<method[+method]>-<UTC time>.rrd`` relative to the cwd."""
    now = now or _dt.datetime.now(_dt.UTC)
    stamp = now.astimezone(_dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    safe = safe_name(f"{sequence_name}-{'+'.join(methods)}", keep="+")
    return Path("recordings") / f"{safe[:120]}-{stamp}.rrd"


def check_recording_path(
    dest: str | os.PathLike,
    *,
    inputs: Sequence[str | os.PathLike] = (),
    name: str = "dest",
    create_parents: bool = False,
) -> Path:
    """Check, before the run, that a recording can be written at `dest` and its partial file.

    :func:`mrc.io.check_output_file` on `dest` (a UTF-8 name: Rerun cannot write to any
    other) and on its ``.partial.rrd``; neither may be one of `inputs`.

    Raises
    ------
    mrc.io.OutputError
    """
    dest = check_output_file(
        dest, inputs=inputs, name=name, create_parents=create_parents, require_utf8=True
    )
    check_output_file(
        partial_path(dest), inputs=inputs, name=f"the partial file of {name}",
        create_parents=create_parents, require_utf8=True,
    )
    return dest


def partial_path(dest: str | os.PathLike) -> Path:
    """The file a recording to ``dest`` is written to until it is complete."""
    dest = Path(dest)
    stem = dest.name[:-4] if dest.name.endswith(".rrd") else dest.name
    return dest.with_name(f"{stem}.partial.rrd")


@contextmanager
def file_recording(
    dest: str | os.PathLike, *, application_id: str = APPLICATION_ID, recording_name: str = ""
) -> Iterator[rr.RecordingStream]:
    """A recording stream saved to ``dest`` atomically.

    On success the stream is flushed, the file finalised (footer written) and renamed to
    ``dest``. On an :class:`Exception` the partial file is removed and ``dest`` untouched;
    on ``KeyboardInterrupt`` (or a kill) the partial file is kept: it opens in the viewer
    with the frames logged so far. A name that is not valid UTF-8, or a failure to write
    or rename the file (disk full, read-only), is one :class:`mrc.io.OutputError`; the
    destination is then untouched.
    """
    dest = Path(dest)
    tmp = partial_path(dest)
    try:
        os.fspath(dest).encode("utf-8")
    except UnicodeEncodeError:
        raise OutputError(
            f"{display_text(os.fspath(dest))}: the recording's file name is not valid UTF-8 "
            "(Rerun cannot write to it); choose a UTF-8 file name"
        ) from None
    try:
        dest.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise write_error(dest, exc, name="dest") from exc
    rec = rr.RecordingStream(application_id)
    try:
        rec.save(tmp)
        if recording_name:
            rec.send_recording_name(display_text(recording_name))
        yield rec
    except KeyboardInterrupt:
        _close(rec)
        raise
    except BaseException as exc:
        abort_partial(rec, dest, exc)
        raise
    finish_partial(rec, dest)


def finish_partial(rec: rr.RecordingStream, dest: str | os.PathLike) -> None:
    """Close ``rec`` (saving to :func:`partial_path` of ``dest``) and rename it to ``dest``.

    A write failure (disk full, read-only, nothing written) removes the partial file and
    is one :class:`mrc.io.OutputError`; ``dest`` is then untouched.
    """
    dest = Path(dest)
    tmp = partial_path(dest)
    try:
        _close(rec)
    except Exception as exc:
        tmp.unlink(missing_ok=True)
        os_exc = _rerun_os_error(exc, tmp)
        if os_exc is None:
            raise
        raise write_error(dest, os_exc, name="dest") from exc
    try:
        if not tmp.is_file() or tmp.stat().st_size == 0:
            raise OSError(errno.EIO, "Rerun wrote no recording", os.fspath(tmp))
        os.replace(tmp, dest)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise write_error(dest, exc, name="dest") from exc


def abort_partial(
    rec: rr.RecordingStream, dest: str | os.PathLike, exc: BaseException | None = None
) -> None:
    """Close ``rec`` and remove the partial file of ``dest``; ``dest`` stays untouched.

    Raises :class:`mrc.io.OutputError` when ``exc`` (what went wrong) was a write failure
    of the recording, so the caller's error says so; returns otherwise.
    """
    dest = Path(dest)
    tmp = partial_path(dest)
    with contextlib.suppress(Exception):  # the sink may be broken (disk full)
        _close(rec)
    tmp.unlink(missing_ok=True)
    os_exc = None if exc is None else _rerun_os_error(exc, tmp)
    if os_exc is not None:
        raise write_error(dest, os_exc, name="dest") from exc


_OS_ERROR = re.compile(r"\(os error (\d+)\)")


def _rerun_os_error(exc: BaseException, path: Path) -> OSError | None:
    """The OSError inside a Rerun error, or None when it is not a write failure.

    Rerun reports ``... No space left on device (os error 28)`` when the file cannot be
    created, and only ``File-writer thread shut down prematurely`` when a write fails
    during the run: the folder's free space then tells a full disk from another failure.
    """
    if isinstance(exc, OSError):
        return exc
    if not isinstance(exc, RuntimeError):
        return None
    m = _OS_ERROR.search(str(exc))
    if m:
        code = int(m.group(1))
        return OSError(code, os.strerror(code), os.fspath(path))
    if "file-writer" in str(exc).lower() or "failed to write" in str(exc).lower():
        try:
            st = os.statvfs(path.parent)
            full = st.f_bavail * st.f_frsize < 1 << 20
        except OSError:
            full = False
        code = errno.ENOSPC if full else errno.EIO
        return OSError(code, os.strerror(code), os.fspath(path))
    return None


def send_blueprint(rec: rr.RecordingStream, blueprint: rrb.BlueprintLike) -> None:
    """``rec.send_blueprint(blueprint)`` (active and default), without its leak.

    rerun-sdk 0.39's ``send_blueprint`` logs the blueprint into a temporary blueprint
    stream that it never disconnects: two threads and about 1 MB stay per call. This is
    the same sequence of calls (``rerun.blueprint.api.create_in_memory_blueprint``) with
    the temporary stream disconnected. Every recording of the project (``mrc-viewer run``,
    the app's runs, previews and view changes) sends its blueprint through here.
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


def _close(rec: rr.RecordingStream) -> None:
    rec.flush()
    rec.disconnect()
