"""The clinician's browser app (Gradio, with the Rerun web viewer embedded).

The session logic is plain Python, testable without a browser, and never imports its
view: :mod:`~mrc_viewer.app.session` (the per-tab state), :mod:`~mrc_viewer.app.registry`
(open sessions, the run queue), :mod:`~mrc_viewer.app.uploads` (what an upload or a typed
path may be), :mod:`~mrc_viewer.app.loading`, :mod:`~mrc_viewer.app.editing` (reference,
training range, vessel mask), :mod:`~mrc_viewer.app.live` (the recordings streamed to the
viewer: preview and run), :mod:`~mrc_viewer.app.cursor` (the viewer's time cursor and
flags), :mod:`~mrc_viewer.app.summary` (what the page says of a run) and
:mod:`~mrc_viewer.app.outputs` (reviews and exports). :mod:`~mrc_viewer.app.view` changes
what the viewer shows (layers, window) without touching a run. The Gradio side is
:mod:`~mrc_viewer.app.controller` (the callbacks), :mod:`~mrc_viewer.app.updates` (the
page's component updates), :mod:`~mrc_viewer.app.layout` (:func:`build_app`) and
:mod:`~mrc_viewer.app.cli` (``mrc-viewer app``, :func:`main`).

Dependencies point one way: controller -> {loading, editing, live, view, cursor, summary,
outputs} -> session; live and view also use :mod:`mrc_viewer.record`. ``build_app`` and
``main`` are imported on first use, so ``import mrc_viewer.app.session`` loads no Gradio.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__all__ = ["build_app", "main"]

if TYPE_CHECKING:
    from mrc_viewer.app.cli import main
    from mrc_viewer.app.layout import build_app


def __getattr__(name: str) -> Any:
    if name == "build_app":
        from mrc_viewer.app.layout import build_app

        return build_app
    if name == "main":
        from mrc_viewer.app.cli import main

        return main
    raise AttributeError(f"module 'mrc_viewer.app' has no attribute {name!r}")
