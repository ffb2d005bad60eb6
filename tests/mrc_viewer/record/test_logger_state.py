"""How the recording draws a roadmap: lost, low-confidence by its tier, or by its error."""

from __future__ import annotations

import numpy as np

from mrc.engine.prediction import Prediction, StageTimings
from mrc.run import FrameVerdict
from mrc_viewer.record.logger import RecordingLogger


def _prediction(**kw) -> Prediction:
    empty = np.empty((0, 2), np.float32)
    return Prediction(
        mask=np.ones((8, 8), bool), vascular_points=empty, vascular_flow=empty,
        vascular_valid=np.empty(0, bool), nonvascular_points=empty, nonvascular_flow=empty,
        nonvascular_tracked=np.empty(0, bool), failed_points=empty,
        gof_rejected_pairs=np.empty((0, 2), np.int32), gof_rejected_points=empty,
        n_inlier_pairs=0, gof_rejection_rate=0.0, mean_displacement=0.0,
        timings=StageTimings(0.0, 0.0, 0.0, 0.0, 0.0), **kw,
    )


def test_a_fallback_frame_judged_on_its_own_error_is_drawn_as_the_run_loop_counts_it():
    state = RecordingLogger.roadmap_state
    tier = _prediction(low_confidence=True, fallback="global", confidence_reason="global tier")
    good = FrameVerdict(expected_error_px=0.4, low=False)
    # Judged on an expected error of its own (robust, gated): the tier alone flags nothing.
    assert state(tier, FrameVerdict(0.4, False, fallback_judged=True)) == (False, False)
    assert state(tier, FrameVerdict(9.0, True, fallback_judged=True)) == (False, True)
    # Not judged (the paper preset, no fallback calibration) or no verdict: its tier flags it.
    assert state(tier, good) == (False, True)
    assert state(tier, None) == (False, True)
    plain = _prediction()
    assert state(plain, good) == (False, False)
    assert state(plain, FrameVerdict(9.0, True)) == (False, True)
    lost = _prediction(lost=True, lost_reason="too few tracked")
    assert state(lost, FrameVerdict(9.0, True)) == (True, False)
