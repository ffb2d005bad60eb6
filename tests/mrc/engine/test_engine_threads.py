"""The learning's threads (docs/ENGINE.md, "Session 11").

The local-contrast copies of the contrasted frames are made on several threads, bit for bit
what one thread makes; and every method learns with BLAS on one thread, so that an idle
OpenBLAS worker does not spin into the next fit or the live frames.
"""

from __future__ import annotations

import numpy as np
import pytest
from threadpoolctl import threadpool_info

import mrc.engine.compensator as compensator
from mrc.baselines.static import StaticRoadmap
from mrc.config import MRCConfig
from mrc.engine._blas import single_threaded_blas
from mrc.engine.window import local_contrast, local_contrast_frames
from mrc.phantom import make_phantom
from mrc.run import fit_method


def _blas_threads() -> list[int]:
    return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]


@pytest.mark.parametrize("workers", [None, 1, 2, 7])
def test_local_contrast_frames_is_local_contrast_of_each_frame_bit_for_bit(workers) -> None:
    rng = np.random.default_rng(4)
    frames = rng.integers(0, 256, (5, 37, 53), dtype=np.uint8)
    frames[2] = 90  # a flat frame: only the floor under the local deviation
    got = local_contrast_frames(frames, 3.0, workers=workers)
    want = np.stack([local_contrast(f, 3.0) for f in frames])
    assert got.dtype == np.uint8 and got.shape == frames.shape
    np.testing.assert_array_equal(got, want)
    assert (got[2] == 128).all()


def test_local_contrast_frames_of_an_empty_stack() -> None:
    got = local_contrast_frames(np.zeros((0, 8, 8), np.uint8), 2.0)
    assert got.shape == (0, 8, 8) and got.dtype == np.uint8


def test_single_threaded_blas_limits_and_then_restores() -> None:
    before = _blas_threads()
    if not before:
        pytest.skip("threadpoolctl finds no BLAS library in this process")
    with single_threaded_blas():
        assert set(_blas_threads()) == {1}
    assert _blas_threads() == before


def test_every_method_learns_with_blas_on_one_thread(monkeypatch) -> None:
    if not _blas_threads():
        pytest.skip("threadpoolctl finds no BLAS library in this process")
    seen: dict[str, list[list[int]]] = {"model": [], "static": []}
    fit_model = compensator.fit_motion_model

    def spy_model(*args, **kwargs):
        seen["model"].append(_blas_threads())
        return fit_model(*args, **kwargs)

    fit_static = StaticRoadmap.fit.__func__

    def spy_static(cls, *args, **kwargs):
        seen["static"].append(_blas_threads())
        return fit_static(cls, *args, **kwargs)

    monkeypatch.setattr(compensator, "fit_motion_model", spy_model)
    monkeypatch.setattr(StaticRoadmap, "fit", classmethod(spy_static))
    ph = make_phantom(seed=1, n_frames=14, n_contrast=8)
    cf = list(ph.contrast_frames)
    before = _blas_threads()
    compensator.Compensator.fit(ph.frames[cf], cf.index(ph.reference), ph.reference_mask)
    for method in ("mrc", "static"):
        fit_method(
            method,
            ph.frames,
            reference=ph.reference,
            contrast_frames=cf,
            mask=ph.reference_mask,
            config=MRCConfig.robust(),
        )
    assert len(seen["model"]) == 2 and len(seen["static"]) == 1
    assert all(set(threads) == {1} for threads in seen["model"] + seen["static"])
    assert _blas_threads() == before
