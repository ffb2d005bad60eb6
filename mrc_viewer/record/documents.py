"""The recording's markdown documents: the run's summary (``/info/summary``).

Plain functions of engine results, so the summary a recording holds can be read, and
tested, without a recording stream.
"""

from __future__ import annotations

import math
from typing import Any

from mrc.confidence import ConfidencePolicy
from mrc.summary import RunSummary

__all__ = ["fmt_value", "summary_document"]


def fmt_value(value: Any) -> str:
    """A value for a markdown cell: a float in 4 significant digits, NaN as a dash."""
    if isinstance(value, float):
        return "—" if math.isnan(value) else f"{value:.4g}"
    return str(value)


def summary_document(summary: RunSummary, *, unit: str, threshold: float | None,
                     policy: ConfidencePolicy | None) -> str:
    """The run's summary as markdown: a row per method, the counts, the alarm's rule.

    ``unit`` and ``threshold`` are the expected error's (None: no expected error);
    ``policy`` the run's confidence policy."""
    lines = ["# Summary", "", f"{summary.n_frames} frames; loop "
             f"{summary.median_loop_ms:.1f} ms/frame (median, all methods and logging)", "",
             "| method | learning s | ms/frame (median, live) | "
             "frames lost (live / contrasted) | "
             "low confidence (fallback / expected error only) | "
             f"expected error (median, live, {unit}) | MD | R |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for ms in summary.methods:
        acc = ms.accuracy
        md = "—" if acc is None else f"{acc.md_mean:.3f} {acc.unit} (median {acc.md_median:.3f})"
        r = "—" if acc is None else f"{acc.r_mean:.3f} (median {acc.r_median:.3f})"
        low = f"{ms.n_low_confidence} ({ms.n_fallback} / {ms.n_expected_error})"
        c = ms.counts
        lost = (f"{ms.n_lost}" if c is None
                else f"{c.n_lost} of {c.n_frames} ({c.n_lost_live} / {c.n_lost_contrast})")
        lines.append(f"| {ms.method} | {ms.learning_time_s:.3f} | {ms.median_ms:.1f} | "
                     f"{lost} | {low} | {fmt_value(ms.expected_error_median)} | {md} | {r} |")
    lines += ["", "Frames are counted over the whole run, contrasted (training) frames "
              "included: a lost frame has no roadmap; the others have one, confident or "
              "low-confidence.", ""]
    if threshold is None:
        lines.append("Expected error: off (only fallback frames are low-confidence).")
    else:
        lines.append(f"A roadmap is low-confidence when it comes through a fallback tier "
                     f"or its expected error passes {threshold:g} {unit} "
                     "(docs/CONFIDENCE.md): its error is above "
                     f"{threshold:g} {unit} with probability {policy.probability:.0%} or "
                     f"more; a flag holds {policy.hold_frames} frames.")
    for ms in summary.methods:
        if ms.refresh_advice:
            lines += ["", f"**{ms.method}: {ms.refresh_advice}.**"]
    return "\n".join(lines)
