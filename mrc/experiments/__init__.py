"""Experiments: the phantom suites and the real runs, scored and reported.

:mod:`~mrc.experiments.suite` runs the methods over phantom suites (the runner),
:mod:`~mrc.experiments.report` writes ``RESULTS.md``, the paper's tables and box plots,
and :mod:`~mrc.experiments.real` evaluates methods on real runs without truth (a
held-out split of the contrasted phase). Their command lines are in :mod:`mrc.cli`.
"""
