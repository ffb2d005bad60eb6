import dataclasses

import pytest

from mrc.config import MRCConfig
from mrc.errors import InputError


def test_paper_preset_is_the_default_and_frozen():
    cfg = MRCConfig.paper()
    assert cfg == MRCConfig()
    assert (cfg.rho_th, cfg.gof, cfg.gof_sigma, cfg.fb_max_error) == (0.9, True, 3.0, None)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.rho_th = 0.5  # type: ignore[misc]


def test_robust_differs_only_by_named_options():
    diff = {
        k for k, v in MRCConfig.robust().to_dict().items() if MRCConfig.paper().to_dict()[k] != v
    }
    assert diff == {
        "fb_max_error",
        "locality_sigma_px",
        "lk_warm_start",
        "lk_warm_max_level",
        "lk_warm_from_reference",
        "lk_live_warm_start",
        "vascular_prior_neighbours",
        "vascular_track_contrast_px",
        "vascular_prior_min_valid",
        "mask_mapping",
        "fb_noise_scale",
        "fallback_global",
    }
    robust = MRCConfig.robust()
    assert (robust.locality_sigma_px, robust.lk_warm_max_level, robust.lk_warm_retry) == (
        30.0,
        0,
        True,
    )
    assert (robust.mask_mapping, MRCConfig.paper().mask_mapping) == ("contour", "remap")
    assert (robust.vascular_prior_min_valid, MRCConfig.paper().vascular_prior_min_valid) == (
        3,
        None,
    )
    assert (robust.fallback_global, MRCConfig.paper().fallback_global) == (True, False)
    assert (robust.fb_noise_scale, MRCConfig.paper().fb_noise_scale) == (10.0, None)


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"rho_th": 1.5}, "rho_th"),
        ({"max_vascular_corners": 0}, "max_vascular_corners"),
        ({"gof_sigma": -1.0}, "gof_sigma"),
        ({"lk_win_size": 20}, "odd"),
        ({"fb_max_error": 0.0}, "fb_max_error"),
        ({"locality_sigma_px": -3.0}, "locality_sigma_px"),
        ({"min_valid_vascular_fraction": 2.0}, "fraction"),
        ({"no_such_field": 1}, "no parameter"),
        ({"fallback": "yes"}, "MRCConfig.fallback:"),
        ({"lk_warm_start": 1}, "MRCConfig.lk_warm_start: expected True or False"),
        ({"lk_warm_retry": 0}, "MRCConfig.lk_warm_retry: expected True or False"),
        ({"lk_warm_from_reference": "yes"}, "MRCConfig.lk_warm_from_reference: expected True"),
        ({"mask_mapping": "nearest"}, "MRCConfig.mask_mapping: expected one of 'remap', 'contour'"),
        ({"lk_live_warm_start": "on"}, "MRCConfig.lk_live_warm_start: expected True or False"),
        ({"lk_live_warm_max_level": -1}, "MRCConfig.lk_live_warm_max_level: expected an int >= 0"),
        ({"fallback_rho_floor": 1.0}, "fallback_rho_floor"),
        ({"fallback_rho_floor": float("nan")}, "fallback_rho_floor"),
        ({"fallback_max_pairs": 0}, "fallback_max_pairs"),
        ({"fallback_ransac_px": 0.0}, "fallback_ransac_px"),
        ({"vascular_prior_min_valid": 1}, "vascular_prior_min_valid: expected None or an int >= 2"),
        ({"vascular_prior_min_valid": True}, "vascular_prior_min_valid"),
        ({"vascular_prior_min_valid": 2.5}, "vascular_prior_min_valid"),
        ({"fb_noise_scale": 0.0}, "MRCConfig.fb_noise_scale: expected None or a finite"),
        ({"fb_noise_max_px": 0.0}, "MRCConfig.fb_noise_max_px: expected > 0 pixels"),
        ({"fallback_global": 1}, "MRCConfig.fallback_global: expected True or False"),
        ({"fallback_global_min_response": 0.0}, "fallback_global_min_response: expected 0 < r"),
        ({"fallback_global_min_response": 1.5}, "fallback_global_min_response"),
    ],
)
def test_bad_values_are_rejected(changes, match):
    with pytest.raises(InputError, match=match):
        MRCConfig.paper().replace(**changes)


def test_unknown_preset():
    with pytest.raises(InputError, match="unknown preset"):
        MRCConfig.preset("fast")


def test_fallback_is_on_in_both_presets_and_can_be_switched_off():
    for cfg in (MRCConfig.paper(), MRCConfig.robust()):
        assert (cfg.fallback, cfg.fallback_rho_floor, cfg.fallback_max_pairs) == (True, 0.5, 20)
    strict = MRCConfig.paper().replace(fallback=False, fallback_rho_floor=None)
    assert not strict.fallback and strict.fallback_rho_floor is None
