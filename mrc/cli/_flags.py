"""Library errors in command-line terms (private to :mod:`mrc.cli`)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping

from mrc.errors import InputError

__all__ = ["flag_names"]


@contextlib.contextmanager
def flag_names(flags: Mapping[str, str]) -> Iterator[None]:
    """Re-raise an :class:`~mrc.errors.InputError` about a parameter as one about its flag.

    Library errors carry the parameter they are about (``InputError.param``, ``"methods"``)
    and start with it (``"methods: unknown method 'x'"``); on the command line the user
    typed a flag, so ``flags`` maps parameter names to flags (``{"methods": "--methods"}``)
    and the error is re-raised as ``"--methods: unknown method 'x'"`` (``param`` the
    flag). An error without a mapped ``param`` passes unchanged; the message is never
    parsed to find the parameter.

    Examples
    --------
    >>> try:
    ...     with flag_names({"jobs": "--jobs"}):
    ...         raise InputError("jobs: expected a positive int, got 0", param="jobs")
    ... except InputError as exc:
    ...     print(exc)
    --jobs: expected a positive int, got 0
    """
    try:
        yield
    except InputError as exc:
        param = exc.param
        if param is None or param not in flags:
            raise
        text, prefix = str(exc), f"{param}: "
        rest = text[len(prefix):] if text.startswith(prefix) else text
        raise InputError(f"{flags[param]}: {rest}", param=flags[param]) from exc
