import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from mrc.engine.outliers import gaussian_outlier_filter, grouped_mean_std


def test_removes_injected_outlier_per_axis():
    rng = np.random.default_rng(0)
    p = np.column_stack([rng.normal(2.0, 0.1, 40), rng.normal(-1.0, 0.1, 40)])
    p[7, 1] = 10.0  # outlier on y only: pins that both axes are tested
    p[21, 0] = -8.0  # outlier on x only
    inl = gaussian_outlier_filter(p, np.zeros(40, int), 1)
    assert not inl[7] and not inl[21]
    assert inl.sum() == 38


def test_groups_are_independent_and_inactive_rows_ignored():
    p = np.array([[0.0, 0], [0.1, 0], [-0.1, 0], [100.0, 0], [5.0, 5], [5.1, 5]])
    groups = np.array([0, 0, 0, 0, 1, 1])
    active = np.array([True, True, True, False, True, True])
    inl = gaussian_outlier_filter(p, groups, 2, active=active)
    assert inl.tolist() == [True, True, True, False, True, True]
    mean, _, count = grouped_mean_std(p, groups, 2, active)
    np.testing.assert_allclose(mean[0], [0.0, 0.0], atol=1e-12)
    assert count.tolist() == [3, 2]


def test_zero_spread_keeps_everything():
    p = np.ones((5, 2))
    assert gaussian_outlier_filter(p, np.zeros(5, int), 1).all()


@settings(max_examples=200, deadline=None)
@given(
    arrays(np.float64, st.tuples(st.integers(1, 60), st.just(2)), elements=st.floats(-1e3, 1e3)),
    st.floats(1.415, 4.0),
)
def test_never_removes_all_pairs_of_a_group(p, n_sigma):
    inl = gaussian_outlier_filter(p, np.zeros(len(p), int), 1, n_sigma=n_sigma)
    assert inl.mean() > 1 - 2 / n_sigma**2 or inl.all()
    assert inl.any()
