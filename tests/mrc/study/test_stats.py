"""mrc.study.stats against hand-computed examples and reference implementations."""

from __future__ import annotations

import math

import numpy as np
import pytest
from sklearn.metrics import cohen_kappa_score

from mrc.study import stats


def _rows(table, *, method="m", showing="first", imported=False, fit=None):
    """Rows from {reader: [grade per case]}."""
    return [{"reader": r, "case": f"c{i}", "method": method, "showing": showing,
             "imported": imported, "grade": float(g),
             "fit_for_use": None if fit is None else fit[r][i]}
            for r, grades in table.items() for i, g in enumerate(grades)]


def test_weighted_kappa_matches_a_hand_computed_table():
    # Two readers, six items, grades 0, 0.5 and 1 (categories 0, 1, 2 of the scale):
    # contingency [[2,1,0],[0,1,1],[0,0,1]]. On the 11-step scale the quadratic
    # disagreement weight of a one-step miss is (1/10)^2, of two steps (2/10)^2:
    #   observed = (1 + 1) * 0.01 / 6                       = 0.0033333
    #   expected = (3*2*(0+.01+.04) + 2*2*(.01+0+.01)
    #               + 1*2*(.04+.01+0)) / 36 = 0.48 / 36    = 0.0133333
    #   kappa    = 1 - 0.0033333 / 0.0133333               = 0.75
    a = [0, 0, 0, 0.5, 0.5, 1]
    b = [0, 0, 0.5, 0.5, 1, 1]
    assert stats.weighted_kappa(a, b)["kappa"] == pytest.approx(0.75)
    # linear: observed 2*0.1/6 = 0.033333; expected (3*2*(.1+.2) + 2*2*(.1+.1)
    # + 1*2*(.2+.1))/36 = 3.2/36 = 0.088889; kappa = 1 - 0.375 = 0.625
    assert stats.weighted_kappa(a, b, weights="linear")["kappa"] == pytest.approx(0.625)
    # unweighted: observed agreement 4/6, chance (3*2 + 2*2 + 1*2)/36 = 1/3 -> 0.5
    assert stats.weighted_kappa(a, b, weights="none")["kappa"] == pytest.approx(0.5)


@pytest.mark.parametrize("weights", ["quadratic", "linear"])
def test_weighted_kappa_matches_scikit_learn(weights):
    rng = np.random.default_rng(3)
    a = rng.integers(0, 11, 60) / 2
    b = np.clip(a + rng.integers(-2, 3, 60) / 2, 0, 5)
    levels = [str(x) for x in stats.GRADE_LEVELS]
    ref = cohen_kappa_score([str(x) for x in a], [str(x) for x in b], labels=levels,
                            weights=weights)
    assert stats.weighted_kappa(a, b, weights=weights)["kappa"] == pytest.approx(ref)


def test_icc_matches_shrout_and_fleiss():
    # Shrout & Fleiss (1979), Table 2: 6 targets, 4 judges; ICC(2,1) = 0.29, ICC(2,4) = 0.62
    data = [[9, 2, 5, 8], [6, 1, 3, 2], [8, 4, 6, 8], [7, 1, 2, 6], [10, 5, 6, 9],
            [6, 2, 4, 7]]
    import pandas as pd

    long = pd.DataFrame([(t, j, v) for t, row in enumerate(data) for j, v in enumerate(row)],
                        columns=["t", "j", "v"])
    out = stats.icc(long, targets="t", raters="j", ratings="v")
    assert out["icc"] == pytest.approx(0.290, abs=0.001)
    assert out["icc_k"] == pytest.approx(0.620, abs=0.001)
    assert out["n"] == 6 and out["raters"] == 4
    # and by hand from the two-way ANOVA mean squares (BMS, JMS, EMS):
    x = np.array(data, float)
    n, k = x.shape
    grand = x.mean()
    bms = k * ((x.mean(1) - grand) ** 2).sum() / (n - 1)
    jms = n * ((x.mean(0) - grand) ** 2).sum() / (k - 1)
    ems = (((x - grand) ** 2).sum() - (n - 1) * bms - (k - 1) * jms) / ((n - 1) * (k - 1))
    by_hand = (bms - ems) / (bms + (k - 1) * ems + k * (jms - ems) / n)
    assert out["icc"] == pytest.approx(by_hand)


def test_the_mean_grade_and_its_interval_by_hand():
    # one method, three cases; case means over two readers: 3, 4, 5 -> mean 4, sd 1,
    # t(0.975, 2) = 4.302653 -> 4 +- 4.302653 / sqrt(3) = 4 +- 2.484138
    df = stats.grades_frame(_rows({"a": [3, 4, 5.5], "b": [3, 4, 4.5]},
                                  fit={"a": [True, True, False], "b": [True, False, True]}))
    (row,) = stats.method_summary(df).to_dict("records")
    assert row["mean_grade"] == pytest.approx(4.0)
    assert row["ci_low"] == pytest.approx(4 - 2.484138, abs=1e-6)
    assert row["ci_high"] == pytest.approx(4 + 2.484138, abs=1e-6)
    # fit for use 4 of 6; Wilson 95 %: (p + z²/2n ± z sqrt(p(1-p)/n + z²/4n²)) / (1 + z²/n)
    assert (row["fit_for_use"], row["answered"]) == (4, 6)
    z, p, n = 1.959964, 4 / 6, 6
    centre, half = p + z * z / (2 * n), z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    assert row["fit_ci_low"] == pytest.approx((centre - half) / (1 + z * z / n), abs=1e-5)
    assert row["fit_ci_high"] == pytest.approx((centre + half) / (1 + z * z / n), abs=1e-5)


def test_repeats_and_imported_grades_stay_out_of_the_summary():
    rows = (_rows({"a": [2, 2, 2]}) + _rows({"a": [5, 5, 5]}, showing="repeat")
            + _rows({"z": [0, 0, 0]}, imported=True))
    (row,) = stats.method_summary(stats.grades_frame(rows)).to_dict("records")
    assert row["mean_grade"] == 2.0 and row["grades"] == 3


def test_the_paired_comparison_is_scipys_wilcoxon_with_holm():
    from scipy.stats import wilcoxon

    a = [4, 4.5, 3, 5, 4, 3.5, 4, 5]
    b = [2, 3, 3.5, 2, 1, 2.5, 3, 2]
    c = [4, 4, 3, 4.5, 4.5, 3.5, 4, 4.5]
    rows = (_rows({"r": a}, method="A") + _rows({"r": b}, method="B")
            + _rows({"r": c}, method="C"))
    table = stats.pairwise_tests(stats.grades_frame(rows)).set_index(["method_a", "method_b"])
    p_ab = wilcoxon(a, b).pvalue
    assert table.loc[("A", "B"), "p"] == pytest.approx(p_ab)
    assert table.loc[("A", "B"), "mean_difference"] == pytest.approx(np.mean(a) - np.mean(b))
    ps = sorted(table["p"])
    # Holm: the smallest p times 3, the next times 2 (monotone), capped at 1
    assert min(table["p_holm"]) == pytest.approx(min(1, 3 * ps[0]))
    assert table.loc[("A", "B"), "cases"] == 8


def test_two_readers_get_kappa_and_several_get_the_icc():
    rng = np.random.default_rng(0)
    truth = rng.integers(0, 11, 12) / 2
    table = {r: list(np.clip(truth + rng.integers(-1, 2, 12) / 2, 0, 5)) for r in "ab"}
    two = stats.inter_reader(stats.grades_frame(_rows(table)))
    ref = cohen_kappa_score([str(x) for x in table["a"]], [str(x) for x in table["b"]],
                            labels=[str(x) for x in stats.GRADE_LEVELS], weights="quadratic")
    assert two["kappa"]["quadratic"]["kappa"] == pytest.approx(ref)
    assert two["icc"]["n"] == 12
    table["c"] = list(truth)
    three = stats.inter_reader(stats.grades_frame(_rows(table)))
    assert three["kappa"] is None and three["icc"]["raters"] == 3
    assert stats.inter_reader(stats.grades_frame(_rows({"a": [1, 2]})))["icc"] is None


def test_intra_reader_agreement_pairs_each_first_grading_with_its_repeat():
    first = _rows({"a": [1, 2, 3, 4, 5, 0]})
    again = _rows({"a": [1, 2, 3, 4, 4.5, 0.5]}, showing="repeat")
    out = stats.intra_reader(stats.grades_frame(first + again))
    (reader,) = out["per_reader"]
    assert reader["pairs"] == 6
    assert reader["mean_abs_difference"] == pytest.approx(1 / 6)
    assert reader["kappa"] == pytest.approx(stats.weighted_kappa(
        [1, 2, 3, 4, 5, 0], [1, 2, 3, 4, 4.5, 0.5])["kappa"])
    assert out["icc"]["n"] == 6 and out["icc"]["icc"] > 0.9
    assert stats.intra_reader(stats.grades_frame(first))["per_reader"] == []
