"""How far beyond the contrasted frames' motion a live frame is (``MRCConfig.max_beyond_range``).

:class:`mrc.engine.subspace.TrainingRange` and :func:`mrc.engine.predict.too_far_beyond`;
not in the paper, off (None) in both presets.
"""

from __future__ import annotations

import numpy as np
import pytest

from mrc.config import MRCConfig
from mrc.engine.predict import too_far_beyond
from mrc.engine.subspace import TrainingRange
from mrc.errors import InputError


def _training(k: int = 10, n: int = 30, seed: int = 0):
    rng = np.random.default_rng(seed)
    field = rng.normal(size=(n, 2)) * 3.0
    amp = np.linspace(0.0, 1.0, k)
    return amp[:, None, None] * field[None], field


def test_ratio_is_the_live_amplitude_over_the_trained_one() -> None:
    train, field = _training()
    span = TrainingRange.fit(train, np.ones(train.shape[:2], bool))
    for gain in (0.5, 1.0, 3.0, 5.8):
        assert span.ratio(gain * field, np.ones(len(field), bool)) == pytest.approx(gain)
    # Exhaling past the reference reads as a positive ratio too.
    assert span.ratio(-2.0 * field, np.ones(len(field), bool)) == pytest.approx(2.0)


def test_ratio_is_robust_to_a_few_stuck_tracks_and_skips_untracked_corners() -> None:
    train, field = _training()
    span = TrainingRange.fit(train, np.ones(train.shape[:2], bool))
    live = 4.0 * field
    live[:5] = 0.0  # stuck on a static edge
    live[5] = 1e3  # untracked garbage
    tracked = np.ones(len(field), bool)
    tracked[5] = False
    assert span.ratio(live, tracked) == pytest.approx(4.0)
    assert np.isnan(span.ratio(live, np.zeros(len(field), bool)))


def test_corners_that_barely_moved_or_were_never_tracked_are_not_measured() -> None:
    train, _ = _training()
    train[:, 0] *= 1e-3  # moved < 1 px
    tracked = np.ones(train.shape[:2], bool)
    tracked[:, 1] = False
    span = TrainingRange.fit(train, tracked)
    assert np.isnan(span.top[:2]).all() and np.isfinite(span.top[2:]).all()
    np.testing.assert_allclose(np.linalg.norm(span.direction[2:], axis=1), 1.0)


def test_too_far_beyond_loses_only_above_the_limit() -> None:
    cfg = MRCConfig.robust().replace(max_beyond_range=4.0)
    assert too_far_beyond(cfg, 3.9) == ""
    assert too_far_beyond(cfg, float("nan")) == ""
    assert "4.5 times as far" in too_far_beyond(cfg, 4.5)
    for preset in (MRCConfig(), MRCConfig.paper(), MRCConfig.robust()):
        assert preset.max_beyond_range is None
        assert too_far_beyond(preset, 100.0) == ""


@pytest.mark.parametrize("value", [1.0, 0.5, -2.0, float("inf"), float("nan"), True, "4"])
def test_bad_limits_are_refused(value: object) -> None:
    with pytest.raises(InputError, match="max_beyond_range: expected None or a finite number > 1"):
        MRCConfig.robust().replace(max_beyond_range=value)


def test_neighbour_median_equals_numpy_nanmedian():
    """VascularNeighbours' one-sort median is np.nanmedian, bit for bit (all-NaN: NaN)."""
    import warnings

    from mrc.engine.subspace import _nanmedian_rows

    rng = np.random.default_rng(0)
    for _ in range(50):
        x = rng.normal(size=(40, int(rng.integers(1, 20)), 2))
        x[rng.random(x.shape[:2]) < rng.random()] = np.nan
        x[rng.random(x.shape) < 0.05] = np.nan
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            expected = np.nanmedian(x, axis=1)
        np.testing.assert_array_equal(_nanmedian_rows(x), expected)
