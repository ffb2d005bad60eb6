"""Tests of mrc.io: DICOM (real and written here), videos, images, arrays, phantoms, errors."""

from __future__ import annotations

import json
import logging
import os
import tempfile
import warnings
from pathlib import Path

import cv2
import numpy as np
import pydicom
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydicom.dataset import Dataset
from pydicom.sequence import Sequence as DicomSequence
from pydicom.uid import (
    UID,
    CTImageStorage,
    EnhancedXAImageStorage,
    RLELossless,
    XRayRadiofluoroscopicImageStorage,
)

from mrc.errors import InputError, SequenceError
from mrc.fov import detect_field_of_view
from mrc.io import (
    Sequence,
    check_mask,
    deidentified_metadata,
    load_mask,
    load_sequence,
    to_display_uint8,
    to_tracking_uint8,
)
from tests.bad_inputs import (
    dicom_dataset,
    jpeg_baseline_dicom,
    mutate,
    png_folder_colour,
    png_folder_two_sizes,
    random_frames,
    save_dicom,
)

REAL_XA = Path("/work/shared/data/xa/XA-MONO2-8-12x-catheter.dcm")
HTJ2K_LOSSLESS = UID("1.2.840.10008.1.2.4.201")


# --------------------------------------------------------------------------- builders


# The DICOM builders are shared with the bad-input corpus (tests/bad_inputs.py).
_frames = random_frames
_dataset = dicom_dataset
_save = save_dicom


# --------------------------------------------------------------------------- real file


def _need_real() -> None:
    if not REAL_XA.is_file():
        pytest.skip(f"real XA sample absent ({REAL_XA}); /work/shared/data not mounted")


def test_real_xa_file_reads_as_documented() -> None:
    _need_real()
    seq = load_sequence(REAL_XA)
    assert isinstance(seq, Sequence)
    assert seq.frames.shape == (12, 512, 512)
    assert seq.frames.dtype == np.uint8
    assert seq.frame_time_ms == 33.0
    assert seq.pixel_spacing_mm is None
    assert seq.spacing_source == "none"
    assert seq.bits_stored == 8
    assert seq.name == "XA-MONO2-8-12x-catheter"
    assert seq.metadata["Modality"] == "XA"
    assert seq.metadata["SOPClassName"] == "X-Ray Angiographic Image Storage"
    assert "JPEG Lossless" in seq.metadata["TransferSyntaxName"]
    assert "InstitutionName" not in seq.metadata
    assert "Community Hospital" not in repr(seq.metadata)
    assert seq.reference is None and seq.mask is None and seq.fov_mask is None

    with_mm = load_sequence(REAL_XA, pixel_mm=0.3)
    assert with_mm.pixel_spacing_mm == 0.3
    assert with_mm.spacing_source == "--pixel-mm"


def test_real_xa_tracks_with_lucas_kanade_inside_fov() -> None:
    _need_real()
    seq = load_sequence(REAL_XA)
    frames = seq.tracking_frames()
    fov = detect_field_of_view(seq.frames)
    f0, f1 = frames[0], frames[1]
    pts = cv2.goodFeaturesToTrack(f0, 200, 0.3, 10, mask=fov.astype(np.uint8) * 255, blockSize=7)
    assert pts is not None and len(pts) >= 20
    lk = {"winSize": (21, 21), "maxLevel": 2}
    fwd, st1, _ = cv2.calcOpticalFlowPyrLK(f0, f1, pts, None, **lk)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(f1, f0, fwd, None, **lk)
    fb = np.linalg.norm((back - pts).reshape(-1, 2), axis=1)
    tracked = (st1.ravel() == 1) & (st2.ravel() == 1)
    assert tracked.mean() > 0.8
    # Real cardiac cine: faint texture and local heart motion. Most corners come back to
    # within a fraction of a pixel; a minority on edges (aperture problem) do not.
    assert np.median(fb[tracked]) < 0.5
    assert (tracked & (fb < 1.0)).mean() > 0.6


# --------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("compressed", [False, True], ids=["native", "rle"])
@pytest.mark.parametrize("bits", [8, 12], ids=["8bit", "12in16bit"])
def test_multiframe_round_trip_exact(tmp_path: Path, compressed: bool, bits: int) -> None:
    arr = _frames(4, 24, 18, bits=bits, seed=bits)
    ds = _dataset(arr, bits_stored=bits, FrameTime="40")
    if compressed:
        ds.compress(RLELossless, arr)
    path = _save(ds, tmp_path / "cine.dcm")
    seq = load_sequence(path)
    assert seq.frames.dtype == arr.dtype
    assert seq.bits_stored == bits
    np.testing.assert_array_equal(seq.frames, arr)
    assert seq.frame_time_ms == 40.0
    assert seq.metadata["TransferSyntaxName"] == (
        "RLE Lossless" if compressed else "Explicit VR Little Endian"
    )


def test_radiofluoroscopic_sop_class(tmp_path: Path) -> None:
    arr = _frames(2)
    path = _save(
        _dataset(arr, sop=XRayRadiofluoroscopicImageStorage, modality="RF"), tmp_path / "rf"
    )
    seq = load_sequence(path)
    np.testing.assert_array_equal(seq.frames, arr)
    assert seq.metadata["SOPClassName"] == "X-Ray Radiofluoroscopic Image Storage"


def test_single_frame_object_is_one_frame(tmp_path: Path) -> None:
    arr = _frames(1)[0]
    path = _save(_dataset(arr), tmp_path / "one.dcm")
    seq = load_sequence(path)
    assert seq.frames.shape == (1, *arr.shape)


def test_monochrome1_is_inverted_with_window(tmp_path: Path) -> None:
    arr = _frames(2, bits=12)
    ds = _dataset(
        arr, bits_stored=12, photometric="MONOCHROME1", WindowCenter="1000", WindowWidth="400"
    )
    seq = load_sequence(_save(ds, tmp_path / "m1.dcm"))
    np.testing.assert_array_equal(seq.frames, 4095 - arr)
    assert seq.frames.dtype == np.uint16
    assert seq.window == (3095.0, 400.0)
    assert "MONOCHROME1 inverted" in seq.metadata["pixel_processing"]


def test_rescale_gives_float32(tmp_path: Path) -> None:
    arr = _frames(2, bits=12)
    ds = _dataset(arr, bits_stored=12, RescaleSlope="2", RescaleIntercept="-100")
    seq = load_sequence(_save(ds, tmp_path / "r.dcm"))
    assert seq.frames.dtype == np.float32
    np.testing.assert_array_equal(seq.frames, arr.astype(np.float32) * 2 - 100)


def test_window_is_kept_and_dataset_not_mutated(tmp_path: Path) -> None:
    arr = _frames(2, bits=12)
    ds = _dataset(arr, bits_stored=12, WindowCenter=["2048", "1000"], WindowWidth=["4096", "50"])
    seq = load_sequence(_save(ds, tmp_path / "w.dcm"))
    assert seq.window == (2048.0, 4096.0)
    disp = seq.display_frames()
    assert disp.dtype == np.uint8 and disp.shape == arr.shape
    np.testing.assert_array_equal(seq.frames, arr)


@pytest.mark.parametrize(
    ("elements", "expected", "source"),
    [
        (
            {
                "ImagerPixelSpacing": ["0.2", "0.2"],
                "EstimatedRadiographicMagnificationFactor": "1.25",
            },
            0.16,
            "(0018,1164) ImagerPixelSpacing corrected by (0018,1114) "
            "EstimatedRadiographicMagnificationFactor",
        ),
        ({"PixelSpacing": ["0.3", "0.3"]}, 0.3, "(0028,0030) PixelSpacing"),
        (
            {"ImagerPixelSpacing": ["0.2", "0.2"], "PixelSpacing": ["0.15", "0.15"]},
            0.15,
            "(0028,0030) PixelSpacing",
        ),
        (
            {
                "ImagerPixelSpacing": ["0.2", "0.2"],
                "DistanceSourceToDetector": "1000",
                "DistanceSourceToPatient": "750",
            },
            0.15,
            "(0018,1164) ImagerPixelSpacing corrected by (0018,1111) DistanceSourceToPatient / "
            "(0018,1110) DistanceSourceToDetector",
        ),
        (
            {"ImagerPixelSpacing": ["0.2", "0.2"]},
            0.2,
            "(0018,1164) ImagerPixelSpacing (detector plane, no magnification)",
        ),
        ({}, None, "none"),
    ],
    ids=["ips-mag", "ps", "ps-over-ips", "ips-sid-sod", "ips-only", "none"],
)
def test_pixel_spacing_order(
    tmp_path: Path, elements: dict, expected: float | None, source: str
) -> None:
    seq = load_sequence(_save(_dataset(_frames(2), **elements), tmp_path / "s.dcm"))
    if expected is None:
        assert seq.pixel_spacing_mm is None
    else:
        assert seq.pixel_spacing_mm == pytest.approx(expected)
    assert seq.spacing_source == source


def test_non_square_spacing_uses_mean_and_records_both(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    ds = _dataset(_frames(2), PixelSpacing=["0.2", "0.3"])
    with caplog.at_level(logging.WARNING, logger="mrc.io"):
        seq = load_sequence(_save(ds, tmp_path / "ns.dcm"))
    assert seq.pixel_spacing_mm == pytest.approx(0.25)
    assert seq.metadata["pixel_spacing_row_col_mm"] == [0.2, 0.3]
    assert "non-square" in caplog.text


def test_file_spacing_wins_over_pixel_mm(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    path = _save(_dataset(_frames(2), PixelSpacing=["0.3", "0.3"]), tmp_path / "c.dcm")
    with caplog.at_level(logging.WARNING, logger="mrc.io"):
        seq = load_sequence(path, pixel_mm=0.5)
    assert seq.pixel_spacing_mm == pytest.approx(0.3)
    assert seq.spacing_source == "(0028,0030) PixelSpacing"
    assert "--pixel-mm 0.5 mm ignored" in caplog.text


@pytest.mark.parametrize("bad", [0, -1.0, float("nan"), "abc"])
def test_bad_pixel_mm(tmp_path: Path, bad: object) -> None:
    with pytest.raises(InputError, match="pixel_mm must be"):
        load_sequence(tmp_path, pixel_mm=bad)  # type: ignore[arg-type]


def test_a_dicomweb_address_is_refused_naming_open_sequence() -> None:
    # mrc.io reads local paths only; the dispatch to mrc.pacs is mrc.sources'
    with pytest.raises(InputError, match=r"path: a dicomweb: series address.*"
                                         r"mrc\.sources\.open_sequence"):
        load_sequence("dicomweb:http://127.0.0.1:9/dicom-web/studies/1.2/series/1.2.3")


@pytest.mark.parametrize(
    ("elements", "expected"),
    [
        ({"FrameTime": "33.3"}, 33.3),
        ({"FrameTimeVector": ["0", "30", "40", "50"]}, [0.0, 30.0, 70.0, 120.0]),
        ({"CineRate": "25"}, 40.0),
        ({"RecommendedDisplayFrameRate": "10"}, 100.0),
        ({"FrameTime": "20", "CineRate": "25"}, 20.0),
        ({}, None),
    ],
    ids=["frame-time", "vector", "cine-rate", "display-rate", "frame-time-first", "none"],
)
def test_frame_time_sources(tmp_path: Path, elements: dict, expected: object) -> None:
    seq = load_sequence(_save(_dataset(_frames(4), **elements), tmp_path / "t.dcm"))
    if isinstance(expected, list):
        assert isinstance(seq.frame_time_ms, np.ndarray)
        assert seq.frame_time_ms.dtype == np.float64
        np.testing.assert_allclose(seq.frame_time_ms, expected)
        np.testing.assert_allclose(seq.timestamps_ms(), expected)
    elif expected is None:
        assert seq.frame_time_ms is None and seq.timestamps_ms() is None
    else:
        assert seq.frame_time_ms == pytest.approx(expected)
        np.testing.assert_allclose(seq.timestamps_ms(), np.arange(4) * expected)


def test_enhanced_xa_functional_groups(tmp_path: Path) -> None:
    arr = _frames(3, bits=12)
    ds = _dataset(arr, bits_stored=12, sop=EnhancedXAImageStorage)
    measures = Dataset()
    measures.PixelSpacing = ["0.25", "0.25"]
    shared = Dataset()
    shared.PixelMeasuresSequence = DicomSequence([measures])
    ds.SharedFunctionalGroupsSequence = DicomSequence([shared])
    per_frame = []
    for i in range(3):
        content = Dataset()
        content.FrameReferenceDateTime = f"20240101120000.{i * 66000:06d}"
        item = Dataset()
        item.FrameContentSequence = DicomSequence([content])
        per_frame.append(item)
    ds.PerFrameFunctionalGroupsSequence = DicomSequence(per_frame)
    seq = load_sequence(_save(ds, tmp_path / "exa.dcm"))
    np.testing.assert_array_equal(seq.frames, arr)
    assert seq.pixel_spacing_mm == pytest.approx(0.25)
    assert seq.spacing_source == (
        "(0028,0030) PixelSpacing in SharedFunctionalGroupsSequence > PixelMeasuresSequence"
    )
    np.testing.assert_allclose(seq.frame_time_ms, [0.0, 66.0, 132.0])
    assert seq.metadata["SOPClassName"] == "Enhanced XA Image Storage"


def test_single_frame_series_sorted_by_instance_number(tmp_path: Path) -> None:
    arr = _frames(5, bits=16)
    folder = tmp_path / "series"
    folder.mkdir()
    order = [3, 0, 4, 1, 2]
    for k, i in enumerate(order):
        ds = _dataset(arr[i], InstanceNumber=i + 1, ContentTime=f"1200{i:02d}.000")
        _save(ds, folder / f"IMG{k:03d}")  # no extension: recognised by the DICM preamble
    seq = load_sequence(folder)
    np.testing.assert_array_equal(seq.frames, arr)
    assert seq.name == "series"
    assert seq.metadata["format"] == "dicom-series"
    np.testing.assert_allclose(seq.frame_time_ms, np.arange(5) * 1000.0)


# --------------------------------------------------------------------------- identifiers


def test_identifiers_never_leak(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    secrets = ("Doe^Jane", "12345", "General Hospital", "Dr^Who", "ACC987")
    ds = _dataset(
        _frames(2),
        PatientName="Doe^Jane",
        PatientID="12345",
        InstitutionName="General Hospital",
        ReferringPhysicianName="Dr^Who",
        AccessionNumber="ACC987",
        StudyDate="20240101",
    )
    path = _save(ds, tmp_path / "anon.dcm")
    with caplog.at_level(logging.DEBUG):
        seq = load_sequence(path)
    text = repr(seq.metadata) + seq.name + repr(seq) + caplog.text
    for secret in secrets:
        assert secret not in text
    assert "20240101" not in repr(seq.metadata)
    assert "identifiers" not in seq.metadata
    direct = deidentified_metadata(pydicom.dcmread(path))
    assert all(s not in repr(direct) for s in secrets)

    opted = load_sequence(path, keep_identifiers=True)
    ids = opted.metadata["identifiers"]
    assert ids["PatientName"] == "Doe^Jane"
    assert ids["PatientID"] == "12345"
    assert ids["InstitutionName"] == "General Hospital"
    assert ids["StudyDate"] == "20240101"


def test_malformed_values_are_logged_redacted(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    ds = _dataset(_frames(2))
    ds.PatientName = "Doe^Jane"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pydicom warns on writing the invalid UID, as wanted
        ds.add_new(0x00200052, "UI", "Doe^Jane.999.1")  # an invalid UID quoting the name
        path = _save(ds, tmp_path / "bad_uid.dcm")
    caplog.clear()  # pydicom logged the value while writing; only reading is under test
    with caplog.at_level(logging.DEBUG):
        seq = load_sequence(path)
    assert seq.frames.shape[0] == 2
    assert "Doe^Jane" not in caplog.text


# --------------------------------------------------------------------------- other formats


def test_video_avi_mjpg(tmp_path: Path) -> None:
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (64, 48), True)
    assert writer.isOpened()
    yy, xx = np.mgrid[0:48, 0:64]
    for i in range(6):
        grey = ((xx * 3 + yy * 2 + i * 10) % 256).astype(np.uint8)
        writer.write(cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR))
    writer.release()
    seq = load_sequence(path)
    assert seq.frames.shape == (6, 48, 64)
    assert seq.frames.dtype == np.uint8
    assert seq.frame_time_ms == pytest.approx(40.0)
    assert seq.name == "clip"
    assert seq.spacing_source == "none"


@pytest.mark.parametrize("ext", [".png", ".tif"])
@pytest.mark.parametrize("bits", [8, 16])
def test_image_folder_natural_order(tmp_path: Path, ext: str, bits: int) -> None:
    arr = _frames(11, bits=bits, seed=bits)
    folder = tmp_path / "imgs"
    folder.mkdir()
    for i in range(11):
        assert cv2.imwrite(str(folder / f"f{i}{ext}"), arr[i])  # f2 before f10 (natural)
    seq = load_sequence(folder, pixel_mm=0.2)
    assert seq.frames.dtype == arr.dtype
    np.testing.assert_array_equal(seq.frames, arr)
    assert seq.bits_stored == bits
    assert (seq.pixel_spacing_mm, seq.spacing_source) == (0.2, "--pixel-mm")


def test_grey_png_saved_as_colour_is_accepted(tmp_path: Path) -> None:
    arr = _frames(2)
    folder = tmp_path / "rgb"
    folder.mkdir()
    for i in range(2):
        cv2.imwrite(str(folder / f"{i}.png"), cv2.cvtColor(arr[i], cv2.COLOR_GRAY2BGR))
    np.testing.assert_array_equal(load_sequence(folder).frames, arr)


def test_npy_and_npz(tmp_path: Path) -> None:
    arr = _frames(3, bits=16)
    np.save(tmp_path / "a.npy", arr)
    np.savez(tmp_path / "b.npz", frames=arr, other=np.zeros(3))
    np.savez(tmp_path / "c.npz", arr.astype(np.float32))
    np.testing.assert_array_equal(load_sequence(tmp_path / "a.npy").frames, arr)
    np.testing.assert_array_equal(load_sequence(tmp_path / "b.npz").frames, arr)
    c = load_sequence(tmp_path / "c.npz")
    assert c.frames.dtype == np.float32
    np.testing.assert_array_equal(c.frames, arr.astype(np.float32))


def _write_phantom(
    folder: Path, *, fov: bool = True, size: tuple[int, int] = (32, 40)
) -> np.ndarray:
    folder.mkdir()
    arr = _frames(4, *size)
    for i in range(4):
        cv2.imwrite(str(folder / f"frame_{i:04d}.png"), arr[i])
    mask = np.zeros(size, np.uint8)
    mask[10:20, 5:30] = 255
    cv2.imwrite(str(folder / "mask.png"), mask)
    if fov:
        cv2.imwrite(str(folder / "fov.png"), np.full(size, 255, np.uint8))
    meta = {
        "format": "mrc-phantom",
        "version": 1,
        "pixel_spacing_mm": 0.25,
        "frame_time_ms": 66.7,
        "reference": 1,
        "contrast_frames": [0, 1, 2],
        "seed": 3,
    }
    (folder / "meta.json").write_text(json.dumps(meta))
    return arr


def test_phantom_folder(tmp_path: Path) -> None:
    arr = _write_phantom(tmp_path / "ph")
    seq = load_sequence(tmp_path / "ph", pixel_mm=0.25)
    np.testing.assert_array_equal(seq.frames, arr)
    assert (seq.pixel_spacing_mm, seq.spacing_source) == (0.25, "meta.json")
    assert seq.frame_time_ms == pytest.approx(66.7)
    assert seq.reference == 1 and seq.contrast_frames == (0, 1, 2)
    assert seq.mask is not None and seq.mask.dtype == bool and seq.mask.sum() == 250
    assert seq.fov_mask is not None and seq.fov_mask.all()


def test_display_and_tracking_use_one_window() -> None:
    arr = np.zeros((2, 4, 4), np.uint16)
    arr[0] = 1000
    arr[1] = 3000
    track = to_tracking_uint8(arr)
    assert track[0].max() == 0 and track[1].min() == 255
    disp = to_display_uint8(arr, None)
    assert disp[0].max() == 0 and disp[1].min() == 255
    u8 = _frames(2)
    assert to_tracking_uint8(u8) is u8
    assert to_display_uint8(np.full((1, 2, 2), 7.0), None).shape == (1, 2, 2)


def test_check_and_load_mask(tmp_path: Path) -> None:
    with pytest.raises(
        SequenceError, match=r"mask shape \(3, 3\) differs from the frames' \(4, 5\)"
    ):
        check_mask(np.ones((3, 3)), (2, 4, 5), source="m.png")
    assert check_mask(np.eye(3, dtype=np.uint8), (3, 3)).sum() == 3
    m = np.zeros((4, 5), np.uint8)
    cv2.imwrite(str(tmp_path / "empty.png"), m)
    with pytest.raises(SequenceError, match=r"empty\.png: mask is empty"):
        load_mask(tmp_path / "empty.png", (4, 5))
    m[1, 2] = 255
    cv2.imwrite(str(tmp_path / "m.png"), m)
    assert load_mask(tmp_path / "m.png", (9, 4, 5)).sum() == 1
    with pytest.raises(SequenceError, match="differs"):
        load_mask(tmp_path / "m.png", (5, 5))
    with pytest.raises(SequenceError, match="does not exist"):
        load_mask(tmp_path / "nope.png", (5, 5))


# --------------------------------------------------------------------------- bad inputs


def _bad_not_dicom(tmp: Path) -> Path:
    p = tmp / "notes.xyz"
    p.write_text("hello, not an image\n" * 20)
    return p


def _bad_no_pixels(tmp: Path) -> Path:
    ds = _dataset(None)
    ds.SOPClassUID = ds.file_meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.88.11"
    return _save(ds, tmp / "report.dcm")


def _bad_colour(tmp: Path) -> Path:
    rgb = np.zeros((2, 8, 8, 3), np.uint8)
    return _save(_dataset(rgb, photometric="RGB"), tmp / "rgb.dcm")


def _bad_volume(tmp: Path) -> Path:
    return _save(_dataset(_frames(4, bits=16), sop=CTImageStorage, modality="CT"), tmp / "ct.dcm")


def _bad_4d(tmp: Path) -> Path:
    np.save(tmp / "vol.npy", np.zeros((2, 3, 4, 5), np.uint8))
    return tmp / "vol.npy"


def _bad_2d(tmp: Path) -> Path:
    np.save(tmp / "img.npy", np.zeros((4, 5), np.uint8))
    return tmp / "img.npy"


def _bad_no_decoder(tmp: Path) -> Path:
    from pydicom.encaps import encapsulate

    ds = _dataset(_frames(2))
    ds.file_meta.TransferSyntaxUID = HTJ2K_LOSSLESS
    ds.PixelData = encapsulate([b"\xff\x4f\xff\x51" + bytes(60)] * 2)
    ds["PixelData"].VR = "OB"
    ds.save_as(tmp / "htj2k.dcm", enforce_file_format=True)
    return tmp / "htj2k.dcm"


def _bad_truncated(tmp: Path) -> Path:
    ds = _dataset(_frames(3))
    ds.PixelData = ds.PixelData[:-100]
    return _save(ds, tmp / "short.dcm")


def _bad_sizes_dicom(tmp: Path) -> Path:
    folder = tmp / "mixed"
    folder.mkdir()
    _save(_dataset(_frames(1)[0], InstanceNumber=1), folder / "a.dcm")
    _save(_dataset(_frames(1, 10, 10)[0], InstanceNumber=2), folder / "b.dcm")
    return folder


def _bad_empty(tmp: Path) -> Path:
    (tmp / "empty").mkdir()
    (tmp / "empty" / "readme.txt").write_text("nothing here")
    return tmp / "empty"


def _bad_video(tmp: Path) -> Path:
    p = tmp / "broken.mp4"
    p.write_bytes(b"\x00\x01garbage" * 100)
    return p


def _bad_npz_keys(tmp: Path) -> Path:
    np.savez(tmp / "many.npz", a=np.zeros((1, 2, 2)), b=np.zeros((1, 2, 2)))
    return tmp / "many.npz"


def _bad_missing(tmp: Path) -> Path:
    return tmp / "does-not-exist.dcm"


BAD_INPUTS = [
    (_bad_missing, r"does-not-exist\.dcm: no such file or folder"),
    (_bad_not_dicom, r"notes\.xyz: not a DICOM file .*supported"),
    (_bad_no_pixels, r"report\.dcm: DICOM object is not an image: no \(7FE0,0010\) PixelData"),
    (_bad_colour, r"rgb\.dcm: colour image \(\(0028,0002\) SamplesPerPixel 3"),
    (_bad_volume, r"ct\.dcm: 3D volume \(CT Image Storage, Modality CT\)"),
    (_bad_4d, r"vol\.npy: array has shape \(2, 3, 4, 5\) \(4D\)"),
    (_bad_2d, r"img\.npy: array has shape \(4, 5\); \(T, H, W\) expected"),
    (
        _bad_no_decoder,
        r"htj2k\.dcm: no decoder installed .*pip install pylibjpeg pylibjpeg-openjpeg",
    ),
    (_bad_truncated, r"short\.dcm: truncated pixel data: \d+ bytes of \d+ expected"),
    (_bad_sizes_dicom, r"mixed: frames of different sizes: a\.dcm .* but b\.dcm"),
    (png_folder_two_sizes, r"pngs: frames of different sizes: f1\.png .* but f2\.png"),
    (png_folder_colour, r"f1\.png: colour image"),
    (_bad_empty, r"empty: empty folder"),
    (_bad_video, r"broken\.mp4: (cannot open video|video has no readable frames)"),
    (_bad_npz_keys, r"many\.npz: no 'frames' array among 2 arrays"),
]


@pytest.mark.parametrize(("make", "match"), BAD_INPUTS,
                         ids=[m.__name__.removeprefix("_bad_") for m, _ in BAD_INPUTS])
def test_bad_inputs_raise_one_line_sequence_error(tmp_path: Path, make, match: str) -> None:
    path = make(tmp_path)
    with pytest.raises(SequenceError, match=match) as info:
        load_sequence(path)
    assert isinstance(info.value, ValueError)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("sop", ["1.2.840.10008.5.1.4.1.1.7", "1.2.840.10008.5.1.4.1.1.7.2"])
def test_a_secondary_capture_of_a_ct_is_a_flat_image_not_a_volume(tmp_path: Path, sop) -> None:
    frames = _frames(3)
    seq = load_sequence(_save(_dataset(frames, sop=sop, modality="CT"), tmp_path / "sc.dcm"))
    np.testing.assert_array_equal(seq.frames, frames)


def test_an_image_object_without_pixel_data_is_not_called_truncated(tmp_path: Path) -> None:
    ds = _dataset(_frames(2))
    del ds.PixelData
    path = _save(ds, tmp_path / "header.dcm")
    with pytest.raises(SequenceError, match=r"header\.dcm: no \(7FE0,0010\) PixelData in an "
                       r"image object \(X-Ray Angiographic Image Storage\): it was stored "
                       r"without its pixels") as info:
        load_sequence(path)
    assert not str(info.value).startswith(f"{path}: truncated")


@pytest.mark.parametrize("kind", ["dcm", "png", "folder"])
def test_a_single_image_is_refused_naming_the_file(tmp_path: Path, kind, capsys) -> None:
    from mrc.cli import main as mrc_main
    from mrc.io import check_run_frames

    frame = _frames(1)
    if kind == "dcm":
        path = _save(_dataset(frame), tmp_path / "still.dcm")
    elif kind == "png":
        path = tmp_path / "still.png"
        cv2.imwrite(str(path), frame[0])
    else:
        path = tmp_path / "still"
        path.mkdir()
        _save(_dataset(frame[0]), path / "a.dcm")
    seq = load_sequence(path)
    with pytest.raises(SequenceError, match=rf"^{path}: a single image \(1 frame\), not a cine"):
        check_run_frames(seq)
    assert mrc_main(["compensate", str(path), "--out", str(tmp_path / "r.npz")]) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"mrc: error: {path}: a single image (1 frame)") and err.count("\n") == 1


# --------------------------------------------------------------------------- fuzzing


def _small_dicom_bytes() -> bytes:
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "small.dcm"
        _save(
            _dataset(
                _frames(2, 6, 5),
                FrameTime="33",
                PixelSpacing=["0.2", "0.2"],
                PatientName="Doe^Jane",
            ),
            p,
        )
        return p.read_bytes()


_VALID = _small_dicom_bytes()

_mutation = st.one_of(
    st.tuples(st.just("flip"), st.integers(0, len(_VALID) - 1), st.integers(1, 255)),
    st.tuples(st.just("insert"), st.integers(0, len(_VALID)), st.binary(min_size=1, max_size=8)),
    st.tuples(st.just("delete"), st.integers(0, len(_VALID) - 1), st.integers(1, 16)),
    st.tuples(st.just("truncate"), st.integers(0, len(_VALID) - 1), st.just(0)),
)


_mutate = mutate


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ops=st.lists(_mutation, min_size=1, max_size=4))
def test_mutated_dicom_returns_sequence_or_sequence_error(ops: list[tuple]) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "fuzz.dcm"
        path.write_bytes(_mutate(_VALID, ops))
        try:
            seq = load_sequence(path)
        except SequenceError as exc:
            assert "\n" not in str(exc)
            assert "Doe^Jane" not in str(exc)
        else:
            assert seq.frames.ndim == 3


# Compressed DICOM and image files: the same mutations, at positions relative to the size.
_relative_mutation = st.one_of(
    st.tuples(st.just("flip"), st.floats(0, 1, exclude_max=True), st.integers(1, 255)),
    st.tuples(st.just("insert"), st.floats(0, 1), st.binary(min_size=1, max_size=8)),
    st.tuples(st.just("delete"), st.floats(0, 1, exclude_max=True), st.integers(1, 16)),
    st.tuples(st.just("truncate"), st.floats(0, 1, exclude_max=True), st.just(0)),
)
SHARED_JPEG_LOSSLESS = REAL_XA
SHARED_JPEG_BASELINE = Path("/work/shared/data/xa-rca-fodicom/HasFragmentSequence.dcm")


def _first_frames_of(path: Path, n: int = 3) -> bytes | None:
    """The file's first `n` compressed frames, re-encapsulated as-is (the real bitstreams)."""
    from pydicom.encaps import encapsulate, generate_frames

    if not path.is_file():
        return None
    with warnings.catch_warnings():  # the shared files carry values pydicom warns about
        warnings.simplefilter("ignore")
        return _cut_frames(path, n, encapsulate, generate_frames)


def _cut_frames(path: Path, n: int, encapsulate, generate_frames) -> bytes:
    ds = pydicom.dcmread(path)
    total = int(ds.get("NumberOfFrames", 1) or 1)
    frames = [f for _, f in zip(range(n), generate_frames(ds.PixelData, number_of_frames=total),
                                strict=False)]
    ds.PixelData = encapsulate(frames)
    ds.NumberOfFrames = len(frames)
    ds.PatientName = "Doe^Jane"
    for kw in ("FrameTimeVector", "FrameIncrementPointer"):
        if kw in ds:
            delattr(ds, kw)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "cut.dcm"
        ds.save_as(out, enforce_file_format=True)
        return out.read_bytes()


def _image_bytes(ext: str) -> bytes:
    rng = np.random.default_rng(7)
    img = rng.integers(0, 255, (24, 20), dtype=np.uint8)
    if ext == "png16":
        ok, buf = cv2.imencode(".png", img.astype(np.uint16) * 257)
    elif ext == "tif":
        ok, buf = cv2.imencodemulti(".tif", [img, 255 - img])
    else:
        ok, buf = cv2.imencode(f".{ext}", img)
    assert ok
    return buf.tobytes()


def _jpeg_dicom_bytes() -> bytes:
    with tempfile.TemporaryDirectory() as tmp:
        p = jpeg_baseline_dicom(Path(tmp) / "j.dcm", _frames(2, 32, 32), PatientName="Doe^Jane")
        return p.read_bytes()


_FUZZ_SEEDS = {
    "jpeg-baseline-generated.dcm": _jpeg_dicom_bytes,
    "jpeg-lossless-shared.dcm": lambda: _first_frames_of(SHARED_JPEG_LOSSLESS),
    "jpeg-baseline-shared.dcm": lambda: _first_frames_of(SHARED_JPEG_BASELINE),
    "png8.png": lambda: _image_bytes("png"),
    "png16.png": lambda: _image_bytes("png16"),
    "jpeg.jpg": lambda: _image_bytes("jpg"),
    "pages.tif": lambda: _image_bytes("tif"),
}
_SEED_CACHE: dict[str, bytes | None] = {}


def _seed(name: str) -> bytes | None:
    if name not in _SEED_CACHE:
        _SEED_CACHE[name] = _FUZZ_SEEDS[name]()
    return _SEED_CACHE[name]


def _load_capturing_stderr(path: Path):
    """load_sequence(path) with fd 2 captured: (sequence or error, what reached stderr)."""
    with tempfile.TemporaryFile() as cap:
        saved = os.dup(2)
        os.dup2(cap.fileno(), 2)
        try:
            try:
                result = load_sequence(path)
            except SequenceError as exc:
                result = exc
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        cap.seek(0)
        return result, cap.read().decode("utf-8", "replace")


@pytest.mark.parametrize("seed", list(_FUZZ_SEEDS))
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ops=st.lists(_relative_mutation, min_size=1, max_size=4))
def test_mutated_compressed_dicom_and_images_give_sequence_or_one_line(
    seed: str, ops: list[tuple]
) -> None:
    """JPEG Baseline/Lossless DICOM (generated, and cut from the shared runs), PNG, JPEG,
    multi-page TIFF: a mutated file loads or raises one SequenceError, prints nothing."""
    data = _seed(seed)
    if data is None:
        pytest.skip(f"shared run absent for {seed} (/work/shared/data not mounted)")
    absolute = [(k, int(pos * len(data)), arg) for k, pos, arg in ops]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / seed
        path.write_bytes(mutate(data, absolute))
        result, err = _load_capturing_stderr(path)
    assert err == "", err
    if isinstance(result, SequenceError):
        assert "\n" not in str(result)
        assert "Doe^Jane" not in str(result)
    else:
        assert result.frames.ndim == 3 and result.frames.shape[0] >= 1
