"""A reader study on disk and in its database: create, add cases and readers, grade, resume.

:class:`Study` is the one entry point, for the ``mrc study`` commands and the reader's
page alike. A study folder holds ``study.json`` (the study's name and where its database
is: ``study.db`` beside it, SQLite, or a PostgreSQL URL without its password), the
database, and ``runs/`` (the prepared run files, :mod:`mrc.study.prepare`).

What a reader is given (:meth:`Study.reader_items`) is blind: a position, the labels and
the run files behind them, the reader's own grades; never a method's name, never another
reader's grade. Every write is one transaction (:func:`mrc.study.db.write`): a grade is
saved whole or not at all, and concurrent readers never lose one.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy import delete, func, insert, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from mrc.errors import InputError
from mrc.io.paths import atomic_write
from mrc.study.blinding import label_letters, plan_showings, reader_seed
from mrc.study.db import StudyDatabaseError, connect, database_url, public_url, write
from mrc.study.models import (
    Assignment,
    Case,
    FrameFlag,
    Grade,
    Label,
    Method,
    Reader,
    Rendition,
    utc_now,
)
from mrc.study.models import Study as StudyRow

__all__ = [
    "GRADE_MAX",
    "GRADE_STEP",
    "STUDY_FILE",
    "CaseSpec",
    "Panel",
    "ReaderItem",
    "SavedGrade",
    "Study",
    "check_grade",
    "check_name",
]

STUDY_FILE = "study.json"
STUDY_FORMAT = "mrc-study"
GRADE_MAX = 5.0
GRADE_STEP = 0.5


def check_grade(value: object) -> float:
    """A grade of Table III's scale: 0 to 5 in steps of 0.5 (else an InputError)."""
    try:
        grade = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise InputError(f"grade: expected a number 0..5, got {value!r}", param="grade") from None
    if not (0.0 <= grade <= GRADE_MAX) or not math.isclose(grade / GRADE_STEP,
                                                            round(grade / GRADE_STEP)):
        raise InputError(f"grade: expected 0..5 in steps of 0.5, got {value!r}", param="grade")
    return grade


def check_name(value: object, param: str) -> str:
    """A reader's, case's or study's name: stripped, 1 to 100 printable characters."""
    text = str(value or "").strip()
    if not text or len(text) > 100 or not text.isprintable():
        raise InputError(f"{param}: expected a name of 1 to 100 printable characters, got "
                         f"{value!r}", param=param)
    return text


@dataclass(frozen=True)
class CaseSpec:
    """A run to add to a study: its name, its source (path or ``dicomweb:``) and spacing."""

    name: str
    source: str
    pixel_mm: float | None = None
    run_files: tuple[tuple[str, str], ...] = ()  # (method, OUT.npz) already made (a batch)


@dataclass(frozen=True)
class SavedGrade:
    """What a reader saved for one label."""

    grade: float
    fit_for_use: bool | None
    flags: tuple[int, ...]
    comment: str
    time_spent_s: float


@dataclass(frozen=True)
class Panel:
    """One labelled roadmap of a showing: its label, its run file (None: not prepared)."""

    label: str
    run_file: Path | None
    saved: SavedGrade | None


@dataclass(frozen=True)
class ReaderItem:
    """One showing as the reader sees it (no method, no case name: a repeat looks new)."""

    position: int
    index: int
    total: int
    source: str
    pixel_mm: float | None
    n_frames: int | None
    panels: tuple[Panel, ...]

    @property
    def complete(self) -> bool:
        """Every panel has a grade."""
        return all(p.saved is not None for p in self.panels)


def _insert(session: Session, table):
    if session.get_bind().dialect.name == "postgresql":
        from sqlalchemy.dialects.postgresql import insert as dialect_insert
    else:
        from sqlalchemy.dialects.sqlite import insert as dialect_insert
    return dialect_insert(table)


class Study:
    """An open reader study (see the module docstring)."""

    def __init__(self, folder: Path, url, sessions, study_id: int) -> None:
        self.folder = folder
        self.url = url
        self.sessions = sessions
        self.id = study_id

    # -- opening -----------------------------------------------------------------------
    @classmethod
    def create(cls, folder: str | os.PathLike, *, name: str, methods: Sequence[str],
               seed: int = 0, side_by_side: bool = False, repeat_fraction: float = 0.0,
               description: str = "", db: str | None = None) -> Study:
        """A new study in ``folder`` (created; an existing study there is refused)."""
        folder = Path(folder)
        name = check_name(name, "name")
        methods = [check_name(m, "methods") for m in methods]
        label_letters(len(methods))
        if len(set(methods)) != len(methods):
            raise InputError(f"methods: expected each method once, got {list(methods)}",
                             param="methods")
        if not 0.0 <= float(repeat_fraction) <= 1.0:
            raise InputError(f"repeat_fraction: expected a share in [0, 1], got "
                             f"{repeat_fraction}", param="repeat_fraction")
        if (folder / STUDY_FILE).exists():
            raise InputError(f"{folder}: a study exists here already; open it (mrc study "
                             "status) or choose another folder", param="folder")
        url = database_url(folder, db)
        folder.mkdir(parents=True, exist_ok=True)
        sessions = connect(url, create=True)

        def work(s: Session) -> int:
            if s.scalar(select(StudyRow.id).where(StudyRow.name == name)) is not None:
                raise InputError(f"name: the database holds a study named {name!r} already",
                                 param="name")
            row = StudyRow(name=name, seed=int(seed), side_by_side=bool(side_by_side),
                           repeat_fraction=float(repeat_fraction), description=description)
            row.methods = [Method(name=m) for m in methods]
            s.add(row)
            s.flush()
            return row.id

        study_id = write(sessions, work)
        doc = {"format": STUDY_FORMAT, "version": 1, "name": name,
               "db": None if db is None else public_url(url)}
        text = json.dumps(doc, indent=2) + "\n"
        atomic_write(folder / STUDY_FILE, lambda tmp: tmp.write_text(text, encoding="utf-8"))
        return cls(folder, url, sessions, study_id)

    @classmethod
    def open(cls, folder: str | os.PathLike, *, db: str | None = None) -> Study:
        """The study of ``folder``; ``db`` (a URL with its password) overrides its file's."""
        folder = Path(folder)
        path = folder / STUDY_FILE
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise InputError(f"{folder}: not a study folder (no {STUDY_FILE}); create one "
                             "with mrc study create", param="folder") from None
        except (OSError, ValueError) as exc:
            raise InputError(f"{path}: unreadable study file ({exc})", param="folder") from None
        if not isinstance(doc, dict) or doc.get("format") != STUDY_FORMAT:
            raise InputError(f"{path}: not an MRC study file", param="folder")
        url = database_url(folder, db if db is not None else doc.get("db"))
        sessions = connect(url)
        with sessions() as s:
            study_id = s.scalar(select(StudyRow.id).where(StudyRow.name == doc.get("name")))
        if study_id is None:
            raise StudyDatabaseError(f"{public_url(url)}: holds no study named "
                                     f"{doc.get('name')!r}")
        return cls(folder, url, sessions, study_id)

    def close(self) -> None:
        """Release the database connections."""
        self.sessions.kw["bind"].dispose()

    def __enter__(self) -> Study:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- design ------------------------------------------------------------------------
    def info(self) -> dict[str, Any]:
        """Name, seed, side by side, repeat share, methods, database (without password)."""
        with self.sessions() as s:
            row = s.get(StudyRow, self.id)
            return {"name": row.name, "seed": row.seed, "side_by_side": row.side_by_side,
                    "repeat_fraction": row.repeat_fraction,
                    "methods": [m.name for m in row.methods], "db": public_url(self.url)}

    def add_cases(self, specs: Iterable[CaseSpec]) -> list[str]:
        """Add runs (each method a pending rendition); the names added. Readers' orders grow.

        A name already in the study with the same source is skipped; with another source
        it is refused.
        """
        specs = list(specs)

        def work(s: Session) -> list[str]:
            methods = {m.name: m.id for m in s.scalars(
                select(Method).where(Method.study_id == self.id))}
            added = []
            for spec in specs:
                name = check_name(spec.name, "name")
                old = s.scalar(select(Case).where(Case.study_id == self.id, Case.name == name))
                if old is not None:
                    if old.source != spec.source:
                        raise InputError(f"inputs: the study has a case {name!r} from "
                                         f"{old.source!r} already, not {spec.source!r}; rename "
                                         "the input", param="inputs")
                    continue
                case = Case(study_id=self.id, name=name, source=spec.source,
                            pixel_mm=spec.pixel_mm)
                made = dict(spec.run_files)
                for method, mid in methods.items():
                    case.renditions.append(Rendition(
                        method_id=mid, run_file=made.get(method, ""),
                        status="ok" if method in made else "pending"))
                s.add(case)
                added.append(name)
            return added

        added = write(self.sessions, work)
        for reader in self.readers():
            self._plan_reader(reader)
        return added

    def readers(self) -> list[str]:
        """The readers' names, in the order they were added."""
        with self.sessions() as s:
            return list(s.scalars(select(Reader.name).where(Reader.study_id == self.id)
                                  .order_by(Reader.id)))

    def add_reader(self, name: str) -> int:
        """Add a reader (an existing one is kept) and plan their order; their showings."""
        name = check_name(name, "reader")

        def work(s: Session) -> None:
            seed = s.scalar(select(StudyRow.seed).where(StudyRow.id == self.id))
            if s.scalar(self._reader_id_query(name)) is None:
                s.add(Reader(study_id=self.id, name=name, seed=reader_seed(seed, name)))

        try:
            write(self.sessions, work)
        except IntegrityError:  # added by someone else at the same moment
            pass
        return self._plan_reader(name)

    def _reader_id_query(self, name: str):
        return select(Reader.id).where(Reader.study_id == self.id, Reader.name == name)

    def _plan_reader(self, name: str) -> int:
        def work(s: Session) -> int:
            reader = s.scalar(select(Reader).where(Reader.study_id == self.id,
                                                   Reader.name == name))
            study = s.get(StudyRow, self.id)
            start = s.scalar(select(func.count(Assignment.id))
                             .where(Assignment.reader_id == reader.id))
            shown = set(s.scalars(select(Assignment.case_id).where(
                Assignment.reader_id == reader.id, Assignment.imported.is_(False))))
            new = [c for c in s.scalars(select(Case.id).where(
                Case.study_id == self.id, Case.origin == "added").order_by(Case.id))
                if c not in shown]
            method_ids = [m.id for m in study.methods]
            plan = plan_showings(new, method_ids, seed=reader.seed,
                                 side_by_side=study.side_by_side,
                                 repeat_fraction=study.repeat_fraction, start=start)
            ids: dict[int, int] = {}
            for k, showing in enumerate(plan):
                row = Assignment(reader_id=reader.id, case_id=showing.case_id,
                                 position=start + k,
                                 repeat_of=None if showing.repeat_of is None
                                 else ids[showing.repeat_of])
                row.labels = [Label(method_id=m, label=lab, panel=p) for p, (m, lab) in
                              enumerate(zip(showing.method_ids, showing.labels, strict=True))]
                s.add(row)
                s.flush()
                ids[start + k] = row.id
            return start + len(plan)

        try:
            return write(self.sessions, work)
        except IntegrityError:  # planned at the same moment by another process: theirs holds
            return write(self.sessions, work)

    # -- preparation -------------------------------------------------------------------
    def renditions(self, status: str | None = None) -> list[dict[str, Any]]:
        """Every (case, method) with its run file and status (``status`` only, if given)."""
        with self.sessions() as s:
            q = (select(Rendition.id, Case.name, Case.source, Case.pixel_mm, Method.name,
                        Rendition.run_file, Rendition.status, Rendition.error)
                 .join(Case, Rendition.case_id == Case.id)
                 .join(Method, Rendition.method_id == Method.id)
                 .where(Case.study_id == self.id).order_by(Case.id, Method.id))
            if status is not None:
                q = q.where(Rendition.status == status)
            keys = ("id", "case", "source", "pixel_mm", "method", "run_file", "status", "error")
            return [dict(zip(keys, row, strict=True)) for row in s.execute(q)]

    def set_rendition(self, rendition_id: int, *, status: str, run_file: str = "",
                      error: str = "", n_frames: int | None = None) -> None:
        """Record a preparation's outcome (``ok`` with its run file, or why not)."""
        def work(s: Session) -> None:
            r = s.get(Rendition, rendition_id)
            r.status, r.run_file, r.error = status, run_file, error
            if n_frames is not None:
                r.case.n_frames = int(n_frames)

        write(self.sessions, work)

    def run_path(self, run_file: str) -> Path:
        """A rendition's run file as a path (relative ones are in the study folder)."""
        p = Path(run_file)
        return p if p.is_absolute() else self.folder / p

    # -- reading and grading -----------------------------------------------------------
    def reader_items(self, reader: str) -> list[ReaderItem]:
        """The reader's showings in order, with their own grades (blind: see the module)."""
        name = check_name(reader, "reader")
        with self.sessions() as s:
            rid = s.scalar(self._reader_id_query(name))
            if rid is None:
                raise InputError(f"reader: {name!r} is not a reader of this study; add them "
                                 "with mrc study add --reader", param="reader")
            rows = s.execute(
                select(Assignment.position, Case.source, Case.pixel_mm, Case.n_frames,
                       Label.id, Label.label, Rendition.run_file, Rendition.status)
                .join(Case, Assignment.case_id == Case.id)
                .join(Label, Label.assignment_id == Assignment.id)
                .join(Rendition, (Rendition.case_id == Case.id)
                      & (Rendition.method_id == Label.method_id))
                .where(Assignment.reader_id == rid, Assignment.imported.is_(False))
                .order_by(Assignment.position, Label.panel)).all()
            saved = self._saved(s, [r.id for r in rows])
        by_pos: dict[int, list] = {}
        for r in rows:
            by_pos.setdefault(r.position, []).append(r)
        total = len(by_pos)
        items = []
        for index, (pos, group) in enumerate(sorted(by_pos.items()), 1):
            first = group[0]
            panels = tuple(Panel(r.label, self.run_path(r.run_file) if r.status == "ok"
                                 else None, saved.get(r.id)) for r in group)
            items.append(ReaderItem(pos, index, total, first.source, first.pixel_mm,
                                    first.n_frames, panels))
        return items

    @staticmethod
    def _saved(s: Session, label_ids: list[int]) -> dict[int, SavedGrade]:
        out: dict[int, SavedGrade] = {}
        if not label_ids:
            return out
        grades = s.scalars(select(Grade).where(Grade.label_id.in_(label_ids)))
        for g in grades:
            out[g.label_id] = SavedGrade(g.grade, g.fit_for_use,
                                         tuple(f.frame for f in g.flags), g.comment,
                                         g.time_spent_s)
        return out

    def resume_index(self, reader: str) -> int:
        """The index (1-based) of the reader's first showing not fully graded (total+1: done)."""
        items = self.reader_items(reader)
        return next((i.index for i in items if not i.complete), len(items) + 1)

    def save_grade(self, reader: str, position: int, label: str, *, grade: object,
                   fit_for_use: bool | None, flags: Iterable[int] = (), comment: str = "",
                   time_spent_s: float = 0.0) -> None:
        """Save (or replace) a reader's grade of one label, in one transaction.

        ``time_spent_s`` is added to the time already spent on it (a resumed case counts
        both sittings). ``fit_for_use`` must be answered (True or False).
        """
        name = check_name(reader, "reader")
        value = check_grade(grade)
        if not isinstance(fit_for_use, bool):
            raise InputError("fit_for_use: answer yes or no before saving", param="fit_for_use")
        try:
            spent = float(time_spent_s)
        except (TypeError, ValueError):
            spent = -1.0
        if not (spent >= 0 and math.isfinite(spent)):
            raise InputError(f"time_spent_s: expected seconds >= 0, got {time_spent_s!r}",
                             param="time_spent_s")
        frames = sorted({int(f) for f in flags})
        comment = str(comment or "")

        def work(s: Session) -> None:
            row = s.execute(
                select(Label.id, Case.n_frames)
                .join(Assignment, Label.assignment_id == Assignment.id)
                .join(Reader, Assignment.reader_id == Reader.id)
                .join(Case, Assignment.case_id == Case.id)
                .where(Reader.study_id == self.id, Reader.name == name,
                       Assignment.position == int(position), Assignment.imported.is_(False),
                       Label.label == label)).one_or_none()
            if row is None:
                raise InputError(f"label: reader {name!r} has no roadmap {label!r} at "
                                 f"position {position}", param="label")
            bad = [f for f in frames if f < 0 or (row.n_frames is not None
                                                  and f >= row.n_frames)]
            if bad:
                raise InputError(f"flags: frames {bad} are not frames of this case "
                                 f"(0..{(row.n_frames or 0) - 1})", param="flags")
            self._upsert_grade(s, row.id, value, fit_for_use, frames, comment, spent)

        write(self.sessions, work)

    @staticmethod
    def _upsert_grade(s: Session, label_id: int, value: float, fit: bool | None,
                      frames: list[int], comment: str, spent: float) -> None:
        stmt = _insert(s, Grade).values(label_id=label_id, grade=value, fit_for_use=fit,
                                        comment=comment, time_spent_s=spent,
                                        saved_utc=utc_now())
        stmt = stmt.on_conflict_do_update(
            index_elements=[Grade.label_id],
            set_={"grade": value, "fit_for_use": fit, "comment": comment,
                  "saved_utc": stmt.excluded.saved_utc,
                  "time_spent_s": Grade.time_spent_s + stmt.excluded.time_spent_s},
        ).returning(Grade.id)
        grade_id = s.execute(stmt).scalar_one()
        s.execute(delete(FrameFlag).where(FrameFlag.grade_id == grade_id))
        if frames:
            s.execute(insert(FrameFlag), [{"grade_id": grade_id, "frame": f} for f in frames])

    # -- importing reviews -------------------------------------------------------------
    def import_reviews(self, reviews: Iterable[Any]) -> int:
        """Grades of review files (``mrc_viewer.review.Review``-like objects) into the study.

        Each review becomes an imported showing of its sequence (a case of the study by
        that name, else an imported case never shown to readers) graded by its reviewer
        (a reader, added if new); fit for use stays unanswered. The same reviewer,
        sequence and method imported again replaces the grade. Returns the count.
        """
        reviews = list(reviews)

        def work(s: Session) -> int:
            study = s.get(StudyRow, self.id)
            methods = {m.name: m.id for m in study.methods}
            for r in reviews:
                if r.method not in methods:
                    raise InputError(f"reviews: {r.method!r} (reviewer {r.reviewer!r}, "
                                     f"{r.sequence!r}) is not a method of this study "
                                     f"({', '.join(methods)})", param="reviews")
            for r in reviews:
                self._import_one(s, study, methods[r.method], r)
            return len(reviews)

        return write(self.sessions, work)

    def _import_one(self, s: Session, study: StudyRow, method_id: int, r: Any) -> None:
        reader_name = check_name(r.reviewer, "reviewer")
        case = s.scalar(select(Case).where(Case.study_id == self.id,
                                           Case.name == check_name(r.sequence, "sequence")))
        if case is None:
            case = Case(study_id=self.id, name=r.sequence, source=r.recording or r.sequence,
                        origin="imported")
            s.add(case)
        reader = s.scalar(select(Reader).where(Reader.study_id == self.id,
                                               Reader.name == reader_name))
        if reader is None:
            reader = Reader(study_id=self.id, name=reader_name,
                            seed=reader_seed(study.seed, reader_name))
            s.add(reader)
        s.flush()
        label = s.scalar(select(Label).join(Assignment).where(
            Assignment.reader_id == reader.id, Assignment.case_id == case.id,
            Assignment.imported.is_(True), Label.method_id == method_id))
        if label is None:
            position = s.scalar(select(func.coalesce(func.max(Assignment.position) + 1, 0))
                                .where(Assignment.reader_id == reader.id))
            shown = Assignment(reader_id=reader.id, case_id=case.id, position=position,
                               imported=True)
            shown.labels = [Label(method_id=method_id, label="A", panel=0)]
            s.add(shown)
            s.flush()
            label = shown.labels[0]
        spent_before = s.scalar(select(Grade.time_spent_s).where(Grade.label_id == label.id))
        self._upsert_grade(s, label.id, check_grade(r.grade), None,
                           sorted({int(f) for f in r.flagged_frames}), r.comment or "",
                           -(spent_before or 0.0))  # time_spent stays 0

    # -- results -----------------------------------------------------------------------
    def grade_rows(self) -> list[dict[str, Any]]:
        """Every grade, unblinded (reader, case, method, label, showing, grade, ...)."""
        with self.sessions() as s:
            rows = s.execute(
                select(Reader.name, Case.name, Method.name, Label.label, Assignment.position,
                       Assignment.repeat_of, Assignment.imported, Grade)
                .join(Label, Grade.label_id == Label.id)
                .join(Assignment, Label.assignment_id == Assignment.id)
                .join(Reader, Assignment.reader_id == Reader.id)
                .join(Case, Assignment.case_id == Case.id)
                .join(Method, Label.method_id == Method.id)
                .where(Reader.study_id == self.id)
                .order_by(Reader.id, Assignment.position, Label.panel)).all()
            return [{"reader": r[0], "case": r[1], "method": r[2], "label": r[3],
                     "position": r[4], "showing": "repeat" if r[5] is not None else "first",
                     "imported": bool(r[6]), "grade": g.grade, "fit_for_use": g.fit_for_use,
                     "roadmap_off_frames": ";".join(str(f.frame) for f in g.flags),
                     "comment": g.comment, "time_spent_s": g.time_spent_s,
                     "saved_utc": g.saved_utc.isoformat() if g.saved_utc else ""}
                    for *r, g in rows]

    def status(self) -> dict[str, Any]:
        """Cases, renditions by status, and per reader: showings, graded, next index."""
        with self.sessions() as s:
            n_cases = s.scalar(select(func.count(Case.id)).where(
                Case.study_id == self.id, Case.origin == "added"))
            by_status = dict(s.execute(
                select(Rendition.status, func.count(Rendition.id))
                .join(Case, Rendition.case_id == Case.id)
                .where(Case.study_id == self.id).group_by(Rendition.status)).all())
        readers = []
        for name in self.readers():
            items = self.reader_items(name)
            done = sum(i.complete for i in items)
            readers.append({"reader": name, "showings": len(items), "graded": done,
                            "next": next((i.index for i in items if not i.complete), None)})
        return {**self.info(), "cases": n_cases, "renditions": by_status, "readers": readers}
