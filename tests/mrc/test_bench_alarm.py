"""The alarm benchmark's offline scoring (benchmarks/bench_alarm.py) judges each row as the
run loop judges its frame: a gated frame that its MRC drew with MRC's calibration."""

import sys

import numpy as np
import pytest

from mrc.alarm import LEVELS, ConformalScale
from mrc.confidence import SIGNALS, load_calibration
from tests._benchmarks import load_benchmark


@pytest.fixture(scope="module")
def ba():
    return load_benchmark("bench_alarm")


def _row(method="gated", **values):
    row = {
        "method": method,
        "family": "f",
        "case": "f-0",
        "frame": 0,
        "md_px": 1.0,
        "spacing_mm": 0.5,
        "fallback_tier": "",
        **dict.fromkeys(SIGNALS, np.nan),
    }
    row.update(
        spread_px=0.8,
        tissue_gap_px=1.5,
        field_residual_px=0.4,
        outlier_track_share=0.1,
        untracked_share=0.2,
    )
    row.update(values)
    return row


def test_a_gated_row_drawn_by_mrc_is_told_by_its_library_frame_or_correction(ba):
    assert ba.GATED_MRC_KEY == "mrc/robust"  # the gated method's MRC runs the default preset
    assert ba.drawn_by_mrc(_row(library_frame=-1))
    assert not ba.drawn_by_mrc(_row(library_frame=3, library_correction_px=np.nan))
    # Rows written without library_frame: the library correction is undefined exactly there.
    assert ba.drawn_by_mrc(_row())
    assert not ba.drawn_by_mrc(_row(library_correction_px=0.7))
    assert not ba.drawn_by_mrc(_row(fallback_tier="image"))  # a tier: the library's
    assert not ba.drawn_by_mrc(_row("mrc/robust", library_frame=-1))


def test_raw_error_and_range_of_a_row_mrc_drew_are_mrcs(ba):
    cals = load_calibration()
    rows = [
        _row(library_frame=-1),
        _row(library_frame=2, library_correction_px=0.5),
        _row("mrc/robust", library_frame=-1),
    ]
    raw = ba.raw_error(rows, cals)

    def fitted(cal, row):
        x = np.nan_to_num([row[s] for s in SIGNALS], nan=0.0)
        return cal.intercept_px + cal.vector() @ x

    assert raw[0] == pytest.approx(fitted(cals["mrc/robust"], rows[0]))
    assert raw[0] == pytest.approx(raw[2])  # the same signals, the same calibration
    assert raw[1] == pytest.approx(fitted(cals["gated"], rows[1]))
    # The rule before (--gated-as-library): the gated calibration for both.
    before = ba.raw_error(rows, cals, mrc_key=None)
    assert before[0] == pytest.approx(fitted(cals["gated"], rows[0]))
    assert before[0] != pytest.approx(raw[0])
    assert [ba.scale_key(r, cals) for r in rows] == ["mrc/robust", "gated", "mrc/robust"]
    # Beyond the range: MRC's signal_max for the row MRC drew.
    top = cals["mrc/robust"].signal_max["tissue_gap_px"]
    far = _row(library_frame=-1, tissue_gap_px=top + 1.0)
    assert ba.beyond_range([far], cals)[0]
    assert top + 1.0 < cals["gated"].signal_max["tissue_gap_px"]
    assert not ba.beyond_range([far], cals, mrc_key=None)[0]


def test_evaluate_gives_the_rows_mrc_drew_mrcs_scale(ba):
    rows = [dict(_row(library_frame=-1), frame=0), dict(_row(library_frame=1), frame=1)]
    raw = np.array([1.0, 1.0])
    one = ConformalScale((1.0,) * len(LEVELS), 10)
    three = ConformalScale((3.0,) * len(LEVELS), 10)
    by_mrc = np.array([True, False])
    res = ba.evaluate(rows, raw, one, 1.0, 0.2, 0, 0.5, mrc_scale=three, by_mrc=by_mrc)
    # md 0.5 mm on both; expected 1.5 mm (MRC's scale) and 0.5 mm (the method's own).
    assert res["mrc_frames"] == 1
    assert res["p90_ratio"] == pytest.approx(np.percentile([0.5 / 1.5, 0.5 / 0.5], 90))


def test_the_fallback_frames_share_one_scale_and_leave_the_scored_family_out(ba):
    def rows_of(method, family, ratio, n):
        return [
            dict(_row(method, fallback_tier="image"), family=family, md_px=ratio) for _ in range(n)
        ]

    rows = (
        rows_of("mrc/robust", "a", 1.0, 30)
        + rows_of("gated", "b", 3.0, 20)
        + rows_of("gated", "a", 2.0, 10)
        + rows_of("gated", "c", 9.0, 10)
    )
    raw = np.ones(len(rows))
    pool = np.array([r["family"] != "c" for r in rows])  # "c": not a judged fallback row
    # Each method's family weighs the same: 1, 2 and 3 a third each.
    both = ba.pooled_fallback_scale(rows, raw, pool)
    assert both.quantile(0.5) == pytest.approx(2.0)
    assert both.quantile(1.0) == pytest.approx(3.0)
    # Scoring family "a", neither method's rows of it are seen.
    assert ba.pooled_fallback_scale(rows, raw, pool, "a").quantile(0.0) == pytest.approx(3.0)
    assert ba.pooled_fallback_scale(rows, raw, pool & (raw > 2), None) is None  # too few


def test_the_shipped_fallback_scale_is_shared_by_the_methods_that_judge_their_tiers():
    cals = load_calibration()
    robust, gated = cals["mrc/robust"].conformal_fallback, cals["gated"].conformal_fallback
    assert robust is not None and robust == gated
    assert "gated, mrc/robust" in robust.source
    assert cals["mrc/paper"].conformal_fallback is None  # flagged by its tier, as before


def test_recollected_methods_replace_their_rows_and_keep_the_others(ba):
    kept = [_row("gated", md_px=9.0), _row("mrc/robust", md_px=1.0), _row("gated", md_px=8.0)]
    fresh = [_row("gated", md_px=0.5)]
    merged = ba.merge_rows(kept, fresh, {"gated"})
    assert [(r["method"], r["md_px"]) for r in merged] == [("mrc/robust", 1.0), ("gated", 0.5)]


def test_recollect_needs_the_rows_it_keeps(ba):
    with pytest.raises(SystemExit, match="--recollect: needs --from-csv"):
        ba.main(["--recollect", "gated"])


def test_the_families_are_run_with_the_library_flow_given(ba, monkeypatch, tmp_path):
    from mrc.engine import gated

    seen = []

    def fake_collect(family, seed, n_frames, data, methods):
        seen.append((methods, gated.GatingConfig().library_flow))
        raise KeyboardInterrupt  # stop after the first case

    monkeypatch.setattr(ba, "collect", fake_collect)
    with pytest.raises(KeyboardInterrupt):
        ba.main(["--methods", "gated", "--library-flow", "vessel-dis"])
    assert seen == [(("gated",), "vessel-dis")]
    default = sys.modules["calibrate_confidence"].DEFAULT_LIBRARY_FLOW  # bench_alarm's import
    assert gated.GatingConfig().library_flow == default
    with pytest.raises(SystemExit):
        ba.main(["--library-flow", "lk"])
