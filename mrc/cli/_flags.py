"""Library errors in command-line terms (private to :mod:`mrc.cli`)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping

from mrc.errors import InputError

__all__ = ["flag_names"]


@contextlib.contextmanager
def flag_names(flags: Mapping[str, str]) -> Iterator[None]:
    """Re-raise an :class:`~mrc.errors.InputError` that names a parameter as its flag.

    Library errors start with the parameter they are about (``"methods: unknown method
    'x'"``); on the command line the user typed a flag, so ``flags`` maps parameter names to
    flags (``{"methods": "--methods"}``) and the message is re-raised as ``"--methods:
    unknown method 'x'"``. Any other error passes unchanged.

    Examples
    --------
    >>> try:
    ...     with flag_names({"jobs": "--jobs"}):
    ...         raise InputError("jobs: expected a positive int, got 0")
    ... except InputError as exc:
    ...     print(exc)
    --jobs: expected a positive int, got 0
    """
    try:
        yield
    except InputError as exc:
        param, sep, rest = str(exc).partition(": ")
        if not sep or param not in flags:
            raise
        raise InputError(f"{flags[param]}: {rest}") from exc
