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
    assert diff == {"fb_max_error", "locality_sigma_px", "lk_warm_start"}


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
    ],
)
def test_bad_values_are_rejected(changes, match):
    with pytest.raises(InputError, match=match):
        MRCConfig.paper().replace(**changes)


def test_unknown_preset():
    with pytest.raises(InputError, match="unknown preset"):
        MRCConfig.preset("fast")
