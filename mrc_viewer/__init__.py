"""Rerun review recordings of MRC runs (``mrc-viewer run``) and, later, the app.

The engine (:mod:`mrc`) never imports rerun; this package turns its results into entities.
"""

from mrc_viewer.recording import (
    MethodSummary,
    RecordingLogger,
    RecordingLogHandler,
    RunSummary,
    record_run,
)
from mrc_viewer.sinks import default_recording_path, file_recording, partial_path

__all__ = [
    "MethodSummary",
    "RecordingLogHandler",
    "RecordingLogger",
    "RunSummary",
    "default_recording_path",
    "file_recording",
    "partial_path",
    "record_run",
]
