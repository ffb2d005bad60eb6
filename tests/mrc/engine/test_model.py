import numpy as np
import pytest

from mrc.engine.model import fit_motion_model, pearson_matrix
from mrc.errors import InputError, ModelError


def _signals(k=12, seed=0):
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 2 * np.pi, k)
    base = np.stack([np.sin(t), 1.7 * np.sin(t + 0.3)], axis=-1)  # (k, 2) x and y differ
    return rng, base


def test_recovers_known_linear_relation_exactly():
    rng, base = _signals()
    nn, nv = 6, 4
    d_n = base[:, None, :] * rng.uniform(0.5, 2.0, (1, nn, 2)) + rng.uniform(-1, 1, (1, nn, 2))
    a = rng.uniform(0.3, 3.0, (nv, 2))
    b = rng.uniform(-2, 2, (nv, 2))
    d_v = a[None] * d_n[:, :nv] + b[None]  # vascular i is linear in non-vascular i
    m = fit_motion_model(d_v, d_n, rho_th=0.9)
    # all pairs are perfectly correlated (same time course): every pair is selected
    assert m.n_pairs == nv * nn
    for i in range(nv):
        sel = (m.pair_vascular == i) & (m.pair_nonvascular == i)
        np.testing.assert_allclose(m.slope[sel][0], a[i], rtol=1e-10)
        np.testing.assert_allclose(m.intercept[sel][0], b[i], atol=1e-10)
    # weights are normalised per vascular corner
    np.testing.assert_allclose(np.bincount(m.pair_vascular, weights=m.weight), 1.0)


def test_pearson_is_product_of_axes_and_axis_order_is_pinned():
    _, base = _signals()
    d_v = base[:, None, :]
    flipped = base.copy()
    flipped[:, 1] *= -1  # y anti-correlated, x correlated
    d_n = np.stack([base, flipped], axis=1)
    rho = pearson_matrix(d_v, d_n)
    np.testing.assert_allclose(rho, [[1.0, -1.0]], atol=1e-12)
    noisy = d_n.copy()
    rng = np.random.default_rng(3)
    noisy[:, 0, 0] += rng.normal(0, 0.5, len(base))  # only x degraded
    r = pearson_matrix(d_v, noisy)[0, 0]
    rx = np.corrcoef(d_v[:, 0, 0], noisy[:, 0, 0])[0, 1]
    ry = np.corrcoef(d_v[:, 0, 1], noisy[:, 0, 1])[0, 1]
    assert r == pytest.approx(rx * ry, abs=1e-12)


def test_threshold_and_unmodelled_are_reported():
    rng, base = _signals()
    d_n = base[:, None, :] + rng.normal(0, 0.01, (len(base), 3, 2))
    d_v = np.stack([2 * base, rng.normal(0, 1, base.shape)], axis=1)  # second is noise
    m = fit_motion_model(d_v, d_n, rho_th=0.9)
    assert set(m.pair_vascular.tolist()) == {0}
    assert m.unmodelled.tolist() == [1]
    assert (m.rho > 0.9).all()
    w, la, lb = m.to_dense()
    assert w.shape == (2, 3) and la.shape == (2, 3, 2) and lb.shape == (2, 3, 2)
    assert (w[1] == 0).all() and np.allclose(w[0].sum(), 1.0)


def test_static_corner_has_no_correlation():
    _, base = _signals()
    d_n = np.stack([base, np.zeros_like(base)], axis=1)
    rho = pearson_matrix(base[:, None, :], d_n)
    assert rho[0, 1] == 0.0


def test_untracked_frames_are_left_out_pairwise():
    rng, base = _signals(k=12)
    d_n = base[:, None, :] * np.array([1.0, 2.0, 0.5])[None, :, None]
    d_v = 3 * d_n[:, :1] + 1
    tracked_n = np.ones((12, 3), bool)
    corrupt = d_n.copy()
    corrupt[4, 0] = 1e3  # a wild value in a frame where corner 0 was not tracked
    tracked_n[4, 0] = False
    tracked_n[:, 1] = False  # corner 1 never tracked
    tracked_n[:9, 1] = True  # ... except in 9 of 12 frames: enough (>= half)
    tracked_n[:, 2] = False
    tracked_n[:5, 2] = True  # 5 of 12 frames: too few
    m = fit_motion_model(d_v, corrupt, nonvascular_tracked=tracked_n)
    assert sorted(m.pair_nonvascular.tolist()) == [0, 1]
    sel = m.pair_nonvascular == 0
    np.testing.assert_allclose(m.slope[sel][0], [3.0, 3.0], rtol=1e-9)
    np.testing.assert_allclose(m.intercept[sel][0], [1.0, 1.0], atol=1e-9)
    full = pearson_matrix(d_v, d_n)
    pairwise = pearson_matrix(d_v, corrupt, None, tracked_n)
    np.testing.assert_allclose(pairwise[0, :2], full[0, :2], atol=1e-12)
    del rng


def test_errors():
    _, base = _signals()
    with pytest.raises(InputError, match="at least 3 contrasted frames"):
        fit_motion_model(base[:2, None], base[:2, None])
    with pytest.raises(InputError, match=r"\(k, Nv, 2\)"):
        fit_motion_model(base[:, None, :1], base[:, None])
    rng = np.random.default_rng(0)
    with pytest.raises(ModelError, match="rho_th"):
        fit_motion_model(rng.normal(size=(10, 2, 2)), rng.normal(size=(10, 2, 2)), rho_th=0.99)


def test_empty_model_predicts_nothing():
    from mrc.engine.model import MotionModel
    from mrc.engine.predict import predict_vascular_flow

    m = MotionModel.empty(3, 4, 0.9, note="none")
    assert (m.fallback, m.note, m.n_pairs) == ("affine", "none", 0)
    assert m.unmodelled.tolist() == [0, 1, 2]
    pred = predict_vascular_flow(m, np.zeros((4, 2)))
    assert pred.flow.shape == (3, 2) and not pred.valid.any()


def test_bad_fallback_arguments():
    _, base = _signals()
    with pytest.raises(InputError, match="fallback_rho_floor"):
        fit_motion_model(base[:, None], base[:, None], fallback_rho_floor=1.0)
    with pytest.raises(InputError, match="fallback_max_pairs"):
        fit_motion_model(base[:, None], base[:, None], fallback_rho_floor=0.5, fallback_max_pairs=0)


def test_pair_moments_match_a_direct_computation():
    """The in-place, axis-first moments (and their flat-index gather) are the textbook ones
    over the frames both corners are tracked in, pair by pair."""
    from mrc.engine.model import _gather
    from mrc.engine.pearson import pair_stats

    rng, base = _signals(k=10, seed=3)
    nv, nn = 5, 7
    v = base[:, None, :] * rng.uniform(0.5, 2.0, (1, nv, 2)) + rng.normal(0, 0.1, (10, nv, 2))
    n = base[:, None, :] * rng.uniform(0.5, 2.0, (1, nn, 2)) + rng.normal(0, 0.1, (10, nn, 2))
    mv, mn = rng.random((10, nv)) > 0.2, rng.random((10, nn)) > 0.2
    for masks in ((mv, mn), (None, None)):
        stats = pair_stats(v, n, *masks)
        iv, jn = np.nonzero(rng.random((nv, nn)) > 0.3)
        got = {f: _gather(getattr(stats, f), iv, jn) for f in ("mean_v", "mean_n", "cov", "var_v")}
        for p, (i, j) in enumerate(zip(iv, jn, strict=True)):
            both = np.ones(10, bool) if masks[0] is None else mv[:, i] & mn[:, j]
            a, b = v[both, i], n[both, j]
            np.testing.assert_allclose(got["mean_v"][p], a.mean(0), rtol=1e-12)
            np.testing.assert_allclose(got["mean_n"][p], b.mean(0), rtol=1e-12)
            cov = ((a - a.mean(0)) * (b - b.mean(0))).mean(0)
            np.testing.assert_allclose(got["cov"][p], cov, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(got["var_v"][p], a.var(0), rtol=1e-9, atol=1e-12)
