"""The prepared studies of ``tests/mrc/study`` (two phantoms x wssd, static), shared."""

from tests.mrc.study.conftest import (  # noqa: F401  (fixtures)
    STUDY_METHODS,
    prepared_study,
    prepared_template,
    study_phantoms,
)
