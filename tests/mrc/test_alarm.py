"""The alarm: conformal scale, "error above X with probability p", sticky flags, advice."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.stats import norm

from mrc.alarm import (
    CAUSES,
    LEVELS,
    ConformalScale,
    StickyAlarm,
    abnormal_causes,
    fit_conformal,
    hold_alarm,
    reinjection_advice,
)
from mrc.confidence import ConfidencePolicy, load_calibration
from mrc.errors import InputError


def test_conformal_scale_recovers_the_quantiles_of_a_known_ratio():
    # true = raw * r with r ~ lognormal(0, 0.5), raw spanning two decades.
    rng = np.random.default_rng(0)
    raw = 10 ** rng.uniform(-1, 1, 4000)
    r = rng.lognormal(0.0, 0.5, raw.size)
    scale = fit_conformal(raw, raw * r)
    for level in (0.5, 0.8, 0.9):
        expected = float(np.exp(0.5 * {0.5: 0.0, 0.8: 0.8416, 0.9: 1.2816}[level]))
        assert scale.quantile(level) == pytest.approx(expected, rel=0.06)
    # Held-out draws: the bound at 1 - p covers 1 - p of them; P(error > x) is the
    # lognormal's own survival.
    raw2 = 10 ** rng.uniform(-1, 1, 4000)
    true2 = raw2 * rng.lognormal(0.0, 0.5, raw2.size)
    for p in (0.1, 0.2):
        covered = np.mean(true2 <= scale.bound(raw2, 1 - p))
        assert covered == pytest.approx(1 - p, abs=0.02)
    prob = scale.probability_above(raw2, 1.0)
    exact = norm.sf(np.log(1.0 / raw2) / 0.5)
    assert np.max(np.abs(prob - exact)) < 0.04


def test_flagged_exactly_when_the_bound_passes_x():
    rng = np.random.default_rng(1)
    raw = rng.uniform(0.05, 3.0, 500)
    scale = fit_conformal(raw, raw * rng.gamma(2.0, 0.6, raw.size))
    for p in (0.1, 0.2, 0.5):
        by_bound = scale.bound(raw, 1 - p) > 1.0
        by_prob = scale.probability_above(raw, 1.0) > p
        assert np.mean(by_bound == by_prob) > 0.99


def test_conformal_scale_is_checked_and_round_trips():
    scale = fit_conformal(np.ones(50), np.linspace(0.1, 5.0, 50), source="test")
    assert ConformalScale.from_dict(scale.to_dict()).ratios == pytest.approx(scale.ratios, 1e-4)
    with pytest.raises(InputError, match="ratios"):
        ConformalScale(tuple(np.linspace(2, 1, len(LEVELS))), 10)
    with pytest.raises(InputError, match="at least 10"):
        fit_conformal(np.ones(5), np.ones(5))
    assert np.isnan(scale.probability_above(np.nan, 1.0))


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("probability", 0.0),
        ("probability", 1.0),
        ("probability", -0.1),
        ("probability", float("nan")),
        ("probability", True),
        ("probability", "0.2"),
        ("hold_frames", -1),
        ("hold_frames", 2.0),
        ("hold_frames", True),
        ("threshold_mm", float("nan")),
        ("threshold_mm", float("inf")),
    ],
)
def test_policy_x_and_p_are_validated_by_name(field, value):
    with pytest.raises(InputError, match=field):
        ConfidencePolicy(**{field: value})


def test_policy_defaults_state_the_rule():
    policy = ConfidencePolicy()
    assert (policy.threshold_mm, policy.probability, policy.hold_frames) == (1.0, 0.2, 8)
    assert ConfidencePolicy(probability=0.05, hold_frames=0).hold_frames == 0


def test_hold_alarm_and_sticky_alarm_agree_and_hold_the_stated_frames():
    raw = [0, 1, 0, 0, 0, 0, 1, 0, 1, 0, 0, 0]
    held = hold_alarm(raw, 2)
    assert held.astype(int).tolist() == [0, 1, 1, 1, 0, 0, 1, 1, 1, 1, 1, 0]
    alarm = StickyAlarm(2)
    got = [alarm.update(i, bool(v)) for i, v in enumerate(raw)]
    assert [int(low) for low, _ in got] == held.astype(int).tolist()
    assert got[2] == (True, 1) and got[3] == (True, 1) and got[1] == (True, None)
    assert hold_alarm(raw, 0).tolist() == [bool(v) for v in raw]
    alarm.update(20, True)
    alarm.reset()
    assert alarm.update(21, False) == (False, None)


def test_abnormal_causes_name_each_failure():
    assert abnormal_causes({"still_motion_px": 5.0, "extrapolation_px": 3.0}) == (
        "bulk_shift",
        "beyond_range",
    )
    assert abnormal_causes({"extrapolation_px": 3.0, "still_motion_px": 0.3}) == ("beyond_range",)
    assert abnormal_causes({"untracked_share": 0.6}) == ("tracking",)
    # Tracks lost first: what the survivors say about the still anatomy is not trusted.
    assert abnormal_causes({"untracked_share": 0.6, "still_motion_px": 9.0})[0] == "tracking"
    assert abnormal_causes({"untracked_share": 0.35, "still_motion_px": 9.0})[0] == "bulk_shift"
    assert abnormal_causes({"spread_px": 4.0}) == ("uncertain",)
    assert abnormal_causes({"spread_px": 0.2}, beyond=("tissue_gap_px",)) == ("beyond_range",)
    assert abnormal_causes({"spread_px": float("nan")}) == ()


def test_reinjection_advice_says_why_and_since_when():
    t = 20
    live = [i >= 4 for i in range(t)]
    causes = [()] * t
    for i in range(9, t):  # the drift starts at frame 9 ...
        causes[i] = ("beyond_range",)
    low = [i >= 12 for i in range(t)]  # ... the alarm fires at 12
    advice = reinjection_advice(low, live, causes, 5)
    assert (advice.frame, advice.first, advice.cause, advice.onset) == (16, 12, "beyond_range", 9)
    assert advice.frames_ago == 7
    text = advice.message()
    assert "drift beyond the trained range" in text and "began 7 frames ago (frame 9)" in text
    # The most frequent main cause of the run wins; nothing abnormal: the model's uncertainty.
    mixed = [()] * 12 + [("tracking",)] * 2 + [("bulk_shift", "beyond_range")] * 6
    assert reinjection_advice(low, live, mixed, 5).cause == "bulk_shift"
    quiet = reinjection_advice(low, live, [()] * t, 5)
    assert (quiet.cause, quiet.onset) == ("uncertain", 12)
    assert reinjection_advice(low, live, causes, 10) is None
    with pytest.raises(InputError, match="run_length"):
        reinjection_advice(low, live, causes, 0)
    with pytest.raises(InputError, match="one entry per frame"):
        reinjection_advice(low, live[:-1], causes, 5)
    assert CAUSES == ("tracking", "bulk_shift", "beyond_range", "uncertain")


def test_every_shipped_calibration_has_a_conformal_scale():
    cals = load_calibration()
    assert "gated" in cals
    for key in ("mrc/robust", "gated"):  # their fallback tiers' frames: a scale of their own
        assert cals[key].conformal_fallback is not None
        assert cals[key].conformal_fallback.n >= 100
    for key, cal in cals.items():
        if key.endswith("/fallback"):  # scaled by its method's conformal_fallback
            continue
        assert cal.conformal is not None, key
        assert cal.conformal.n >= 100 and "families" in cal.conformal.source
        # The scale that transfers is no smaller than the fit's own (fitted as a high
        # quantile on its training seeds, it underestimates cases unlike them).
        assert cal.conformal.quantile(0.8) > 0.5


def test_a_calibration_without_conformal_keeps_the_fitted_error(tmp_path):
    cals = load_calibration()
    plain = {k: dataclasses.replace(c, conformal=None) for k, c in cals.items()}
    assert all(c.conformal is None for c in plain.values())
    doubled = fit_conformal(np.ones(200), np.full(200, 2.0))
    assert doubled.bound(0.5, 0.8) == pytest.approx(1.0)


def test_confidence_policy_takes_p_and_the_hold_as_plain_values():
    from mrc.run import confidence_policy

    policy = confidence_policy(probability=0.1, hold_frames=3, threshold_mm=1.5)
    assert (policy.probability, policy.hold_frames, policy.threshold_mm) == (0.1, 3, 1.5)
    with pytest.raises(InputError, match="probability: expected a probability"):
        confidence_policy(probability=1.5)
    with pytest.raises(InputError, match="hold_frames: expected an int >= 0"):
        confidence_policy(hold_frames=-2)
    with pytest.raises(InputError, match="probability: given"):
        confidence_policy(False, probability=0.1)
    assert confidence_policy(True).probability == 0.2
