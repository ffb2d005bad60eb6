"""What the page says about a run: its summary, its confidence, one frame's verdict."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mrc.frames import format_frame_ranges
from mrc.io.paths import display_text
from mrc_viewer.app.session import RunOutcome, Session

__all__ = ["confidence_line", "frame_verdict", "run_summary"]


def run_summary(session: Session) -> str:
    """Markdown summary of the last run (MD and R when the truth is known)."""
    run = session.run
    if run is None:
        return "No run yet."
    s = run.summary.methods[0]
    lines = [
        f"**{run.method}** on **{session.seq.name}**: learning {s.learning_time_s:.2f} s, "
        f"{s.median_ms:.1f} ms/frame (median, live frames), {run.fps:.1f} frames/s in the app "
        f"(acquisition {session.fps or float('nan'):.1f} frames/s), {s.lost_text()}",
    ]
    if run.method_note:
        lines.append(display_text(run.method_note))
    acc = run.accuracy
    if acc is not None:
        lines.append(f"MD {acc.md_mean:.3f} {acc.unit} (median {acc.md_median:.3f}), "
                     f"R {acc.r_mean:.3f} (median {acc.r_median:.3f}) over the live frames")
    else:
        lines.append("MD and R need ground truth (phantom); none for this sequence")
    lines.append(confidence_line(run))
    if s.refresh_advice:
        lines.append(f"**{s.refresh_advice}**")
    for other in run.summary.methods[1:]:
        acc = other.accuracy
        lines.append(f"side by side: **{other.method}**, {other.lost_text()}, "
                     f"{other.n_low_confidence} low-confidence"
                     + (f", MD {acc.md_mean:.3f} {acc.unit}, R {acc.r_mean:.3f}"
                        if acc is not None else ""))
    if run.live is not None:
        lines.append(f"training (contrasted) frames {_ranges(np.flatnonzero(~run.live))}; "
                     f"live frames {_ranges(np.flatnonzero(run.live))}; no roadmap (lost): "
                     f"{_ranges(np.flatnonzero(run.lost), empty='none')}")
    for text in run.warnings:
        lines.append(f"**engine warning:** {display_text(text)}")
    return "  \n".join(lines)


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
        median = (f"median {s.expected_error_median:.2f} {s.confidence_unit}"
                  if np.isfinite(s.expected_error_median)
                  else "none defined on the live frames")
        over = f"expected error > {s.threshold:g} {s.confidence_unit}, {median}"
    phases = ("" if c is None else f"{c.n_low_confidence_live} live, "
              f"{c.n_low_confidence_contrast} contrasted; ")
    n = "" if c is None else f" of {c.n_frames} frames"
    tiers = "" if c is None or not c.tiers else (
        "; by tier: " + ", ".join(f"{k} {t}" for t, k in c.tiers))
    return (f"low confidence: **{s.n_low_confidence}{n}** "
            f"({phases}{s.n_fallback} fallback, {s.n_expected_error} {over}){tiers}")


def frame_verdict(session: Session, frame: int) -> str:
    """One line on ``frame`` of the last run: training, lost, or its expected error and
    whether the alarm flagged it (with the reason)."""
    run = session.run
    if run is None or run.expected_error is None or not 0 <= frame < len(run.lost):
        return f"frame {frame}"
    unit = run.confidence.confidence_unit
    if run.live is not None and not run.live[frame]:
        return f"frame {frame}: contrasted (training) frame"
    if run.lost[frame]:
        return f"frame {frame}: **no roadmap (lost)**"
    err = float(run.expected_error[frame])
    text = (f"frame {frame}: expected error {err:.2f} {unit}" if np.isfinite(err)
            else f"frame {frame}: no expected error")
    if run.low_confidence[frame]:
        return f"{text} · **LOW CONFIDENCE** ({run.confidence_reason[frame]})"
    return text
