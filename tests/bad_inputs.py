"""A corpus of bad inputs and outputs for the command lines, generated in a temporary folder.

Each kind builds its files (small: a few kilobytes, the "bombs" included, whose headers
declare what they do not hold) under a given folder and returns a :class:`BadCase`: the
arguments of ``mrc compensate`` / ``mrc-viewer run`` and what the one-line error must say.
``tests/test_hardening.py`` runs the whole corpus through both commands;
``benchmarks/bench_fuzz.py`` uses the DICOM builders and the mutation helpers.

The DICOM builders (:func:`random_frames`, :func:`dicom_dataset`, :func:`save_dicom`) and
the bad PNG folders (:func:`png_folder_two_sizes`, :func:`png_folder_colour`) are shared
with ``tests/mrc/io/test_io.py``.
"""

from __future__ import annotations

import json
import os
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.encaps import encapsulate
from pydicom.uid import (
    UID,
    CTImageStorage,
    ExplicitVRLittleEndian,
    JPEGBaseline8Bit,
    XRayAngiographicImageStorage,
    generate_uid,
)

__all__ = [
    "CORPUS",
    "BadCase",
    "Kind",
    "dicom_dataset",
    "jpeg_baseline_dicom",
    "mutate",
    "png_folder_colour",
    "png_folder_two_sizes",
    "png_header_only",
    "random_frames",
    "random_mutations",
    "save_dicom",
]

HTJ2K_LOSSLESS = UID("1.2.840.10008.1.2.4.201")


# --------------------------------------------------------------------------- builders


def random_frames(
    t: int = 3, h: int = 16, w: int = 20, *, bits: int = 8, seed: int = 0
) -> np.ndarray:
    """Random frames (t, h, w), uint8 (bits <= 8) or uint16, from `seed`."""
    rng = np.random.default_rng(seed)
    dtype = np.uint8 if bits <= 8 else np.uint16
    return rng.integers(0, 2**bits, (t, h, w), dtype=dtype)


def dicom_dataset(
    arr: np.ndarray | None,
    *,
    bits_stored: int | None = None,
    photometric: str = "MONOCHROME2",
    sop: str = XRayAngiographicImageStorage,
    modality: str = "XA",
    **elements: object,
) -> Dataset:
    """A minimal XA/RF dataset; `elements` are set as keywords (e.g. FrameTime=33)."""
    ds = Dataset()
    ds.file_meta = FileMetaDataset()
    ds.file_meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds.file_meta.MediaStorageSOPClassUID = sop
    ds.file_meta.MediaStorageSOPInstanceUID = generate_uid()
    ds.SOPClassUID = sop
    ds.SOPInstanceUID = ds.file_meta.MediaStorageSOPInstanceUID
    ds.StudyInstanceUID = generate_uid()
    ds.SeriesInstanceUID = "1.2.826.0.1.3680043.8.498.1"
    ds.Modality = modality
    if arr is not None:
        ds.set_pixel_data(arr, photometric, bits_stored or arr.dtype.itemsize * 8)
        if arr.ndim == 3 and "NumberOfFrames" not in ds:
            ds.NumberOfFrames = arr.shape[0]
    for key, value in elements.items():
        setattr(ds, key, value)
    return ds


def save_dicom(ds: Dataset, path: Path) -> Path:
    """Write `ds` as DICOM Part 10 at `path`."""
    ds.save_as(path, enforce_file_format=True)
    return path


def jpeg_baseline_dicom(
    path: Path, frames: np.ndarray, *, corrupt: str | None = None, **elements: object
) -> Path:
    """An XA cine in JPEG Baseline (frames encoded by OpenCV), optionally corrupted.

    Parameters
    ----------
    path : Path
    frames : ndarray, shape (T, H, W), uint8
    corrupt : {None, "scan", "garbage", "short"}
        Damage the first frame's JPEG stream: bytes of the entropy-coded scan overwritten,
        the whole fragment replaced by non-JPEG bytes, or the stream cut in half.
    """
    streams = []
    for f in frames:
        ok, buf = cv2.imencode(".jpg", f, [cv2.IMWRITE_JPEG_QUALITY, 90])
        assert ok
        streams.append(buf.tobytes())
    if corrupt == "scan":
        b = bytearray(streams[0])
        sos = b.find(b"\xff\xda")
        for i in range(sos + 20, min(len(b) - 2, sos + 60)):
            b[i] = 0xFF if i % 2 else 0x97
        streams[0] = bytes(b)
    elif corrupt == "garbage":
        streams[0] = b"\x00\x11garbage" * 16
    elif corrupt == "short":
        streams[0] = streams[0][: len(streams[0]) // 2]
    ds = dicom_dataset(None, **elements)
    ds.file_meta.TransferSyntaxUID = JPEGBaseline8Bit
    t, h, w = frames.shape
    ds.Rows, ds.Columns, ds.NumberOfFrames = h, w, t
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 8, 8, 7, 0
    ds.PixelData = encapsulate(streams)
    ds["PixelData"].VR = "OB"
    return save_dicom(ds, path)


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(
        ">I", zlib.crc32(kind + data) & 0xFFFFFFFF
    )


def png_header_only(path: Path, width: int, height: int, *, colour_type: int = 0) -> Path:
    """A PNG whose header declares `width` x `height` but whose data is a few bytes.

    Enough to test that the size is refused from the header, before any decoding.
    """
    ihdr = struct.pack(">IIBBBBB", width, height, 8, colour_type, 0, 0, 0)
    body = _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", zlib.compress(b"\x00" * 64))
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + body + _png_chunk(b"IEND", b""))
    return path


def png_bomb(path: Path, width: int, height: int) -> Path:
    """A real grey PNG of `width` x `height` zeros (30000^2: 900 Mpixel in about 1 MB).

    The deflate stream repeats one fully flushed block of rows (each flush makes the block
    self-contained), so a bomb is written in a second rather than compressed row by row.
    """
    block_rows = 100
    assert height % block_rows == 0
    block = b"\x00" * ((width + 1) * block_rows)
    comp = zlib.compressobj(9)
    first = comp.compress(block) + comp.flush(zlib.Z_FULL_FLUSH)
    head, body = first[:2], first[2:]
    adler = 1
    for _ in range(height // block_rows):
        adler = zlib.adler32(block, adler)
    stream = head + body * (height // block_rows) + b"\x01\x00\x00\xff\xff"
    stream += struct.pack(">I", adler & 0xFFFFFFFF)
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    chunks = _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", stream)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunks + _png_chunk(b"IEND", b""))
    return path


# --------------------------------------------------------------------------- mutations


def mutate(data: bytes, ops: list[tuple]) -> bytes:
    """Apply mutations ``(kind, position, argument)`` in order.

    Kinds: ``"flip"`` (XOR the byte at position with argument), ``"insert"`` (bytes
    argument at position), ``"delete"`` (argument bytes from position), ``"truncate"``
    (cut at position).
    """
    buf = bytearray(data)
    for kind, pos, arg in ops:
        pos = min(pos, len(buf))
        if kind == "flip" and pos < len(buf):
            buf[pos] ^= arg
        elif kind == "insert":
            buf[pos:pos] = arg
        elif kind == "delete":
            del buf[pos : pos + arg]
        elif kind == "truncate":
            del buf[pos:]
    return bytes(buf)


def random_mutations(rng: np.random.Generator, size: int, n_max: int = 4) -> list[tuple]:
    """Between 1 and `n_max` random mutations of a `size`-byte file (see :func:`mutate`)."""
    ops: list[tuple] = []
    for _ in range(int(rng.integers(1, n_max + 1))):
        kind = ("flip", "insert", "delete", "truncate")[int(rng.integers(0, 4))]
        pos = int(rng.integers(0, max(size, 1)))
        if kind == "flip":
            ops.append((kind, pos, int(rng.integers(1, 256))))
        elif kind == "insert":
            ops.append((kind, pos, rng.bytes(int(rng.integers(1, 9)))))
        elif kind == "delete":
            ops.append((kind, pos, int(rng.integers(1, 17))))
        elif rng.random() < 0.3:  # truncation ends the file: less often
            ops.append((kind, pos, 0))
    return ops or [("flip", 0, 1)]


# --------------------------------------------------------------------------- the corpus


@dataclass(frozen=True)
class BadCase:
    """One bad run: its arguments and what its error line must say.

    Attributes
    ----------
    input : str
        The sequence argument.
    extra : tuple of str
        More arguments (``--mask FILE``...).
    out : str or None
        The output: ``--out`` of ``mrc compensate``, ``--save`` of ``mrc-viewer run``;
        None writes to a fresh file in the case's folder.
    shown : str
        Text the error line must contain (the file's name).
    match : str
        Regular expression the error line must match.
    child : bool
        Run in a child process with a timeout (the input could block if refused late).
    """

    input: str
    extra: tuple[str, ...] = ()
    out: str | None = None
    shown: str = ""
    match: str = ""
    child: bool = False


@dataclass(frozen=True)
class Kind:
    """A kind of bad input or output and its builder ``make(folder) -> BadCase``."""

    name: str
    make: Callable[[Path], BadCase]


def _npy(tmp: Path, name: str, arr: np.ndarray, **kw) -> Path:
    p = tmp / name
    np.save(p, arr, **kw)
    return p


def _good_npy(tmp: Path, name: str = "good.npy") -> Path:
    return _npy(tmp, name, random_frames(6, 32, 32, seed=3))


def _case(p: Path, match: str, **kw) -> BadCase:
    return BadCase(input=str(p), shown=p.name, match=match, **kw)


def _write(tmp: Path, name: str, data: bytes) -> Path:
    p = tmp / name
    p.write_bytes(data)
    return p


def _dcm(tmp: Path, name: str, arr: np.ndarray | None = None, **kw) -> Path:
    return save_dicom(dicom_dataset(random_frames() if arr is None else arr, **kw), tmp / name)


def _dcm_bytes(tmp: Path, name: str, **kw) -> bytes:
    return _dcm(tmp, name, **kw).read_bytes()


def _k_missing(tmp: Path) -> BadCase:
    return _case(tmp / "nowhere.dcm", r"no such file or folder; check the path")


def _k_empty_dcm(tmp: Path) -> BadCase:
    return _case(_write(tmp, "empty.dcm", b""), r"not a DICOM file|truncated|cannot read")


def _k_text_dcm(tmp: Path) -> BadCase:
    return _case(_write(tmp, "notes.dcm", b"hello\n" * 50), r"not a DICOM file")


def _k_unknown_ext(tmp: Path) -> BadCase:
    return _case(_write(tmp, "data.xyz", b"\x01\x02" * 100), r"not a DICOM file .*supported")


def _k_no_pixels(tmp: Path) -> BadCase:
    ds = dicom_dataset(None)
    ds.SOPClassUID = ds.file_meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.88.11"
    return _case(save_dicom(ds, tmp / "report.dcm"), r"not an image: no \(7FE0,0010\)")


def _k_rgb(tmp: Path) -> BadCase:
    p = save_dicom(dicom_dataset(np.zeros((2, 8, 8, 3), np.uint8), photometric="RGB"),
                   tmp / "rgb.dcm")
    return _case(p, r"colour image")


def _k_ct(tmp: Path) -> BadCase:
    p = _dcm(tmp, "ct.dcm", random_frames(3, bits=16), sop=CTImageStorage, modality="CT")
    return _case(p, r"3D volume")


def _k_truncated_header(tmp: Path) -> BadCase:
    data = _dcm_bytes(tmp, "whole.dcm")
    return _case(_write(tmp, "head.dcm", data[:300]), r"truncated")


def _k_truncated_before_pixels(tmp: Path) -> BadCase:
    data = _dcm_bytes(tmp, "whole.dcm")
    cut = data.rfind(b"\xe0\x7f\x10\x00")
    return _case(_write(tmp, "nopix.dcm", data[:cut]),
                 r"no \(7FE0,0010\) PixelData in an image object .*or the file was cut short")


def _k_truncated_pixels(tmp: Path) -> BadCase:
    data = _dcm_bytes(tmp, "whole.dcm")
    return _case(_write(tmp, "half.dcm", data[: len(data) - 400]), r"truncated")


def _k_frames_abc(tmp: Path) -> BadCase:
    data = _dcm_bytes(tmp, "n.dcm", NumberOfFrames=3)
    i = data.find(b"\x28\x00\x08\x00IS")
    b = bytearray(data)
    b[i + 8 : i + 10] = b"ab"  # the value "3 " becomes "ab"
    return _case(_write(tmp, "abc.dcm", bytes(b)), r"\(0028,0008\) NumberOfFrames")


def _k_frames_zero(tmp: Path) -> BadCase:
    return _case(_dcm(tmp, "zero.dcm", NumberOfFrames=0), r"NumberOfFrames")


def _k_no_photometric(tmp: Path) -> BadCase:
    ds = dicom_dataset(random_frames())
    del ds.PhotometricInterpretation
    return _case(save_dicom(ds, tmp / "nophoto.dcm"), r"\(0028,0004\) PhotometricInterpretation")


def _k_bits12(tmp: Path) -> BadCase:
    return _case(_dcm(tmp, "bits12.dcm", BitsAllocated=12), r"BitsAllocated 12")


def _k_rows_zero(tmp: Path) -> BadCase:
    return _case(_dcm(tmp, "rows0.dcm", Rows=0), r"Rows 0")


def _k_bits_stored_bad(tmp: Path) -> BadCase:
    return _case(_dcm(tmp, "stored40.dcm", BitsStored=40), r"BitsStored 40")


def _k_htj2k(tmp: Path) -> BadCase:
    ds = dicom_dataset(random_frames(2))
    ds.file_meta.TransferSyntaxUID = HTJ2K_LOSSLESS
    ds.PixelData = encapsulate([b"\xff\x4f\xff\x51" + bytes(60)] * 2)
    ds["PixelData"].VR = "OB"
    return _case(save_dicom(ds, tmp / "htj2k.dcm"), r"no decoder installed")


def _k_dicom_huge(tmp: Path) -> BadCase:
    ds = dicom_dataset(random_frames(1, 4, 4)[0])
    ds.Rows, ds.Columns, ds.NumberOfFrames = 60000, 60000, 5000
    return _case(save_dicom(ds, tmp / "huge.dcm"), r"would take .* above the limit")


def _k_jpeg_scan(tmp: Path) -> BadCase:
    p = jpeg_baseline_dicom(tmp / "jscan.dcm", random_frames(3, 64, 64), corrupt="scan")
    return _case(p, r"cannot decode the \(7FE0,0010\) PixelData \(JPEG Baseline")


def _k_jpeg_garbage(tmp: Path) -> BadCase:
    p = jpeg_baseline_dicom(tmp / "jgarb.dcm", random_frames(3, 64, 64), corrupt="garbage")
    return _case(p, r"cannot decode the \(7FE0,0010\) PixelData")


def _k_jpeg_short(tmp: Path) -> BadCase:
    p = jpeg_baseline_dicom(tmp / "jshort.dcm", random_frames(3, 64, 64), corrupt="short")
    return _case(p, r"cannot decode the \(7FE0,0010\) PixelData")


def _k_jpeg_truncated_file(tmp: Path) -> BadCase:
    p = jpeg_baseline_dicom(tmp / "jfull.dcm", random_frames(3, 64, 64))
    data = p.read_bytes()
    return _case(_write(tmp, "jcut.dcm", data[: len(data) * 2 // 3]),
                 r"truncated|cannot decode")


def _k_series_sizes(tmp: Path) -> BadCase:
    f = tmp / "series"
    f.mkdir()
    _dcm(f, "a.dcm", random_frames(1)[0], InstanceNumber=1)
    _dcm(f, "b.dcm", random_frames(1, 10, 10)[0], InstanceNumber=2)
    return _case(f, r"frames of different sizes")


def _k_series_mixed(tmp: Path) -> BadCase:
    f = tmp / "twoseries"
    f.mkdir()
    _dcm(f, "a.dcm", random_frames(1)[0], InstanceNumber=1)
    _dcm(f, "b.dcm", random_frames(1)[0], InstanceNumber=2, SeriesInstanceUID=generate_uid())
    return _case(f, r"different series")


def _k_series_multiframe(tmp: Path) -> BadCase:
    f = tmp / "withcine"
    f.mkdir()
    _dcm(f, "a.dcm", random_frames(1)[0], InstanceNumber=1)
    _dcm(f, "b.dcm", random_frames(3), InstanceNumber=2)
    return _case(f, r"is multi-frame")


def _k_fifo(tmp: Path) -> BadCase:
    p = tmp / "pipe.dcm"
    os.mkfifo(p)
    return _case(p, r"a FIFO \(named pipe\), not a regular file", child=True)


def _k_dev_zero(tmp: Path) -> BadCase:
    return BadCase(input="/dev/zero", shown="/dev/zero", match=r"character device", child=True)


def _k_link_dev_zero(tmp: Path) -> BadCase:
    p = tmp / "zero.dcm"
    p.symlink_to("/dev/zero")
    return _case(p, r"character device", child=True)


def _k_proc(tmp: Path) -> BadCase:
    return BadCase(input="/proc/self/status", shown="/proc/self/status", match=r"under /proc")


def _k_npy_4d(tmp: Path) -> BadCase:
    return _case(_npy(tmp, "vol.npy", np.zeros((2, 3, 4, 5), np.uint8)), r"\(4D\)")


def _k_npy_2d(tmp: Path) -> BadCase:
    return _case(_npy(tmp, "img.npy", np.zeros((4, 5), np.uint8)), r"\(T, H, W\) expected")


def _k_npy_all_nan(tmp: Path) -> BadCase:
    return _case(_npy(tmp, "nan.npy", np.full((4, 16, 16), np.nan, np.float32)),
                 r"frame 0 has 256 NaN or infinite pixels \(all of it\)")


def _k_npy_nan_patch(tmp: Path) -> BadCase:
    a = random_frames(5, 32, 32).astype(np.float32)
    a[3, 4:8, 10:12] = np.nan
    return _case(_npy(tmp, "patch.npy", a),
                 r"frame 3 has 8 NaN or infinite pixels, first at row 4, column 10")


def _k_npy_inf(tmp: Path) -> BadCase:
    a = random_frames(4, 16, 16).astype(np.float64)
    a[2, 0, 0] = np.inf
    return _case(_npy(tmp, "inf.npy", a), r"frame 2 has 1 NaN or infinite")


def _k_npy_object(tmp: Path) -> BadCase:
    return _case(_npy(tmp, "obj.npy", np.array([[[{"a": 1}]]], dtype=object), allow_pickle=True),
                 r"not numeric")


def _k_npy_bool(tmp: Path) -> BadCase:
    return _case(_npy(tmp, "bool.npy", np.zeros((2, 4, 4), bool)), r"not numeric")


def _k_npy_complex(tmp: Path) -> BadCase:
    return _case(_npy(tmp, "cplx.npy", np.zeros((2, 4, 4), np.complex64)), r"not numeric")


def _k_npy_huge_header(tmp: Path) -> BadCase:
    p = tmp / "big.npy"
    header = "{'descr': '<u2', 'fortran_order': False, 'shape': (100000, 10000, 10000), }"
    header = header.ljust(118) + "\n"
    p.write_bytes(b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header.encode())
    return _case(p, r"would take .* above the limit")


def _k_npy_truncated(tmp: Path) -> BadCase:
    p = _good_npy(tmp, "short.npy")
    p.write_bytes(p.read_bytes()[:-100])
    return _case(p, r"cannot read array file")


def _k_npy_garbage(tmp: Path) -> BadCase:
    return _case(_write(tmp, "junk.npy", b"not numpy at all" * 10), r"not a NumPy array file")


def _k_npz_keys(tmp: Path) -> BadCase:
    p = tmp / "many.npz"
    np.savez(p, a=np.zeros((1, 2, 2)), b=np.zeros((1, 2, 2)))
    return _case(p, r"no 'frames' array among 2 arrays")


def _k_npz_garbage(tmp: Path) -> BadCase:
    return _case(_write(tmp, "junk.npz", b"PK\x03\x04broken" * 5), r"not a NumPy array file")


def _k_npz_empty(tmp: Path) -> BadCase:
    p = tmp / "none.npz"
    np.savez(p)
    return _case(p, r"no 'frames' array|cannot read array")


def _k_npy_no_frames(tmp: Path) -> BadCase:
    return _case(_npy(tmp, "noframes.npy", np.zeros((0, 8, 8), np.uint8)), r"no frames")


def png_folder_two_sizes(tmp: Path) -> Path:
    """``tmp/pngs``: ``f1.png`` (16x20) and ``f2.png`` (8x8), grey frames of two sizes."""
    f = tmp / "pngs"
    f.mkdir()
    cv2.imwrite(str(f / "f1.png"), random_frames(1)[0])
    cv2.imwrite(str(f / "f2.png"), random_frames(1, 8, 8)[0])
    return f


def png_folder_colour(tmp: Path) -> Path:
    """``tmp/colour``: one colour PNG, ``f1.png`` (8x8, red)."""
    f = tmp / "colour"
    f.mkdir()
    img = np.zeros((8, 8, 3), np.uint8)
    img[..., 2] = 200
    cv2.imwrite(str(f / "f1.png"), img)
    return f


def _k_png_sizes(tmp: Path) -> BadCase:
    return _case(png_folder_two_sizes(tmp), r"frames of different sizes")


def _k_png_colour(tmp: Path) -> BadCase:
    return BadCase(input=str(png_folder_colour(tmp)), shown="f1.png", match=r"colour image")


def _k_png_transparent(tmp: Path) -> BadCase:
    img = np.full((8, 8, 4), 100, np.uint8)
    img[0, 0, 3] = 0
    p = tmp / "alpha.png"
    cv2.imwrite(str(p), img)
    return _case(p, r"transparent pixels")


def _k_mixed_formats(tmp: Path) -> BadCase:
    f = tmp / "mixed"
    f.mkdir()
    cv2.imwrite(str(f / "a.png"), random_frames(1)[0])
    cv2.imwrite(str(f / "b.jpg"), random_frames(1)[0])
    return _case(f, r"mixed image formats")


def _k_empty_folder(tmp: Path) -> BadCase:
    f = tmp / "emptydir"
    f.mkdir()
    return _case(f, r"empty folder")


def _k_text_folder(tmp: Path) -> BadCase:
    f = tmp / "textdir"
    f.mkdir()
    (f / "readme.txt").write_text("nothing")
    return _case(f, r"empty folder")


def _k_png_truncated(tmp: Path) -> BadCase:
    _, buf = cv2.imencode(".png", random_frames(1, 64, 64)[0])
    return _case(_write(tmp, "cut.png", buf.tobytes()[:200]), r"cannot decode image")


def _k_png_garbage(tmp: Path) -> BadCase:
    return _case(_write(tmp, "junk.png", b"\x89PNG\r\n\x1a\nrubbish" * 4), r"cannot decode")


def _k_png_header_bomb(tmp: Path) -> BadCase:
    f = tmp / "bombs"
    f.mkdir()
    for i in range(3):
        png_header_only(f / f"frame{i}.png", 30000, 30000)
    return BadCase(input=str(f), shown="frame0.png", match=r"decompression bombs")


def _k_png_many_large(tmp: Path) -> BadCase:
    f = tmp / "large"
    f.mkdir()
    for i in range(400):  # 400 frames of 12000^2 (under the bomb guard): 53 GiB declared
        png_header_only(f / f"frame{i:03d}.png", 12000, 12000)
    return BadCase(input=str(f), shown="large", match=r"would take .* above the limit")


def _k_tiff_bomb(tmp: Path) -> BadCase:
    p = tmp / "bomb.tif"
    # A little-endian TIFF whose one IFD declares a 40000 x 40000 8-bit image.
    entries = [(256, 4, 1, 40000), (257, 4, 1, 40000), (258, 3, 1, 8), (259, 3, 1, 1),
               (262, 3, 1, 1), (273, 4, 1, 8), (277, 3, 1, 1), (278, 4, 1, 40000),
               (279, 4, 1, 16)]
    ifd = struct.pack("<H", len(entries)) + b"".join(
        struct.pack("<HHII", tag, typ, n, val) for tag, typ, n, val in entries
    ) + struct.pack("<I", 0)
    p.write_bytes(b"II*\x00" + struct.pack("<I", 8 + 16) + bytes(16) + ifd)
    return _case(p, r"decompression bombs")


def _k_jpeg_corrupt(tmp: Path) -> BadCase:
    _, buf = cv2.imencode(".jpg", random_frames(1, 64, 64)[0])
    return _case(_write(tmp, "cut.jpg", buf.tobytes()[:40]), r"cannot decode")


def _k_gif_colour(tmp: Path) -> BadCase:
    from PIL import Image

    p = tmp / "colour.gif"
    frames = [Image.new("RGB", (8, 8), c) for c in ((255, 0, 0), (0, 0, 255))]
    frames[0].save(p, save_all=True, append_images=frames[1:])
    return _case(p, r"colour image")


def _k_bmp_garbage(tmp: Path) -> BadCase:
    return _case(_write(tmp, "junk.bmp", b"BM" + bytes(30)), r"cannot decode")


def _k_tiff_garbage(tmp: Path) -> BadCase:
    return _case(_write(tmp, "junk.tif", b"II*\x00" + b"\xff" * 40), r"cannot decode")


def _k_video_garbage(tmp: Path) -> BadCase:
    return _case(_write(tmp, "broken.mp4", b"\x00\x01garbage" * 100),
                 r"cannot open video|no readable frames")


def _k_video_empty(tmp: Path) -> BadCase:
    return _case(_write(tmp, "empty.avi", b""), r"cannot open video|no readable frames")


def _phantom_like(tmp: Path, name: str, meta: dict | str | None, mask: bool = True) -> Path:
    f = tmp / name
    f.mkdir()
    for i, fr in enumerate(random_frames(4, 16, 16)):
        cv2.imwrite(str(f / f"frame_{i:04d}.png"), fr)
    if mask:
        cv2.imwrite(str(f / "mask.png"), np.full((16, 16), 255, np.uint8))
    if meta is not None:
        (f / "meta.json").write_text(meta if isinstance(meta, str) else json.dumps(meta))
    return f


def _k_meta_invalid(tmp: Path) -> BadCase:
    f = _phantom_like(tmp, "badmeta", "{not json")
    return BadCase(input=str(f), shown="meta.json", match=r"cannot read meta\.json")


def _k_meta_reference(tmp: Path) -> BadCase:
    f = _phantom_like(tmp, "badref", {"format": "mrc-phantom", "reference": 99,
                                      "contrast_frames": [0, 1]})
    return BadCase(input=str(f), shown="meta.json", match=r"reference 99 .* outside 0\.\.3")


def _k_meta_value(tmp: Path) -> BadCase:
    f = _phantom_like(tmp, "badval", {"format": "mrc-phantom", "reference": "x"})
    return BadCase(input=str(f), shown="meta.json", match=r"invalid value")


def _k_meta_no_mask(tmp: Path) -> BadCase:
    f = _phantom_like(tmp, "nomask", {"format": "mrc-phantom"}, mask=False)
    return _case(f, r"no mask\.png")


def _k_meta_huge(tmp: Path) -> BadCase:
    f = _phantom_like(tmp, "hugemeta", " " * (2 << 20) + "{}")
    return BadCase(input=str(f), shown="meta.json", match=r"larger than")


def _k_mask_missing(tmp: Path) -> BadCase:
    return BadCase(input=str(_good_npy(tmp)), extra=("--mask", str(tmp / "nomask.png")),
                   shown="nomask.png", match=r"mask file does not exist")


def _flag_image_case(tmp: Path, flag: str, name: str, img: np.ndarray, match: str) -> BadCase:
    """Good frames with ``flag`` naming the image ``img``, written as ``name``."""
    m = tmp / name
    cv2.imwrite(str(m), img)
    return BadCase(input=str(_good_npy(tmp)), extra=(flag, str(m)), shown=name, match=match)


def _k_mask_size(tmp: Path) -> BadCase:
    return _flag_image_case(tmp, "--mask", "small.png", np.full((8, 8), 255, np.uint8),
                            r"mask shape \(8, 8\) differs")


def _k_mask_empty(tmp: Path) -> BadCase:
    return _flag_image_case(tmp, "--mask", "blank.png", np.zeros((32, 32), np.uint8),
                            r"mask is empty")


def _k_mask_corrupt(tmp: Path) -> BadCase:
    m = _write(tmp, "junkmask.png", b"\x89PNG\r\n\x1a\n" + bytes(20))
    return BadCase(input=str(_good_npy(tmp)), extra=("--mask", str(m)), shown="junkmask.png",
                   match=r"cannot decode mask|cannot read mask")


def _k_mask_fifo(tmp: Path) -> BadCase:
    m = tmp / "maskpipe.png"
    os.mkfifo(m)
    return BadCase(input=str(_good_npy(tmp)), extra=("--mask", str(m)), shown="maskpipe.png",
                   match=r"FIFO", child=True)


def _k_fov_size(tmp: Path) -> BadCase:
    return _flag_image_case(tmp, "--fov", "fov.png", np.full((9, 9), 255, np.uint8),
                            r"differs from the frames")


def _k_out_is_input(tmp: Path) -> BadCase:
    p = _good_npy(tmp, "same.npy")
    return BadCase(input=str(p), out=str(p), shown="same.npy", match=r"is the input")


def _k_out_is_input_dicom(tmp: Path) -> BadCase:
    p = _dcm(tmp, "same.dcm")
    return BadCase(input=str(p), out=str(p), shown="same.dcm", match=r"is the input")


def _k_out_hard_link(tmp: Path) -> BadCase:
    p = _good_npy(tmp, "orig.npy")
    link = tmp / "hard.npz"
    os.link(p, link)
    return BadCase(input=str(p), out=str(link), shown="hard.npz", match=r"is the input")


def _k_out_symlink(tmp: Path) -> BadCase:
    p = _good_npy(tmp, "target.npy")
    link = tmp / "soft.npz"
    link.symlink_to(p)
    return BadCase(input=str(p), out=str(link), shown="soft.npz", match=r"is the input")


def _k_out_is_mask(tmp: Path) -> BadCase:
    m = tmp / "vessels.png"
    cv2.imwrite(str(m), np.full((32, 32), 255, np.uint8))
    return BadCase(input=str(_good_npy(tmp)), extra=("--mask", str(m)), out=str(m),
                   shown="vessels.png", match=r"is the input")


def _k_out_folder(tmp: Path) -> BadCase:
    d = tmp / "existing"
    d.mkdir()
    return BadCase(input=str(_good_npy(tmp)), out=str(d), shown="existing",
                   match=r"is an existing folder")


def _k_out_input_folder(tmp: Path) -> BadCase:
    f = _phantom_like(tmp, "inputdir", None)
    return BadCase(input=str(f), out=str(f), shown="inputdir",
                   match=r"is the input|existing folder")


def _k_out_in_input_folder(tmp: Path) -> BadCase:
    f = _phantom_like(tmp, "frames", None, mask=False)
    return BadCase(input=str(f), out=str(f / "result.png"), shown="result.png",
                   match=r"inside the input folder")


def _k_out_parent_file(tmp: Path) -> BadCase:
    f = _write(tmp, "afile", b"x")
    return BadCase(input=str(_good_npy(tmp)), out=str(f / "run.npz"), shown="afile",
                   match=r"is not a folder")


def _k_out_parent_missing(tmp: Path) -> BadCase:
    return BadCase(input=str(_good_npy(tmp)), out=str(tmp / "no" / "such" / "run.npz"),
                   shown="run.npz", match=r"does not exist")


def _k_out_proc(tmp: Path) -> BadCase:
    return BadCase(input=str(_good_npy(tmp)), out="/proc/x.npz", shown="/proc/x.npz",
                   match=r"under /proc")


def _k_out_dev_null(tmp: Path) -> BadCase:
    return BadCase(input=str(_good_npy(tmp)), out="/dev/null", shown="/dev/null",
                   match=r"under /dev")


def _k_out_fifo(tmp: Path) -> BadCase:
    p = tmp / "outpipe.npz"
    os.mkfifo(p)
    return BadCase(input=str(_good_npy(tmp)), out=str(p), shown="outpipe.npz",
                   match=r"FIFO", child=True)


def _k_non_utf8_name(tmp: Path) -> BadCase:
    p = Path(os.fsdecode(os.fsencode(tmp) + b"/caf\xe9-nan.npy"))
    np.save(p, np.full((3, 8, 8), np.nan, np.float32))
    return BadCase(input=str(p), shown="nan.npy", match=r"NaN or infinite")


def _k_empty_path(tmp: Path) -> BadCase:
    return BadCase(input="", shown="path", match=r"path: empty")


CORPUS: list[Kind] = [
    Kind(f.__name__[3:], f)
    for f in (
        _k_missing, _k_empty_dcm, _k_text_dcm, _k_unknown_ext, _k_no_pixels, _k_rgb, _k_ct,
        _k_truncated_header, _k_truncated_before_pixels, _k_truncated_pixels, _k_frames_abc,
        _k_frames_zero, _k_no_photometric, _k_bits12, _k_rows_zero, _k_bits_stored_bad,
        _k_htj2k, _k_dicom_huge, _k_jpeg_scan, _k_jpeg_garbage, _k_jpeg_short,
        _k_jpeg_truncated_file, _k_series_sizes, _k_series_mixed, _k_series_multiframe,
        _k_fifo, _k_dev_zero, _k_link_dev_zero, _k_proc, _k_npy_4d, _k_npy_2d,
        _k_npy_all_nan, _k_npy_nan_patch, _k_npy_inf, _k_npy_object, _k_npy_bool,
        _k_npy_complex, _k_npy_huge_header, _k_npy_truncated, _k_npy_garbage, _k_npz_keys,
        _k_npz_garbage, _k_npz_empty, _k_npy_no_frames, _k_png_sizes, _k_png_colour,
        _k_png_transparent, _k_mixed_formats, _k_empty_folder, _k_text_folder,
        _k_png_truncated, _k_png_garbage, _k_png_header_bomb, _k_png_many_large,
        _k_tiff_bomb, _k_jpeg_corrupt, _k_gif_colour, _k_bmp_garbage, _k_tiff_garbage,
        _k_video_garbage, _k_video_empty, _k_meta_invalid, _k_meta_reference, _k_meta_value,
        _k_meta_no_mask, _k_meta_huge, _k_mask_missing, _k_mask_size, _k_mask_empty,
        _k_mask_corrupt, _k_mask_fifo, _k_fov_size, _k_out_is_input, _k_out_is_input_dicom,
        _k_out_hard_link, _k_out_symlink, _k_out_is_mask, _k_out_folder,
        _k_out_input_folder, _k_out_in_input_folder, _k_out_parent_file,
        _k_out_parent_missing, _k_out_proc, _k_out_dev_null, _k_out_fifo,
        _k_non_utf8_name, _k_empty_path,
    )
]
