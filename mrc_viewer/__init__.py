"""Rerun review recordings of MRC runs (``mrc-viewer run``), exports and the browser app.

Layout: :mod:`mrc_viewer.record` writes Rerun (entities, sinks, the logger, the run
recorder, the app's preview) and knows nothing of Gradio; :mod:`mrc_viewer.app` is the
Gradio app (session logic, layout, controller); the top level holds what needs neither
(:mod:`~mrc_viewer.display`, :mod:`~mrc_viewer.exports`, :mod:`~mrc_viewer.review`) and the
``mrc-viewer`` command (:mod:`~mrc_viewer.cli`).

The engine (:mod:`mrc`) never imports rerun; this package turns its results into entities.
It needs the ``viewer`` extra (``pip install 'mrc[viewer]'``; the app needs ``app``). The
names below are imported on first use, so ``import mrc_viewer`` alone loads no Rerun and
``mrc-viewer`` can say in one line which extra is missing.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from mrc import __version__
from mrc_viewer import _privacy  # noqa: F401  (usage analytics off before rerun/gradio load)

__all__ = [
    "MethodSummary",
    "RecordingLogHandler",
    "RecordingLogger",
    "RunSummary",
    "__version__",
    "default_recording_path",
    "file_recording",
    "partial_path",
    "record_run",
]

# Public name -> the submodule that defines it.
_LAZY = {
    "MethodSummary": "mrc.summary",
    "RecordingLogHandler": "mrc_viewer.record.recorder",
    "RecordingLogger": "mrc_viewer.record.logger",
    "RunSummary": "mrc.summary",
    "record_run": "mrc_viewer.record.recorder",
    "default_recording_path": "mrc_viewer.record.sinks",
    "file_recording": "mrc_viewer.record.sinks",
    "partial_path": "mrc_viewer.record.sinks",
}

if TYPE_CHECKING:
    from mrc.summary import MethodSummary, RunSummary
    from mrc_viewer.record.logger import RecordingLogger
    from mrc_viewer.record.recorder import RecordingLogHandler, record_run
    from mrc_viewer.record.sinks import default_recording_path, file_recording, partial_path


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'mrc_viewer' has no attribute {name!r}")
    from mrc._extras import require

    require("viewer", "rerun")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
