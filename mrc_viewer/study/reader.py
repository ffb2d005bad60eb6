"""What a reader's page does, in plain Python (no Gradio): show, navigate, flag, save.

:class:`ReaderPage` holds one reader of one study. :meth:`ReaderPage.show` gives
everything the page displays for a showing (:class:`ShowingView`: the header, the image of
one frame, each panel's label and the reader's own saved grade), all blind: labels,
positions and frame indices, never a method or a case name (a repeated case looks new).
:meth:`ReaderPage.save` checks every panel's answers first and then saves each grade in
its own transaction (:meth:`mrc.study.store.Study.save_grade`), so a page or a server that
dies loses at most the answers not yet saved. The time between showing a case and saving
it is split evenly over its panels and added to what was spent on it before.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mrc.errors import InputError
from mrc.study.store import ReaderItem, Study, check_grade
from mrc_viewer.study.render import showing_frames

__all__ = ["GRADE_CHOICES", "PanelAnswer", "PanelView", "ReaderPage", "ShowingView"]

#: The 0-5 scale of Table III in steps of 0.5, as the page's choices.
GRADE_CHOICES = tuple(f"{k / 2:g}" for k in range(11))


@dataclass(frozen=True)
class PanelView:
    """One panel as shown: its label and the reader's saved answers (None: not graded)."""

    label: str
    grade: str | None
    fit_for_use: str | None
    flags: tuple[int, ...]
    comment: str
    prepared: bool


@dataclass(frozen=True)
class ShowingView:
    """A showing as the page displays it."""

    index: int
    total: int
    n_frames: int
    header: str
    image: np.ndarray
    panels: tuple[PanelView, ...]


@dataclass(frozen=True)
class PanelAnswer:
    """What the reader entered for one panel."""

    label: str
    grade: str | float | None
    fit_for_use: str | bool | None
    flags: Sequence[int]
    comment: str


def _fit(value: str | bool | None) -> bool | None:
    if isinstance(value, bool) or value is None:
        return value
    return {"yes": True, "no": False}.get(str(value).strip().lower())


class ReaderPage:
    """One reader's view of a study (see the module docstring)."""

    def __init__(self, study: Study, reader: str) -> None:
        self.study = study
        self.reader = reader
        study.reader_items(reader)  # an unknown reader is refused now, not on the page

    def items(self) -> list[ReaderItem]:
        """The reader's showings, fresh from the database."""
        return self.study.reader_items(self.reader)

    def resume_index(self) -> int:
        """Where the reader goes on: the first showing not fully graded (else the last)."""
        items = self.items()
        if not items:
            return 0
        return min(self.study.resume_index(self.reader), len(items))

    def _item(self, index: int) -> ReaderItem:
        items = self.items()
        if not items:
            raise InputError("reader: no case to grade yet; ask the study's investigator",
                             param="reader")
        return items[int(np.clip(index, 1, len(items))) - 1]

    def show(self, index: int, frame: int = 0) -> ShowingView:
        """The showing ``index`` (1-based, clipped) at ``frame``."""
        item = self._item(index)
        frames = showing_frames(item.source, item.pixel_mm,
                                [(p.label, p.run_file) for p in item.panels])
        panels = tuple(
            PanelView(p.label,
                      None if p.saved is None else f"{p.saved.grade:g}",
                      None if p.saved is None or p.saved.fit_for_use is None
                      else ("yes" if p.saved.fit_for_use else "no"),
                      () if p.saved is None else p.saved.flags,
                      "" if p.saved is None else p.saved.comment,
                      p.run_file is not None)
            for p in item.panels)
        graded = sum(i.complete for i in self.items())
        header = (f"### Case {item.index} of {item.total}\n"
                  f"Reader **{self.reader}** · {graded} of {item.total} cases graded · "
                  f"roadmap{'s' if len(panels) > 1 else ''} "
                  f"{', '.join(p.label for p in panels)}")
        return ShowingView(item.index, item.total, frames.n_frames, header,
                           frames.render(frame), panels)

    def frame(self, index: int, frame: int) -> np.ndarray:
        """Only the image of ``frame`` (the slider)."""
        item = self._item(index)
        return showing_frames(item.source, item.pixel_mm,
                              [(p.label, p.run_file) for p in item.panels]).render(frame)

    def save(self, index: int, answers: Sequence[PanelAnswer], *, shown_at: float,
             now: float | None = None) -> None:
        """Save every panel's answers of showing ``index``; all checked before any is saved."""
        item = self._item(index)
        labels = [p.label for p in item.panels]
        by_label = {a.label: a for a in answers}
        if sorted(by_label) != sorted(labels):
            raise InputError(f"answers: expected roadmaps {', '.join(labels)}", param="answers")
        checked = []
        for label in labels:
            a = by_label[label]
            if a.grade in (None, ""):
                raise InputError(f"grade: choose a grade for roadmap {label}", param="grade")
            grade = check_grade(a.grade)
            fit = _fit(a.fit_for_use)
            if fit is None:
                raise InputError(f"fit_for_use: answer yes or no for roadmap {label}",
                                 param="fit_for_use")
            checked.append((label, grade, fit, a))
        spent = max(0.0, (time.monotonic() if now is None else now) - shown_at) / len(labels)
        for label, grade, fit, a in checked:
            self.study.save_grade(self.reader, item.position, label, grade=grade,
                                  fit_for_use=fit, flags=a.flags, comment=a.comment,
                                  time_spent_s=spent)
