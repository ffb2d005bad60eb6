import numpy as np
import pytest

from mrc.errors import InputError
from mrc.metrics import centerline, coverage_ratio, mean_distance, score_frame, summarize


@pytest.mark.parametrize("k", [1, 2, 5])
@pytest.mark.parametrize("spacing", [0.3, 0.746])
def test_md_of_shifted_straight_centerline_is_k_times_spacing(k, spacing):
    a = np.zeros((60, 60), bool)
    a[20, 5:55] = True
    b = np.roll(a, k, axis=0)
    assert mean_distance(a, b, spacing) == pytest.approx(k * spacing)
    assert mean_distance(a, b, None) == pytest.approx(k)


def test_r_is_share_of_true_centerline_covered():
    gt = np.zeros((30, 30), bool)
    gt[10, 0:20] = True
    pred = np.zeros((30, 30), bool)
    pred[8:13, 0:5] = True
    assert coverage_ratio(gt, pred) == pytest.approx(5 / 20)


def test_perfect_and_lost_frames():
    mask = np.zeros((64, 64), bool)
    mask[30:35, 5:60] = True
    s = score_frame(mask, mask, pixel_spacing_mm=0.5)
    assert s.r == 1.0 and s.md == 0.0 and s.unit == "mm"
    lost = score_frame(mask, np.zeros_like(mask), pixel_spacing_mm=None, frame=3)
    assert lost.r == 0.0 and np.isnan(lost.md) and lost.unit == "px"
    summ = summarize([s, lost])
    assert summ.n_lost == 1 and summ.md_mean == 0.0 and summ.r_mean == 0.5
    assert "1 without roadmap" in summ.line()


def test_centerline_is_thin():
    mask = np.zeros((40, 40), bool)
    mask[15:22, 3:37] = True
    cl = centerline(mask)
    assert cl.sum() < 40 and (cl & mask).sum() == cl.sum()


def test_shape_mismatch():
    with pytest.raises(InputError, match=r"predicted_mask: expected shape \(4, 4\) \(the true"):
        score_frame(np.zeros((4, 4), bool), np.zeros((5, 4), bool), pixel_spacing_mm=1)
    with pytest.raises(InputError, match=r"true_mask: expected shape \(H, W\)"):
        score_frame(np.zeros((2, 4, 4), bool), np.zeros((4, 4), bool), pixel_spacing_mm=1)
    with pytest.raises(InputError, match=r"mask: expected shape \(H, W\), got shape \(4,\)"):
        centerline(np.zeros(4, bool))
