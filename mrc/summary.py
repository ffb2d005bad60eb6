"""One count of every frame's roadmap state, shared by every surface that reports a run.

Each frame of a run is in exactly one state: a **confident** roadmap, a **low-confidence**
roadmap (a fallback or gated tier, or an expected error over the threshold) or **lost** (no
roadmap). The states are counted over *every* frame, contrasted (training) frames
included, and split by phase, so the numbers add up::

    n_frames == n_confident + n_low_confidence + n_lost
    n_lost == n_lost_live + n_lost_contrast

The command line, ``OUT.npz``, the recordings' summary, the app, the batch table and the
DICOM, PNG and MP4 exports all take their counts from :func:`frame_counts` (or
:func:`count_frames` where only the arrays are at hand), and mark a lost frame with
:data:`LOST_TEXT`.

Examples
--------
>>> import numpy as np
>>> c = count_frames(np.array([0, 0, 1, 1, 0, 1], bool), contrast_frames=(0, 1, 2))
>>> c.n_lost, c.n_lost_live, c.n_lost_contrast, c.n_confident
(3, 2, 1, 3)
>>> c.line()
'3 of 6 frames lost (2 live, 1 contrasted)'
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from mrc.errors import InputError
from mrc.metrics import SequenceSummary

__all__ = [
    "LOST_TEXT", "FrameCounts", "MethodSummary", "RunSummary", "count_frames", "frame_counts",
]

#: How every image export marks a frame without a roadmap (burned into the SC, PNG, MP4).
LOST_TEXT = "NO ROADMAP (tracking lost)"


@dataclass(frozen=True)
class FrameCounts:
    """How many frames of a run are in each roadmap state.

    Attributes
    ----------
    n_frames, n_live : int
        Frames of the run; those outside the contrast phase.
    n_lost_live, n_lost_contrast : int
        Frames without a roadmap (tracking lost), live and contrasted.
    n_low_confidence_live, n_low_confidence_contrast : int
        Frames with a roadmap flagged low-confidence (never a lost one), live and
        contrasted.
    n_fallback : int
        Low-confidence frames whose roadmap came through a fallback or gated tier (any
        tier name: ``floor``, ``affine``, ``global``, ``phase``, ``image``, ...); the
        others passed only the expected error's threshold.
    tiers : tuple of (str, int)
        Low-confidence frames by tier, sorted by name.
    lost_frames : tuple of int
        The lost frames' indices.
    """

    n_frames: int
    n_live: int
    n_lost_live: int
    n_lost_contrast: int
    n_low_confidence_live: int
    n_low_confidence_contrast: int
    n_fallback: int
    tiers: tuple[tuple[str, int], ...] = ()
    lost_frames: tuple[int, ...] = ()

    @property
    def n_contrast(self) -> int:
        """Contrasted (training) frames."""
        return self.n_frames - self.n_live

    @property
    def n_lost(self) -> int:
        """Frames without a roadmap, every phase."""
        return self.n_lost_live + self.n_lost_contrast

    @property
    def n_low_confidence(self) -> int:
        """Frames with a low-confidence roadmap, every phase."""
        return self.n_low_confidence_live + self.n_low_confidence_contrast

    @property
    def n_expected_error(self) -> int:
        """Low-confidence frames flagged by the expected error only (no tier)."""
        return self.n_low_confidence - self.n_fallback

    @property
    def n_confident(self) -> int:
        """Frames with a confident roadmap."""
        return self.n_frames - self.n_lost - self.n_low_confidence

    @property
    def n_roadmap(self) -> int:
        """Frames with a roadmap (confident or not)."""
        return self.n_frames - self.n_lost

    def lost_text(self) -> str:
        """``"3 of 6 frames lost (1 live, 2 contrasted)"``, or ``"0 of 6 frames lost"``."""
        text = f"{self.n_lost} of {self.n_frames} frames lost"
        if self.n_lost:
            text += f" ({self.n_lost_live} live, {self.n_lost_contrast} contrasted)"
        return text

    def low_confidence_text(self) -> str:
        """``"2 low-confidence (1 live, 1 contrasted; 1 by the expected error only, 1
        fallback: 1 floor)"``, or "" when there is none."""
        n = self.n_low_confidence
        if not n:
            return ""
        tiers = ", ".join(f"{k} {t}" for t, k in self.tiers)
        fallback = f"{self.n_fallback} fallback" + (f": {tiers}" if tiers else "")
        return (
            f"{n} low-confidence ({self.n_low_confidence_live} live, "
            f"{self.n_low_confidence_contrast} contrasted; {self.n_expected_error} by the "
            f"expected error only, {fallback})"
        )

    def line(self) -> str:
        """The lost and low-confidence counts in one phrase (as the CLI prints them)."""
        low = self.low_confidence_text()
        return self.lost_text() + (f", {low}" if low else "")

    def to_dict(self) -> dict[str, Any]:
        """Every count, derived ones included (JSON-ready; ``tiers`` a dict)."""
        doc = asdict(self)
        doc["tiers"] = dict(self.tiers)
        doc["lost_frames"] = list(self.lost_frames)
        for name in ("n_contrast", "n_lost", "n_low_confidence", "n_expected_error",
                     "n_confident", "n_roadmap"):
            doc[name] = getattr(self, name)
        return doc


def count_frames(
    lost: np.ndarray,
    *,
    contrast_frames: Iterable[int] = (),
    low_confidence: np.ndarray | None = None,
    fallback: np.ndarray | None = None,
) -> FrameCounts:
    """Count every frame's roadmap state from the run's per-frame arrays.

    Parameters
    ----------
    lost : ndarray, shape (T,), bool
        Tracking lost (no roadmap).
    contrast_frames : iterable of int
        The contrasted (training) frames; the others are live.
    low_confidence : ndarray, shape (T,), bool, optional
        The run's alarm; a lost frame is counted as lost, never as low-confidence.
    fallback : ndarray, shape (T,), str, optional
        The tier of each frame (``""``: none).

    Returns
    -------
    FrameCounts

    Raises
    ------
    mrc.errors.InputError
        Arrays of different lengths, or a contrasted frame outside ``0..T-1``.
    """
    lost = np.asarray(lost, bool).reshape(-1)
    t = len(lost)
    low = np.zeros(t, bool) if low_confidence is None else np.asarray(low_confidence, bool)
    tiers = np.full(t, "") if fallback is None else np.asarray(fallback, str)
    if low.shape != (t,) or tiers.shape != (t,):
        raise InputError(
            f"count_frames: low_confidence and fallback must have shape ({t},) like lost, "
            f"got {low.shape} and {tiers.shape}"
        )
    contrast = np.zeros(t, bool)
    cf = [int(i) for i in contrast_frames]
    bad = [i for i in cf if not 0 <= i < t]
    if bad:
        raise InputError(
            f"contrast_frames: {bad[:5]} fall outside 0..{t - 1}",
            param="contrast_frames",
        )
    contrast[cf] = True
    low = low & ~lost
    by_tier = Counter(tiers[low & (tiers != "")].tolist())
    return FrameCounts(
        n_frames=t,
        n_live=int((~contrast).sum()),
        n_lost_live=int((lost & ~contrast).sum()),
        n_lost_contrast=int((lost & contrast).sum()),
        n_low_confidence_live=int((low & ~contrast).sum()),
        n_low_confidence_contrast=int((low & contrast).sum()),
        n_fallback=int(sum(by_tier.values())),
        tiers=tuple(sorted(by_tier.items())),
        lost_frames=tuple(int(i) for i in np.flatnonzero(lost)),
    )


def frame_counts(result: Any) -> FrameCounts:
    """:func:`count_frames` of a :class:`mrc.run.RunResult` (or anything with its
    ``lost``, ``contrast_frames``, ``low_confidence`` and ``fallback``)."""
    return count_frames(
        result.lost,
        contrast_frames=result.contrast_frames,
        low_confidence=getattr(result, "low_confidence", None),
        fallback=getattr(result, "fallback", None),
    )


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
    error was off); ``refresh_advice`` "" or the call for a new contrast injection (with
    why and since which frame). ``probability`` is the alarm's p (flagged when
    ``P(error > threshold) >= p``, :mod:`mrc.alarm`; None: the expected error was off) and
    ``hold_frames`` how many frames a flag holds; ``reinjection_cause`` and
    ``reinjection_onset`` the advice's cause (:data:`mrc.alarm.CAUSES`) and the frame it
    began ("" and -1 without advice).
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
    probability: float | None = None
    hold_frames: int = 0
    reinjection_cause: str = ""
    reinjection_onset: int = -1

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
    """What a recorded run did (:func:`mrc_viewer.record.recorder.record_run`, the app)."""

    n_frames: int
    methods: list[MethodSummary]
    loop_ms: list[float] = field(default_factory=list)

    @property
    def median_loop_ms(self) -> float:
        """Median wall time of one frame of the loop (all methods and logging), ms."""
        return float(np.median(self.loop_ms)) if self.loop_ms else float("nan")
