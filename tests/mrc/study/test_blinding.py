"""mrc.study.blinding: seeded per-reader orders, neutral labels, repeats at the end."""

from __future__ import annotations

import collections
import math

import pytest

from mrc.errors import InputError
from mrc.study.blinding import plan_showings, reader_seed

CASES = list(range(100, 130))
METHODS = [1, 2, 3]


def test_an_order_is_reproducible_and_each_reader_has_their_own():
    a1 = plan_showings(CASES, METHODS, seed=reader_seed(5, "dr a"), side_by_side=True)
    a2 = plan_showings(CASES, METHODS, seed=reader_seed(5, "dr a"), side_by_side=True)
    b = plan_showings(CASES, METHODS, seed=reader_seed(5, "dr b"), side_by_side=True)
    other_study = plan_showings(CASES, METHODS, seed=reader_seed(6, "dr a"),
                                side_by_side=True)
    assert a1 == a2
    order = [s.case_id for s in a1]
    assert sorted(order) == CASES and order != CASES  # every case once, shuffled
    assert order != [s.case_id for s in b]
    assert order != [s.case_id for s in other_study]


def test_labels_are_a_new_permutation_in_every_showing():
    plan = plan_showings(CASES, METHODS, seed=1, side_by_side=True)
    for s in plan:
        assert s.labels == ("A", "B", "C") and sorted(s.method_ids) == METHODS
    # label A is not one method: over 30 showings every method gets it
    under_a = collections.Counter(s.method_ids[0] for s in plan)
    assert set(under_a) == set(METHODS)
    # and the panel order is not the study's method order every time
    assert any(list(s.method_ids) != METHODS for s in plan)


def test_one_method_per_showing_shows_every_case_and_method_once():
    plan = plan_showings(CASES, METHODS, seed=2)
    pairs = [(s.case_id, s.method_ids) for s in plan]
    assert sorted(pairs) == sorted((c, (m,)) for c in CASES for m in METHODS)
    assert all(len(s.labels) == 1 and s.labels[0] in "ABC" for s in plan)
    assert len({s.labels[0] for s in plan}) == 3


@pytest.mark.parametrize("share", [0.1, 0.25, 1.0])
def test_repeats_follow_every_first_showing_and_name_it(share):
    plan = plan_showings(CASES, METHODS, seed=3, side_by_side=True, repeat_fraction=share,
                         start=7)
    first = [s for s in plan if s.repeat_of is None]
    again = [s for s in plan if s.repeat_of is not None]
    assert len(first) == len(CASES) and len(again) == math.ceil(share * len(CASES))
    assert plan[:len(first)] == first  # repeats only after every first showing
    for s in again:
        origin = plan[s.repeat_of - 7]  # counted from start
        assert origin.repeat_of is None and origin.case_id == s.case_id
        assert sorted(origin.method_ids) == sorted(s.method_ids)
    assert len({s.case_id for s in again}) == len(again)


def test_cases_added_later_keep_the_earlier_plan():
    before = plan_showings(CASES[:10], METHODS, seed=4, side_by_side=True)
    later = plan_showings(CASES[10:], METHODS, seed=4, side_by_side=True, start=10)
    assert before == plan_showings(CASES[:10], METHODS, seed=4, side_by_side=True)
    assert sorted(s.case_id for s in later) == CASES[10:]


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"repeat_fraction": 1.5}, r"repeat_fraction: expected a share in \[0, 1\], got 1.5"),
    ({"repeat_fraction": -0.1}, r"repeat_fraction: expected a share"),
])
def test_bad_designs_name_the_parameter(kwargs, message):
    with pytest.raises(InputError, match=message):
        plan_showings(CASES, METHODS, seed=0, **kwargs)


def test_too_many_methods_are_refused():
    with pytest.raises(InputError, match="methods: expected 1 to 26 methods, got 27"):
        plan_showings([1], list(range(27)), seed=0)
