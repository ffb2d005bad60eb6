"""Stopping a fit that is no longer wanted, between two contrasted frames.

A fit runs for seconds (every corner tracked through every contrasted frame). A caller that
fits in the background (the app learns while the user checks the reference and mask) wraps
the fit in :func:`cancellable` with a check that says whether its result is still wanted;
the engine's frame loops call :func:`check_cancelled`, which raises :class:`FitCancelled`
when the check says no. Outside :func:`cancellable` the check is one context-variable read
and never raises, so every other caller sees the engine as before.

The scope is per thread (a :class:`contextvars.ContextVar`): a fit in one thread is never
stopped by another thread's scope.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar

from mrc.errors import MRCError

__all__ = ["FitCancelled", "cancellable", "check_cancelled"]

_CHECK: ContextVar[Callable[[], bool] | None] = ContextVar("mrc_fit_cancelled", default=None)


class FitCancelled(MRCError):
    """The fit was stopped because its caller no longer wants it (not a user error)."""


@contextmanager
def cancellable(cancelled: Callable[[], bool]) -> Iterator[None]:
    """Within this block, :func:`check_cancelled` raises once ``cancelled()`` is true.

    Parameters
    ----------
    cancelled : callable
        Called with no argument at each check (cheap: once per contrasted frame of a
        loop); true when the fit's result is no longer wanted.

    Examples
    --------
    >>> stop = []
    >>> with cancellable(lambda: bool(stop)):
    ...     check_cancelled()          # still wanted: nothing happens
    ...     stop.append(True)
    ...     try:
    ...         check_cancelled()
    ...     except FitCancelled as exc:
    ...         print(exc)
    the fit was cancelled
    >>> check_cancelled()              # outside the block: never raises
    """
    token = _CHECK.set(cancelled)
    try:
        yield
    finally:
        _CHECK.reset(token)


def check_cancelled() -> None:
    """Raise :class:`FitCancelled` if the enclosing :func:`cancellable` check is true.

    Raises
    ------
    FitCancelled
        Inside a :func:`cancellable` block whose check returns true.
    """
    cancelled = _CHECK.get()
    if cancelled is not None and cancelled():
        raise FitCancelled("the fit was cancelled")
