"""The tables of a reader study (SQLAlchemy 2 declarative models; docs/STUDY.md).

A **study** is a set of **cases** (runs: a file, a folder, a ``dicomweb:`` series) times a
set of **methods**; each (case, method) has a **rendition**, the method's run file
(``OUT.npz``) made once by the preparation. A **reader** is given **assignments** in an
order of their own; an assignment shows one case under neutral **labels** (A, B, ...: one
label row per method shown, the key to the methods that the reader's page never sends),
possibly again later (``repeat_of``) for intra-reader agreement. A **grade** is one
reader's score of one labelled method in one assignment: the 0-5 scale of Table III in
steps of 0.5, fit for use yes/no, the frames flagged "roadmap off" (**frame flags**), a
comment and the time spent.

The schema is created and changed only by the migrations (:mod:`mrc.study.db`,
``mrc/study/migrations/``); these classes and the latest migration describe the same
tables (``tests/mrc/study/test_db.py`` compares them).
"""

from __future__ import annotations

import datetime as _dt

from sqlalchemy import (
    Boolean,
    CheckConstraint,
    DateTime,
    Float,
    ForeignKey,
    Integer,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, declared_attr, mapped_column, relationship

__all__ = [
    "Assignment",
    "Base",
    "Case",
    "FrameFlag",
    "Grade",
    "Label",
    "Method",
    "Reader",
    "Rendition",
    "Study",
    "utc_now",
]


def utc_now() -> _dt.datetime:
    """Now, in UTC, timezone-aware."""
    return _dt.datetime.now(_dt.UTC)


class Base(DeclarativeBase):
    """The declarative base of the study tables: each has an integer primary key ``id``."""

    id: Mapped[int] = mapped_column(Integer, primary_key=True, sort_order=-2)


def _parent(table: str) -> Mapped[int]:
    """The foreign key of a row to the ``table`` row it belongs to (deleted with it)."""
    return mapped_column(ForeignKey(f"{table}.id", ondelete="CASCADE"))


class _NamedInStudy:
    """A row of one study whose ``name`` is unique in the study (``uq_<table>_name``)."""

    study_id: Mapped[int] = mapped_column(ForeignKey("study.id", ondelete="CASCADE"),
                                          sort_order=-1)

    @declared_attr.directive
    def __table_args__(cls) -> tuple[UniqueConstraint]:
        return (UniqueConstraint("study_id", "name", name=f"uq_{cls.__tablename__}_name"),)


class Study(Base):
    """One reader study: its design (seed, side by side, repeats) and its tables' root."""

    __tablename__ = "study"

    name: Mapped[str] = mapped_column(String(200), unique=True)
    created_utc: Mapped[_dt.datetime] = mapped_column(DateTime(timezone=True), default=utc_now)
    seed: Mapped[int] = mapped_column(Integer)
    side_by_side: Mapped[bool] = mapped_column(Boolean, default=False)
    repeat_fraction: Mapped[float] = mapped_column(Float, default=0.0)
    description: Mapped[str] = mapped_column(Text, default="")

    cases: Mapped[list[Case]] = relationship(back_populates="study", order_by="Case.id")
    methods: Mapped[list[Method]] = relationship(back_populates="study", order_by="Method.id")
    readers: Mapped[list[Reader]] = relationship(back_populates="study", order_by="Reader.id")


class Method(_NamedInStudy, Base):
    """A method of the study (a key of :data:`mrc.methods.METHODS`, or an imported name)."""

    __tablename__ = "method"

    name: Mapped[str] = mapped_column(String(100))

    study: Mapped[Study] = relationship(back_populates="methods")


class Case(_NamedInStudy, Base):
    """A run of the study: where its frames come from and how it was prepared."""

    __tablename__ = "case"

    name: Mapped[str] = mapped_column(String(200))
    source: Mapped[str] = mapped_column(Text)
    pixel_mm: Mapped[float | None] = mapped_column(Float, nullable=True)
    n_frames: Mapped[int | None] = mapped_column(Integer, nullable=True)
    #: "added" (a run to prepare and show to every reader) or "imported" (a review file's
    #: sequence: its grades only, never shown).
    origin: Mapped[str] = mapped_column(String(20), default="added")
    added_utc: Mapped[_dt.datetime] = mapped_column(DateTime(timezone=True), default=utc_now)

    study: Mapped[Study] = relationship(back_populates="cases")
    renditions: Mapped[list[Rendition]] = relationship(back_populates="case",
                                                       order_by="Rendition.id")


class Rendition(Base):
    """One method's run file of one case (relative to the study folder), or why it failed."""

    __tablename__ = "rendition"
    __table_args__ = (UniqueConstraint("case_id", "method_id", name="uq_rendition"),)

    case_id: Mapped[int] = _parent("case")
    method_id: Mapped[int] = _parent("method")
    run_file: Mapped[str] = mapped_column(Text, default="")
    status: Mapped[str] = mapped_column(String(20), default="pending")
    error: Mapped[str] = mapped_column(Text, default="")

    case: Mapped[Case] = relationship(back_populates="renditions")
    method: Mapped[Method] = relationship()


class Reader(_NamedInStudy, Base):
    """A clinician who grades; their order comes from ``seed``."""

    __tablename__ = "reader"

    name: Mapped[str] = mapped_column(String(100))
    seed: Mapped[int] = mapped_column(Integer)
    added_utc: Mapped[_dt.datetime] = mapped_column(DateTime(timezone=True), default=utc_now)

    study: Mapped[Study] = relationship(back_populates="readers")
    assignments: Mapped[list[Assignment]] = relationship(
        back_populates="reader", order_by="Assignment.position")


class Assignment(Base):
    """The ``position``-th case a reader is shown (a repeat names the first showing)."""

    __tablename__ = "assignment"
    __table_args__ = (UniqueConstraint("reader_id", "position", name="uq_assignment_position"),)

    reader_id: Mapped[int] = _parent("reader")
    case_id: Mapped[int] = _parent("case")
    position: Mapped[int] = mapped_column(Integer)
    repeat_of: Mapped[int | None] = mapped_column(
        ForeignKey("assignment.id", ondelete="CASCADE"), nullable=True)
    imported: Mapped[bool] = mapped_column(Boolean, default=False)

    reader: Mapped[Reader] = relationship(back_populates="assignments")
    case: Mapped[Case] = relationship()
    labels: Mapped[list[Label]] = relationship(back_populates="assignment",
                                               order_by="Label.panel")


class Label(Base):
    """The neutral label (``A``) and screen position of one method in one assignment."""

    __tablename__ = "label"
    __table_args__ = (UniqueConstraint("assignment_id", "label", name="uq_label"),
                      UniqueConstraint("assignment_id", "method_id", name="uq_label_method"))

    assignment_id: Mapped[int] = _parent("assignment")
    method_id: Mapped[int] = _parent("method")
    label: Mapped[str] = mapped_column(String(4))
    panel: Mapped[int] = mapped_column(Integer)

    assignment: Mapped[Assignment] = relationship(back_populates="labels")
    method: Mapped[Method] = relationship()


class Grade(Base):
    """One reader's grade of one labelled method in one assignment (the last save wins)."""

    __tablename__ = "grade"
    __table_args__ = (
        UniqueConstraint("label_id", name="uq_grade_label"),
        CheckConstraint("grade >= 0 AND grade <= 5", name="ck_grade_scale"),
        CheckConstraint("time_spent_s >= 0", name="ck_grade_time"),
    )

    label_id: Mapped[int] = _parent("label")
    grade: Mapped[float] = mapped_column(Float)
    #: None where it was not asked (a grade imported from a review file).
    fit_for_use: Mapped[bool | None] = mapped_column(Boolean, nullable=True)
    comment: Mapped[str] = mapped_column(Text, default="")
    time_spent_s: Mapped[float] = mapped_column(Float, default=0.0)
    saved_utc: Mapped[_dt.datetime] = mapped_column(DateTime(timezone=True), default=utc_now)

    flags: Mapped[list[FrameFlag]] = relationship(back_populates="grade",
                                                  order_by="FrameFlag.frame",
                                                  cascade="all, delete-orphan")


class FrameFlag(Base):
    """A frame a reader flagged "roadmap off" in a grade."""

    __tablename__ = "frame_flag"
    __table_args__ = (UniqueConstraint("grade_id", "frame", name="uq_frame_flag"),)

    grade_id: Mapped[int] = _parent("grade")
    frame: Mapped[int] = mapped_column(Integer)

    grade: Mapped[Grade] = relationship(back_populates="flags")
