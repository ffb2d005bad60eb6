"""Alembic's environment for the study database (run by :func:`mrc.study.db.upgrade`).

The connection comes from ``config.attributes["connection"]`` (the caller's transaction);
run from the ``alembic`` command instead, ``sqlalchemy.url`` of the ini file is used.
"""

from __future__ import annotations

from alembic import context
from sqlalchemy import engine_from_config, pool

from mrc.study.models import Base

config = context.config
target_metadata = Base.metadata


def _run(connection) -> None:
    context.configure(connection=connection, target_metadata=target_metadata,
                      render_as_batch=connection.dialect.name == "sqlite")
    with context.begin_transaction():
        context.run_migrations()


connection = config.attributes.get("connection")
if connection is not None:
    _run(connection)
else:
    engine = engine_from_config(config.get_section(config.config_ini_section, {}),
                                prefix="sqlalchemy.", poolclass=pool.NullPool)
    with engine.begin() as conn:
        _run(conn)
