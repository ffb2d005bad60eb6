"""mrc.study.db: the schema comes from the migrations and matches the models; SQLite in
WAL mode; PostgreSQL by URL; clear errors."""

from __future__ import annotations

import sqlite3

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import inspect

from mrc.errors import InputError
from mrc.study.db import (
    StudyDatabaseError,
    connect,
    database_url,
    head_revision,
    public_url,
    schema_revision,
    upgrade,
)
from mrc.study.models import Base

TABLES = {"study", "method", "case", "rendition", "reader", "assignment", "label", "grade",
          "frame_flag"}


def _url(tmp_path, db):
    return database_url(tmp_path, db)


def test_the_migrations_build_the_models_tables(tmp_path, db):
    sessions = connect(_url(tmp_path, db), create=True)
    engine = sessions.kw["bind"]
    assert TABLES <= set(inspect(engine).get_table_names())
    assert schema_revision(engine) == head_revision()
    with engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn), Base.metadata)
    assert diff == [], diff  # a model changed without its migration
    engine.dispose()


def test_downgrade_to_base_removes_every_table(tmp_path, db):
    sessions = connect(_url(tmp_path, db), create=True)
    engine = sessions.kw["bind"]
    from alembic import command
    from alembic.config import Config

    from mrc.study.db import MIGRATIONS

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    with engine.begin() as conn:
        cfg.attributes["connection"] = conn
        command.downgrade(cfg, "base")
    assert not TABLES & set(inspect(engine).get_table_names())
    upgrade(engine)  # and back
    assert TABLES <= set(inspect(engine).get_table_names())
    engine.dispose()


def test_sqlite_is_a_wal_file_in_the_study_folder(tmp_path):
    url = database_url(tmp_path)
    assert url.database == str(tmp_path / "study.db")
    connect(url, create=True).kw["bind"].dispose()
    with sqlite3.connect(tmp_path / "study.db") as conn:
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_an_empty_database_is_refused_unless_created(tmp_path):
    with pytest.raises(StudyDatabaseError, match="no study database here; create the study"):
        connect(database_url(tmp_path))


@pytest.mark.parametrize(("url", "message"), [
    ("mysql://u@h/d", r"db: expected a postgresql:// or sqlite:// URL, got mysql://"),
    ("not a url", r"db: expected a database URL"),
])
def test_bad_database_urls_name_the_parameter(tmp_path, url, message):
    with pytest.raises(InputError, match=message) as info:
        database_url(tmp_path, url)
    assert info.value.param == "db"


def test_postgresql_urls_get_psycopg_and_lose_their_password(tmp_path):
    url = database_url(tmp_path, "postgresql://dr:secret@db.example/studies")
    assert url.drivername == "postgresql+psycopg"
    assert "secret" not in public_url(url)
    assert public_url(url) == "postgresql+psycopg://dr@db.example/studies"


def test_an_unreachable_server_is_one_message(tmp_path):
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(StudyDatabaseError, match="cannot open the study database"):
        connect(database_url(tmp_path, f"postgresql://x@127.0.0.1:{port}/none"))
