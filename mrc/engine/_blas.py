"""The learning's BLAS calls on one thread.

NumPy's OpenBLAS runs a matrix product of the model's size (300 x 14 x 500) on every
core, and its idle workers then spin for about 0.1 s, taking a core from whatever runs
next: the Lucas-Kanade and blur threads of the next fit, the first live frames, or another
batch worker. One thread is as fast for these products (docs/ENGINE.md, "Speed").
"""

from __future__ import annotations

from contextlib import AbstractContextManager

from threadpoolctl import threadpool_limits

__all__ = ["single_threaded_blas"]


def single_threaded_blas() -> AbstractContextManager[object]:
    """A context in which the BLAS libraries loaded so far use one thread.

    The limit is lifted on exit (the previous thread counts come back).

    Examples
    --------
    >>> import numpy as np
    >>> with single_threaded_blas():
    ...     float((np.ones((64, 64)) @ np.ones((64, 64)))[0, 0])
    64.0
    """
    return threadpool_limits(limits=1, user_api="blas")
