"""The summary of a recorded run: per method, timings, frame counts and accuracy."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mrc.metrics import SequenceSummary
from mrc.summary import FrameCounts

__all__ = ["MethodSummary", "RunSummary", "fmt_value"]


@dataclass
class MethodSummary:
    """What one method did over the sequence.

    ``counts`` is :func:`mrc.summary.frame_counts` of the run: every frame, contrasted
    ones included, the same count the command line, ``OUT.npz``, the app, the batch table
    and the exports report. ``n_lost`` and ``n_low_confidence`` are its frames without a
    roadmap, and with a low-confidence roadmap (a fallback or gated tier, or an expected
    error over the threshold); ``n_fallback`` and ``n_expected_error`` split the latter
    (a fallback frame whose expected error also passed counts as fallback).
    ``expected_error_median`` (in
    ``confidence_unit``) is the median over the live frames where it is defined (NaN if
    none); ``threshold`` the low-confidence threshold in that unit (None: the expected
    error was off); ``refresh_advice`` "" or the call for a new contrast injection.
    """

    method: str
    learning_time_s: float
    ms_per_frame: list[float] = field(default_factory=list)
    live_ms: list[float] = field(default_factory=list)
    n_lost: int = 0
    n_low_confidence: int = 0
    accuracy: SequenceSummary | None = None
    n_fallback: int = 0
    n_expected_error: int = 0
    expected_error_median: float = float("nan")
    confidence_unit: str = "mm"
    threshold: float | None = None
    refresh_advice: str = ""
    counts: FrameCounts | None = None

    def confidence_text(self) -> str:
        """``"N low-confidence (...)"`` or "" when no frame was low-confidence."""
        n = self.n_low_confidence
        if not n:
            return ""
        over = (f"expected error > {self.threshold:g} {self.confidence_unit}"
                if self.threshold is not None else "expected error")
        if n == self.n_expected_error:
            return f"{n} low-confidence ({over})"
        if not self.n_expected_error:
            return f"{n} low-confidence (fallback)"
        return f"{n} low-confidence ({self.n_fallback} fallback, {self.n_expected_error} {over})"

    def lost_text(self) -> str:
        """``"N of T frames lost (L live, C contrasted)"`` (``"N frames lost"`` without
        :attr:`counts`)."""
        return self.counts.lost_text() if self.counts else f"{self.n_lost} frames lost"

    @property
    def median_ms(self) -> float:
        """Median prediction time over the live frames, ms (NaN if none)."""
        values = self.live_ms or self.ms_per_frame
        return float(np.median(values)) if values else float("nan")

    def line(self) -> str:
        """One human-readable line."""
        text = (
            f"{self.method}: learning {self.learning_time_s:.3f} s, "
            f"{self.median_ms:.1f} ms/frame (median over live frames), {self.lost_text()}"
        )
        if self.n_low_confidence:
            text += f", {self.confidence_text()}"
        return text + (f"; {self.accuracy.line()}" if self.accuracy is not None else "")


@dataclass
class RunSummary:
    """What :func:`record_run` recorded."""

    n_frames: int
    methods: list[MethodSummary]
    loop_ms: list[float] = field(default_factory=list)

    @property
    def median_loop_ms(self) -> float:
        """Median wall time of one frame of the loop (all methods and logging), ms."""
        return float(np.median(self.loop_ms)) if self.loop_ms else float("nan")


def fmt_value(value: Any) -> str:
    if isinstance(value, float):
        return "—" if math.isnan(value) else f"{value:.4g}"
    return str(value)
