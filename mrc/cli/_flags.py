"""Library errors in command-line terms, and the small argparse checks (private to
:mod:`mrc.cli`)."""

from __future__ import annotations

import argparse
import contextlib
from collections.abc import Callable, Iterator, Mapping
from typing import TypeVar

from mrc.errors import InputError

__all__ = ["bounded", "flag_map", "flag_names"]

_Number = TypeVar("_Number", int, float)


def bounded(
    kind: Callable[[str], _Number], low: _Number, high: _Number, *, what: str = "a number"
) -> Callable[[str], _Number]:
    """An argparse ``type=``: the text as `kind`, refused outside ``low..high`` (inclusive).

    The one range check of the command lines: the message names `what` and the range
    (``[0, 1]`` for a float, ``1..100`` for an int) and the text or value refused, and
    argparse prefixes the flag.

    Parameters
    ----------
    kind : int or float
    low, high : int or float
        The range, both ends allowed.
    what : str
        What the value is, with its article (``"a share"``).

    Returns
    -------
    callable
        ``str -> kind``, raising :class:`argparse.ArgumentTypeError`.

    Examples
    --------
    >>> share = bounded(float, 0.0, 1.0, what="a share")
    >>> share("0.25")
    0.25
    >>> share("2")
    Traceback (most recent call last):
    ...
    argparse.ArgumentTypeError: expected a share in [0, 1], got 2.0
    """
    span = f"[{low:g}, {high:g}]" if kind is float else f"{low}..{high}"

    def parse(text: str) -> _Number:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what} in {span}, got {text!r}") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"expected {what} in {span}, got {value}")
        return value

    return parse


def flag_map(*params: str, **renamed: str) -> dict[str, str]:
    """The flags of library parameters, for :func:`flag_names`.

    A parameter's flag is ``--`` and its name with dashes (``contrast_frames`` ->
    ``--contrast-frames``) unless `renamed` gives it another (``methods="--method"``, or a
    positional argument's name).

    Examples
    --------
    >>> flag_map("train", "contrast_frames", methods="--method")
    {'train': '--train', 'contrast_frames': '--contrast-frames', 'methods': '--method'}
    """
    return {**{p: "--" + p.replace("_", "-") for p in params}, **renamed}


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
