"""Where a recording goes: an ``.rrd`` written safely, or a live viewer.

A file recording is written to ``<stem>.partial.rrd`` beside the destination and renamed
into place only when the run succeeds, so the destination is never half-written. Rerun
writes chunks as it goes, so a run killed part way leaves a readable ``.partial.rrd`` with
the frames logged so far.
"""

from __future__ import annotations

import datetime as _dt
import os
import re
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import rerun as rr

__all__ = ["APPLICATION_ID", "default_recording_path", "file_recording", "partial_path"]

APPLICATION_ID = "mrc"


def default_recording_path(
    sequence_name: str, methods: Sequence[str], *, now: _dt.datetime | None = None
) -> Path:
    """``recordings/<sequence>-<method[+method]>-<UTC time>.rrd`` relative to the cwd."""
    now = now or _dt.datetime.now(_dt.UTC)
    stamp = now.astimezone(_dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    safe = re.sub(r"[^A-Za-z0-9._+-]+", "_", f"{sequence_name}-{'+'.join(methods)}")
    return Path("recordings") / f"{safe}-{stamp}.rrd"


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
    with the frames logged so far.
    """
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = partial_path(dest)
    rec = rr.RecordingStream(application_id)
    rec.save(tmp)
    if recording_name:
        rec.send_recording_name(recording_name)
    try:
        yield rec
    except KeyboardInterrupt:
        _close(rec)
        raise
    except BaseException:
        _close(rec)
        tmp.unlink(missing_ok=True)
        raise
    _close(rec)
    os.replace(tmp, dest)


def _close(rec: rr.RecordingStream) -> None:
    rec.flush()
    rec.disconnect()
