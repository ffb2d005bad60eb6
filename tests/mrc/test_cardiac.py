"""Tests of mrc/cardiac.py and of the heartbeat the loader carries out of files."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from pydicom.dataset import Dataset
from pydicom.sequence import Sequence as DicomSequence

from mrc.cardiac import (
    CardiacPhase,
    cardiac_phase,
    detect_r_peaks,
    estimate_from_images,
    phase_from_r_waves,
)
from mrc.errors import InputError
from mrc.io import load_sequence
from tests.bad_inputs import dicom_dataset, save_dicom
from tests.conftest import require_shared_data, textured_image

RCA = ("xa-rca-fodicom", "HasFragmentSequence.dcm")


def beating_stack(
    *, n_frames: int = 96, size: int = 256, bpm: float = 72.0, frame_time_ms: float = 33.0,
    seed: int = 0, breath_px: float = 3.0, noise: float = 8.0, amplitude: float = 0.12,
) -> tuple[np.ndarray, float, np.ndarray]:
    """A textured image warped by a periodic cardiac contraction, plus breathing and noise.

    The contraction (fast systole over the first 35 % of the cycle, slow diastole) scales
    a Gaussian region about the centre by up to `amplitude`; breathing shifts the whole
    image by ``breath_px * sin(2 pi t / 4 s)`` rows. Returns the frames (T, size, size)
    uint8, the true period in frames and the true R-wave positions (cycle starts).
    """
    rng = np.random.default_rng(seed)
    tex = textured_image(size, seed=seed, sigma=6.0).astype(np.float32)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    c = size / 2.0
    period = 60000.0 / bpm / frame_time_ms
    t = np.arange(n_frames)
    ph = np.mod(t / period + 0.3, 1.0)
    g = np.where(ph < 0.35, np.sin(np.pi / 2 * ph / 0.35), np.cos(np.pi / 2 * (ph - 0.35) / 0.65))
    g = g**2
    breath = breath_px * np.sin(2 * np.pi * t * frame_time_ms / 4000.0)
    weight = np.exp(-((xx - c) ** 2 + (yy - c) ** 2) / (0.35 * size) ** 2)
    out = np.empty((n_frames, size, size), np.uint8)
    for i in range(n_frames):
        s = amplitude * g[i] * weight
        mx = (c + (xx - c) * (1 + s)).astype(np.float32)
        my = (c + (yy - c) * (1 + s) - breath[i]).astype(np.float32)
        img = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        out[i] = np.clip(img + rng.normal(0.0, noise, img.shape), 0, 255).astype(np.uint8)
    starts = (np.arange(-1, n_frames / period + 1) - 0.3) * period
    return out, period, starts[(starts >= 0) & (starts < n_frames)]


def _circular_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a - b| on the unit circle of phases, in cycles (0..0.5)."""
    return np.abs(np.angle(np.exp(2j * np.pi * (a - b)))) / (2 * np.pi)


# --------------------------------------------------------------------------- R waves


def test_phase_is_linear_between_r_waves_and_extrapolated_with_the_median() -> None:
    phase = phase_from_r_waves([2, 6, 12], 14)
    np.testing.assert_allclose(phase[2:7], [0, 0.25, 0.5, 0.75, 0])
    np.testing.assert_allclose(phase[6:13], [0, 1 / 6, 2 / 6, 3 / 6, 4 / 6, 5 / 6, 0])
    # Median R-R = 5 frames (intervals 4 and 6) outside the first and last R waves.
    np.testing.assert_allclose(phase[:2], [0.6, 0.8])
    np.testing.assert_allclose(phase[13], 0.2)
    assert np.all((phase >= 0) & (phase < 1))


def test_single_r_wave_needs_a_period() -> None:
    alone = phase_from_r_waves([3], 6)
    assert alone[3] == 0 and np.isnan(np.delete(alone, 3)).all()
    np.testing.assert_allclose(phase_from_r_waves([3], 6, period_frames=4.0),
                               [0.25, 0.5, 0.75, 0, 0.25, 0.5])
    assert np.isnan(phase_from_r_waves([], 4)).all()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"r_waves": [1, math.nan], "n_frames": 4}, "finite"),
        ({"r_waves": [1], "n_frames": 0}, "n_frames"),
        ({"r_waves": [1], "n_frames": 4, "period_frames": -1.0}, "period_frames"),
    ],
)
def test_phase_from_r_waves_validates(kwargs: dict, match: str) -> None:
    with pytest.raises(InputError, match=match):
        phase_from_r_waves(**kwargs)


def test_r_wave_pointer_is_read_one_based(tmp_path: Path) -> None:
    frames = np.zeros((10, 8, 8), np.uint8)
    # Frame numbers 1 (the first frame), 5 and 10 (the last); 0 and 11 are no frames.
    ds = dicom_dataset(frames, FrameTime=50.0, RWavePointer=[0, 1, 5, 10, 11])
    seq = load_sequence(save_dicom(ds, tmp_path / "rw.dcm"))
    assert seq.metadata["r_wave_frames"] == [0, 4, 9]
    cp = cardiac_phase(seq)
    assert cp.source == "dicom-r-wave" and cp.r_waves == (0.0, 4.0, 9.0)
    assert cp.period_frames == 4.5 and cp.period_ms(seq.frame_time_ms) == 225.0
    assert "(0028,6040)" in cp.note and "225 ms" in cp.note


def test_rca_file_r_waves_and_identifiers_stay_out() -> None:
    seq = load_sequence(require_shared_data(*RCA))
    # (0028,6040) = 20, 53, 77 (1-based frame numbers).
    assert seq.metadata["r_wave_frames"] == [19, 52, 76]
    assert "identifiers" not in seq.metadata
    cp = cardiac_phase(seq, mode="dicom")
    assert cp.source == "dicom-r-wave" and cp.period_frames == 28.5
    assert cp.phase[19] == 0 and cp.phase[52] == 0 and cp.phase[76] == 0
    assert cp.phase[36] == pytest.approx(17 / 33)


def test_without_heartbeat_auto_falls_back_to_the_images(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    frames = rng.integers(90, 110, (40, 16, 16), dtype=np.uint8)
    seq = load_sequence(save_dicom(dicom_dataset(frames, FrameTime=33.0), tmp_path / "no.dcm"))
    assert "r_wave_frames" not in seq.metadata and "ecg_r_wave_frames" not in seq.metadata
    cp = cardiac_phase(seq)
    assert cp.source == "none" and not cp.has_heartbeat and np.isnan(cp.phase).all()
    with pytest.raises(InputError, match=r"\(0028,6040\).*\(5400,0100\)"):
        cardiac_phase(seq, mode="dicom")


def test_mode_validation_and_off() -> None:
    frames = np.zeros((4, 8, 8), np.uint8)
    with pytest.raises(InputError, match=r"cardiac_phase: mode .*'auto'.*got 'ecg'"):
        cardiac_phase(frames, mode="ecg")
    off = cardiac_phase(frames, mode="off", metadata={"r_wave_frames": [0, 2]})
    assert off.source == "off" and np.isnan(off.phase).all() and not off.has_heartbeat


def test_phantom_meta_json_heartbeat(tmp_path: Path) -> None:
    folder = tmp_path / "beat"
    folder.mkdir()
    for i in range(12):
        cv2.imwrite(str(folder / f"frame_{i:04d}.png"), np.full((16, 16), 100, np.uint8))
    cv2.imwrite(str(folder / "mask.png"), np.zeros((16, 16), np.uint8))
    meta = {"format": "mrc-phantom", "frame_time_ms": 100.0, "reference": 0,
            "contrast_frames": [0, 1], "r_wave_frames": [1, 6, 11], "heart_rate_bpm": 120.0}
    (folder / "meta.json").write_text(json.dumps(meta))
    seq = load_sequence(folder)
    assert seq.metadata["r_wave_frames"] == [1, 6, 11]
    assert seq.metadata["heart_rate_bpm"] == 120.0
    cp = cardiac_phase(seq)
    assert cp.source == "phantom" and cp.period_frames == 5.0
    assert cp.heart_rate_bpm(seq.frame_time_ms) == pytest.approx(120.0)
    meta["r_wave_frames"] = [1, 12]
    (folder / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match="r_wave_frames"):
        load_sequence(folder)


# --------------------------------------------------------------------------- ECG


def _ecg(n: int, fs: float, r_times_ms: list[float], rng: np.random.Generator) -> np.ndarray:
    t = np.arange(n) * 1000.0 / fs
    x = 150 * np.sin(2 * np.pi * t / 3000.0) + rng.normal(0, 15, n)  # baseline wander
    for r in r_times_ms:
        x += 1000 * np.exp(-0.5 * ((t - r) / 8.0) ** 2)  # QRS
        x -= 250 * np.exp(-0.5 * ((t - r - 30) / 10.0) ** 2)  # S
        x += 300 * np.exp(-0.5 * ((t - r - 250) / 40.0) ** 2)  # T wave
    return np.round(x).astype(np.int16)


def test_detect_r_peaks_on_a_synthetic_lead() -> None:
    rng = np.random.default_rng(1)
    truth = [300.0, 1100.0, 1850.0, 2700.0]
    peaks = detect_r_peaks(_ecg(1500, 500.0, truth, rng), 500.0) * 2.0  # samples to ms
    np.testing.assert_allclose(peaks, truth, atol=3.0)
    inverted = detect_r_peaks(-_ecg(1500, 500.0, truth, rng).astype(np.float64), 500.0) * 2.0
    np.testing.assert_allclose(inverted, truth, atol=3.0)


def _ecg_file(tmp_path: Path, *, offset_ms: float, label: str = "ECG") -> Path:
    """A 40-frame XA (50 ms frames) with an ECG whose R peaks fall on frames 3, 19, 35.

    The ECG (500 Hz) starts `offset_ms` after the first frame ((0018,1068)).
    """
    rng = np.random.default_rng(2)
    fs, n = 500.0, 1400
    r_frames = [3.0, 19.0, 35.0]
    r_times = [f * 50.0 - offset_ms for f in r_frames]  # on the ECG's own clock
    group = Dataset()
    group.MultiplexGroupTimeOffset = offset_ms
    group.WaveformOriginality = "ORIGINAL"
    group.NumberOfWaveformChannels = 1
    group.NumberOfWaveformSamples = n
    group.SamplingFrequency = fs
    group.MultiplexGroupLabel = label
    channel = Dataset()
    source = Dataset()
    source.CodeValue = "5.6.3-9-1"
    source.CodingSchemeDesignator = "SCPECG"
    source.CodeMeaning = "Lead I (Einthoven)" if label == "ECG" else "Pressure"
    channel.ChannelSourceSequence = DicomSequence([source])
    channel.WaveformBitsStored = 16
    group.ChannelDefinitionSequence = DicomSequence([channel])
    group.WaveformBitsAllocated = 16
    group.WaveformSampleInterpretation = "SS"
    group.WaveformData = _ecg(n, fs, r_times, rng).tobytes()
    frames = np.zeros((40, 8, 8), np.uint8)
    ds = dicom_dataset(frames, FrameTime=50.0)
    ds.WaveformSequence = DicomSequence([group])
    return save_dicom(ds, tmp_path / f"ecg{offset_ms:+.0f}{label}.dcm")


@pytest.mark.parametrize("offset_ms", [0.0, -120.0])
def test_ecg_waveform_r_peaks_map_to_frames(tmp_path: Path, offset_ms: float) -> None:
    seq = load_sequence(_ecg_file(tmp_path, offset_ms=offset_ms))
    np.testing.assert_allclose(seq.metadata["ecg_r_wave_frames"], [3.0, 19.0, 35.0], atol=0.1)
    cp = cardiac_phase(seq, mode="dicom")
    assert cp.source == "dicom-ecg" and cp.period_frames == pytest.approx(16.0, abs=0.1)
    assert "(5400,0100)" in cp.note
    assert cp.phase[11] == pytest.approx(0.5, abs=0.01)


def test_non_ecg_waveform_is_ignored(tmp_path: Path) -> None:
    seq = load_sequence(_ecg_file(tmp_path, offset_ms=0.0, label="PRESSURE"))
    assert "ecg_r_wave_frames" not in seq.metadata


# --------------------------------------------------------------------------- images


def test_image_period_within_ten_percent_on_a_beating_stack() -> None:
    frames, period, starts = beating_stack()
    cp = estimate_from_images(frames, frame_time_ms=33.0)
    assert cp.source == "image" and cp.has_heartbeat
    assert abs(cp.period_frames - period) <= 0.1 * period
    assert "72 bpm" in cp.note or "73 bpm" in cp.note or "71 bpm" in cp.note
    # The image phase is the true phase up to a constant offset.
    truth = phase_from_r_waves(starts, frames.shape[0])
    d = np.angle(np.exp(2j * np.pi * (cp.phase - truth)))
    offset = np.angle(np.mean(np.exp(1j * d))) / (2 * np.pi)
    # Measured 0.12 of a cycle: on this stack one beat's systolic landmark is misplaced
    # (docs/CARDIAC.md, Limits); the phantom test below holds it to 0.1.
    assert np.median(_circular_error(cp.phase - offset, truth)) < 0.15


def test_image_estimate_of_a_faster_heart() -> None:
    frames, period, _ = beating_stack(bpm=100.0, seed=3)
    cp = cardiac_phase(frames, mode="image", frame_time_ms=33.0)
    assert abs(cp.period_frames - period) <= 0.1 * period


def test_image_period_within_ten_percent_on_a_beating_phantom() -> None:
    from mrc.phantom import make_phantom

    ph = make_phantom(seed=1, heart_rate_bpm=90.0, n_frames=40)
    r = np.asarray(ph.r_wave_frames, np.float64)
    true_period = (r[-1] - r[0]) / (r.size - 1)
    cp = cardiac_phase(ph.frames, mode="image", frame_time_ms=ph.frame_time_ms,
                       fov_mask=ph.fov_mask)
    assert cp.source == "image" and cp.has_heartbeat
    assert abs(cp.period_frames - true_period) <= 0.1 * true_period
    # The image phase is the true phase up to a constant offset (systole after the R wave).
    truth = phase_from_r_waves(r, 40)
    offset = np.angle(np.mean(np.exp(2j * np.pi * (cp.phase - truth)))) / (2 * np.pi)
    assert np.median(_circular_error(cp.phase - offset, truth)) < 0.1


@pytest.mark.parametrize("realistic", [False, True])
def test_respiratory_phantom_has_no_heartbeat(realistic: bool) -> None:
    from mrc.phantom import make_phantom

    ph = make_phantom(seed=1 if realistic else 0, realistic=realistic)
    cp = cardiac_phase(ph.frames, frame_time_ms=ph.frame_time_ms, fov_mask=ph.fov_mask)
    assert cp.source == "none" and not cp.has_heartbeat
    assert np.isnan(cp.phase).all() and math.isnan(cp.period_frames)
    assert "no heartbeat" in cp.note


def test_too_short_run_says_so() -> None:
    frames, _, _ = beating_stack(n_frames=12, size=64)
    cp = estimate_from_images(frames)
    assert cp.source == "none" and "too few" in cp.note and "33 ms assumed" in cp.note


def test_rca_image_estimate_agrees_with_the_r_wave_pointer() -> None:
    seq = load_sequence(require_shared_data(*RCA))
    image = cardiac_phase(seq, mode="image")
    assert image.source == "image"
    # The pointer's two intervals are 33 and 24 frames (median 28.5).
    assert abs(image.period_frames - 28.5) <= 0.1 * 28.5
    # The systolic landmarks of its last two beats fall within 2 frames of the R waves at
    # frames 52 and 76 (the first beat is missed: the first frames move most).
    for r in (52, 76):
        assert min(abs(v - r) for v in image.r_waves) <= 2.0


def test_fov_mask_is_checked() -> None:
    frames = np.zeros((40, 16, 16), np.uint8)
    with pytest.raises(InputError, match="fov_mask"):
        estimate_from_images(frames, fov_mask=np.zeros((8, 8), bool))
    with pytest.raises(InputError, match="fov_mask: no"):
        estimate_from_images(frames, fov_mask=np.zeros((16, 16), bool))


def test_cardiac_phase_is_frozen_plain_data() -> None:
    cp = CardiacPhase(np.zeros(2), (0.0,), 2.0, "image", "n")
    with pytest.raises(AttributeError):
        cp.source = "none"  # type: ignore[misc]


def test_an_in_memory_phantom_states_its_heartbeat_as_its_folder_does():
    """A Phantom object (not a Sequence: no metadata) gives its R waves, and a breathing
    one says it has none, as its folder's meta.json would; before, its frames were read
    as a 0-d array and the call failed."""
    from mrc.phantom import make_phantom

    beating = make_phantom(seed=0, n_frames=24, n_contrast=10, heart_rate_bpm=72.0)
    heart = cardiac_phase(beating)
    assert heart.source == "phantom" and heart.has_heartbeat
    assert heart.r_waves == tuple(float(r) for r in beating.r_wave_frames)
    r = [round(v) for v in beating.r_wave_frames]
    np.testing.assert_allclose(heart.phase[r], 0.0, atol=0.05)  # phase 0 at each R wave
    breathing = make_phantom(seed=0, n_frames=24, n_contrast=10)
    heart = cardiac_phase(breathing)
    assert heart.source == "none" and not heart.has_heartbeat
    assert "breathing-only" in heart.note
