"""The low-confidence alarm: "the error is above X mm with probability p", sticky, with advice.

Not in the paper. :mod:`mrc.confidence` gives every frame a *raw* expected error, a linear
quantile fit of the true error on the calibration phantoms. Its ranking transfers to cases
it never saw, its **scale** does not (on new cases it underestimated large errors
about fourfold). This module turns it into an alarm whose scale is checked on families of
cases held out from each other:

**Conformal scale.** On calibration rows of several *families* of phantom runs (kinds of
case: deeper breaths, bulk drifts, dose drops, beating hearts, real backgrounds...), the
ratio ``r = true error / raw expected error`` is collected; :class:`ConformalScale` keeps
its quantiles (split conformal prediction with a finite-sample correction). Then for a live
frame with raw error ``e``:

- ``P(error > X) = P(r > X / e)`` (:meth:`ConformalScale.probability_above`),
- the **expected error** is the bound the error passes with probability ``p``:
  ``e * q_{1-p}(r)`` (:meth:`ConformalScale.bound`), so a frame is flagged exactly when its
  expected error passes X.

A ratio rather than a residual because the raw errors span two decades (0.1-10 px): an
additive margin that covers a 3 mm error would flag every good frame. ``benchmarks/
bench_alarm.py`` fits the scale leaving out the family it scores (the family is unseen
twice: by the raw fit and by the scale), docs/CONFIDENCE.md reports the numbers.

**Sticky.** After a flagged frame the alarm holds for ``hold`` frames (:func:`hold_alarm`,
:class:`StickyAlarm`): a roadmap that went wrong does not flicker back to confident for a
frame between two bad ones; 8 frames at 7.5 frames/s (1.07 s) cover a heartbeat at 56 bpm
or faster. A frame whose expected error falls to a fraction of X (half by default)
releases it early: when a breath deeper than the contrasted ones takes the roadmap off at
inspiration only, its good frames at expiration are not flagged.

**Re-injection advice.** After ``refresh_after_frames`` flagged live frames in a row,
:func:`reinjection_advice` says why (a bulk shift, drift beyond the trained range, tracking
thinning, or the model's own uncertainty: :data:`CAUSES`) from the signals of the flagged
frames, and how many frames ago the cause began (the first frame, going back, from which
its signal stayed above its normal level).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from mrc.errors import InputError

__all__ = [
    "CAUSES",
    "CAUSE_LABELS",
    "ConformalScale",
    "ReinjectionAdvice",
    "StickyAlarm",
    "abnormal_causes",
    "fit_conformal",
    "frame_cause",
    "hold_alarm",
    "reinjection_advice",
]

#: Quantile levels a :class:`ConformalScale` stores.
LEVELS: tuple[float, ...] = tuple(np.round(np.linspace(0.0, 1.0, 101), 2).tolist())

#: Why a roadmap went wrong, as the re-injection advice says it (checked in this order).
CAUSES: tuple[str, ...] = ("tracking", "bulk_shift", "beyond_range", "uncertain")
CAUSE_LABELS: dict[str, str] = {
    "bulk_shift": "a bulk shift of the patient (still anatomy moved)",
    "beyond_range": "drift beyond the trained range (motion the contrasted frames never saw)",
    "tracking": "tracking thinning (tracks lost or disagreeing with their neighbours)",
    "uncertain": "the motion model's own uncertainty (its predictions disagree)",
}
#: Signals of each cause, and the level (px or share) above which the signal is abnormal.
#: Tracking first: when most tracks fail (a dose drop), the still corners' few survivors
#: and the extrapolation say nothing; a bulk shift loses at most 30 % of the tracks on the
#: alarm's held-out families, a dose drop 45-65 % (median over its frames).
CAUSE_SIGNALS: dict[str, dict[str, float]] = {
    "tracking": {"untracked_share": 0.4, "unpredicted_share": 0.2, "outlier_track_share": 0.35},
    "bulk_shift": {"still_motion_px": 3.0},
    "beyond_range": {"extrapolation_px": 2.0, "library_correction_px": 6.0},
    "uncertain": {"spread_px": 1.5, "tissue_gap_px": 1.0},
}


@dataclass(frozen=True)
class ConformalScale:
    """Quantiles of the ratio true / raw expected error on calibration rows.

    Attributes
    ----------
    ratios : tuple of float
        The ratio's quantile at each level of :data:`LEVELS` (non-decreasing), with the
        split-conformal correction (level ``q`` read at ``ceil((n + 1) q) / n``).
    n : int
        Number of calibration rows.
    source : str
        How it was made (families, command).
    """

    ratios: tuple[float, ...]
    n: int
    source: str = ""

    def __post_init__(self) -> None:
        r = np.asarray(self.ratios, np.float64)
        if (
            r.shape != (len(LEVELS),)
            or not np.isfinite(r).all()
            or (r < 0).any()
            or (np.diff(r) < 0).any()
        ):
            raise InputError(
                f"ConformalScale.ratios: expected {len(LEVELS)} finite non-negative "
                f"non-decreasing quantiles, got {r.shape} {r[:3]}..."
            )
        if self.n < 1:
            raise InputError(f"ConformalScale.n: expected >= 1, got {self.n!r}")

    def quantile(self, level: float) -> float:
        """The ratio's quantile at ``level`` in [0, 1] (interpolated between levels)."""
        return float(np.interp(level, LEVELS, self.ratios))

    def bound(self, raw_px: np.ndarray | float, level: float) -> np.ndarray | float:
        """The error the frame stays under with probability ``level``: raw * quantile."""
        return (
            np.asarray(raw_px, np.float64) * self.quantile(level)
            if np.ndim(raw_px)
            else float(raw_px) * self.quantile(level)
        )

    def probability_above(
        self, raw_px: np.ndarray | float, x_px: np.ndarray | float
    ) -> np.ndarray | float:
        """``P(error > x)`` for a frame of raw expected error ``raw_px`` (NaN where NaN).

        ``P(r > x / raw)``, the ratio's survival read from its quantiles (linear between
        them); 1 below the smallest ratio, 0 above the largest.
        """
        raw = np.asarray(raw_px, np.float64)
        x = np.asarray(x_px, np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(raw > 0, x / raw, np.inf)
        r = np.asarray(self.ratios)
        # Survival at t: 1 - F(t), F from the quantile table (flat steps: take the last).
        cdf = np.interp(t, r, LEVELS, left=0.0, right=1.0)
        hi = np.searchsorted(r, t, side="right")
        cdf = np.where(
            (hi > 0) & (hi < len(r)) & (r[np.clip(hi - 1, 0, len(r) - 1)] == t),
            np.asarray(LEVELS)[np.clip(hi - 1, 0, len(r) - 1)],
            cdf,
        )
        out = np.where(np.isfinite(raw), 1.0 - cdf, np.nan)
        return out if np.ndim(out) else float(out)

    def to_dict(self) -> dict[str, Any]:
        """Plain dictionary (for ``confidence.json``)."""
        return {
            "ratios": [round(float(v), 5) for v in self.ratios],
            "n": int(self.n),
            "source": self.source,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ConformalScale:
        """Inverse of :meth:`to_dict`."""
        try:
            return cls(
                tuple(float(v) for v in data["ratios"]), int(data["n"]), str(data.get("source", ""))
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"confidence calibration: bad 'conformal' entry ({exc!r})") from None


def fit_conformal(
    raw_px: np.ndarray,
    true_px: np.ndarray,
    *,
    groups: np.ndarray | None = None,
    source: str = "",
) -> ConformalScale:
    """The :class:`ConformalScale` of calibration rows (raw expected and true errors).

    Parameters
    ----------
    raw_px, true_px : ndarray, shape (N,)
        Rows where either is not finite, or the raw error is not positive, are left out.
    groups : ndarray, shape (N,), optional, keyword-only
        The family of each row: every family then weighs the same in the quantiles
        (each row ``1 / rows of its family``), so that a large family (the calibration
        suite) does not set the scale alone. None: every row weighs the same.
    source : str, keyword-only

    Examples
    --------
    >>> raw = np.ones(99)
    >>> s = fit_conformal(raw, np.linspace(0.02, 1.98, 99))
    >>> round(s.quantile(0.5), 2), round(float(s.probability_above(1.0, 1.5)), 2)
    (1.0, 0.25)
    """
    raw = np.asarray(raw_px, np.float64)
    true = np.asarray(true_px, np.float64)
    if raw.shape != true.shape or raw.ndim != 1:
        raise InputError(
            f"fit_conformal: expected raw_px and true_px of one shape (N,), got {raw.shape} "
            f"and {true.shape}"
        )
    if groups is not None and np.shape(groups) != raw.shape:
        raise InputError(
            f"fit_conformal: groups must have shape {raw.shape}, got {np.shape(groups)}",
            param="groups",
        )
    ok = np.isfinite(raw) & np.isfinite(true) & (raw > 0)
    n = int(np.count_nonzero(ok))
    if n < 10:
        raise InputError(f"fit_conformal: need at least 10 usable rows, got {n}")
    ratio = true[ok] / raw[ok]
    if groups is None:
        weight = np.ones(n)
    else:
        g = np.asarray(groups)[ok]
        _, inverse, counts = np.unique(g, return_inverse=True, return_counts=True)
        weight = 1.0 / counts[inverse]
    order = np.argsort(ratio, kind="stable")
    ratio, weight = ratio[order], weight[order]
    cum = np.cumsum(weight) / weight.sum()
    # Split-conformal correction: level q is read at ceil((n + 1) q) / n, n the number of
    # families' worth of rows (the effective sample size of the weights).
    n_eff = weight.sum() ** 2 / np.sum(weight**2)
    levels = np.minimum(1.0, np.ceil((n_eff + 1) * np.asarray(LEVELS)) / n_eff)
    idx = np.minimum(np.searchsorted(cum, levels - 1e-12, side="left"), n - 1)
    q = np.maximum.accumulate(np.maximum(ratio[idx], 0.0))
    q[0] = ratio[0]
    return ConformalScale(tuple(float(v) for v in q), n, source)


def hold_alarm(
    raw_low: Iterable[bool],
    hold: int,
    expected: Iterable[float] | None = None,
    release: float = 0.0,
) -> np.ndarray:
    """Flags that stay up for ``hold`` frames after each raw flag (consecutive frames),
    while the frame's ``expected`` error stays above ``release`` (:class:`StickyAlarm`).

    >>> hold_alarm([0, 1, 0, 0, 0, 1, 0], 2).astype(int).tolist()
    [0, 1, 1, 1, 0, 1, 1]
    >>> held = hold_alarm([0, 1, 0, 0, 0], 3, expected=[0, 2, 0.8, 0.3, 0.9], release=0.5)
    >>> held.astype(int).tolist()
    [0, 1, 1, 0, 0]
    """
    raw = [bool(v) for v in raw_low]
    values = [np.nan] * len(raw) if expected is None else [float(v) for v in expected]
    if len(values) != len(raw):
        raise InputError(
            f"hold_alarm: expected one expected error per frame ({len(raw)}), got {len(values)}"
        )
    alarm = StickyAlarm(hold, release)
    pairs = enumerate(zip(raw, values, strict=True))
    return np.array([alarm.update(i, r, v)[0] for i, (r, v) in pairs], bool)


class StickyAlarm:
    """The alarm of one method over consecutive frames (the run loop's, frame by frame).

    A frame is flagged when its own verdict is low, or when one of the ``hold`` frames
    before it was and the alarm has not been released since: it is released by a frame
    whose expected error falls to ``release`` or below (a roadmap that is clearly good
    again, not one hovering under the threshold; an undefined error does not release).
    :meth:`reset` forgets (a frame that does not follow the previous one).

    Parameters
    ----------
    hold : int
        Frames a flag holds (>= 0).
    release : float
        The expected error (the unit of the values given to :meth:`update`) at or below
        which a held alarm is released; 0 (default): only time releases it.
    """

    def __init__(self, hold: int, release: float = 0.0) -> None:
        if isinstance(hold, bool) or not isinstance(hold, int) or hold < 0:
            raise InputError(f"hold: expected an int >= 0, got {hold!r}", param="hold")
        self.hold = hold
        self.release = float(release)
        self.reset()

    def reset(self) -> None:
        """Forget the last flag."""
        self.since: int | None = None  # frames since the last raw flag
        self.first: int | None = None  # frame index of the last raw flag

    def update(
        self, index: int, raw_low: bool, expected: float = float("nan")
    ) -> tuple[bool, int | None]:
        """Whether frame ``index`` is flagged, and the raw flag that holds it (its index;
        None when the frame is flagged on its own or not at all)."""
        if raw_low:
            self.since, self.first = 0, index
            return True, None
        if self.since is None:
            return False, None
        self.since += 1
        if self.since <= self.hold and not expected <= self.release:
            return True, self.first
        self.reset()
        return False, None


def abnormal_causes(signals: Mapping[str, float], beyond: Sequence[str] = ()) -> tuple[str, ...]:
    """The causes of :data:`CAUSES` whose signals are above their normal level in one
    frame (in the order of :data:`CAUSES`; the first is the frame's main cause).

    ``beyond``: the frame's signals beyond the calibrated range
    (:attr:`mrc.confidence.FrameConfidence.beyond`), which count as ``beyond_range``.

    >>> abnormal_causes({"still_motion_px": 6.0, "extrapolation_px": 4.0})
    ('bulk_shift', 'beyond_range')
    >>> abnormal_causes({"untracked_share": 0.5, "still_motion_px": 0.2})
    ('tracking',)
    >>> abnormal_causes({"untracked_share": 0.6, "still_motion_px": 9.0})
    ('tracking', 'bulk_shift')
    """
    found = []
    for cause in CAUSES:
        levels = CAUSE_SIGNALS[cause]
        if (cause == "beyond_range" and beyond) or any(
            np.isfinite(signals.get(s, np.nan)) and signals[s] > level
            for s, level in levels.items()
        ):
            found.append(cause)
    return tuple(found)


def frame_cause(signals: Mapping[str, float], beyond: Sequence[str] = ()) -> str:
    """The main cause of one frame (the first of :func:`abnormal_causes`; "" when none)."""
    found = abnormal_causes(signals, beyond)
    return found[0] if found else ""


@dataclass(frozen=True)
class ReinjectionAdvice:
    """A call for a new contrast injection.

    Attributes
    ----------
    frame : int
        The frame at which it is given (the ``run_length``-th flagged live frame in a row).
    first : int
        The first flagged frame of that run.
    cause : str
        A key of :data:`CAUSES`: the main cause most frequent over the run ("uncertain"
        when no cause's signals are abnormal).
    onset : int
        The frame from which the cause's signals stayed abnormal up to the run (going
        back over the live frames); the first flagged frame when they never were.
    """

    frame: int
    first: int
    cause: str
    onset: int

    @property
    def frames_ago(self) -> int:
        """How many frames before the advice its cause began."""
        return int(self.frame - self.onset)

    def message(self) -> str:
        """The advice in words."""
        n = self.frame - self.first + 1
        return (
            f"{n} low-confidence live frames in a row from frame {self.first}: the roadmap "
            f"should be refreshed (a new contrast injection); why: "
            f"{CAUSE_LABELS.get(self.cause, self.cause)}, which began {self.frames_ago} "
            f"frames ago (frame {self.onset})"
        )


def reinjection_advice(
    low: Sequence[bool],
    live: Sequence[bool],
    causes: Sequence[Iterable[str]],
    run_length: int,
) -> ReinjectionAdvice | None:
    """The first re-injection advice of a run, or None.

    Parameters
    ----------
    low : sequence of bool, length T
        The (sticky) alarm of every frame.
    live : sequence of bool, length T
        Frames outside the contrast phase (only they count).
    causes : sequence of iterable of str, length T
        Each frame's :func:`abnormal_causes` (empty for a frame not assessed).
    run_length : int
        Flagged live frames in a row that call for a new injection (>= 1).

    Examples
    --------
    >>> c = [(), (), ("bulk_shift",), ("bulk_shift",), ("bulk_shift", "tracking"), ()]
    >>> a = reinjection_advice([0, 0, 0, 1, 1, 1], [1] * 6, c, 3)
    >>> a.cause, a.frame, a.first, a.onset, a.frames_ago
    ('bulk_shift', 5, 3, 2, 3)
    """
    if isinstance(run_length, bool) or not isinstance(run_length, int) or run_length < 1:
        raise InputError(
            f"run_length: expected an int >= 1, got {run_length!r}", param="run_length"
        )
    low, live = [bool(v) for v in low], [bool(v) for v in live]
    sets = [tuple(c) for c in causes]
    if not len(low) == len(live) == len(sets):
        raise InputError(
            f"reinjection_advice: low, live and causes must have one entry per frame, got "
            f"{len(low)}, {len(live)} and {len(sets)}"
        )
    run: list[int] = []
    for i in range(len(low)):
        if not live[i]:
            continue
        if not low[i]:
            run = []
            continue
        run.append(i)
        if len(run) < run_length:
            continue
        main = [sets[j][0] for j in run if sets[j]]
        if not main:
            return ReinjectionAdvice(i, run[0], "uncertain", run[0])
        cause = max(CAUSES, key=lambda c: (main.count(c), -CAUSES.index(c)))
        last = max(j for j in run if cause in sets[j])
        onset = last
        for j in range(last, -1, -1):
            if not live[j]:
                continue
            if cause not in sets[j]:
                break
            onset = j
        return ReinjectionAdvice(i, run[0], cause, onset)
    return None


def _is_prob(value: Any) -> bool:
    return (
        not isinstance(value, bool)
        and isinstance(value, (int, float))
        and math.isfinite(value)
        and 0.0 < value < 1.0
    )
