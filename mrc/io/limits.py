"""The memory limit on decoded sequences, checked before any pixel is decoded.

Every reader of :mod:`mrc.io` computes what the decoded frames will take from what the
file declares (DICOM Rows x Columns x NumberOfFrames x BitsAllocated, an image header's
width x height x channels x pages, a video's frame count and size, a ``.npy`` header's
shape and dtype) and refuses, in one line, a sequence above the limit before decoding.

The limit, in bytes, is the first of:

1. the ``memory_limit`` argument of :func:`mrc.io.load_sequence` (bytes, or text such as
   ``"8G"``);
2. the environment variable ``MRC_MEMORY_LIMIT`` (same syntax);
3. half of the memory available now (``MemAvailable`` in ``/proc/meminfo``, else the
   available physical pages), else 4 GiB where neither is known.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from mrc.errors import InputError, SequenceError

__all__ = [
    "ENV_VAR",
    "check_decoded_size",
    "default_memory_limit",
    "format_bytes",
    "parse_size",
    "resolve_memory_limit",
]

ENV_VAR = "MRC_MEMORY_LIMIT"
_FALLBACK = 4 * 2**30
_UNITS = {"": 1, "B": 1, "K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}
_SIZE = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*([KMGT]?)(?:I?B)?\s*$", re.IGNORECASE)


def parse_size(text: str | int | float, *, name: str = "memory_limit") -> int:
    """Bytes from ``12345``, ``"512M"``, ``"8G"``, ``"1.5GiB"`` (binary units).

    Examples
    --------
    >>> parse_size("512M"), parse_size("2GiB"), parse_size(1000)
    (536870912, 2147483648, 1000)
    """
    if isinstance(text, bool):
        raise InputError(f"{name}: expected a size in bytes (e.g. 8G), got {text!r}", param=name)
    if isinstance(text, int | float):
        value = float(text)
    else:
        m = _SIZE.match(str(text))
        if m is None:
            raise InputError(
                f"{name}: expected a size such as 4096, 512M or 8G, got {str(text)[:40]!r}",
                param=name,
            )
        value = float(m.group(1)) * _UNITS[m.group(2).upper()]
    if not value > 0 or value != value or value == float("inf"):
        raise InputError(f"{name}: expected a positive size, got {text!r}", param=name)
    return int(value)


def _available_bytes() -> int | None:
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, OSError, ValueError):
        return None


def default_memory_limit() -> int:
    """Half of the memory available now, in bytes (4 GiB where it is unknown)."""
    avail = _available_bytes()
    return _FALLBACK if not avail else max(avail // 2, 64 * 2**20)


def resolve_memory_limit(memory_limit: int | str | None = None) -> tuple[int, str]:
    """The limit in bytes and where it comes from (for messages).

    Parameters
    ----------
    memory_limit : int, str or None
        Bytes or a size text; None reads ``MRC_MEMORY_LIMIT``, then the default.

    Returns
    -------
    (int, str)
        Bytes, and ``"memory_limit"``, ``"MRC_MEMORY_LIMIT"`` or ``"half of the
        available memory"``.

    Raises
    ------
    InputError
        `memory_limit` or the environment variable is not a positive size.
    """
    if memory_limit is not None:
        return parse_size(memory_limit, name="memory_limit"), "memory_limit"
    env = os.environ.get(ENV_VAR, "").strip()
    if env:
        return parse_size(env, name=ENV_VAR), ENV_VAR
    return default_memory_limit(), "half of the available memory"


def format_bytes(n: float) -> str:
    """``1536 -> '1.5 KiB'``.

    Examples
    --------
    >>> format_bytes(3 * 2**30)
    '3.0 GiB'
    """
    for unit, size in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{int(n)} B"


def check_decoded_size(
    path: str | os.PathLike[str],
    n_bytes: int,
    *,
    what: str,
    limit: tuple[int, str],
) -> None:
    """Refuse `n_bytes` of decoded frames above the limit, naming the file and the remedy.

    Parameters
    ----------
    path : path-like
        The file or folder, named in the message.
    n_bytes : int
        What decoding would allocate, from the declared sizes.
    what : str
        What was declared, e.g. ``"96 frames of 512x512 x 1 byte"``.
    limit : (int, str)
        From :func:`resolve_memory_limit`.

    Raises
    ------
    SequenceError
    """
    cap, source = limit
    if n_bytes > cap:
        from mrc.io.paths import display_text

        raise SequenceError(
            f"{display_text(os.fspath(Path(path)))}: {what} would take {format_bytes(n_bytes)} "
            f"in memory, above the limit of {format_bytes(cap)} ({source}); load fewer or "
            f"smaller frames, or raise the limit (environment variable {ENV_VAR}=16G, or "
            "memory_limit)"
        )
