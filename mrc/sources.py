"""Where a sequence comes from: a local file or folder, or a DICOMweb series.

:func:`open_sequence` is the one entry point for a sequence named by the user: a
``dicomweb:URL/studies/S/series/R`` address goes to :mod:`mrc.pacs.dicomweb` (fetched into a
local cache, then read by :mod:`mrc.io`), anything else to :func:`mrc.io.load_sequence`.
The dispatch sits above both layers so that :mod:`mrc.io` reads local paths only and never
imports :mod:`mrc.pacs`; :func:`is_dicomweb` is the one test of an address (defined in
:mod:`mrc.io.paths`, which refuses an address, and used from here by every other caller).
"""

from __future__ import annotations

import os
from collections.abc import Callable

from mrc.io.loader import load_sequence
from mrc.io.paths import DICOMWEB_SCHEME, is_dicomweb
from mrc.io.sequence import Sequence

__all__ = ["DICOMWEB_SCHEME", "is_dicomweb", "open_sequence"]


def open_sequence(
    spec: str | os.PathLike,
    *,
    pixel_mm: float | None = None,
    keep_identifiers: bool = False,
    memory_limit: int | str | None = None,
    cache_dir: str | os.PathLike | None = None,
    progress: Callable[[int, int, int], None] | None = None,
) -> Sequence:
    """Load a sequence from a local path or a ``dicomweb:`` series address.

    Parameters
    ----------
    spec : str or path-like
        A file or folder (:func:`mrc.io.load_sequence`), or
        ``"dicomweb:URL/studies/S/series/R"`` (:func:`mrc.pacs.dicomweb.load_dicomweb_sequence`;
        docs/PACS.md).
    pixel_mm, keep_identifiers, memory_limit
        As in :func:`mrc.io.load_sequence`, for both kinds of source.
    cache_dir : path-like, optional
        A DICOMweb series only: where the fetched instances are kept (default
        :func:`mrc.pacs.dicomweb.default_cache_dir`).
    progress : callable, optional
        A DICOMweb series only: called with ``(index, count, bytes)`` while fetching.

    Returns
    -------
    Sequence

    Raises
    ------
    SequenceError, InputError
        As :func:`mrc.io.load_sequence` (a malformed address, a series that is not XA/RF
        too).
    mrc.pacs.dicomweb.PacsError
        The DICOMweb server is unreachable or refuses the request.

    Examples
    --------
    >>> import numpy as np, tempfile, pathlib
    >>> tmp = pathlib.Path(tempfile.mkdtemp()) / "cine.npy"
    >>> np.save(tmp, np.zeros((3, 8, 8), np.uint8))
    >>> open_sequence(tmp).frames.shape
    (3, 8, 8)
    """
    if is_dicomweb(spec):
        # lazy: the pacs package (dicomweb-client, highdicom) only for a DICOMweb address
        from mrc.pacs.dicomweb import load_dicomweb_sequence

        return load_dicomweb_sequence(
            str(spec), pixel_mm=pixel_mm, keep_identifiers=keep_identifiers,
            memory_limit=memory_limit, cache_dir=cache_dir, progress=progress,
        )
    return load_sequence(
        spec, pixel_mm=pixel_mm, keep_identifiers=keep_identifiers, memory_limit=memory_limit
    )
