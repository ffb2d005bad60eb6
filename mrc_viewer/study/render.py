"""A blinded showing as images: the case's frames with each labelled roadmap drawn on them.

:class:`ShowingFrames` opens a showing's sequence (:func:`mrc.sources.open_sequence`) and
run files (:func:`mrc.io.runs.load_run`) once and draws frame ``k`` of every panel with
:func:`mrc_viewer.display.render_overlay`, tiled left to right in panel order. The only
text drawn is the frame index and the neutral label (``frame 12 | A``); the badges of
lost and low-confidence frames carry no reason (a reason can name a method's tier), and
nothing read from a run file (its method, its configuration) reaches the image.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mrc.errors import InputError
from mrc.io.runs import load_run
from mrc.sources import open_sequence
from mrc_viewer.display import preset_window, render_overlay, tile_horizontal, window_level

__all__ = ["ShowingFrames", "showing_frames"]


class ShowingFrames:
    """The windowed frames of a case and the runs of its panels (see the module)."""

    def __init__(self, source: str, pixel_mm: float | None,
                 panels: Sequence[tuple[str, Path | None]]) -> None:
        seq = open_sequence(source, pixel_mm=pixel_mm)
        center, width = preset_window(seq.frames, "default", file_window=seq.window,
                                      fov_mask=seq.fov_mask)
        self.display = window_level(seq.frames, center, width)
        self.labels = tuple(label for label, _ in panels)
        self.runs = []
        for label, path in panels:
            run = None if path is None else load_run(path)[0]
            if run is not None and run.masks.shape != self.display.shape:
                raise InputError(f"panel {label}: its run file does not match the case's "
                                 "frames; prepare the study again")
            self.runs.append(run)

    @property
    def n_frames(self) -> int:
        """Frames of the case."""
        return int(self.display.shape[0])

    def render(self, k: int) -> np.ndarray:
        """Frame ``k`` of every panel, tiled: ndarray (H, W_total, 3) uint8."""
        k = int(np.clip(k, 0, self.n_frames - 1))
        frame = self.display[k]
        images = []
        for label, run in zip(self.labels, self.runs, strict=True):
            if run is None:  # not prepared: the frame alone, marked
                images.append(render_overlay(frame, np.zeros_like(frame, bool), lost=True,
                                             frame_index=k, method=label,
                                             reason="not prepared"))
                continue
            images.append(render_overlay(
                frame, run.masks[k], lost=bool(run.lost[k]),
                low_confidence=bool(run.low_confidence[k]), frame_index=k, method=label))
        return tile_horizontal(images)


_CACHE: OrderedDict[tuple, ShowingFrames] = OrderedDict()
_LOCK = threading.Lock()
_CACHE_SIZE = 3


def showing_frames(source: str, pixel_mm: float | None,
                   panels: Sequence[tuple[str, Path | None]]) -> ShowingFrames:
    """A :class:`ShowingFrames`, kept for the last few showings (navigation back and forth)."""
    key = (source, pixel_mm, tuple(panels))
    with _LOCK:
        if key in _CACHE:
            _CACHE.move_to_end(key)
            return _CACHE[key]
    frames = ShowingFrames(source, pixel_mm, panels)
    with _LOCK:
        _CACHE[key] = frames
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
    return frames
