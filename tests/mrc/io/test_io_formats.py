"""Tests of mrc.io image formats: JPEG, BMP, animated GIF, multi-page TIFF, grey vs colour."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from mrc.errors import SequenceError
from mrc.io import load_sequence
from mrc.io.images import NEAR_GREY_LEVELS

_SHARED = Path(__file__).resolve().parents[4] / "shared" / "data"
REAL_JPEG_XA = _SHARED / "xa-rca-fodicom" / "HasFragmentSequence.dcm"


def _frames(t: int = 3, h: int = 24, w: int = 32, *, seed: int = 0) -> np.ndarray:
    """Smooth uint8 frames (JPEG-friendly), each with a distinct mean level."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    base = 60 + 40 * np.sin(xx / 5.0) + 30 * np.cos(yy / 4.0)
    out = [np.clip(base + 12 * i + rng.normal(0, 2, (h, w)), 0, 255) for i in range(t)]
    return np.rint(np.stack(out)).astype(np.uint8)


def _write(path: Path, img: np.ndarray, *params: int) -> None:
    assert cv2.imwrite(str(path), img, list(params))


def _image_folder(folder: Path, images: dict[str, np.ndarray]) -> Path:
    """A new folder holding each image under its file name (the format from the suffix)."""
    folder.mkdir()
    for name, img in images.items():
        _write(folder / name, img)
    return folder


def _save_gif(path: Path, frames: list[np.ndarray], **kwargs: object) -> None:
    pil = pytest.importorskip("PIL.Image")
    images = [pil.fromarray(f) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=40, loop=0, **kwargs)


# --------------------------------------------------------------------------- JPEG / BMP


@pytest.mark.parametrize("ext", [".jpg", ".jpeg", ".JPG"])
def test_jpeg_folder_loads_in_natural_order(tmp_path: Path, ext: str) -> None:
    arr = _frames(3)
    folder = tmp_path / "jpegs"
    folder.mkdir()
    # Lexicographic order would be frame1, frame10, frame2.
    for name, frame in zip(("frame1", "frame2", "frame10"), arr, strict=True):
        _write(folder / f"{name}{ext}", frame, cv2.IMWRITE_JPEG_QUALITY, 95)
    seq = load_sequence(folder, pixel_mm=0.3)
    assert seq.frames.shape == (3, 24, 32)
    assert seq.frames.dtype == np.uint8
    assert seq.metadata["format"] == "image-folder"
    assert seq.metadata["image_format"] == "JPEG"
    assert (seq.pixel_spacing_mm, seq.spacing_source) == (0.3, "--pixel-mm")
    err = np.abs(seq.frames.astype(int) - arr)
    assert err.mean() < 2.0 and err.max() <= 12
    # Order: the mean level rises by 12 per frame.
    means = seq.frames.reshape(3, -1).mean(axis=1)
    assert np.all(np.diff(means) > 8)


def test_bmp_folder_is_exact(tmp_path: Path) -> None:
    arr = _frames(11, seed=1)
    folder = tmp_path / "bmps"
    folder.mkdir()
    for i in range(11):
        _write(folder / f"img_{i}.bmp", arr[i])  # img_2 before img_10 (natural)
    seq = load_sequence(folder)
    np.testing.assert_array_equal(seq.frames, arr)
    assert seq.metadata["image_format"] == "BMP"


@pytest.mark.parametrize("ext", [".jpg", ".bmp"])
def test_single_jpeg_or_bmp_file(tmp_path: Path, ext: str) -> None:
    frame = _frames(1)[0]
    _write(tmp_path / f"one{ext}", frame)
    seq = load_sequence(tmp_path / f"one{ext}")
    assert seq.frames.shape == (1, 24, 32)
    assert seq.name == "one"
    assert seq.metadata["format"] == "image"
    assert np.abs(seq.frames[0].astype(int) - frame).mean() < 2.0


def test_grey_jpeg_saved_as_bgr_is_accepted(tmp_path: Path) -> None:
    arr = _frames(2, seed=2)
    folder = tmp_path / "bgr"
    folder.mkdir()
    for i in range(2):
        _write(folder / f"{i}.jpg", cv2.cvtColor(arr[i], cv2.COLOR_GRAY2BGR))
    seq = load_sequence(folder)
    assert seq.frames.shape == (2, 24, 32)
    assert np.abs(seq.frames.astype(int) - arr).mean() < 2.0


def test_near_grey_jpeg_is_read_as_bt601_luma(tmp_path: Path) -> None:
    grey = _frames(1, seed=3)[0]
    bgr = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR).astype(int)
    bgr[..., 2] += 3  # a faint tint: R three levels above B and G
    path = tmp_path / "tinted.jpg"
    _write(path, np.clip(bgr, 0, 255).astype(np.uint8), cv2.IMWRITE_JPEG_QUALITY, 95)
    decoded = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    spread = int((decoded.max(axis=2).astype(int) - decoded.min(axis=2)).max())
    assert 0 < spread <= NEAR_GREY_LEVELS  # the case under test: channels differ slightly
    seq = load_sequence(path)
    np.testing.assert_array_equal(seq.frames[0], cv2.cvtColor(decoded, cv2.COLOR_BGR2GRAY))


def test_colour_jpeg_is_refused(tmp_path: Path) -> None:
    grey = _frames(1)[0]
    bgr = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    bgr[4:12, 4:20] = (0, 200, 255)  # an orange annotation on the angiogram
    folder = tmp_path / "colour"
    folder.mkdir()
    _write(folder / "f1.jpg", bgr, cv2.IMWRITE_JPEG_QUALITY, 95)
    with pytest.raises(
        SequenceError,
        match=r"f1\.jpg: colour image \(R, G, B channels that differ by up to \d+ grey levels; "
        r"up to 8 is read as grey in 8-bit JPEG/GIF\) .*export the frames as grey-level",
    ) as info:
        load_sequence(folder)
    assert "\n" not in str(info.value)


def test_lossless_bmp_needs_equal_channels(tmp_path: Path) -> None:
    bgr = cv2.cvtColor(_frames(1)[0], cv2.COLOR_GRAY2BGR)
    bgr[..., 2] = np.clip(bgr[..., 2].astype(int) + 1, 0, 255).astype(np.uint8)
    _write(tmp_path / "tint.bmp", bgr)
    with pytest.raises(
        SequenceError,
        match=r"tint\.bmp: colour image .*up to 1 grey levels; a lossless image must have equal",
    ):
        load_sequence(tmp_path / "tint.bmp")


def test_transparent_png_is_refused(tmp_path: Path) -> None:
    bgra = cv2.cvtColor(_frames(1)[0], cv2.COLOR_GRAY2BGRA)
    bgra[0, :5, 3] = 0
    _write(tmp_path / "alpha.png", bgra)
    with pytest.raises(SequenceError, match=r"alpha\.png: image has transparent pixels \(5 of"):
        load_sequence(tmp_path / "alpha.png")
    bgra[..., 3] = 255  # fully opaque: the alpha channel carries nothing
    _write(tmp_path / "opaque.png", bgra)
    np.testing.assert_array_equal(load_sequence(tmp_path / "opaque.png").frames[0], bgra[..., 0])


# --------------------------------------------------------------------------- GIF / TIFF


def test_animated_gif_is_one_sequence(tmp_path: Path) -> None:
    arr = _frames(5, seed=4)
    arr[1:, 2:6, 3:9] = 255  # frames that differ only in part (GIF frame differencing)
    _save_gif(tmp_path / "cine.gif", list(arr))
    seq = load_sequence(tmp_path / "cine.gif")
    assert seq.metadata["image_format"] == "GIF"
    assert seq.frames.dtype == np.uint8
    np.testing.assert_array_equal(seq.frames, arr)  # grey palette: exact levels


def test_gif_pillow_fallback_when_opencv_lacks_gif(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    arr = _frames(3, seed=5)
    _save_gif(tmp_path / "cine.gif", list(arr))
    monkeypatch.setattr(cv2, "imdecodemulti", lambda buf, flags: (False, ()))
    monkeypatch.setattr(cv2, "imdecode", lambda buf, flags: None)
    np.testing.assert_array_equal(load_sequence(tmp_path / "cine.gif").frames, arr)


def test_colour_gif_is_refused(tmp_path: Path) -> None:
    rgb = np.zeros((3, 16, 16, 3), np.uint8)
    rgb[..., 0] = 220  # red, with a moving blue band
    for i in range(3):
        rgb[i, 4 * i : 4 * i + 4, :, 2] = 180
    _save_gif(tmp_path / "colour.gif", list(rgb))
    with pytest.raises(
        SequenceError, match=r"colour\.gif: colour image \(R, G, B channels that differ"
    ):
        load_sequence(tmp_path / "colour.gif")


def test_transparent_gif_is_refused(tmp_path: Path) -> None:
    arr = _frames(2, seed=6)
    arr[:, 0, 0] = 0
    arr[:, 1:, :] = np.maximum(arr[:, 1:, :], 1)  # level 0 only at the corner pixel
    _save_gif(tmp_path / "holes.gif", list(arr), transparency=0)
    with pytest.raises(SequenceError, match=r"holes\.gif: image has transparent pixels"):
        load_sequence(tmp_path / "holes.gif")


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_multipage_tiff_file_is_one_sequence(tmp_path: Path, dtype: type) -> None:
    arr = _frames(4, seed=7).astype(dtype) * (257 if dtype == np.uint16 else 1)
    path = tmp_path / "stack.tiff"
    assert cv2.imwritemulti(str(path), list(arr))
    seq = load_sequence(path)
    assert seq.metadata["format"] == "image"
    assert seq.metadata["image_format"] == "TIFF"
    assert seq.frames.dtype == dtype
    np.testing.assert_array_equal(seq.frames, arr)


def test_folder_of_multipage_tiffs_concatenates_in_natural_order(tmp_path: Path) -> None:
    arr = _frames(6, seed=8)
    folder = tmp_path / "stacks"
    folder.mkdir()
    assert cv2.imwritemulti(str(folder / "part10.tif"), list(arr[3:]))
    assert cv2.imwritemulti(str(folder / "part2.tif"), list(arr[:3]))
    np.testing.assert_array_equal(load_sequence(folder).frames, arr)


# --------------------------------------------------------------------------- folders


def test_mixed_formats_folder_is_refused(tmp_path: Path) -> None:
    arr = _frames(3)
    folder = _image_folder(tmp_path / "mixed",
                           {"f1.png": arr[0], "f2.png": arr[1], "snapshot.jpg": arr[2]})
    with pytest.raises(
        SequenceError,
        match=r"mixed: mixed image formats in one folder: 2 PNG \(f1\.png, \.\.\.\), "
        r"1 JPEG \(snapshot\.jpg\); one format is expected; keep the frames",
    ):
        load_sequence(folder)


def test_jpg_and_jpeg_are_one_format(tmp_path: Path) -> None:
    arr = _frames(2)
    folder = _image_folder(tmp_path / "jp", {"a1.jpg": arr[0], "a2.jpeg": arr[1]})
    assert load_sequence(folder).frames.shape == (2, 24, 32)


def test_jpeg_frames_of_different_sizes_are_refused(tmp_path: Path) -> None:
    folder = _image_folder(tmp_path / "sizes",
                           {"f1.jpg": _frames(1)[0], "f2.jpg": _frames(1, 16, 16)[0]})
    with pytest.raises(
        SequenceError, match=r"sizes: frames of different sizes: f1\.jpg .* f2\.jpg"
    ):
        load_sequence(folder)


def test_empty_folder_names_the_formats(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("no frames")
    with pytest.raises(SequenceError, match=r"empty folder: no DICOM, PNG, TIFF, JPEG, BMP or GIF"):
        load_sequence(tmp_path)


def test_corrupt_jpeg_is_refused(tmp_path: Path) -> None:
    (tmp_path / "bad.jpg").write_bytes(b"\xff\xd8\xff\xe0" + bytes(50))
    with pytest.raises(SequenceError, match=r"bad\.jpg: cannot decode image"):
        load_sequence(tmp_path / "bad.jpg")


# --------------------------------------------------------------------------- real angiogram


def test_real_jpeg_baseline_xa_round_trips_through_a_jpeg_folder(tmp_path: Path) -> None:
    if not REAL_JPEG_XA.is_file():
        pytest.skip(f"real JPEG-baseline XA sample absent ({REAL_JPEG_XA}); shared data missing")
    original = load_sequence(REAL_JPEG_XA).frames[:20]
    assert original.shape == (20, 512, 512) and original.dtype == np.uint8
    folder = tmp_path / "rca"
    folder.mkdir()
    for i, frame in enumerate(original):
        _write(folder / f"rca_{i + 1}.jpg", frame, cv2.IMWRITE_JPEG_QUALITY, 95)
    seq = load_sequence(folder)
    assert seq.frames.shape == (20, 512, 512)
    assert seq.frames.dtype == np.uint8
    err = np.abs(seq.frames.astype(np.int16) - original)
    assert err.mean() < 1.0
    assert np.percentile(err, 99.9) <= 6
    # Natural order (rca_2 before rca_10): each reloaded frame is closest to its original.
    per_frame = np.abs(seq.frames[:, None].astype(np.int16) - original[None]).mean(axis=(2, 3))
    np.testing.assert_array_equal(per_frame.argmin(axis=1), np.arange(20))
