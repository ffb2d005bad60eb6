"""The calibration script's training severities (benchmarks/calibrate_confidence.py)."""

import argparse
from types import SimpleNamespace

import numpy as np
import pytest

from mrc.confidence import SIGNALS
from tests._benchmarks import load_benchmark


@pytest.fixture(scope="module")
def cc():
    return load_benchmark("calibrate_confidence")


def test_training_severities_default_to_one_more_than_held_out(cc) -> None:
    assert cc.TRAIN_SEVERITIES == (1.0, 2.0, 3.0)
    assert cc.SEVERITIES == (1.0, 2.0)
    assert cc._severities("1, 2,3") == (1.0, 2.0, 3.0)


@pytest.mark.parametrize("text", ["", "1,x", "0,1", "-2"])
def test_bad_training_severities_are_refused_by_name(cc, text) -> None:
    with pytest.raises(argparse.ArgumentTypeError, match="--train-severities"):
        cc._severities(text)


def _args(**changes) -> SimpleNamespace:
    """The command-line arguments calibrate() reads, with ``changes``."""
    args = {"quantile": 0.9, "threshold_mm": 1.0, "train_seeds": "0-5", "heldout_seeds": "6-9",
            "train_realistic": "0-2", "heldout_realistic": "3-4", "frames": 60, "contrast": 14}
    return SimpleNamespace(**{**args, **changes})


def _rows(rng, n, severities, split):
    rows = []
    for j in range(n):
        sig = {s: 0.0 for s in SIGNALS}
        sig["spread_px"] = float(rng.uniform(0, 4))
        sig["tissue_gap_px"] = float(rng.uniform(0, 4))
        kind = "clean" if j % 4 == 0 else "shift"
        md = 0.2 + 0.5 * sig["tissue_gap_px"] + float(rng.uniform(0, 0.2))
        rows.append(
            {
                **sig,
                "kind": kind,
                "severity": 0.0 if kind == "clean" else severities[j % len(severities)],
                "md_px": md,
                "spacing_mm": 0.5,
                "confidence_ms": 0.5,
                "predict_ms": 8.0,
                "frame_step": 1,
                "split": split,
            }
        )
    return rows


def test_the_fit_records_both_splits_severities_and_weighs_the_tissue_gap(cc) -> None:
    rng = np.random.default_rng(0)
    train = _rows(rng, 200, (1.0, 2.0, 3.0), "train")
    held = _rows(rng, 120, (1.0, 2.0), "heldout")
    args = _args()
    cal = cc.calibrate("mrc/robust", train, held, args, cc.FIT_SIGNALS["mrc/robust"])
    assert "severities 1, 2, 3 (training), 1, 2 (held out)" in cal.source
    assert "tissue_gap_px" in cc.FIT_SIGNALS["mrc/robust"]
    assert cal.coefficients["tissue_gap_px"] == pytest.approx(0.5, abs=0.05)
    assert cal.heldout["spearman"] > 0.9


def test_the_fallback_fit_weighs_only_what_a_tier_could_not_see(cc) -> None:
    rng = np.random.default_rng(1)
    rows = []
    for j in range(240):
        sig = {s: float("nan") for s in SIGNALS}
        sig["untracked_share"], sig["fallback"] = 1.0, 1.0
        sig["spread_px"] = float(rng.uniform(0, 4))  # no pair on such a frame: ignored
        sig["fallback_residual_px"] = float(rng.uniform(0, 6))
        sig["fallback_state_gap_px"] = float(rng.uniform(0, 2))
        md = 0.1 + 0.6 * sig["fallback_residual_px"] + float(rng.uniform(0, 0.1))
        rows.append(
            {
                **sig,
                "kind": "tracks_lost",
                "severity": 1.0,
                "md_px": md,
                "spacing_mm": 0.3,
                "confidence_ms": 0.5,
                "predict_ms": 5.0,
                "frame_step": 1,
                "split": "train" if j < 160 else "heldout",
                "case": f"syn-{j % 6 if j < 160 else 6 + j % 4}",
            }
        )
    args = _args()
    cal = cc.calibrate_fallback("mrc/robust", rows[:160], rows[160:], args)
    assert cal.method == "mrc/robust/fallback"
    weighed = {s for s, c in cal.coefficients.items() if c > 0}
    assert weighed <= set(cc.FALLBACK_FIT_SIGNALS)
    assert cal.coefficients["fallback_residual_px"] == pytest.approx(0.6, abs=0.05)
    assert "--tracks-lost" in cal.source and "held out syn-6" in cal.source
    assert set(cal.signal_max) <= weighed


def test_the_gated_fit_leaves_out_the_frames_its_mrc_drew(cc) -> None:
    base = {
        "method": "gated",
        "lost": 0,
        "md_px": 1.0,
        "fallback_tier": "",
        "fallback": 0.0,
        "library_correction_px": 0.4,
    }
    library = dict(base, library_frame=3)
    mrc = dict(base, library_frame=-1, library_correction_px=float("nan"))
    old_mrc = dict(base, library_correction_px=float("nan"))  # written without the column
    tier = dict(base, fallback_tier="image", fallback=1.0, library_frame=2)
    robust = dict(base, method="mrc/robust", library_frame=-1)
    lost = dict(library, lost=1)
    assert [cc.drawn_by_mrc(r) for r in (library, mrc, old_mrc, tier, robust)] == [
        False,
        True,
        True,
        False,
        False,
    ]
    kept = cc.fit_rows([library, mrc, old_mrc, tier, robust, lost])
    assert kept == [library, tier, robust]


def test_library_flow_sets_the_gated_default_inside_the_block_only(cc) -> None:
    from mrc.engine import gated
    from mrc.engine.gating import GatingConfig

    assert cc.DEFAULT_LIBRARY_FLOW == GatingConfig().library_flow
    with cc.library_flow("vessel-dis"):
        inside = gated.GatingConfig()
        assert inside.library_flow == "vessel-dis"
        assert inside.mrc_share == GatingConfig().mrc_share  # the other fields as they are
    assert gated.GatingConfig is GatingConfig
    with cc.library_flow(None):
        assert gated.GatingConfig is GatingConfig
    with pytest.raises(ValueError, match="--library-flow: expected one of"), cc.library_flow("lk"):
        pass


def test_the_gated_fit_is_fitted_with_the_flow_given(cc) -> None:
    from mrc.phantom import make_phantom
    from mrc.run import fit_method

    ph = make_phantom(seed=0, n_frames=12, n_contrast=8, heart_rate_bpm=70.0)
    kw = dict(
        reference=ph.reference,
        contrast_frames=ph.contrast_frames,
        mask=ph.reference_mask,
        fov_mask=ph.fov_mask,
        cardiac_phase=ph.cardiac_phase,
    )
    with cc.library_flow("vessel-dis"):
        comp = fit_method("gated", ph.frames, **kw)
    assert comp.gating.library_flow == "vessel-dis"


def test_the_calibration_source_names_a_library_flow_other_than_the_default(cc) -> None:
    rng = np.random.default_rng(1)
    rows = _rows(rng, 80, (1.0, 2.0), "train")
    args = _args(train_seeds="0-3", heldout_seeds="6-7", train_realistic="0-1",
                 heldout_realistic="3", heart_rate_bpm=70.0, library_flow="vessel-dis")
    assert "--library-flow vessel-dis" in cc.calibrate("gated", rows, rows, args).source
    assert "--library-flow" not in cc.calibrate("mrc/robust", rows, rows, args).source
    args.library_flow = cc.DEFAULT_LIBRARY_FLOW
    assert "--library-flow" not in cc.calibrate("gated", rows, rows, args).source
