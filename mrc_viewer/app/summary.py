"""What the page says about a run: its summary, its confidence, one frame's verdict.

Every count is the run's :class:`mrc.summary.FrameCounts` (:func:`mrc.summary.frame_counts`,
the counts of the command line and the recording): one number per kind, and they add up
(``frames = contrasted + live = confident + low-confidence + lost``).
"""

from __future__ import annotations

import re
from collections.abc import Sequence

import numpy as np

from mrc.errors import MRCError
from mrc.frames import format_frame_ranges
from mrc.io.paths import display_text
from mrc.summary import FrameCounts, MethodSummary
from mrc_viewer.app.session import AlarmSettings, RunOutcome, Session, describe_error

__all__ = [
    "alarm_line",
    "alarm_text",
    "confidence_line",
    "count_line",
    "frame_verdict",
    "lost_lines",
    "next_alarm_line",
    "run_summary",
]


def run_summary(session: Session) -> str:
    """Markdown summary of the last run (MD and R when the truth is known)."""
    run = session.run
    if run is None:
        return "No run yet."
    s = run.summary.methods[0]
    rate = (f"acquisition {session.fps:.1f} frames/s" if session.fps
            else "acquisition frame rate unknown")
    speed = (f"{s.median_ms:.1f} ms/frame (median, live frames)" if np.isfinite(s.median_ms)
             else "no live frame timed")
    lines = [
        f"**{run.method}** on **{session.seq.name}**: learning {s.learning_time_s:.2f} s, "
        f"{speed}, {run.fps:.1f} frames/s in the app ({rate})",
    ]
    if run.method_note:
        lines.append(display_text(run.method_note))
    if s.counts is not None:
        lines.append(count_line(s.counts))
    acc = run.accuracy
    if acc is not None:
        lines.append(f"MD {acc.md_mean:.3f} {acc.unit} (median {acc.md_median:.3f}), "
                     f"R {acc.r_mean:.3f} (median {acc.r_median:.3f}) over the live frames")
    else:
        lines.append("MD and R need ground truth (phantom); none for this sequence")
    lines.append(confidence_line(run))
    lines.append(alarm_line(s))
    if s.refresh_advice:
        lines.append(f"**{s.refresh_advice}**")
    lines.extend(lost_lines(run))
    for other in run.summary.methods[1:]:
        acc = other.accuracy
        lines.append(f"side by side: **{other.method}**, {other.lost_text()}, "
                     f"{other.n_low_confidence} low-confidence"
                     + (f", MD {acc.md_mean:.3f} {acc.unit}, R {acc.r_mean:.3f}"
                        if acc is not None else ""))
    if run.live is not None:
        live, lost = run.live, np.asarray(run.lost, bool)
        lines.append(f"training (contrasted) frames {_ranges(np.flatnonzero(~live), empty='none')}"
                     f"; live frames {_ranges(np.flatnonzero(live), empty='none')}; no roadmap "
                     f"(lost): live {_ranges(np.flatnonzero(lost & live), empty='none')}, "
                     f"contrasted {_ranges(np.flatnonzero(lost & ~live), empty='none')}")
    for text in run.warnings:
        lines.append(f"**engine warning:** {display_text(text)}")
    return "  \n".join(lines)


def count_line(c: FrameCounts) -> str:
    """Every frame of the run counted once per split: by phase, then by roadmap state (the
    lost frames in the command line's words, :meth:`mrc.summary.FrameCounts.lost_text`).

    Examples
    --------
    >>> import numpy as np
    >>> from mrc.summary import count_frames
    >>> count_line(count_frames(np.array([0, 0, 1, 1, 0, 1], bool), contrast_frames=(0, 1, 2)))
    'frames: **6** = 3 contrasted (training) + 3 live; 3 of 6 frames lost (2 live, 1 \
contrasted); 3 with a roadmap: 3 confident, 0 low-confidence'
    """
    return (f"frames: **{c.n_frames}** = {c.n_contrast} contrasted (training) + {c.n_live} "
            f"live; {c.lost_text()}; {c.n_roadmap} with a roadmap: {c.n_confident} "
            f"confident, {c.n_low_confidence} low-confidence")


def _ranges(frames: Sequence[int], *, empty: str = "") -> str:
    """``[0, 1, 2, 5, 7, 8]`` -> ``"0-2, 5, 7-8"`` (:func:`mrc.frames.format_frame_ranges`)."""
    return format_frame_ranges(frames, sep=", ", empty=empty)


def confidence_line(run: RunOutcome) -> str:
    """How many frames are low-confidence (every frame, split live / contrasted and
    fallback / expected error, :func:`mrc.summary.frame_counts`: MRC's fallbacks and the
    gated method's tiers ``shift``/``phase``/``image`` are fallback), the threshold (or
    that the expected error was off), and the fallback frames by tier when there are any."""
    s = run.confidence
    c = s.counts
    if s.threshold is None:
        over = "no expected error (this method has none, or it was off)"
    else:
        median = (f"median {s.expected_error_median:.2f} {s.confidence_unit} on the live "
                  "frames with a roadmap" if np.isfinite(s.expected_error_median)
                  else "none defined on the live frames")
        over = f"expected error > {s.threshold:g} {s.confidence_unit}, {median}"
    phases = ("" if c is None else f"{c.n_low_confidence_live} live, "
              f"{c.n_low_confidence_contrast} contrasted; ")
    n = "" if c is None else f" of {c.n_frames} frames"
    tiers = "" if c is None or not c.tiers else (
        "; by tier: " + ", ".join(f"{k} {t}" for t, k in c.tiers))
    return (f"low confidence: **{s.n_low_confidence}{n}** "
            f"({phases}{s.n_fallback} fallback, {s.n_expected_error} {over}){tiers}")


def alarm_text(threshold: float | str, unit: str, probability: float,
               hold_frames: int) -> str:
    """The alarm in words: "the error is above X with probability p", and its hold.

    ``threshold`` is X in ``unit`` (or X already in words, ``unit`` then "").

    Examples
    --------
    >>> alarm_text(1.0, "mm", 0.2, 8)
    'alarm: error above 1 mm with probability ≥ 20 %, held 8 frames'
    >>> alarm_text(3.0, "px", 0.05, 0)
    'alarm: error above 3 px with probability ≥ 5 %, not held (each frame on its own)'
    """
    x = f"{threshold:g} {unit}" if unit else str(threshold)
    held = (f"held {hold_frames} frame{'s' if hold_frames != 1 else ''}" if hold_frames
            else "not held (each frame on its own)")
    return f"alarm: error above {x} with probability ≥ {probability * 100:g} %, {held}"


def alarm_line(s: MethodSummary) -> str:
    """The alarm a run used (:func:`alarm_text` of its summary), or that it had none
    (the expected error off: only fallback tiers flag a frame)."""
    if s.probability is None or s.threshold is None:
        return "alarm: fallback tiers only (no expected error)"
    return alarm_text(s.threshold, s.confidence_unit, s.probability, s.hold_frames)


def next_alarm_line(alarm: AlarmSettings, seq=None) -> str:
    """The alarm the next run uses (``alarm``: the page's alarm controls), in the unit of
    the loaded sequence ``seq`` (both units before a load); what a run would refuse (a mm
    threshold for a sequence without pixel spacing), said in words.

    Examples
    --------
    >>> next_alarm_line(AlarmSettings())
    'alarm: error above 1 mm (3 px without pixel spacing) with probability ≥ 20 %, held 8 frames'
    """
    has_spacing = seq is None or seq.pixel_spacing_mm is not None
    try:
        policy = alarm.policy(has_spacing=has_spacing)
    except MRCError as exc:
        return f"**{describe_error(exc)}**"
    if seq is None and alarm.threshold_mm is None:
        x = f"{policy.threshold_mm:g} mm ({policy.threshold_px:g} px without pixel spacing)"
    elif has_spacing:
        x = f"{policy.threshold_mm:g} mm"
    else:
        x = f"{policy.threshold_px:g} px (the sequence has no pixel spacing)"
    return alarm_text(x, "", policy.probability, policy.hold_frames)


# What to try when frames have no roadmap, by what the reason says.
_ADVICE = (
    ("tracked", "the tissue around the vessels could not be followed into these frames "
                "(breathing beyond the contrasted frames, the table moved, or too little "
                "texture): take contrasted frames that span a whole breath (tab 2), or run "
                "the dense or gated method side by side"),
    ("predicted", "too few vascular corners had a correlated tissue corner: lower rho_th "
                  "(tab 4), or check that the vessel mask covers the vessels (tab 3)"),
    ("as far", "the tissue moved beyond the breathing seen in the contrasted frames: take "
               "contrasted frames that span a deeper breath (tab 2)"),
)
_DEFAULT_ADVICE = ("check the contrasted frames (tab 2) and the vessel mask (tab 3), then run "
                   "again")


def lost_lines(run: RunOutcome) -> list[str]:
    """Why frames have no roadmap and what to try, one line per reason (frames grouped
    by the reason's words, its numbers aside); none when every frame has a roadmap.

    A frame without a roadmap shows no overlay (never a wrong one)."""
    lost = np.asarray(run.lost, bool)
    if not lost.any():
        return []
    reasons = run.lost_reason if run.lost_reason is not None else np.full(len(lost), "")
    groups: dict[str, list[int]] = {}
    examples: dict[str, str] = {}
    for i in np.flatnonzero(lost):
        why = str(reasons[i]) or "no confident roadmap"
        key = re.sub(r"\d+(\.\d+)?", "#", why)
        groups.setdefault(key, []).append(int(i))
        examples.setdefault(key, why)
    lines = []
    for key, frames in groups.items():
        why = display_text(examples[key])
        advice = next((a for word, a in _ADVICE if word in why), _DEFAULT_ADVICE)
        lines.append(f"**no roadmap on {len(frames)} frame(s)** ({_ranges(frames)}): {why} "
                     f"(e.g. frame {frames[0]}); try: {advice}")
    if run.live is not None and not run.live.any():
        lines.append("**no live frame**: every frame is in the contrasted (training) range; "
                     "narrow it in tab 2 to keep frames to predict")
    return lines


def frame_verdict(session: Session, frame: int) -> str:
    """One line on ``frame`` of the last run: training, lost (and why), or its expected
    error and whether the alarm flagged it (with the reason)."""
    run = session.run
    if run is None or not 0 <= frame < len(run.lost):
        return f"frame {frame}"
    unit = run.confidence.confidence_unit
    if run.live is not None and not run.live[frame]:
        return f"frame {frame}: contrasted (training) frame"
    if run.lost[frame]:
        why = "" if run.lost_reason is None else str(run.lost_reason[frame])
        return f"frame {frame}: **no roadmap (lost)**" + (f": {display_text(why)}" if why
                                                          else "")
    err = float(run.expected_error[frame])
    text = (f"frame {frame}: expected error {err:.2f} {unit}" if np.isfinite(err)
            else f"frame {frame}: no expected error")
    if run.low_confidence[frame]:
        return f"{text} · **LOW CONFIDENCE** ({run.confidence_reason[frame]})"
    return text
