"""Tests of mrc/phantom: the oracle must be exact, consistent and trackable."""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest

from mrc._morphology import disk
from mrc.errors import InputError, SequenceError
from mrc.phantom import Phantom, invert_displacement, load_truth, make_phantom, write_phantom
from mrc.phantom._phantom import _contrast_curve, _synthetic_breathing
from tests.conftest import lk_error_against_truth


@pytest.fixture(scope="module")
def ph() -> Phantom:
    return make_phantom(seed=0)


@pytest.fixture(scope="module")
def small() -> Phantom:
    return make_phantom(seed=3, n_frames=6, n_contrast=3)


def _pull_back(frame: np.ndarray, disp: np.ndarray) -> np.ndarray:
    """Sample a frame at the forward positions of the reference pixels (frame in ref space)."""
    h, w = frame.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    return cv2.remap(frame.astype(np.float32), xs + disp[..., 0], ys + disp[..., 1],
                     cv2.INTER_LINEAR)


def test_shapes_and_dtypes(ph: Phantom) -> None:
    t, h, w = 60, 512, 512
    assert ph.frames.shape == (t, h, w) and ph.frames.dtype == np.uint8
    assert ph.true_masks.shape == (t, h, w) and ph.true_masks.dtype == bool
    assert ph.true_displacement.shape == (t, h, w, 2)
    assert ph.true_displacement.dtype == np.float32
    assert ph.reference_mask.shape == (h, w) and ph.reference_mask.dtype == bool
    assert ph.fov_mask.shape == (h, w) and ph.fov_mask.dtype == bool
    assert ph.contrast.shape == (t,) and ph.contrast.dtype == bool
    assert ph.contrast_frames == tuple(range(14))
    assert ph.contrast[:14].all() and not ph.contrast[14:].any()
    assert ph.reference in ph.contrast_frames
    assert ph.respiratory_state.shape == (t,)
    assert 0.3 < ph.pixel_spacing_mm < 0.4
    assert ph.frame_time_ms == pytest.approx(133.33, abs=0.01)
    assert ph.diaphragm_visible
    assert ph.seed == 0 and ph.realistic is False


def test_reference_is_exact(ph: Phantom) -> None:
    assert (ph.true_displacement[ph.reference] == 0).all()
    assert np.array_equal(ph.true_masks[ph.reference], ph.reference_mask)
    assert ph.contrast_level[ph.reference] == ph.contrast_level.max() == 1.0
    # Near end-expiration: within the lowest 10 % of the breathing range.
    rs = ph.respiratory_state
    assert rs[ph.reference] - rs.min() < 0.1 * np.ptp(rs)


def test_determinism() -> None:
    a = make_phantom(seed=5, n_frames=5, n_contrast=3)
    b = make_phantom(seed=5, n_frames=5, n_contrast=3)
    c = make_phantom(seed=6, n_frames=5, n_contrast=3)
    assert np.array_equal(a.frames, b.frames)
    assert np.array_equal(a.true_displacement, b.true_displacement)
    assert np.array_equal(a.true_masks, b.true_masks)
    assert not np.array_equal(a.frames, c.frames)


def test_vessels_visible_only_with_contrast(ph: Phantom) -> None:
    # Vessel pixels vs a ring around them, both read at their true position in every frame;
    # the live frames give the no-contrast baseline of the texture under the tree.
    excluded = (cv2.dilate(ph.catheter_mask.astype(np.uint8), disk(4)) > 0) | ph.static_mask
    inside = ph.reference_mask & ~excluded & ph.fov_mask
    near = cv2.dilate(ph.reference_mask.astype(np.uint8), disk(4)) > 0
    ring = near & ~(cv2.dilate(ph.reference_mask.astype(np.uint8), disk(2)) > 0)
    ring &= ~excluded & ph.fov_mask
    assert inside.sum() > 500 and ring.sum() > 500
    darkening = []
    for t in range(ph.frames.shape[0]):
        img = _pull_back(ph.frames[t], ph.true_displacement[t])
        darkening.append(float(img[ring].mean() - img[inside].mean()))
    darkening = np.array(darkening)
    live = darkening[~ph.contrast]
    baseline = float(np.median(live))
    assert np.abs(live - baseline).max() < 1.0
    assert (darkening[ph.contrast] - baseline > 8).all()
    assert darkening[ph.reference] - baseline > 20
    # Wash-in then wash-out: opacity rises to the reference, then falls.
    assert darkening[0] < darkening[ph.reference] > darkening[ph.contrast_frames[-1]]


def test_catheter_visible_in_live_frames(ph: Phantom) -> None:
    cath = ph.catheter_mask & ph.fov_mask
    around = (cv2.dilate(ph.catheter_mask.astype(np.uint8), disk(7)) > 0) & ~(
        cv2.dilate(ph.catheter_mask.astype(np.uint8), disk(4)) > 0) & ph.fov_mask
    t = ph.frames.shape[0] - 1
    img = _pull_back(ph.frames[t], ph.true_displacement[t])
    assert img[around].mean() - img[cath].mean() > 10


def test_motion_larger_near_diaphragm(ph: Phantom) -> None:
    t = int(np.argmax(ph.respiratory_state))
    mag = np.linalg.norm(ph.true_displacement[t], axis=-1)
    near = mag[150:170, 100:400].mean()   # just below the dome
    far = mag[440:460, 100:400].mean()    # far caudally
    assert near > 1.4 * far
    # Mostly cranio-caudal, realistic amplitude (10-16 mm).
    d = ph.true_displacement[t][ph.fov_mask]
    assert np.abs(d[:, 1]).mean() > 2 * np.abs(d[:, 0]).mean()
    assert 10 < mag[ph.fov_mask].max() * ph.pixel_spacing_mm < 16


@pytest.mark.parametrize("seed", range(5))
def test_live_breath_deeper_than_contrasted(seed: int) -> None:
    # The breathing signal alone, drawn exactly as make_phantom draws it (defaults).
    rng_time = np.random.default_rng(seed).spawn(4)[0]
    _, reference = _contrast_curve(rng_time, 60, 14)
    s1, _, _ = _synthetic_breathing(rng_time, 60, reference, 1000.0 / 7.5 / 1000.0)
    assert s1[14:].max() > s1[:14].max() + 0.05


def test_breath_deeper_in_phantom(ph: Phantom) -> None:
    rs = ph.respiratory_state
    assert rs[14:].max() > rs[:14].max()


def test_modes_are_not_a_single_pattern(ph: Phantom) -> None:
    # Two modes with different time courses: the field is not one pattern times a scalar.
    d = ph.true_displacement[:, ::16, ::16].reshape(ph.frames.shape[0], -1)
    sv = np.linalg.svd(d.astype(np.float64), compute_uv=False)
    assert sv[1] > 0.02 * sv[0]


def test_static_structures_do_not_move(ph: Phantom) -> None:
    from scipy.ndimage import gaussian_filter1d

    t = 14 + int(np.argmax(ph.respiratory_state[14:]))
    cols = np.flatnonzero(ph.static_mask[256])
    marker_x = int(cols[cols > 380].min()) + 8  # the ruler's radiopaque markers
    rows = slice(140, 370)

    def profile(frame: np.ndarray) -> np.ndarray:
        p = frame[rows, marker_x - 2:marker_x + 3].astype(np.float64).mean(axis=1)
        return p - gaussian_filter1d(p, 6.0)

    a, b = profile(ph.frames[ph.reference]), profile(ph.frames[t])
    lags = range(-8, 9)
    score = [float(np.dot(a[8:-8], np.roll(b, -lag)[8:-8])) for lag in lags]
    assert list(lags)[int(np.argmax(score))] == 0
    # ... while the soft tissue under the ruler moves by several pixels.
    assert np.abs(ph.true_displacement[t, rows, marker_x, 1]).min() > 5


def test_inversion_residual(ph: Phantom) -> None:
    t = int(np.argmax(ph.respiratory_state))
    disp = ph.true_displacement[t]
    q = invert_displacement(disp)
    d_at_q = cv2.remap(disp, q, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    ys, xs = np.mgrid[0:512, 0:512].astype(np.float32)
    res = np.linalg.norm(q + d_at_q - np.stack([xs, ys], axis=-1), axis=-1)
    inside = (q[..., 0] >= 0) & (q[..., 0] <= 511) & (q[..., 1] >= 0) & (q[..., 1] <= 511)
    assert res[inside].max() < 0.05


def test_warped_reference_mask_matches_true_masks(ph: Phantom) -> None:
    ref = ph.reference_mask.astype(np.float32)
    for t in (0, ph.reference + 3, 20, 35, 59):
        q = invert_displacement(ph.true_displacement[t])
        warped = cv2.remap(ref, q, None, cv2.INTER_LINEAR) >= 0.5
        truth = ph.true_masks[t]
        iou = (warped & truth).sum() / (warped | truth).sum()
        assert iou > 0.9, (t, iou)


def test_write_and_load_round_trip(small: Phantom, tmp_path) -> None:
    out = write_phantom(small, tmp_path / "ph")
    names = sorted(p.name for p in out.iterdir())
    expected = sorted([f"frame_{i:04d}.png" for i in range(6)]
                      + ["mask.png", "fov.png", "truth.npz", "meta.json"])
    assert names == expected
    for i in range(6):
        assert np.array_equal(cv2.imread(str(out / f"frame_{i:04d}.png"), cv2.IMREAD_UNCHANGED),
                              small.frames[i])
    mask = cv2.imread(str(out / "mask.png"), cv2.IMREAD_UNCHANGED)
    assert set(np.unique(mask)) <= {0, 255}
    assert np.array_equal(mask == 255, small.reference_mask)
    meta = json.loads((out / "meta.json").read_text())
    assert meta == {"format": "mrc-phantom", "version": 1,
                    "pixel_spacing_mm": small.pixel_spacing_mm,
                    "frame_time_ms": small.frame_time_ms, "reference": small.reference,
                    "contrast_frames": [0, 1, 2], "seed": 3, "realistic": False,
                    "size": 512, "n_frames": 6}
    with np.load(out / "truth.npz") as z:
        assert z["masks"].dtype == np.uint8 and z["displacement"].dtype == np.float32
    truth = load_truth(out)
    assert np.array_equal(truth.masks, small.true_masks)
    assert np.array_equal(truth.displacement, small.true_displacement)
    assert truth.reference == small.reference
    assert truth.contrast_frames == small.contrast_frames
    assert truth.pixel_spacing_mm == small.pixel_spacing_mm
    assert truth.frame_time_ms == small.frame_time_ms


def _siblings(folder) -> list[str]:
    """Hidden temporaries write_phantom might leave next to its folder."""
    return sorted(p.name for p in folder.parent.iterdir() if p.name.startswith("."))


def test_rewrite_replaces_a_phantom_and_keeps_the_users_files(small: Phantom, tmp_path) -> None:
    longer = dataclasses.replace(small, frames=np.concatenate([small.frames, small.frames[:3]]))
    out = write_phantom(longer, tmp_path / "ph")
    assert (out / "frame_0008.png").is_file()
    (out / "run.npz").write_bytes(b"a run the user saved here")
    assert write_phantom(small, out) == out
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted([f"frame_{i:04d}.png" for i in range(6)]
                           + ["mask.png", "fov.png", "truth.npz", "meta.json", "run.npz"])
    assert (out / "run.npz").read_bytes() == b"a run the user saved here"
    assert json.loads((out / "meta.json").read_text())["n_frames"] == 6
    assert _siblings(out) == []


def test_write_into_an_empty_folder(small: Phantom, tmp_path) -> None:
    (tmp_path / "empty").mkdir()
    out = write_phantom(small, tmp_path / "empty")
    assert load_truth(out).reference == small.reference
    assert _siblings(out) == []


def test_write_refuses_a_folder_that_is_not_a_phantom(small: Phantom, tmp_path) -> None:
    folder = tmp_path / "data"
    folder.mkdir()
    (folder / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match=r"^out_dir: .*data is a folder that is neither empty "
                       r"nor a phantom folder"):
        write_phantom(small, folder)
    assert [p.name for p in folder.iterdir()] == ["notes.txt"]
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match=r"^out_dir: .*file exists and is not a folder"):
        write_phantom(small, tmp_path / "file")
    assert _siblings(folder) == []


def test_failed_write_leaves_nothing_and_keeps_the_previous_phantom(small: Phantom,
                                                                     tmp_path) -> None:
    broken = dataclasses.replace(small, seed=object())  # meta.json, written last, fails
    with pytest.raises(TypeError):
        write_phantom(broken, tmp_path / "new")
    assert not (tmp_path / "new").exists() and _siblings(tmp_path / "new") == []
    out = write_phantom(small, tmp_path / "ph")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    with pytest.raises(TypeError):
        write_phantom(dataclasses.replace(broken, frames=small.frames[:4]), out)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert _siblings(out) == []


def test_load_truth_errors(small: Phantom, tmp_path) -> None:
    with pytest.raises(SequenceError, match=r"meta\.json"):
        load_truth(tmp_path / "nowhere")
    out = write_phantom(small, tmp_path / "ph")
    (out / "truth.npz").write_bytes(b"not a zip")
    with pytest.raises(SequenceError, match=r"truth\.npz"):
        load_truth(out)
    (out / "truth.npz").unlink()
    with pytest.raises(SequenceError, match=r"truth\.npz"):
        load_truth(out)
    (out / "meta.json").write_text("{garbled")
    with pytest.raises(SequenceError, match=r"meta\.json"):
        load_truth(out)
    (out / "meta.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(SequenceError, match="format"):
        load_truth(out)


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"size": 600}, r"size must be 512 or 1024, got 600"),
    ({"size": 512.0}, r"size must be 512 or 1024, got 512\.0"),
    ({"seed": -1}, r"seed must be >= 0, got -1"),
    ({"seed": 1.5}, r"seed must be an int"),
    ({"n_contrast": 2}, r"n_contrast must be >= 3, got 2"),
    ({"n_frames": 10, "n_contrast": 10},
     r"n_contrast must be < n_frames \(10\).*got n_contrast=10"),
    ({"n_frames": 3}, r"n_frames must be in \[4, 9999\], got 3"),
    ({"realistic": "yes"}, r"realistic must be a bool"),
    ({"live_breath_gain": 0.5}, r"live_breath_gain must be a number in \[1, 4\], got 0\.5"),
    ({"sliding": 1.5}, r"sliding must be a number in \[0, 1\], got 1\.5"),
    ({"sliding": True}, r"sliding must be a number"),
])
def test_bad_arguments(kwargs: dict, match: str) -> None:
    with pytest.raises(InputError, match=match):
        make_phantom(**kwargs)


def test_realistic_mode() -> None:
    ph = make_phantom(seed=0, realistic=True, n_frames=24, n_contrast=8)
    assert ph.realistic and ph.frames.shape == (24, 512, 512)
    assert (ph.true_displacement[ph.reference] == 0).all()
    assert np.array_equal(ph.true_masks[ph.reference], ph.reference_mask)
    assert ph.pixel_spacing_mm == pytest.approx(0.25355859375 * 2)
    area = ph.reference_mask[ph.fov_mask].mean()
    assert 0.02 < area < 0.3
    ys, xs = np.nonzero(ph.reference_mask)
    assert np.ptp(xs) > 200 and np.ptp(ys) > 200  # the tree spans the liver
    # Real catheter trajectory: about 25 px (6.5 mm) cranio-caudal swing at 1024.
    mag = np.linalg.norm(ph.true_displacement, axis=-1).max()
    assert 4 < mag * ph.pixel_spacing_mm < 16


def test_lk_tracks_soft_tissue(ph: Phantom) -> None:
    vessels = cv2.dilate((ph.reference_mask | ph.catheter_mask).astype(np.uint8), disk(7)) > 0
    fov = cv2.erode(ph.fov_mask.astype(np.uint8), disk(40)) > 0
    allowed = (fov & ~vessels & ~ph.static_mask).astype(np.uint8) * 255
    ok, err, true = lk_error_against_truth(ph, 45, allowed, 1000)
    assert len(ok) >= 300
    assert np.linalg.norm(true, axis=1).max() > 10
    assert ok.mean() > 0.95
    assert np.median(err[ok]) < 0.5


def test_deeper_live_breaths_leave_the_contrasted_range(small: Phantom) -> None:
    deep = make_phantom(seed=3, n_frames=6, n_contrast=3, live_breath_gain=2.0)
    # Contrasted frames and the reference unchanged; live motion deeper (ramped in).
    np.testing.assert_array_equal(deep.frames[:3], small.frames[:3])
    np.testing.assert_array_equal(deep.true_displacement[:3], small.true_displacement[:3])
    s0 = small.respiratory_state - small.respiratory_state[small.reference]
    s1 = deep.respiratory_state - deep.respiratory_state[deep.reference]
    np.testing.assert_allclose(s1[3:], s0[3:] * (1.0 + np.clip((np.arange(3, 6) - 2) / 6, 0, 1)))
    assert np.abs(deep.true_displacement[5]).max() > np.abs(small.true_displacement[5]).max()


def test_sliding_tissue_keeps_the_truth(small: Phantom) -> None:
    slide = make_phantom(seed=3, n_frames=6, n_contrast=3, sliding=1.0)
    # The vessels (truth, masks) move as before; the tissue above the dome does not.
    np.testing.assert_array_equal(slide.true_displacement, small.true_displacement)
    np.testing.assert_array_equal(slide.true_masks, small.true_masks)
    np.testing.assert_array_equal(slide.frames[slide.reference], small.frames[small.reference])
    t = int(np.argmax(np.abs(small.true_displacement).reshape(6, -1).max(axis=1)))
    changed = np.abs(slide.frames[t].astype(int) - small.frames[t]) > 20
    rows = np.flatnonzero(changed.any(axis=1))
    assert rows.size and rows.min() < 256  # above the dome, in the upper half


def test_default_motion_options_are_bit_identical(small: Phantom) -> None:
    same = make_phantom(seed=3, n_frames=6, n_contrast=3, live_breath_gain=1.0, sliding=0.0)
    np.testing.assert_array_equal(same.frames, small.frames)
