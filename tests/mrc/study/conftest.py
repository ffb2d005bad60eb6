"""Fixtures of the study tests: a database of each kind (SQLite always, PostgreSQL when
it can be started; see ``_postgres.py``) and small studies."""

from __future__ import annotations

import itertools

import pytest

from tests.mrc.study._postgres import postgres_missing, running_postgres

_counter = itertools.count()


@pytest.fixture(scope="session")
def postgres_server():
    """The URL of a throw-away server's ``postgres`` database (skipped with a reason)."""
    why = postgres_missing()
    if why:
        pytest.skip(why)
    with running_postgres() as url:
        yield url


@pytest.fixture
def postgres_url(postgres_server):
    """A new, empty database on the throw-away server."""
    import psycopg

    name = f"study_{next(_counter)}"
    with psycopg.connect(postgres_server.replace("postgresql://", "postgresql://", 1),
                         autocommit=True) as conn:
        conn.execute(f"CREATE DATABASE {name}")
    return postgres_server.rsplit("/", 1)[0] + f"/{name}"


@pytest.fixture(params=["sqlite", "postgresql"])
def db(request):
    """``None`` (SQLite in the study folder) or a PostgreSQL URL."""
    if request.param == "sqlite":
        return None
    return request.getfixturevalue("postgres_url")
