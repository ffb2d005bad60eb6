"""Frame index lists as text: the one grammar (``"0-3"``, ``"0-2,5"``) and safe file names.

:func:`parse_frame_range` reads what a user types (``--contrast-frames 5-18``,
``--train 0-7``), :func:`format_frame_ranges` writes a list back in the same form (notes,
messages, table cells), and :func:`safe_name` turns a run's name into a file name.

Convention: frame indices are positions in the whole sequence, from 0.
"""

from __future__ import annotations

import re
from collections.abc import Iterable

from mrc.errors import InputError

__all__ = ["format_frame_ranges", "parse_frame_range", "safe_name"]


def parse_frame_range(
    text: str, n_frames: int, *, name: str = "contrast_frames"
) -> tuple[int, ...]:
    """Parse ``"A-B"`` (inclusive), ``"A,B,C"`` or ``"A"`` into sorted frame indices.

    Raises
    ------
    InputError
        Not of that form, a range that ends before it starts, or a frame outside
        ``0..n_frames - 1``; the message (and ``param``) names `name`.

    Examples
    --------
    >>> parse_frame_range("0-3", 10)
    (0, 1, 2, 3)
    >>> format_frame_ranges(parse_frame_range("5,0-2", 10))
    '0-2,5'
    """
    parts: list[int] = []
    for chunk in text.split(","):
        chunk = chunk.strip()
        try:
            bounds = [int(v) for v in chunk.split("-", 1)]
        except ValueError:
            raise InputError(
                f"{name}: expected A-B or a comma-separated list of frame indices, got {text!r}",
                param=name,
            ) from None
        if len(bounds) == 2:
            if bounds[1] < bounds[0]:
                raise InputError(f"{name}: range {chunk!r} ends before it starts", param=name)
            parts.extend(range(bounds[0], bounds[1] + 1))
        else:
            parts.append(bounds[0])
    idx = tuple(sorted(set(parts)))
    bad = [i for i in idx if not 0 <= i < n_frames]
    if bad:
        raise InputError(
            f"{name}: frame {bad[0]} is out of range for {n_frames} frames (0..{n_frames - 1})",
            param=name,
        )
    return idx


def format_frame_ranges(frames: Iterable[int], *, sep: str = ",", empty: str = "") -> str:
    """Sorted frame indices as ranges: ``(0, 1, 2, 5)`` -> ``"0-2,5"``.

    The inverse of :func:`parse_frame_range` (with the default `sep`).

    Parameters
    ----------
    frames : iterable of int
        In increasing order (runs of consecutive indices become ``A-B``).
    sep : str
        Between the ranges (``", "`` for prose).
    empty : str
        The text of no frame at all (``"none"`` in messages).

    Examples
    --------
    >>> format_frame_ranges([0, 1, 2, 5, 7, 8], sep=", ")
    '0-2, 5, 7-8'
    >>> format_frame_ranges([], empty="none")
    'none'
    """
    idx = [int(i) for i in frames]
    parts: list[str] = []
    i = 0
    while i < len(idx):
        j = i
        while j + 1 < len(idx) and idx[j + 1] == idx[j] + 1:
            j += 1
        parts.append(str(idx[i]) if i == j else f"{idx[i]}-{idx[j]}")
        i = j + 1
    return sep.join(parts) or empty


def safe_name(name: str, *, default: str = "run", keep: str = "", strip: str = "._") -> str:
    """A file-name-safe form of a name: ``/`` and odd characters become ``_``.

    The one rule for every file name made from a name (a run, an upload, a recording, a
    reviewer): each run of characters other than ``A-Z a-z 0-9 . _ -`` (and `keep`)
    becomes one ``_``, then the characters of `strip` go from both ends (by default dots
    and underscores: no hidden file, no ``..``); `default` when nothing is left.

    Parameters
    ----------
    name : str
        Any text (a sequence's name, an upload's file name, a reviewer's name).
    default : str
        The name when nothing is left (``"upload"``, ``"x"``).
    keep : str
        More characters kept as they are: ``"+"`` where names are joined by it (a
        recording of several methods, ``HasFragmentSequence-mrc+static``) and in reviewers'
        names, whose review files already on disk must keep their names.
    strip : str
        The characters removed from both ends. A review file's name only loses ``_``
        around the reviewer (``"_"``): its name follows ``<recording>.review-``, so a dot
        there hides nothing, and the reviews saved before (``Dr.O+Brien``, ``J. Smith
        Jr.``) are found under the names they were saved with.

    Returns
    -------
    str
        Never empty (`default` when nothing is left), no ``/``.

    Examples
    --------
    >>> safe_name("liver/run 1.dcm")
    'liver_run_1.dcm'
    >>> safe_name("..")
    'run'
    >>> safe_name("J. Smith Jr.", keep="+", strip="_", default="x")
    'J._Smith_Jr.'
    """
    unsafe = f"[^A-Za-z0-9._{re.escape(keep)}-]+"
    return re.sub(unsafe, "_", name).strip(strip) or default
