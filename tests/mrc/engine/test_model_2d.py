"""The 2-D pair model (``fit_motion_model(pair_model_2d=True)``, ``MRCConfig.pair_model_2d``).

Not in the paper, off in both presets: each selected pair maps the non-vascular corner's
whole 2-D flow to the vascular one, ``d_v = A d_n + b``, with a ridge prior towards the
paper's per-axis lines.
"""

from __future__ import annotations

import numpy as np
import pytest

from mrc.config import MRCConfig
from mrc.engine.model import fit_motion_model
from mrc.engine.predict import predict_vascular_flow
from mrc.errors import InputError


def _two_modes(k: int = 14, nv: int = 6, nn: int = 12, seed: int = 0):
    """Corners moved by two breathing modes with different time courses.

    Returns the training flows (k, N, 2), the mode fields of each corner (N, 2, 2) (column
    m: the flow per unit of mode m) and the largest training amplitude of the modes.
    """
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, k)
    modes = np.stack([t, 0.6 * np.sin(np.pi * t) ** 2], axis=1)  # (k, 2), not collinear
    field_v = rng.normal(size=(nv, 2, 2))
    field_n = rng.normal(size=(nn, 2, 2))
    d_v = np.einsum("nab,kb->kna", field_v, modes)
    d_n = np.einsum("nab,kb->kna", field_n, modes)
    return d_v, d_n, field_v, field_n, np.abs(modes).max(axis=0)


def test_two_mode_field_is_followed_three_times_beyond_the_trained_range() -> None:
    d_v, d_n, field_v, field_n, top = _two_modes()
    # Live: three times the trained range, the modes mixed unlike any contrasted frame.
    live_modes = np.array([3.0 * top[0], -1.5 * top[1]])
    live_n = field_n @ live_modes
    live_v = field_v @ live_modes
    lines = fit_motion_model(d_v, d_n, rho_th=-1.0)
    plane = fit_motion_model(d_v, d_n, rho_th=-1.0, pair_model_2d=True, pair_model_ridge=0.0)
    truth = live_v[plane.pair_vascular]
    err_2d = np.linalg.norm(plane.predict_pairs(live_n) - truth, axis=1)
    err_lines = np.linalg.norm(lines.predict_pairs(live_n) - truth, axis=1)
    scale = np.median(np.linalg.norm(live_v, axis=1))
    assert np.median(err_2d) < 1e-6 * scale
    assert np.median(err_lines) > 0.2 * scale
    # Same pairs and weights as the paper's selection.
    np.testing.assert_array_equal(plane.pair_vascular, lines.pair_vascular)
    np.testing.assert_array_equal(plane.pair_nonvascular, lines.pair_nonvascular)
    np.testing.assert_array_equal(plane.weight, lines.weight)


def test_axis_order_of_the_cross_terms_is_pinned() -> None:
    # v_x = 2 d_y, v_y = -3 d_x: pure cross terms, asymmetric.
    rng = np.random.default_rng(1)
    d_n = rng.normal(size=(10, 1, 2))
    d_v = np.stack([2.0 * d_n[..., 1], -3.0 * d_n[..., 0]], axis=-1)
    m = fit_motion_model(d_v, d_n, rho_th=-1.0, pair_model_2d=True, pair_model_ridge=0.0)
    np.testing.assert_allclose(m.cross, [[2.0, -3.0]], atol=1e-10)
    np.testing.assert_allclose(m.slope, [[0.0, 0.0]], atol=1e-10)
    np.testing.assert_allclose(m.predict_pairs(np.array([[1.0, 0.5]])), [[1.0, -3.0]])


def test_a_large_ridge_gives_the_paper_lines() -> None:
    d_v, d_n, *_ = _two_modes(seed=2)
    for through_origin in (False, True):
        lines = fit_motion_model(d_v, d_n, rho_th=-1.0, through_origin=through_origin)
        plane = fit_motion_model(
            d_v,
            d_n,
            rho_th=-1.0,
            through_origin=through_origin,
            pair_model_2d=True,
            pair_model_ridge=1e9,
        )
        np.testing.assert_allclose(plane.slope, lines.slope, rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(plane.cross, 0.0, atol=1e-7)
        np.testing.assert_allclose(plane.intercept, lines.intercept, atol=1e-7)


def test_a_corner_moving_along_one_line_keeps_the_paper_slope_across_it() -> None:
    # The non-vascular corner moves along one line through the origin: the direction
    # across it is never seen, and the paper's lines are kept there instead of an
    # undefined 2-D fit.
    t = np.linspace(0.0, 1.0, 8)
    d_n = np.stack([t, 0.3 * t], axis=-1)[:, None, :]
    d_v = np.stack([2.0 * t, 0.9 * t], axis=-1)[:, None, :]
    lines = fit_motion_model(d_v, d_n, rho_th=-1.0)
    plane = fit_motion_model(d_v, d_n, rho_th=-1.0, pair_model_2d=True, pair_model_ridge=0.0)
    # Singular scatter and no ridge: the paper's lines.
    np.testing.assert_allclose(plane.slope, lines.slope)
    np.testing.assert_allclose(plane.cross, 0.0)
    ridged = fit_motion_model(d_v, d_n, rho_th=-1.0, pair_model_2d=True, pair_model_ridge=0.01)
    assert np.isfinite(ridged.slope).all() and np.isfinite(ridged.cross).all()
    # Along the seen direction both predict the training relation.
    np.testing.assert_allclose(
        ridged.predict_pairs(d_n[-1]), lines.predict_pairs(d_n[-1]), atol=1e-6
    )


def test_untracked_frames_are_left_out_of_the_2d_fit() -> None:
    d_v, d_n, field_v, field_n, top = _two_modes(seed=3)
    mv = np.ones(d_v.shape[:2], bool)
    mn = np.ones(d_n.shape[:2], bool)
    d_n = d_n.copy()
    d_n[4, 0] = 50.0  # a lost track with a wild flow
    mn[4, 0] = False
    m = fit_motion_model(
        d_v,
        d_n,
        rho_th=-1.0,
        vascular_tracked=mv,
        nonvascular_tracked=mn,
        pair_model_2d=True,
        pair_model_ridge=0.0,
    )
    live_modes = np.array([2.0 * top[0], 2.0 * top[1]])
    err = m.predict_pairs(field_n @ live_modes) - (field_v @ live_modes)[m.pair_vascular]
    np.testing.assert_allclose(err, 0.0, atol=1e-8)


def test_prediction_gof_and_spread_use_the_2d_pairs() -> None:
    d_v, d_n, field_v, field_n, top = _two_modes(seed=4)
    m = fit_motion_model(d_v, d_n, rho_th=-1.0, pair_model_2d=True, pair_model_ridge=0.0)
    live = np.array([2.5 * top[0], 0.5 * top[1]])
    pred = predict_vascular_flow(m, field_n @ live)
    np.testing.assert_allclose(pred.flow, field_v @ live, atol=1e-8)
    np.testing.assert_allclose(pred.spread, 0.0, atol=1e-6)  # every pair agrees
    assert pred.pair_predictions.shape == (m.n_pairs, 2)
    assert pred.inlier.all()


def test_off_by_default_and_in_both_presets() -> None:
    for cfg in (MRCConfig(), MRCConfig.paper(), MRCConfig.robust()):
        assert cfg.pair_model_2d is False
    d_v, d_n, *_ = _two_modes(seed=5)
    m = fit_motion_model(d_v, d_n, rho_th=-1.0)
    assert m.cross is None


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"pair_model_2d": 1}, r"pair_model_2d: expected True or False"),
        ({"pair_model_ridge": -0.1}, r"pair_model_ridge: expected a finite number >= 0"),
        ({"pair_model_ridge": float("inf")}, r"pair_model_ridge"),
        ({"pair_model_ridge": float("nan")}, r"pair_model_ridge"),
        ({"pair_model_ridge": True}, r"pair_model_ridge"),
        ({"pair_model_ridge": "0.1"}, r"pair_model_ridge"),
    ],
)
def test_bad_config_values_are_refused(changes: dict, match: str) -> None:
    with pytest.raises(InputError, match=match):
        MRCConfig.robust().replace(**changes)


@pytest.mark.parametrize("ridge", [-1.0, float("nan"), float("inf"), True])
def test_bad_ridge_is_refused(ridge: float) -> None:
    d_v, d_n, *_ = _two_modes()
    with pytest.raises(InputError, match="pair_model_ridge must be a finite number >= 0"):
        fit_motion_model(d_v, d_n, pair_model_2d=True, pair_model_ridge=ridge)


def test_identity_prior_with_a_large_ridge_moves_the_vessel_with_its_partner() -> None:
    d_v, d_n, *_ = _two_modes(seed=6)
    m = fit_motion_model(
        d_v, d_n, rho_th=-1.0, pair_model_2d=True, pair_model_ridge=1e9, pair_model_prior="identity"
    )
    np.testing.assert_allclose(m.slope, 1.0, atol=1e-6)
    np.testing.assert_allclose(m.cross, 0.0, atol=1e-6)
    offset = d_v.mean(axis=0)[m.pair_vascular] - d_n.mean(axis=0)[m.pair_nonvascular]
    np.testing.assert_allclose(m.intercept, offset, atol=1e-6)


def test_identity_prior_extrapolates_a_noisy_shared_motion_better_than_lines() -> None:
    # Vessel and tissue move alike (a smooth field, near corners); the contrasted tracks
    # are noisy and cover a small range, so the lines' slopes are off and the error grows
    # with the live depth, the identity's does not.
    rng = np.random.default_rng(7)
    k, nv, nn = 14, 20, 20
    field = rng.normal(size=(nn, 2)) * 2.0
    amp = np.linspace(0.0, 1.0, k)[:, None, None]
    d_n = amp * field + rng.normal(scale=0.15, size=(k, nn, 2))
    d_v = amp * field[:nv] + rng.normal(scale=0.15, size=(k, nv, 2))
    live = 4.0 * field
    err = {}
    for prior in ("lines", "identity"):
        m = fit_motion_model(
            d_v, d_n, rho_th=-1.0, pair_model_2d=True, pair_model_ridge=3.0, pair_model_prior=prior
        )
        own = m.pair_vascular == m.pair_nonvascular
        pred = m.predict_pairs(live)[own]
        err[prior] = float(np.median(np.linalg.norm(pred - live[m.pair_vascular[own]], axis=1)))
    assert err["identity"] < 0.5 * err["lines"]


def test_bad_prior_is_refused() -> None:
    d_v, d_n, *_ = _two_modes()
    with pytest.raises(InputError, match="pair_model_prior must be 'lines' or 'identity'"):
        fit_motion_model(d_v, d_n, pair_model_2d=True, pair_model_prior="eye")
    with pytest.raises(InputError, match=r"MRCConfig\.pair_model_prior: expected 'lines' or"):
        MRCConfig.robust().replace(pair_model_prior="eye")
    assert MRCConfig().pair_model_prior == MRCConfig.robust().pair_model_prior == "lines"
