"""Reader studies: blinded, randomised grading of methods by several clinicians (docs/STUDY.md).

The engine side of a study, no UI: the tables (:mod:`mrc.study.models`) and their database
(:mod:`mrc.study.db`: SQLite in the study folder or PostgreSQL, Alembic migrations), the
readers' orders and labels (:mod:`mrc.study.blinding`), the study itself
(:mod:`mrc.study.store`: create, add cases and readers, save grades, resume), the
preparation of every case by the run loop (:mod:`mrc.study.prepare`), the statistics
(:mod:`mrc.study.stats`) and the report (:mod:`mrc.study.report`). The reader's page is in
``mrc_viewer.study``. Needs the ``study`` extra (SQLAlchemy, Alembic, psycopg, pingouin,
statsmodels).
"""
