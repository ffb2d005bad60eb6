"""The gated method's roadmap library (mrc.engine.library) and its live-frame reads.

The live frame's match and dense correction are computed for speed (all candidates in one
sort, the flow's read positions kept per library frame); these tests pin them to the plain
per-candidate ``np.median`` and per-frame computations they replace, value for value.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from mrc.config import MRCConfig
from mrc.engine.gated import GatedCompensator
from mrc.engine.library import RoadmapLibrary, _medians
from mrc.phantom import make_phantom


def _library(nflows: np.ndarray) -> RoadmapLibrary:
    k = nflows.shape[0]
    return RoadmapLibrary(
        tree=np.zeros((4, 4), bool), reference=0,
        vascular_flows=np.zeros((k, 1, 2)), nonvascular_flows=nflows,
        mrc_flows=np.zeros((k, 1, 2)), phase=np.full(k, np.nan), quality=np.ones(k),
        thumbnails=np.zeros((k, 2, 2), np.float32), keep=np.ones((2, 2), bool),
    )


def _match_per_candidate(lib, flow, tracked, candidates, min_tracked):
    """match_tracks as one np.median per candidate over its shared corners."""
    live = np.where(tracked[:, None], flow, np.nan)
    resid = live[None] - lib.nonvascular_flows[candidates]
    ok = np.isfinite(resid).all(axis=2)
    n = ok.sum(axis=1)
    rows = np.flatnonzero(n >= min_tracked)
    if not rows.size:
        return None
    shift = np.array([np.median(resid[c][ok[c]], axis=0) for c in rows])
    cost = np.array([np.median(np.linalg.norm(resid[c][ok[c]] - s, axis=1))
                     for c, s in zip(rows, shift, strict=True)])
    best = 0 if rows.size == 1 else int(np.argmin(cost))
    return int(candidates[rows[best]]), shift[best].astype(np.float64), int(n[rows[best]])


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("shape", [(5, 41), (5, 40, 2), (1, 7, 2)])
def test_medians_are_numpys_over_each_rows_finite_values(dtype, shape):
    rng = np.random.default_rng(len(shape))
    values = rng.normal(size=shape).astype(dtype)
    values[..., :3] = np.round(values[..., :3])  # ties
    counts = rng.integers(1, shape[1] + 1, size=shape[0])
    padded = values.copy()
    for i, c in enumerate(counts):
        padded[i, c:] = np.nan
    got = _medians(padded, counts)
    want = np.array([np.median(values[i, :c], axis=0) for i, c in enumerate(counts)])
    assert got.dtype == want.dtype
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_match_tracks_is_the_per_candidate_median_match(seed, dtype):
    rng = np.random.default_rng(seed)
    k, nn = 6, 60
    nflows = rng.normal(size=(k, nn, 2)).astype(dtype)
    nflows[rng.random((k, nn)) < 0.3 * (seed % 3)] = np.nan  # none, some, many lost
    nflows[2, :5, 1] = np.nan  # one coordinate only: not shared
    flow = (nflows[seed % k] + rng.normal(scale=0.05, size=(nn, 2))).astype(np.float32)
    flow[:10] = np.round(flow[:10])
    tracked = rng.random(nn) < 0.85
    lib = _library(nflows)
    for cand in (np.arange(k), np.array([seed % k]), np.array([3, 1]), np.array([5, 0, 2])):
        for min_tracked in (1, 8, 45):
            got = lib.match_tracks(flow, tracked, cand, min_tracked)
            want = _match_per_candidate(lib, flow, tracked, cand, min_tracked)
            if want is None:
                assert got is None
                continue
            assert got[0] == want[0] and got[2] == want[2]
            assert got[1].dtype == np.float64
            np.testing.assert_array_equal(got[1], want[1])


def test_the_dense_correction_reads_the_flow_where_each_corner_lies_in_the_library():
    ph = make_phantom(seed=0, heart_rate_bpm=72.0, n_frames=24, n_contrast=10)
    cf = list(ph.contrast_frames)
    gated = GatedCompensator.fit(ph.frames[cf], cf.index(ph.reference), ph.reference_mask,
                                 MRCConfig.robust(), fov_mask=ph.fov_mask,
                                 frame_phase=ph.cardiac_phase[cf])
    frame8 = np.ascontiguousarray(gated.window.apply(ph.frames[18]))
    scale = gated.gating.flow_scale
    x0, y0, x1, y1 = gated.library.flow_box
    for j in (0, 3, 3):
        got = gated._dense_motion(j, frame8)
        flow = gated._box_flow
        at = gated.vascular_corners + np.nan_to_num(gated.library.vascular_flows[j])
        off = (scale - 1) / 2.0
        x = ((np.clip(at[:, 0] - x0, 0, x1 - x0 - 1) - off) / scale).astype(np.float32)[None]
        y = ((np.clip(at[:, 1] - y0, 0, y1 - y0 - 1) - off) / scale).astype(np.float32)[None]
        want = np.stack([cv2.remap(flow[..., c], x, y, cv2.INTER_LINEAR,
                                   borderMode=cv2.BORDER_REPLICATE)[0] for c in (0, 1)],
                        axis=1).astype(np.float64)
        assert got.dtype == np.float64
        np.testing.assert_array_equal(got, want)
    assert len(gated._samples) == 2  # one set of read positions per library frame used
