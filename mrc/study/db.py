"""The study database: SQLite in the study folder (WAL) or PostgreSQL by URL, one data layer.

:func:`connect` opens the database of a study (SQLAlchemy 2 engine), creates or upgrades
its schema through the Alembic migrations of ``mrc/study/migrations/`` (never
``create_all``), and :func:`write` runs a unit of work in one transaction, again when the
database was busy, so that concurrent readers never lose a grade.

SQLite (the default, ``STUDY/study.db``): WAL journal (readers never block the writer, a
killed process loses only its open transaction), foreign keys on, every transaction
``BEGIN IMMEDIATE`` (the write lock taken up front: two writers wait for each other
instead of failing on a lock upgrade) with a 30 s busy timeout. PostgreSQL
(``postgresql://user@host/db``, the psycopg 3 driver): the server's transactions; a
serialization failure or a deadlock is retried likewise. The password is never stored in
the study folder: give it in the URL each time, or through ``PGPASSWORD`` / ``~/.pgpass``.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from sqlalchemy import create_engine, event, inspect
from sqlalchemy.engine import URL, Engine, make_url
from sqlalchemy.exc import ArgumentError, DBAPIError, IntegrityError, OperationalError
from sqlalchemy.orm import Session, sessionmaker

from mrc.errors import InputError, MRCError

__all__ = [
    "DB_FILE",
    "MIGRATIONS",
    "StudyDatabaseError",
    "connect",
    "database_url",
    "head_revision",
    "public_url",
    "schema_revision",
    "upgrade",
    "write",
]

DB_FILE = "study.db"
MIGRATIONS = Path(__file__).resolve().parent / "migrations"
_BUSY_TIMEOUT_S = 30.0
T = TypeVar("T")


class StudyDatabaseError(MRCError):
    """The study database cannot be opened or written (the message says why)."""


def database_url(folder: str | os.PathLike, db: str | None = None) -> URL:
    """The URL of a study's database: ``db`` when given, else ``FOLDER/study.db``.

    ``postgresql://`` and ``postgres://`` URLs get the psycopg 3 driver.
    """
    if db is None:
        return URL.create("sqlite", database=str(Path(folder).absolute() / DB_FILE))
    try:
        url = make_url(db)
    except ArgumentError:
        raise InputError(f"db: expected a database URL (postgresql://user@host/name or "
                         f"sqlite:///file), got {db!r}", param="db") from None
    if url.drivername in ("postgresql", "postgres"):
        url = url.set(drivername="postgresql+psycopg")
    if url.get_backend_name() not in ("sqlite", "postgresql"):
        raise InputError(f"db: expected a postgresql:// or sqlite:// URL, got "
                         f"{url.get_backend_name()}://", param="db")
    return url


def public_url(url: URL) -> str:
    """The URL without its password (what the study folder may keep and print)."""
    bare = URL.create(url.drivername, username=url.username, host=url.host, port=url.port,
                      database=url.database, query=url.query)
    return bare.render_as_string(hide_password=False)


def _sqlite_engine(url: URL) -> Engine:
    engine = create_engine(url, connect_args={"timeout": _BUSY_TIMEOUT_S})

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn, _record) -> None:
        dbapi_conn.isolation_level = None  # SQLAlchemy emits BEGIN itself (below)
        cur = dbapi_conn.cursor()
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute("PRAGMA foreign_keys=ON")
        cur.execute("PRAGMA synchronous=NORMAL")  # WAL: durable at each checkpoint
        cur.execute(f"PRAGMA busy_timeout={int(_BUSY_TIMEOUT_S * 1000)}")
        cur.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn) -> None:
        conn.exec_driver_sql("BEGIN IMMEDIATE")

    return engine


def _engine(url: URL) -> Engine:
    if url.get_backend_name() == "sqlite":
        return _sqlite_engine(url)
    return create_engine(url, pool_pre_ping=True)


def head_revision() -> str:
    """The latest migration's revision."""
    from alembic.script import ScriptDirectory

    return ScriptDirectory(str(MIGRATIONS)).get_current_head()


def schema_revision(engine: Engine) -> str | None:
    """The revision of the database's schema (None: no study schema yet)."""
    from alembic.runtime.migration import MigrationContext

    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


def upgrade(engine: Engine, revision: str = "head") -> None:
    """Run the migrations up to ``revision`` in one transaction."""
    from alembic import command
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    with engine.begin() as conn:
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, revision)


def connect(url: URL, *, create: bool = False) -> sessionmaker[Session]:
    """Open the study database at ``url``; create its schema when ``create``.

    An existing database of an older schema is upgraded to the latest migration; one with
    no study schema is refused unless ``create``.
    """
    engine = _engine(url)
    where = public_url(url)
    try:
        current = schema_revision(engine)
        if current is None and not create:
            raise StudyDatabaseError(f"{where}: no study database here; create the study "
                                     "first (mrc study create)")
        if current != head_revision():
            upgrade(engine)
    except (OperationalError, DBAPIError) as exc:
        engine.dispose()
        reason = " ".join(str(exc.orig).split()) if exc.orig is not None else str(exc)
        raise StudyDatabaseError(f"{where}: cannot open the study database ({reason})") from None
    if create and "study" not in inspect(engine).get_table_names():
        raise StudyDatabaseError(f"{where}: the migrations did not create the study tables")
    return sessionmaker(engine, expire_on_commit=False)


def _retryable(exc: DBAPIError) -> bool:
    if isinstance(exc, IntegrityError):
        return False
    text = str(exc.orig).lower()
    code = getattr(exc.orig, "sqlstate", None)
    return ("locked" in text or "busy" in text
            or code in ("40001", "40P01"))  # serialization failure, deadlock (PostgreSQL)


def write(sessions: sessionmaker[Session], work: Callable[[Session], T], *,
          attempts: int = 8) -> T:
    """Run ``work(session)`` in one transaction; again (with a back-off) when busy.

    The transaction commits when ``work`` returns and rolls back when it raises; a busy
    database (SQLite's lock after its timeout, PostgreSQL's serialization failures and
    deadlocks) is retried ``attempts`` times in all. ``work`` must therefore only touch the
    database.
    """
    for attempt in range(attempts):
        try:
            with sessions.begin() as session:
                return work(session)
        except DBAPIError as exc:
            if attempt + 1 == attempts or not _retryable(exc):
                raise
            time.sleep(min(2.0, 0.05 * 2 ** attempt))
    raise AssertionError("unreachable")  # pragma: no cover
