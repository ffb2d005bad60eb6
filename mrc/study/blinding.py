"""Blinding and order of a reader study: who sees which case when, under which labels.

Pure Python and numpy (no database): :func:`plan_showings` turns the study's cases and
methods into one reader's list of showings, reproducibly from the reader's seed
(:func:`reader_seed`, the study's seed and the reader's name). Every showing puts its
methods under neutral labels ``A``, ``B``, ... in a random permutation of its own, so a
label says nothing about a method from one case to the next; with ``side_by_side`` all
methods of a case are one showing, panel ``k`` holding label ``k``; without it each
(case, method) is a showing of its own. A share ``repeat_fraction`` of the showings is
shown a second time after every first showing (in another random order, with new labels)
for intra-reader agreement.

Examples
--------
>>> plan = plan_showings([1, 2], [10, 20], seed=reader_seed(7, "dr a"), side_by_side=True)
>>> sorted(s.case_id for s in plan)
[1, 2]
>>> sorted(plan[0].method_ids), plan[0].labels
([10, 20], ('A', 'B'))
>>> plan == plan_showings([1, 2], [10, 20], seed=reader_seed(7, "dr a"), side_by_side=True)
True
"""

from __future__ import annotations

import hashlib
import math
import string
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mrc.errors import InputError

__all__ = ["MAX_METHODS", "Showing", "label_letters", "plan_showings", "reader_seed"]

#: Labels are single letters: at most 26 methods per showing.
MAX_METHODS = len(string.ascii_uppercase)


@dataclass(frozen=True)
class Showing:
    """One showing of one case: the methods in panel order and their labels.

    ``repeat_of`` is the index (in the same plan) of the first showing of a repeat,
    None for a first showing.
    """

    case_id: int
    method_ids: tuple[int, ...]
    labels: tuple[str, ...]
    repeat_of: int | None = None


def reader_seed(study_seed: int, reader: str) -> int:
    """A reader's seed: the same study seed and name always give the same order.

    >>> reader_seed(0, "dr a") == reader_seed(0, "dr a") != reader_seed(0, "dr b")
    True
    """
    digest = hashlib.sha256(f"{int(study_seed)}\0{reader}".encode()).digest()
    return int.from_bytes(digest[:4], "big") & 0x7FFFFFFF


def label_letters(n: int) -> tuple[str, ...]:
    """``('A', 'B', ...)``, ``n`` of them."""
    if not 0 < n <= MAX_METHODS:
        raise InputError(f"methods: expected 1 to {MAX_METHODS} methods, got {n}",
                         param="methods")
    return tuple(string.ascii_uppercase[:n])


def plan_showings(
    case_ids: Sequence[int],
    method_ids: Sequence[int],
    *,
    seed: int,
    side_by_side: bool = False,
    repeat_fraction: float = 0.0,
    start: int = 0,
) -> list[Showing]:
    """One reader's showings of ``case_ids`` (in the order shown), seeded.

    Parameters
    ----------
    case_ids, method_ids : sequence of int
        The cases to show and the methods of the study (every case shows every method).
    seed : int
        The reader's seed (:func:`reader_seed`).
    side_by_side : bool
        All methods of a case in one showing (else one showing per case and method).
    repeat_fraction : float in [0, 1]
        Share of the showings shown again at the end (rounded up; 0: none).
    start : int
        How many showings the reader already has: cases added to a running study are
        planned after them, from a generator of their own (the earlier plan unchanged),
        and a repeat's ``repeat_of`` counts from ``start``.

    Returns
    -------
    list of Showing
    """
    if not 0.0 <= float(repeat_fraction) <= 1.0:
        raise InputError(f"repeat_fraction: expected a share in [0, 1], got {repeat_fraction}",
                         param="repeat_fraction")
    if len(set(case_ids)) != len(case_ids) or len(set(method_ids)) != len(method_ids):
        raise InputError("case_ids, method_ids: expected each id once", param="case_ids")
    if not case_ids:
        return []
    letters = label_letters(len(method_ids))
    rng = np.random.default_rng([int(seed), int(start)])
    units: list[tuple[int, tuple[int, ...]]] = (
        [(c, tuple(method_ids)) for c in case_ids] if side_by_side
        else [(c, (m,)) for c in case_ids for m in method_ids])

    def shown(case_id: int, methods: tuple[int, ...], repeat_of: int | None) -> Showing:
        # a fresh permutation of the study's labels per showing: a label is no method's
        perm = rng.permutation(len(method_ids))
        label_of = {method_ids[int(p)]: letters[k] for k, p in enumerate(perm)}
        if len(methods) > 1:
            methods = tuple(sorted(methods, key=lambda m: label_of[m]))
        return Showing(case_id, methods, tuple(label_of[m] for m in methods), repeat_of)

    first = [shown(*units[int(i)], None) for i in rng.permutation(len(units))]
    n_repeat = math.ceil(float(repeat_fraction) * len(first))
    again = sorted(int(i) for i in rng.choice(len(first), size=n_repeat, replace=False))
    repeats = [shown(first[i].case_id, first[i].method_ids, start + i)
               for i in (again[int(j)] for j in rng.permutation(len(again)))]
    return first + repeats
