"""Stopping a fit between two contrasted frames (mrc/engine/cancel.py)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from mrc.engine.cancel import FitCancelled, cancellable, check_cancelled
from mrc.engine.tracking import ReferenceTracker, track_contrasted


def _frames() -> np.ndarray:
    rng = np.random.default_rng(0)
    ref = rng.integers(0, 255, (64, 64)).astype(np.uint8)
    return np.stack([np.roll(ref, s, axis=1) for s in range(5)])


def test_track_contrasted_stops_once_the_check_is_true():
    frames, seen = _frames(), []

    def cancelled() -> bool:
        seen.append(1)
        return len(seen) > 2

    pts = np.array([[32.0, 32.0]])
    with cancellable(cancelled), pytest.raises(FitCancelled, match="cancelled"):
        track_contrasted(ReferenceTracker(frames[0]), frames, 0, pts)
    assert len(seen) == 3  # checked before each frame, stopped at the third
    flows, ok = track_contrasted(ReferenceTracker(frames[0]), frames, 0, pts)  # outside
    assert ok.all() and flows.shape == (5, 1, 2)


def test_the_scope_is_per_thread_and_nests():
    stopped = threading.Event()
    errors = []

    def other() -> None:
        try:
            check_cancelled()  # another thread's scope does not reach here
        except FitCancelled as exc:  # pragma: no cover - the failure being tested
            errors.append(exc)
        stopped.set()

    with cancellable(lambda: True):
        t = threading.Thread(target=other)
        t.start()
        t.join()
        with cancellable(lambda: False):
            check_cancelled()  # the inner scope wins
        with pytest.raises(FitCancelled):
            check_cancelled()  # the outer one is back
    assert stopped.is_set() and not errors
    check_cancelled()
