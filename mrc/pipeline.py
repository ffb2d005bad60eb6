"""Former home of the run helpers, kept only as the old import path (issue 30).

Everything here moved: :func:`~mrc.run.run_sequence`, :func:`~mrc.run.confidence_policy`,
:func:`~mrc.run.fit_method`, :func:`~mrc.run.validate_run_spec` and
:class:`~mrc.run.RunResult` to :mod:`mrc.run`; :func:`~mrc.io.runs.save_run` and
:func:`~mrc.io.runs.load_run` to :mod:`mrc.io.runs`; :func:`~mrc.io.paths.atomic_write` to
:mod:`mrc.io.paths`; :func:`~mrc.metrics.score_run` and :func:`~mrc.metrics.confidence_counts`
to :mod:`mrc.metrics`; :func:`~mrc.frames.parse_frame_range` to :mod:`mrc.frames`;
``METHODS`` and ``Method`` are :mod:`mrc.methods`'. Import them from there: this module
goes once ``mrc_viewer`` and the tests are re-pointed.
"""

from __future__ import annotations

from mrc.frames import parse_frame_range
from mrc.io.paths import atomic_write
from mrc.io.runs import load_run, save_run
from mrc.methods import METHODS, Method
from mrc.metrics import confidence_counts, score_run
from mrc.run import (
    RunResult,
    confidence_policy,
    fit_method,
    run_sequence,
    validate_run_spec,
)

__all__ = [
    "METHODS",
    "Method",
    "RunResult",
    "atomic_write",
    "confidence_counts",
    "confidence_policy",
    "fit_method",
    "load_run",
    "parse_frame_range",
    "run_sequence",
    "save_run",
    "score_run",
    "validate_run_spec",
]
