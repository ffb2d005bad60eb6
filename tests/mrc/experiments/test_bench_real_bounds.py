"""The hindsight bounds of benchmarks/bench_real_bounds.py: MD of shifted roadmaps."""

import numpy as np
import pytest

from mrc.metrics import centerline, mean_distance
from tests._benchmarks import load_benchmark


@pytest.fixture(scope="module")
def bb():
    return load_benchmark("bench_real_bounds")


def _tree(shape=(96, 96)):
    m = np.zeros(shape, bool)
    m[20:23, 15:80] = True
    m[20:75, 50:53] = True
    m[60:63, 30:52] = True
    return m


def test_the_best_shift_finds_the_motion_and_reads_as_mean_distance(bb):
    mask = _tree()
    moved = np.roll(np.roll(mask, 7, axis=0), -5, axis=1)
    truth = bb._Truth(moved)
    md, back, shift = bb.best_shift(mask, truth, max_shift=12)
    assert shift == (7, -5)
    assert md == pytest.approx(0.0) and back == pytest.approx(0.0)
    # Unshifted, the pair is the metric's own MD both ways.
    md0, back0 = bb._md_pair(centerline(mask), truth)
    assert md0 == pytest.approx(mean_distance(truth.cl, centerline(mask), None))
    assert back0 == pytest.approx(mean_distance(centerline(mask), truth.cl, None))
    assert md0 > 3


def test_the_shift_stays_within_its_bound(bb):
    mask = _tree()
    truth = bb._Truth(np.roll(mask, 20, axis=0))
    md, _, shift = bb.best_shift(mask, truth, max_shift=6)
    assert shift[0] == 6 and max(abs(s) for s in shift) <= 6
    wide, _, far = bb.best_shift(mask, truth, max_shift=24)
    assert far == (20, 0) and wide == pytest.approx(0.0) and md > 1
