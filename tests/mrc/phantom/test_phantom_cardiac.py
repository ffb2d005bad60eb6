"""Tests of the beating phantom (``make_phantom(heart_rate_bpm=...)``): exact truth, a heartbeat
at the given rate, a background that breathes only away from the heart, and the phantom
without a heart rate unchanged bit for bit."""

from __future__ import annotations

import dataclasses
import hashlib
import json

import cv2
import numpy as np
import pytest

from mrc._morphology import disk
from mrc.errors import InputError
from mrc.phantom import Phantom, invert_displacement, load_truth, make_phantom, write_phantom
from mrc.phantom._cardiac import RR_SD, compose_fields, make_heartbeat
from tests.conftest import lk_error_against_truth

HR = 72.0
DT = 1000.0 / 7.5 / 1000.0  # frame time, s

# sha256 of (frames, true_masks, true_displacement) as written by the phantom before it could
# beat (commit cf7fc38; numpy 2.4, OpenCV 5.1): a phantom without a heart rate must not move.
RECORDED = {
    (3, False): ("9d843fbdd22e877b0cd6a4fb648aac99ae8aca2b546026eef0c18e7493a1eef8",
                 "73c3706af0caa3bb1ab4a2c24bc0adc94ed5692cfac499d2bb82bd14ade587da",
                 "b4969e11d5f04b43bd7362bb8360efaca70387f1cc888614b80fb1159ebfa1ac"),
    (1, True): ("23698042aa34e019c63306d4fa7cf1a5f175d8dcf2802f2e2514937df0995f1b",
                "fccd2171248c8ecdd03bc4ee3ffa9f8f294155787776169d5f27231318f4babf",
                "99205351c38a2761082c69eff23f0aae8eae78d3ffe0c87823625d8d3f40b205"),
}


@pytest.fixture(scope="module")
def beat() -> Phantom:
    """The conftest ``small_phantom`` (seed 0, 40 frames, 14 contrasted), beating at 72 bpm."""
    return make_phantom(seed=0, n_frames=40, n_contrast=14, heart_rate_bpm=HR)


def _cardiac_part(beat: Phantom, still: Phantom) -> np.ndarray:
    """Displacement of the reference vessel pixels due to the beat, (T, N, 2) float64."""
    m = beat.reference_mask
    return (beat.true_displacement[:, m].astype(np.float64)
            - still.true_displacement[:, m].astype(np.float64))


def _end_systole(beat: Phantom, still: Phantom) -> int:
    """The live frame with the largest mean cardiac displacement of the vessels."""
    mag = np.linalg.norm(_cardiac_part(beat, still), axis=-1).mean(axis=1)
    live = np.flatnonzero(~beat.contrast)
    return int(live[np.argmax(mag[live])])


def _iou_of_warped_reference(ph: Phantom, displacement: np.ndarray, t: int) -> float:
    q = invert_displacement(displacement)
    warped = cv2.remap(ph.reference_mask.astype(np.float32), q, None, cv2.INTER_LINEAR) >= 0.5
    truth = ph.true_masks[t]
    return float((warped & truth).sum() / (warped | truth).sum())


@pytest.mark.parametrize(("seed", "realistic"), sorted(RECORDED))
def test_no_heart_rate_is_bit_identical(seed: int, realistic: bool, tmp_path) -> None:
    ph = make_phantom(seed=seed, realistic=realistic, n_frames=6 if seed == 3 else 5,
                      n_contrast=3, heart_rate_bpm=None)
    got = tuple(hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()
                for a in (ph.frames, ph.true_masks, ph.true_displacement))
    assert got == RECORDED[seed, realistic]
    assert ph.heart_rate_bpm is None and ph.r_wave_frames == () and ph.heart_weight is None
    meta = json.loads((write_phantom(ph, tmp_path / "ph") / "meta.json").read_text())
    assert "heart_rate_bpm" not in meta and "r_wave_frames" not in meta


def test_beating_truth_is_exact(beat: Phantom, small_phantom: Phantom) -> None:
    assert (beat.true_displacement[beat.reference] == 0).all()
    assert np.array_equal(beat.true_masks[beat.reference], beat.reference_mask)
    es = _end_systole(beat, small_phantom)
    for t in (0, beat.reference + 1, beat.reference + 2, 20, es, 39):
        assert _iou_of_warped_reference(beat, beat.true_displacement[t], t) > 0.9, t
    # The beat matters: breathing alone does not carry the reference mask onto it.
    assert _iou_of_warped_reference(beat, small_phantom.true_displacement[es], es) < 0.6
    # The stored field is invertible, to the renderer's tolerance.
    disp = beat.true_displacement[es]
    q = invert_displacement(disp)
    d_at_q = cv2.remap(disp, q, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    ys, xs = np.mgrid[0:512, 0:512].astype(np.float32)
    res = np.linalg.norm(q + d_at_q - np.stack([xs, ys], axis=-1), axis=-1)
    inside = (q >= 0).all(axis=-1) & (q <= 511).all(axis=-1)
    assert res[inside].max() < 0.05


def test_frames_beat_as_the_truth_says(beat: Phantom, small_phantom: Phantom) -> None:
    # Texture over the heart, away from the vessels, tracked by LK to end-systole, lands
    # where the truth says, and the beat's own share of that motion is several pixels.
    es = _end_systole(beat, small_phantom)
    vessels = cv2.dilate((beat.reference_mask | beat.catheter_mask).astype(np.uint8),
                         disk(7)) > 0
    fov = cv2.erode(beat.fov_mask.astype(np.uint8), disk(40)) > 0
    allowed = (fov & ~vessels & ~beat.static_mask & (beat.heart_weight > 0.99))
    ok, err, _ = lk_error_against_truth(beat, es, allowed.astype(np.uint8) * 255, 500)
    assert len(ok) >= 50 and ok.mean() > 0.9
    assert np.median(err[ok]) < 1.0
    breathing_only = dataclasses.replace(beat,
                                         true_displacement=small_phantom.true_displacement)
    _, err_still, _ = lk_error_against_truth(breathing_only, es,
                                             allowed.astype(np.uint8) * 255, 500)
    assert np.median(err_still[ok]) > 3.0


def test_cardiac_amplitude_at_the_vessels(beat: Phantom, small_phantom: Phantom) -> None:
    card = _cardiac_part(beat, small_phantom)
    ptp_mm = np.hypot(np.ptp(card[..., 0], axis=0), np.ptp(card[..., 1], axis=0)) \
        * beat.pixel_spacing_mm
    # Default 6 mm for the most mobile vessel point (times the beat depths, 1 +- 7.5 %).
    assert 5.0 < ptp_mm.max() < 7.0
    assert 2.0 < np.median(ptp_mm) < ptp_mm.max()


def test_r_wave_frames_follow_the_heart_rate(beat: Phantom) -> None:
    r = np.array(beat.r_wave_frames)
    assert beat.reference in beat.r_wave_frames and beat.heart_rate_bpm == HR
    rr = 60.0 / HR
    lo, hi = rr * (1 - 2.5 * RR_SD) - DT, rr * (1 + 2.5 * RR_SD) + DT
    assert len(r) >= 5 and (np.diff(r) * DT >= lo).all() and (np.diff(r) * DT <= hi).all()
    # Each R-wave frame is the frame nearest its R wave: phase within half a frame of 0.
    half = 0.5 * DT / (rr * (1 - 2.5 * RR_SD))
    phase = beat.cardiac_phase[r]
    assert (np.minimum(phase, 1.0 - phase) <= half + 1e-9).all()
    assert beat.cardiac_phase[beat.reference] == 0.0
    assert beat.r_wave_pointer == tuple(int(i) + 1 for i in r)
    # Over many beats: the mean rate is the one asked for, the variability small but there.
    hb = make_heartbeat(np.random.default_rng(1), heart_rate_bpm=HR, t_start=0.0,
                        t_end=600.0, t_anchor=0.0)
    intervals = np.diff(hb.r_times)
    assert intervals.mean() == pytest.approx(rr, rel=0.01)
    assert 0.6 * RR_SD < intervals.std() / rr < 1.4 * RR_SD


def test_learning_covers_a_heart_cycle(beat: Phantom) -> None:
    # The default 14 contrasted frames (1.87 s at 7.5 frames/s) hold a whole R-R interval.
    assert sum(r in beat.contrast_frames for r in beat.r_wave_frames) >= 2


def test_cardiac_period_in_the_truth(beat: Phantom, small_phantom: Phantom) -> None:
    centroid = _cardiac_part(beat, small_phantom).mean(axis=1)       # (T, 2)
    x = (centroid - centroid.mean(axis=0)) * np.hanning(len(centroid))[:, None]
    n = 16 * len(x)
    power = (np.abs(np.fft.rfft(x, n=n, axis=0)) ** 2).sum(axis=1)
    freq = np.fft.rfftfreq(n, d=DT)
    assert 60.0 * freq[1 + np.argmax(power[1:])] == pytest.approx(HR, rel=0.08)


def test_waveform_is_asymmetric() -> None:
    # Fast systole after the R wave, slower relaxation (70 bpm, one beat of depth 1).
    hb = make_heartbeat(np.random.default_rng(0), heart_rate_bpm=70.0, t_start=0.0,
                        t_end=1.0, t_anchor=0.0)
    t = np.linspace(0.0, hb.r_times[1], 2001, endpoint=False)
    c, twist = hb.evaluate(t)
    c, twist = c / c.max(), twist / twist.max()
    assert c[0] == 0.0 and twist[0] == 0.0
    peak = int(np.argmax(c))
    up = np.flatnonzero(c[:peak] >= 0.1)[0]
    down = peak + np.flatnonzero(c[peak:] <= 0.1)[0]
    assert (t[peak] - t[up]) < 0.7 * (t[down] - t[peak])
    assert t[peak] < 0.45 * hb.r_times[1]
    assert int(np.argmax(twist)) == peak


def test_background_away_from_the_heart_breathes_only(beat: Phantom,
                                                      small_phantom: Phantom) -> None:
    far = beat.heart_weight == 0
    near = (beat.heart_weight == 1) & beat.fov_mask
    assert (far & beat.fov_mask).sum() > 0.2 * beat.fov_mask.sum()
    assert not (far & beat.reference_mask).any()
    # Away from the heart: the breathing field exactly, and the same images.
    np.testing.assert_array_equal(beat.true_displacement[:, far],
                                  small_phantom.true_displacement[:, far])
    es = _end_systole(beat, small_phantom)
    diff = np.abs(beat.frames[es].astype(np.int16) - small_phantom.frames[es])
    assert diff[far & beat.fov_mask].mean() < 0.05
    assert diff[near].mean() > 2.0
    assert beat.rib_displacement_max_px == small_phantom.rib_displacement_max_px


def test_meta_and_truth_carry_the_heartbeat(beat: Phantom, tmp_path) -> None:
    short = make_phantom(seed=2, n_frames=8, n_contrast=4, heart_rate_bpm=90.0)
    out = write_phantom(short, tmp_path / "beat")
    meta = json.loads((out / "meta.json").read_text())
    assert meta["heart_rate_bpm"] == 90.0
    assert meta["r_wave_frames"] == list(short.r_wave_frames)
    truth = load_truth(out)
    assert truth.heart_rate_bpm == 90.0 and truth.r_wave_frames == short.r_wave_frames
    np.testing.assert_array_equal(truth.displacement, short.true_displacement)


def test_beating_on_a_real_style_background() -> None:
    # A textured background (as a real run's before-contrast frames): the truth is that of
    # the same seed without a background, and the texture over the heart beats.
    rng = np.random.default_rng(7)
    tex = cv2.GaussianBlur(rng.standard_normal((512, 512)).astype(np.float32), (0, 0), 5.0)
    frames = np.clip(128.0 + 30.0 * tex / tex.std()
                     + 2.0 * rng.standard_normal((3, 512, 512)), 0, 255).astype(np.uint8)
    kw = {"seed": 4, "realistic": True, "n_frames": 6, "n_contrast": 4, "heart_rate_bpm": 80.0}
    on_bg = make_phantom(background=frames, **kw)
    plain = make_phantom(**kw)
    still = make_phantom(background=frames, **{**kw, "heart_rate_bpm": None})
    np.testing.assert_array_equal(on_bg.true_displacement, plain.true_displacement)
    np.testing.assert_array_equal(on_bg.true_masks, plain.true_masks)
    assert on_bg.r_wave_frames == plain.r_wave_frames and on_bg.real_background
    t = max(range(6), key=lambda i: float(np.abs(on_bg.true_displacement[i]
                                                 - still.true_displacement[i]).max()))
    for i in (t, on_bg.reference):
        assert _iou_of_warped_reference(on_bg, on_bg.true_displacement[i], i) > 0.9
    tubes = on_bg.true_masks[t] | on_bg.reference_mask | on_bg.catheter_mask
    beats = ((on_bg.heart_weight == 1) & on_bg.fov_mask
             & ~(cv2.dilate(tubes.astype(np.uint8), disk(9)) > 0))
    diff = np.abs(on_bg.frames[t].astype(np.int16) - still.frames[t])
    assert diff[beats].mean() > 2.0


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"heart_rate_bpm": 20.0}, r"heart_rate_bpm must be None \(no heartbeat\) or a number in "
                               r"\[30, 180\] \(beats per minute\), got 20\.0"),
    ({"heart_rate_bpm": 200}, r"heart_rate_bpm must be .*got 200"),
    ({"heart_rate_bpm": True}, r"heart_rate_bpm must be .*got True"),
    ({"heart_rate_bpm": "70"}, r"heart_rate_bpm must be .*got '70'"),
    ({"heart_rate_bpm": 70.0, "cardiac_amplitude_mm": 0.0},
     r"cardiac_amplitude_mm must be a number in \[0\.5, 12\] \(mm\), got 0\.0"),
    ({"heart_rate_bpm": 70.0, "cardiac_amplitude_mm": 13}, r"cardiac_amplitude_mm must be"),
    ({"cardiac_amplitude_mm": 4.0}, r"cardiac_amplitude_mm needs heart_rate_bpm"),
])
def test_bad_cardiac_arguments(kwargs: dict, match: str) -> None:
    with pytest.raises(InputError, match=match):
        make_phantom(n_frames=4, n_contrast=3, **kwargs)


def test_the_beat_is_carried_by_the_breathing() -> None:
    # D(p) = C(p) + B(p + C(p)): a constant beat (2, -1) under a linear breathing field.
    ys, xs = np.mgrid[0:32, 0:40].astype(np.float32)
    breathing = np.stack([0.05 * ys, 0.5 + 0.1 * xs], axis=-1)
    beat = np.broadcast_to(np.float32([2.0, -1.0]), breathing.shape).copy()
    d = compose_fields(beat, breathing)
    inner = (slice(2, 30), slice(2, 38))
    expected = np.stack([2.0 + 0.05 * (ys - 1.0), -1.0 + 0.5 + 0.1 * (xs + 2.0)], axis=-1)
    np.testing.assert_allclose(d[inner], expected[inner], atol=1e-5)
    np.testing.assert_array_equal(compose_fields(np.zeros_like(breathing), breathing),
                                  breathing)


def test_still_tissue_beats_the_vessels_not_the_texture(beat: Phantom,
                                                        small_phantom: Phantom) -> None:
    """beating_tissue=False: the same beating truth, but away from the vessels and the
    catheter every frame is the breathing-only phantom's, pixel for pixel."""
    still = make_phantom(seed=0, n_frames=40, n_contrast=14, heart_rate_bpm=HR,
                         beating_tissue=False)
    assert np.array_equal(still.true_displacement, beat.true_displacement)
    assert np.array_equal(still.true_masks, beat.true_masks)
    es = _end_systole(beat, small_phantom)
    near = cv2.dilate((beat.true_masks.any(axis=0) | small_phantom.true_masks.any(axis=0)
                       | beat.catheter_mask).astype(np.uint8), disk(10)) > 0
    heart = (beat.heart_weight > 0.99) & beat.fov_mask & ~near
    assert heart.sum() > 1000
    for t in (es, 39):
        assert np.array_equal(still.frames[t][heart], small_phantom.frames[t][heart]), t
    # With the default the texture over the heart beats: those pixels differ.
    assert not np.array_equal(beat.frames[es][heart], small_phantom.frames[es][heart])


def test_still_tissue_needs_a_heartbeat() -> None:
    with pytest.raises(InputError, match="beating_tissue=False needs heart_rate_bpm"):
        make_phantom(seed=0, n_frames=5, n_contrast=3, beating_tissue=False)
    with pytest.raises(InputError, match="beating_tissue must be True or False"):
        make_phantom(seed=0, n_frames=5, n_contrast=3, heart_rate_bpm=70, beating_tissue=1)
