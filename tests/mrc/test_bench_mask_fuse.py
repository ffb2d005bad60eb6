"""benchmarks/bench_mask_fuse.py: its tree and stray shares and its summary table."""

from __future__ import annotations

import numpy as np
import pytest

from tests._benchmarks import load_benchmark

bench = load_benchmark("bench_mask_fuse")


def test_tree_and_stray_shares():
    truth = np.zeros((40, 60), bool)
    truth[18:23, 5:55] = True                      # one horizontal vessel
    half = np.zeros_like(truth)
    half[18:23, 5:30] = True                       # its left half
    stray = half.copy()
    stray[2:6, 40:50] = True                       # and a blob far from it
    tree, extra = bench.tree_shares(truth, truth)
    assert tree == 1.0 and extra == 0.0
    tree, extra = bench.tree_shares(half, truth)
    assert tree == pytest.approx(0.5, abs=0.1) and extra == 0.0
    tree2, extra2 = bench.tree_shares(stray, truth)
    assert tree2 == tree and extra2 == pytest.approx(40 / stray.sum())


def test_summary_averages_by_kind_filling_and_mask():
    rows = [
        {"kind": "synthetic", "filling_frames": 12.0, "mask": m, "tree_share": t,
         "stray_share": 0.1, "static_md_mm": 1.0, "md_mm": md, "mask_s": 1.0}
        for m, t, md in (("reference", 0.4, 3.0), ("reference", 0.6, 5.0),
                         ("fused-8", 0.9, 1.0), ("fused-8", 0.8, 2.0))
    ]
    lines = bench.summary(rows)
    assert lines[2] == ("| synthetic (2) | 12 | reference | 50.0% | 10.0% | 1.000 | 4.000 "
                        "| 1.0 |")
    assert lines[3].startswith("| synthetic (2) | 12 | fused-8 | 85.0% |")
