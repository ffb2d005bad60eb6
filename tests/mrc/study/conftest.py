"""Fixtures of the study tests: a database of each kind (SQLite always, PostgreSQL when
it can be started; see ``_postgres.py``) and small studies."""

from __future__ import annotations

import itertools
from pathlib import Path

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


STUDY_METHODS = ("wssd", "static")


@pytest.fixture(scope="session")
def study_phantoms(tmp_path_factory):
    """Two short phantom folders (the cases of the prepared studies)."""
    from mrc.phantom import make_phantom, write_phantom

    base = tmp_path_factory.mktemp("study-phantoms")
    out = []
    for seed in (0, 1):
        ph = make_phantom(seed=seed, n_frames=20, n_contrast=8)
        out.append(write_phantom(ph, base / f"ph{seed}"))
    return out


@pytest.fixture(scope="session")
def prepared_template(tmp_path_factory, study_phantoms):
    """A side-by-side study of both phantoms x wssd, static, prepared by the run loop,
    with readers 'dr a' and 'dr b' and half the cases repeated (never modified)."""
    from mrc.study.prepare import prepare_study
    from mrc.study.store import CaseSpec, Study

    folder = tmp_path_factory.mktemp("prepared") / "st"
    with Study.create(folder, name="prepared", methods=STUDY_METHODS, seed=2,
                      side_by_side=True, repeat_fraction=0.5) as study:
        study.add_cases([CaseSpec(p.name, str(p)) for p in study_phantoms])
        for reader in ("dr a", "dr b"):
            study.add_reader(reader)
        result = prepare_study(study)
    assert (result.ok, result.failed, result.refused) == (4, 0, 0)
    return folder


@pytest.fixture
def prepared_study(tmp_path, prepared_template):
    """A copy of the prepared study to change."""
    import shutil

    return Path(shutil.copytree(prepared_template, tmp_path / "st"))
