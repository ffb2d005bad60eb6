"""Tests of the phantom on a real X-ray background (``make_phantom(background=...)``).

The real-data tests use the before-contrast frames 0-12 of the shared right-coronary run
(fo-dicom HasFragmentSequence.dcm, MS-PL) and are skipped when it is absent; the rest build
their background from arrays.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from scipy import ndimage as ndi

from mrc.errors import InputError
from mrc.fov import detect_field_of_view
from mrc.phantom import (
    Phantom,
    load_truth,
    make_phantom,
    measure_realism,
    noise_std,
    unshadowed_fov,
    write_phantom,
)
from tests.conftest import lk_error_against_truth

RCA = ("xa-rca-fodicom", "HasFragmentSequence.dcm")
MARKERS = ((326, 33), (473, 181))  # radiopaque markers fixed to the tube in the RCA run

# Tolerances of the phantom's statistics against the real run's (measure_realism, same way).
NOISE_TOL = 0.15           # relative, noise standard deviation
PEAK_CONTRAST_TOL = 0.25   # relative, contrast of the largest vessels
MEAN_CONTRAST_TOL = 0.25   # relative, mean artery-to-ring contrast (hepatic tree)
RATIO_TOL = 0.12           # absolute, artery/ring ratio by vessel half-width
SATO_OFF_TOL = 0.25        # relative, vesselness away from the arteries (texture + noise)


def _rca_fov(frames: np.ndarray) -> np.ndarray:
    """Unshadowed field of view of the RCA run (as benchmarks/bench_phantom_realism.py).

    The exposure less its penumbra, less what is fixed to the tube there: the top penumbra
    at the image edge, the leaf at the bottom, the wedge filter on the left and two markers.
    """
    fov = unshadowed_fov(frames)
    fov[:22], fov[452:], fov[:, :54] = False, False, False
    yy, xx = np.mgrid[0:frames.shape[1], 0:frames.shape[2]]
    for x, y in MARKERS:
        fov &= np.hypot(xx - x, yy - y) > 7
    return fov


@pytest.fixture(scope="module")
def rca() -> np.ndarray:
    from mrc.io import load_sequence
    from tests.conftest import require_shared_data

    return load_sequence(require_shared_data(*RCA)).frames


@pytest.fixture(scope="module")
def background(rca: np.ndarray) -> np.ndarray:
    return rca[:13]


@pytest.fixture(scope="module")
def fov(background: np.ndarray) -> np.ndarray:
    return _rca_fov(background)


@pytest.fixture(scope="module")
def ph(background: np.ndarray, fov: np.ndarray) -> Phantom:
    return make_phantom(seed=0, background=background, background_fov=fov)


@pytest.fixture(scope="module")
def real_stats(rca: np.ndarray, background: np.ndarray):
    return measure_realism(background, rca[50], detect_field_of_view(background, margin_px=0))


def _synthetic_background(k: int, size: int = 512, sigma: float = 2.0, seed: int = 0,
                          collimator: bool = True) -> np.ndarray:
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.standard_normal((size, size)).astype(np.float32), (0, 0), 6.0)
    tex = 120.0 + 35.0 * tex / tex.std()
    yy, xx = np.mgrid[0:size, 0:size]
    inside = np.hypot(xx - size / 2, yy - size / 2) < 0.45 * size if collimator else True
    frames = [np.where(inside, np.clip(tex + sigma * rng.standard_normal((size, size)), 0, 255),
                       0.0) for _ in range(k)]
    return np.rint(np.stack(frames)).astype(np.uint8)


# -- real background ---------------------------------------------------------------------------

def test_shapes_and_flags(ph: Phantom, background: np.ndarray) -> None:
    assert ph.frames.shape == (60, 512, 512) and ph.frames.dtype == np.uint8
    assert ph.real_background and not ph.realistic
    assert ph.contrast_frames == tuple(range(14))
    assert not ph.diaphragm_visible and ph.rib_displacement_max_px == 0.0
    assert np.array_equal(ph.fov_mask, detect_field_of_view(background, margin_px=0))


def test_deterministic(background: np.ndarray, fov: np.ndarray) -> None:
    kw = {"background": background, "background_fov": fov, "n_frames": 6, "n_contrast": 3}
    a = make_phantom(seed=4, **kw)
    b = make_phantom(seed=4, **kw)
    c = make_phantom(seed=5, **kw)
    assert np.array_equal(a.frames, b.frames)
    assert np.array_equal(a.true_masks, b.true_masks)
    assert not np.array_equal(a.frames, c.frames)


@pytest.mark.parametrize("realistic", [False, True])
def test_truth_is_that_of_the_plain_mode(background: np.ndarray, fov: np.ndarray,
                                         realistic: bool) -> None:
    # The background changes the pixels only: same tree, motion, reference, contrast curve.
    kw = {"seed": 2, "realistic": realistic, "n_frames": 8, "n_contrast": 4}
    real = make_phantom(background=background, background_fov=fov, **kw)
    plain = make_phantom(**kw)
    assert np.array_equal(real.true_masks, plain.true_masks)
    assert np.array_equal(real.true_displacement, plain.true_displacement)
    assert real.reference == plain.reference
    assert np.array_equal(real.contrast_level, plain.contrast_level)
    assert np.array_equal(real.true_masks[real.reference], real.reference_mask)
    assert (real.true_displacement[real.reference] == 0).all()


def test_outside_the_collimator_is_static(ph: Phantom, background: np.ndarray) -> None:
    out = ~ph.fov_mask
    assert out.mean() > 0.15
    for t in range(ph.n_frames):
        assert np.array_equal(ph.frames[t][out], ph.frames[0][out])
    median = np.median(background.astype(np.float32), axis=0)
    assert np.abs(ph.frames[0][out].astype(np.float32) - median[out]).max() <= 1.0


def test_tube_fixed_markers_stay_put(ph: Phantom) -> None:
    t = ph.n_frames - 1 - int(np.argmax(ph.respiratory_state[::-1]))
    for x, y in MARKERS:
        assert np.linalg.norm(ph.true_displacement[t, y, x]) > 3  # the patient moves ...
        for frame in (ph.frames[ph.reference], ph.frames[t]):
            win = cv2.GaussianBlur(frame[y - 12:y + 13, x - 12:x + 13].astype(np.float32),
                                   (0, 0), 1.5)
            dy, dx = np.unravel_index(np.argmin(win), win.shape)
            assert abs(dx - 12) <= 1 and abs(dy - 12) <= 1  # ... the markers do not


def test_vessels_darken_only_with_contrast(ph: Phantom) -> None:
    inside = ph.reference_mask & ph.fov_mask & ~ph.static_mask
    ring = (cv2.dilate(ph.reference_mask.astype(np.uint8), np.ones((11, 11), np.uint8)) > 0)
    ring &= ~(cv2.dilate(ph.reference_mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0)
    ring &= ph.fov_mask & ~ph.static_mask
    cath = cv2.dilate(ph.catheter_mask.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    inside &= ~cath
    ring &= ~cath

    def darkening(t: int) -> float:
        h, w = ph.frames.shape[1:]
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
        d = ph.true_displacement[t]
        img = cv2.remap(ph.frames[t].astype(np.float32), xs + d[..., 0], ys + d[..., 1],
                        cv2.INTER_LINEAR)
        return float(img[ring].mean() - img[inside].mean())

    live = [darkening(t) for t in range(14, 60, 9)]
    assert darkening(ph.reference) - np.median(live) > 10
    assert np.ptp(live) < 2.0


def test_noise_matches_the_real_run(ph: Phantom, background: np.ndarray) -> None:
    real = noise_std(background, detect_field_of_view(background, margin_px=0))
    phantom = noise_std(ph.frames[~ph.contrast], ph.fov_mask)
    assert 0.5 < real < 2.0
    assert abs(phantom / real - 1.0) < NOISE_TOL, (phantom, real)


def test_contrast_and_vesselness_match_the_real_run(ph: Phantom, real_stats) -> None:
    stats = measure_realism(ph.frames[~ph.contrast], ph.frames[ph.reference], ph.fov_mask)
    assert abs(stats.contrast_peak / real_stats.contrast_peak - 1.0) < PEAK_CONTRAST_TOL
    for got, want in zip(stats.ratio_by_halfwidth[:3], real_stats.ratio_by_halfwidth[:3],
                         strict=True):
        assert abs(got - want) < RATIO_TOL, (stats.ratio_by_halfwidth,
                                             real_stats.ratio_by_halfwidth)
    for got, want in zip(stats.vesselness_out, real_stats.vesselness_out, strict=True):
        assert abs(got / want - 1.0) < SATO_OFF_TOL, (stats.vesselness_out,
                                                      real_stats.vesselness_out)


def test_hepatic_tree_contrast_matches_the_real_run(background: np.ndarray, fov: np.ndarray,
                                                    real_stats) -> None:
    ph = make_phantom(seed=0, realistic=True, background=background, background_fov=fov,
                      n_frames=24, n_contrast=8)
    stats = measure_realism(ph.frames[~ph.contrast], ph.frames[ph.reference], ph.fov_mask)
    assert abs(stats.contrast_relative / real_stats.contrast_relative - 1.0) < MEAN_CONTRAST_TOL
    assert abs(stats.contrast_peak / real_stats.contrast_peak - 1.0) < PEAK_CONTRAST_TOL


def test_existing_modes_are_far_noisier_than_the_real_run(background: np.ndarray) -> None:
    # Why this mode exists: the rendered phantoms have about 3x the real run's noise.
    plain = make_phantom(seed=0, n_frames=30, n_contrast=8)
    real = noise_std(background, detect_field_of_view(background, margin_px=0))
    assert noise_std(plain.frames[8:], plain.fov_mask) > 2 * real


def test_lk_tracks_the_real_texture(ph: Phantom) -> None:
    vessels = cv2.dilate((ph.reference_mask | ph.catheter_mask).astype(np.uint8),
                         np.ones((15, 15), np.uint8)) > 0
    inner = ndi.distance_transform_edt(~ph.static_mask) > 30
    allowed = (inner & ~vessels).astype(np.uint8) * 255
    deepest = ph.n_frames - 1 - int(np.argmax(ph.respiratory_state[::-1]))
    ok, err, true = lk_error_against_truth(ph, deepest, allowed, 500)
    assert len(ok) >= 100
    assert np.linalg.norm(true, axis=1).max() > 8
    assert ok.mean() > 0.9
    assert np.median(err[ok]) < 0.5


def test_write_phantom_marks_the_real_background(background: np.ndarray, fov: np.ndarray,
                                                 tmp_path) -> None:
    small = make_phantom(seed=1, background=background, background_fov=fov, n_frames=4,
                         n_contrast=3)
    out = write_phantom(small, tmp_path / "ph")
    meta = json.loads((out / "meta.json").read_text())
    assert meta["real_background"] is True
    truth = load_truth(out)
    assert np.array_equal(truth.masks, small.true_masks)


# -- array backgrounds (no shared data) ---------------------------------------------------------

def test_synthetic_array_background() -> None:
    bg = _synthetic_background(4, sigma=2.0)
    ph = make_phantom(seed=1, background=bg, n_frames=40, n_contrast=6)
    plain = make_phantom(seed=1, n_frames=40, n_contrast=6)
    assert ph.real_background and ph.frames.shape == (40, 512, 512)
    assert np.array_equal(ph.true_masks, plain.true_masks)
    assert np.array_equal(ph.true_displacement, plain.true_displacement)
    out = ~ph.fov_mask
    assert out.any() and (ph.frames[:, out] == 0).all()
    # Fresh noise at the level measured on the background frames (not doubled, not frozen).
    measured = noise_std(ph.frames[~ph.contrast], ph.fov_mask)
    assert abs(measured / noise_std(bg, ph.fov_mask) - 1.0) < NOISE_TOL
    # The texture moves with the true field: the live frame pulled back matches the
    # reference far better than the unmoved one does.
    t = ph.n_frames - 1 - int(np.argmax(ph.respiratory_state[::-1]))
    d = ph.true_displacement[t]
    ys, xs = np.mgrid[0:512, 0:512].astype(np.float32)
    back = cv2.remap(ph.frames[t].astype(np.float32), xs + d[..., 0], ys + d[..., 1],
                     cv2.INTER_LINEAR)
    region = (ndi.distance_transform_edt(ph.fov_mask) > 40) & ~(
        cv2.dilate((ph.reference_mask | ph.catheter_mask).astype(np.uint8),
                   np.ones((9, 9), np.uint8)) > 0)
    ref = ph.frames[ph.reference].astype(np.float32)
    err_back = np.abs(back - ref)[region].mean()
    err_still = np.abs(ph.frames[t].astype(np.float32) - ref)[region].mean()
    assert err_back < 0.5 * err_still


@pytest.mark.parametrize("shape", ["single", "pair", "no-collimator"])
def test_few_frames_and_no_collimator(shape: str) -> None:
    if shape == "single":
        bg = _synthetic_background(1)[0]
    elif shape == "pair":
        bg = _synthetic_background(2)
    else:
        bg = _synthetic_background(3, collimator=False)
    ph = make_phantom(seed=0, background=bg, n_frames=5, n_contrast=3)
    assert ph.frames.shape == (5, 512, 512)
    if shape == "no-collimator":
        assert ph.fov_mask.all()
    # Every frame differs inside the exposure (fresh noise), none outside.
    inside = ph.fov_mask
    assert all((ph.frames[t][inside] != ph.frames[0][inside]).mean() > 0.3 for t in range(1, 5))


def test_float_background_and_1024() -> None:
    bg = _synthetic_background(3, size=1024).astype(np.float64)
    ph = make_phantom(seed=0, size=1024, background=bg, n_frames=4, n_contrast=3)
    assert ph.frames.shape == (4, 1024, 1024)
    assert ph.pixel_spacing_mm == pytest.approx(0.175)


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"background": [[1, 2], [3, 4]]}, r"background must be a numpy array"),
    ({"background": np.zeros((512, 512), bool)}, r"grey levels \(integer or float\)"),
    ({"background": np.zeros((2, 3, 512, 512))}, r"shape \(H, W\) or \(K, H, W\)"),
    ({"background": np.zeros((0, 512, 512))}, r"shape \(H, W\) or \(K, H, W\)"),
    ({"background": np.zeros((256, 256))}, r"256x256 but size=512"),
    ({"background": np.full((512, 512), 300.0)}, r"\[0, 255\].*to_display_uint8"),
    ({"background": np.full((512, 512), np.nan)}, r"NaN"),
    ({"background": np.full((512, 512), 7.0)}, r"constant"),
    ({"background_fov": np.ones((512, 512), bool)}, r"background_fov needs a background"),
])
def test_bad_background_arguments(kwargs: dict, match: str) -> None:
    with pytest.raises(InputError, match=match):
        make_phantom(n_frames=4, n_contrast=3, **kwargs)


@pytest.mark.parametrize(("fov", "match"), [
    (np.ones((512, 512), np.uint8), r"bool array of shape \(512, 512\)"),
    (np.ones((256, 256), bool), r"bool array of shape \(512, 512\)"),
    (np.zeros((512, 512), bool), r"covers 0\.0 %"),
])
def test_bad_background_fov(fov: np.ndarray, match: str) -> None:
    bg = _synthetic_background(1)
    with pytest.raises(InputError, match=match):
        make_phantom(n_frames=4, n_contrast=3, background=bg, background_fov=fov)
