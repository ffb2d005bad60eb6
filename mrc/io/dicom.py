"""DICOM reading: XA/RF cines (classic and Enhanced) and single-frame series in a folder.

Pixel data decode through pydicom's pixel decoders (pydicom itself for native and RLE data,
python-gdcm for JPEG Lossless, JPEG baseline/extended, JPEG-LS and JPEG 2000). The dataset
is never modified in a way that leaks: the Modality LUT, MONOCHROME1 inversion and window
are computed on copies.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import logging
import math
import os
import signal
import struct
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pydicom
from pydicom.dataset import Dataset
from pydicom.errors import InvalidDicomError
from pydicom.multival import MultiValue
from pydicom.uid import UID

from mrc.errors import MRCError, SequenceError
from mrc.io._common import LOGGER, _describe, _error, _natural_key, _quiet_pydicom
from mrc.io._quiet import QUIET_LOCK, quiet_stderr
from mrc.io.limits import check_decoded_size, format_bytes, resolve_memory_limit
from mrc.io.paths import check_input_path

__all__ = ["deidentified_metadata", "read_dicom", "read_dicom_series"]

# Allow-list (never a deny-list): only these elements may reach `Sequence.metadata`.
_ALLOWED_KEYWORDS = (
    "Modality",
    "Manufacturer",
    "ManufacturerModelName",
    "ImageType",
    "BodyPartExamined",
    "Rows",
    "Columns",
    "SamplesPerPixel",
    "PhotometricInterpretation",
    "BitsAllocated",
    "BitsStored",
    "HighBit",
    "PixelRepresentation",
    "NumberOfFrames",
    "PixelIntensityRelationship",
    "RescaleSlope",
    "RescaleIntercept",
    "WindowCenter",
    "WindowWidth",
    "ImagerPixelSpacing",
    "PixelSpacing",
    "EstimatedRadiographicMagnificationFactor",
    "DistanceSourceToDetector",
    "DistanceSourceToPatient",
    "FrameTime",
    "CineRate",
    "RecommendedDisplayFrameRate",
    "KVP",
    "XRayTubeCurrent",
    "ExposureTime",
    "Exposure",
    "AveragePulseWidth",
    "RadiationSetting",
    "PositionerMotion",
    "PositionerPrimaryAngle",
    "PositionerSecondaryAngle",
    "FieldOfViewShape",
    "FieldOfViewDimensions",
    "IntensifierSize",
    "HeartRate",
)

# Explicit opt-in only (``keep_identifiers=True``).
_IDENTIFYING_KEYWORDS = (
    "PatientName",
    "PatientID",
    "PatientBirthDate",
    "PatientSex",
    "OtherPatientIDs",
    "AccessionNumber",
    "InstitutionName",
    "InstitutionAddress",
    "ReferringPhysicianName",
    "OperatorsName",
    "PerformingPhysicianName",
    "StudyID",
    "StudyDate",
    "StudyTime",
    "SeriesDate",
    "AcquisitionDate",
    "ContentDate",
    "StudyDescription",
    "SeriesDescription",
    "StudyInstanceUID",
    "SeriesInstanceUID",
    "SOPInstanceUID",
)

# Cross-sectional modalities / SOP classes: a 3D volume, not a 2D projection cine.
_VOLUME_MODALITIES = frozenset({"CT", "MR", "PT", "NM"})
_VOLUME_SOP_CLASSES = frozenset(
    {
        "1.2.840.10008.5.1.4.1.1.2",  # CT
        "1.2.840.10008.5.1.4.1.1.2.1",  # Enhanced CT
        "1.2.840.10008.5.1.4.1.1.4",  # MR
        "1.2.840.10008.5.1.4.1.1.4.1",  # Enhanced MR
        "1.2.840.10008.5.1.4.1.1.128",  # PET
        "1.2.840.10008.5.1.4.1.1.130",  # Enhanced PET
        "1.2.840.10008.5.1.4.1.1.20",  # NM
        "1.2.840.10008.5.1.4.1.1.13.1.1",  # X-Ray 3D Angiographic
        "1.2.840.10008.5.1.4.1.1.13.1.2",  # X-Ray 3D Craniofacial
        "1.2.840.10008.5.1.4.1.1.13.1.3",  # Breast Tomosynthesis
    }
)

# Remedies for compressed transfer syntaxes without an installed decoder (BSD plugins first;
# pylibjpeg-libjpeg is GPL and is not suggested).
_GDCM = "pip install python-gdcm"
_OPENJPEG = "pip install pylibjpeg pylibjpeg-openjpeg"
_REMEDY_BY_PREFIX = (
    ("1.2.840.10008.1.2.4.20", _OPENJPEG),  # HTJ2K (.201/.202/.203)
    ("1.2.840.10008.1.2.4.9", f"{_GDCM} (or {_OPENJPEG})"),  # JPEG 2000
    ("1.2.840.10008.1.2.4.8", f"{_GDCM} (or pip install pyjpegls)"),  # JPEG-LS
    ("1.2.840.10008.1.2.4.", _GDCM),  # JPEG baseline/extended/lossless
    ("1.2.840.10008.1.2.5", "pip install pylibjpeg pylibjpeg-rle"),  # RLE
)

# Secondary Capture (single-frame and the multi-frame families, .7 and .7.x): a flat image
# whatever its Modality says (a CT or MR screenshot is not a volume).
_SECONDARY_CAPTURE_PREFIX = "1.2.840.10008.5.1.4.1.1.7"

# Where a DICOM image's pixels are: a dataset without them, from a file whose meta says it
# is an image, was cut short (the pixel data come last).
_PIXEL_KEYWORDS = ("PixelData", "FloatPixelData", "DoubleFloatPixelData")
_NUMERIC_TEXT = frozenset("0123456789+-.eE ")


@dataclass
class _DicomParts:
    """What one DICOM object gives to a :class:`~mrc.io.Sequence` (internal)."""

    frames: np.ndarray
    bits_stored: int
    window: tuple[float, float] | None
    spacing_mm: float | None
    spacing_source: str
    frame_time_ms: float | np.ndarray | None
    metadata: dict[str, Any] = field(default_factory=dict)
    sort_key: tuple[Any, ...] = ()
    series: str = ""
    time_s: float | None = None


# --------------------------------------------------------------------------- values


def _plain(value: Any) -> Any:
    """A DICOM value as plain Python (float/int/str/list); None for what is not plain."""
    if isinstance(value, MultiValue | list | tuple):
        items = [_plain(v) for v in value]
        return items
    if isinstance(value, UID):
        return None
    if isinstance(value, bool | int | float | str):
        if isinstance(value, float) or type(value).__name__ in ("DSfloat", "DSdecimal"):
            return float(value)
        if isinstance(value, int):
            return int(value)
        return str(value)
    if isinstance(value, bytes):
        return None
    try:
        return float(value)
    except (TypeError, ValueError):
        return str(value)


def _first_float(value: Any) -> float | None:
    if value is None:
        return None
    if isinstance(value, MultiValue | list | tuple):
        if len(value) == 0:
            return None
        value = value[0]
    try:
        out = float(value)
    except (TypeError, ValueError):
        return None
    return out if math.isfinite(out) else None


def _floats(value: Any) -> list[float] | None:
    if value is None:
        return None
    seq = list(value) if isinstance(value, MultiValue | list | tuple) else [value]
    try:
        out = [float(v) for v in seq]
    except (TypeError, ValueError):
        return None
    return out if out and all(math.isfinite(v) for v in out) else None


def _find(ds: Dataset, keyword: str, frame: int = 0) -> tuple[Any, str]:
    """Look up `keyword` at top level, then in the Shared, then Per-frame Functional Groups.

    Returns ``(value, where)``; ``(None, "")`` when absent. `where` is ``""`` at top level,
    else e.g. ``" in SharedFunctionalGroupsSequence > PixelMeasuresSequence"``.
    """
    if keyword in ds and ds[keyword].value not in (None, ""):
        return ds[keyword].value, ""
    for group_kw in ("SharedFunctionalGroupsSequence", "PerFrameFunctionalGroupsSequence"):
        groups = ds.get(group_kw)
        if not groups:
            continue
        item = groups[min(frame, len(groups) - 1)] if group_kw.startswith("Per") else groups[0]
        for elem in item:
            if elem.VR != "SQ" or not elem.value:
                continue
            inner = elem.value[0]
            if keyword in inner and inner[keyword].value not in (None, ""):
                return inner[keyword].value, f" in {group_kw} > {elem.keyword}"
    return None, ""


def _tag(keyword: str) -> str:
    from pydicom.datadict import tag_for_keyword

    tag = tag_for_keyword(keyword)
    if tag is None:
        return keyword
    return f"({tag >> 16:04X},{tag & 0xFFFF:04X}) {keyword}"


# --------------------------------------------------------------------------- metadata


def _registered_uid_name(source: Dataset | None, keyword: str) -> str | None:
    """The registered name of a UID element (e.g. a SOP class), never the raw UID.

    A malformed element gives None: metadata is informative and never fatal.
    """
    if source is None:
        return None
    try:
        value = source.get(keyword)
        name = UID(str(value)).name if value else None
    except Exception:
        return None
    return name if name and name != str(value) else None


def deidentified_metadata(ds: Dataset, *, keep_identifiers: bool = False) -> dict[str, Any]:
    """Build the non-identifying metadata of a DICOM dataset from an allow-list.

    Parameters
    ----------
    ds : pydicom.dataset.Dataset
        Read only; not modified.
    keep_identifiers : bool
        Explicit opt-in: add patient/study identifiers (names, IDs, dates, UIDs) under the
        ``"identifiers"`` key.

    Returns
    -------
    dict
        Keys are DICOM keywords of allow-listed elements (looked up in the functional
        groups of Enhanced objects too), plus ``"SOPClassName"`` and
        ``"TransferSyntaxName"``. Values are plain Python (str, int, float, list).

    Examples
    --------
    >>> from pydicom.dataset import Dataset
    >>> ds = Dataset()
    >>> ds.PatientName, ds.Modality, ds.Rows = "Doe^Jane", "XA", 4
    >>> deidentified_metadata(ds)
    {'Modality': 'XA', 'Rows': 4}
    """
    out: dict[str, Any] = {}
    for kw in _ALLOWED_KEYWORDS:
        try:
            value, _ = _find(ds, kw)
            value = _plain(value) if value is not None else None
        except Exception:  # a malformed element is left out, never fatal
            continue
        if value is not None and value != "" and value != []:
            out[kw] = value
    meta = ds.file_meta if hasattr(ds, "file_meta") else None
    for key, source, tag in (
        ("SOPClassName", ds, "SOPClassUID"),
        ("TransferSyntaxName", meta, "TransferSyntaxUID"),
    ):
        name = _registered_uid_name(source, tag)
        if name is not None:
            out[key] = name
    if keep_identifiers:
        ids: dict[str, Any] = {}
        for kw in _IDENTIFYING_KEYWORDS:
            try:
                if kw in ds and ds[kw].value not in (None, ""):
                    val = ds[kw].value
                    ids[kw] = [str(v) for v in val] if isinstance(val, MultiValue) else str(val)
            except Exception:
                continue
        out["identifiers"] = ids
    return out


# --------------------------------------------------------------------------- geometry/time


def _spacing(ds: Dataset) -> tuple[float | None, str, list[float] | None]:
    """Pixel spacing for projection X-ray: ``(mm, source, [row, col] mm)``.

    Order: (0018,1164) ImagerPixelSpacing / (0018,1114) EstimatedRadiographicMagnification-
    Factor; (0028,0030) PixelSpacing; ImagerPixelSpacing / (SID / SOD) from (0018,1110) and
    (0018,1111); ImagerPixelSpacing uncorrected (detector plane). Non-square spacing gives
    the mean of row and column spacing; both are returned.
    """
    ips_v, ips_where = _find(ds, "ImagerPixelSpacing")
    ips = _floats(ips_v)
    ps_v, ps_where = _find(ds, "PixelSpacing")
    ps = _floats(ps_v)
    mag_v, mag_where = _find(ds, "EstimatedRadiographicMagnificationFactor")
    mag = _first_float(mag_v)
    ips = ips if ips is not None and len(ips) == 2 and min(ips) > 0 else None
    ps = ps if ps is not None and len(ps) == 2 and min(ps) > 0 else None

    if ips is not None and mag is not None and mag > 0:
        rc = [v / mag for v in ips]
        src = (
            f"{_tag('ImagerPixelSpacing')}{ips_where} corrected by "
            f"{_tag('EstimatedRadiographicMagnificationFactor')}{mag_where}"
        )
        return float(np.mean(rc)), src, rc
    if ps is not None:
        return float(np.mean(ps)), f"{_tag('PixelSpacing')}{ps_where}", ps
    if ips is not None:
        sid = _first_float(_find(ds, "DistanceSourceToDetector")[0])
        sod = _first_float(_find(ds, "DistanceSourceToPatient")[0])
        if sid and sod and sid > 0 and sod > 0:
            rc = [v * sod / sid for v in ips]
            src = (
                f"{_tag('ImagerPixelSpacing')}{ips_where} corrected by "
                f"{_tag('DistanceSourceToPatient')} / {_tag('DistanceSourceToDetector')}"
            )
            return float(np.mean(rc)), src, rc
        src = f"{_tag('ImagerPixelSpacing')}{ips_where} (detector plane, no magnification)"
        return float(np.mean(ips)), src, ips
    return None, "none", None


def _parse_tm(value: Any) -> float | None:
    """DICOM TM (``HHMMSS.FFFFFF`` or ``HH:MM:SS``) as seconds since midnight."""
    text = str(value or "").strip().replace(":", "")
    if len(text) < 2 or not text[:2].isdigit():
        return None
    try:
        hh = int(text[0:2])
        mm = int(text[2:4]) if len(text) >= 4 else 0
        ss = float(text[4:]) if len(text) > 4 else 0.0
    except ValueError:
        return None
    return hh * 3600.0 + mm * 60.0 + ss


def _parse_dt(value: Any) -> _dt.datetime | None:
    """DICOM DT (``YYYYMMDDHHMMSS.FFFFFF&ZZXX``) as a naive datetime (offset dropped)."""
    text = str(value or "").strip()
    for sep in ("+", "-"):
        if sep in text[8:]:
            text = text[: 8 + text[8:].index(sep)]
    try:
        base = _dt.datetime.strptime(text[:14].ljust(14, "0"), "%Y%m%d%H%M%S")
    except ValueError:
        return None
    frac = text[15:21] if text[14:15] == "." and text[15:21].isdigit() else ""
    return base.replace(microsecond=int(frac.ljust(6, "0"))) if frac else base


def _frame_time(ds: Dataset, n_frames: int) -> tuple[float | np.ndarray | None, str]:
    """Frame time in ms: a float interval, per-frame timestamps (T,), or None."""
    ft = _first_float(_find(ds, "FrameTime")[0])
    if ft is not None and ft > 0:
        return ft, _tag("FrameTime")
    vec = _floats(_find(ds, "FrameTimeVector")[0])
    if vec is not None:
        if len(vec) == n_frames:
            # Entry i is the interval between frames i-1 and i; entry 0 is 0 by the standard.
            times = np.concatenate([[0.0], np.cumsum(np.asarray(vec[1:], np.float64))])
            return times, _tag("FrameTimeVector")
        LOGGER.warning(
            "(0018,1065) FrameTimeVector has %d values for %d frames; ignored",
            len(vec),
            n_frames,
        )
    pf = ds.get("PerFrameFunctionalGroupsSequence")
    if pf and len(pf) == n_frames and n_frames > 1:
        stamps: list[_dt.datetime] = []
        for item in pf:
            fc = item.get("FrameContentSequence")
            t = None
            if fc:
                t = _parse_dt(fc[0].get("FrameReferenceDateTime")) or _parse_dt(
                    fc[0].get("FrameAcquisitionDateTime")
                )
            if t is None:
                break
            stamps.append(t)
        if len(stamps) == n_frames:
            times = np.array([(s - stamps[0]).total_seconds() * 1000.0 for s in stamps], np.float64)
            if np.all(np.diff(times) > 0):
                return times, "(0020,9111) FrameContentSequence > FrameReferenceDateTime"
    for kw in ("CineRate", "RecommendedDisplayFrameRate"):
        rate = _first_float(_find(ds, kw)[0])
        if rate is not None and rate > 0:
            return 1000.0 / rate, _tag(kw)
    return None, "none"


def _window(ds: Dataset) -> tuple[float, float] | None:
    """Display window ``(center, width)`` from VOI elements (first value), or None."""
    center = _first_float(_find(ds, "WindowCenter")[0])
    width = _first_float(_find(ds, "WindowWidth")[0])
    if center is not None and width is not None and width > 0:
        return center, width
    voi, _ = _find(ds, "VOILUTSequence")
    if voi:
        desc = voi[0].get("LUTDescriptor")
        if desc and len(desc) == 3 and int(desc[0]) > 1:
            n = int(desc[0])
            first = int(desc[1])
            # A VOI LUT shown as its linear span: input range [first, first + n).
            return first + n / 2.0, float(n)
    return None


def _rescale(ds: Dataset, n_frames: int) -> list[tuple[float, float]]:
    """Rescale (slope, intercept) per frame (functional groups of Enhanced objects too)."""
    out = []
    for i in range(n_frames if "PerFrameFunctionalGroupsSequence" in ds else 1):
        slope = _first_float(_find(ds, "RescaleSlope", frame=i)[0])
        inter = _first_float(_find(ds, "RescaleIntercept", frame=i)[0])
        out.append((1.0 if slope is None else slope, 0.0 if inter is None else inter))
    return out * (n_frames if len(out) == 1 else 1)


# --------------------------------------------------------------------------- heartbeat

# A multiplex group or channel whose label or source code names one of these is an ECG.
_ECG_WORDS = ("ecg", "ekg", "electrocardio", "lead")


def _r_wave_frames(ds: Dataset, n_frames: int, path: Path) -> list[int] | None:
    """0-based frame indices from (0028,6040) R Wave Pointer, None when absent.

    The element holds DICOM frame numbers, and frame numbers of a multi-frame image
    start at 1 (PS3.3 C.7.6.6, Multi-frame Module: the first frame is frame 1), so
    frame number ``n`` is index ``n - 1``. Values outside ``1..NumberOfFrames`` are
    dropped with a warning.
    """
    if "RWavePointer" not in ds:
        return None
    try:
        raw = ds["RWavePointer"].value
        values = [int(v) for v in (raw if isinstance(raw, MultiValue | list | tuple) else [raw])]
    except Exception as exc:  # informative, never fatal
        LOGGER.warning("%s: (0028,6040) RWavePointer unreadable (%s); ignored", path,
                       _describe(exc))
        return None
    kept = sorted({v - 1 for v in values if 1 <= v <= n_frames})
    if len(kept) < len(set(values)):
        LOGGER.warning(
            "%s: (0028,6040) RWavePointer values %s outside the frame numbers 1..%d; dropped",
            path, sorted(v for v in set(values) if not 1 <= v <= n_frames)[:8], n_frames,
        )
    return kept or None


def _is_ecg_group(item: Dataset) -> int | None:
    """Index of the first ECG channel of a (5400,0100) multiplex group, or None."""
    label = str(item.get("MultiplexGroupLabel", "") or "").lower()
    channels = item.get("ChannelDefinitionSequence") or []
    for i, ch in enumerate(channels):
        words = [label, str(ch.get("ChannelLabel", "") or "").lower()]
        for src in ch.get("ChannelSourceSequence") or []:
            words.append(str(src.get("CodeMeaning", "") or "").lower())
        if any(w in text for text in words for w in _ECG_WORDS):
            return i
    if any(w in label for w in _ECG_WORDS):
        return 0
    return None


def _ecg_r_wave_frames(
    ds: Dataset, frame_time: float | np.ndarray | None, n_frames: int, path: Path
) -> list[float] | None:
    """R waves of the ECG in (5400,0100) Waveform Sequence, as fractional frame positions.

    Sample ``k`` of a multiplex group is at ``MultiplexGroupTimeOffset + 1000 k / fs`` ms
    ((0018,1068), (003A,001A)); frame ``i`` at ``FrameDelay + t_i`` ms ((0018,1066), and
    ``t_i`` from (0018,1063) FrameTime or (0018,1065) FrameTimeVector). Both are taken
    relative to the same reference time of the instance (an assumption: the acquisition
    start); absent offsets count as 0. An R peak maps to
    the frame position interpolated between the frame times, and is kept within half a
    frame of the run. None without an ECG or a frame time; a damaged waveform is logged
    and ignored (metadata is never fatal).
    """
    groups = ds.get("WaveformSequence")
    if not groups or frame_time is None or n_frames < 2:
        return None
    from mrc.cardiac import detect_r_peaks
    from mrc.io.sequence import frame_timestamps_ms

    times = frame_timestamps_ms(frame_time, n_frames)
    delay = _first_float(ds.get("FrameDelay")) or 0.0
    times = times + delay
    half = 0.5 * float(np.median(np.diff(times)))
    for index, item in enumerate(groups):
        channel = _is_ecg_group(item)
        if channel is None:
            continue
        try:
            fs = _first_float(item.get("SamplingFrequency"))
            if fs is None or fs <= 0:
                raise ValueError("(003A,001A) SamplingFrequency missing or not positive")
            samples = np.asarray(ds.waveform_array(index), dtype=np.float64)[:, channel]
            offset = _first_float(item.get("MultiplexGroupTimeOffset")) or 0.0
            peaks = detect_r_peaks(samples, fs)
        except Exception as exc:
            LOGGER.warning("%s: ECG in (5400,0100) WaveformSequence item %d unreadable (%s); "
                           "ignored", path, index + 1, _describe(exc))
            continue
        t_peaks = offset + peaks * 1000.0 / fs
        inside = (t_peaks >= times[0] - half) & (t_peaks <= times[-1] + half)
        frames = np.interp(t_peaks[inside], times, np.arange(n_frames, dtype=np.float64),
                           left=np.nan, right=np.nan)
        # Within half a frame outside the run: extrapolate with the end intervals.
        first, last = times[1] - times[0], times[-1] - times[-2]
        t_in = t_peaks[inside]
        frames = np.where(t_in < times[0], (t_in - times[0]) / first, frames)
        frames = np.where(t_in > times[-1], n_frames - 1 + (t_in - times[-1]) / last, frames)
        return [round(float(v), 3) for v in frames] or None
    return None


# --------------------------------------------------------------------------- pixels


def _int_element(ds: Dataset, keyword: str, path: Path, *, default: int) -> int:
    """An integer element (IS/US/SS), `default` when absent; a damaged value names the tag."""
    try:
        raw = ds.get(keyword)
    except Exception as exc:  # pydicom parses values lazily; a damaged one raises here
        raise _error(
            path,
            f"{_tag(keyword)} cannot be read ({_describe(exc)})",
            "the file header is damaged; copy or export the file again",
        ) from exc
    if isinstance(raw, MultiValue | list | tuple):
        raw = raw[0] if len(raw) else None
    if raw is None or (isinstance(raw, str | bytes) and not raw.strip()):
        return default
    try:
        value = float(raw)
        if not math.isfinite(value) or value != int(value):
            raise ValueError(raw)
        return int(value)
    except (TypeError, ValueError):
        text = str(raw)
        found = (
            f"'{text.strip()}'"
            if len(text) <= 16 and set(text) <= _NUMERIC_TEXT
            else "a value that is not a number"
        )
        raise _error(
            path,
            f"{_tag(keyword)} is {found} where an integer is expected",
            "the file header is damaged; copy or export the file again",
        ) from None


def _sop_class_name(ds: Dataset) -> tuple[str, str]:
    """The SOP class UID (dataset, else file meta) and its registered name."""
    sop = str(ds.get("SOPClassUID", "") or "")
    if not sop and hasattr(ds, "file_meta"):
        sop = str(ds.file_meta.get("MediaStorageSOPClassUID", "") or "")
    if not sop:
        return "", "unknown SOP class"
    name = UID(sop).name
    return sop, ("unregistered SOP class" if name == sop else name)


def _check_image(ds: Dataset, path: Path) -> None:
    """Refuse what is not a 2D grey-level projection cine (no pixels, colour, volume)."""
    sop, sop_name = _sop_class_name(ds)
    if not any(k in ds for k in _PIXEL_KEYWORDS):
        if len(ds) == 0 and "Image Storage" in sop_name:  # only the file meta was read
            raise _error(
                path,
                f"truncated: the file ends inside its header, before any data element "
                f"({sop_name})",
                "the file is incomplete; copy or export it again",
            )
        if "Image Storage" in sop_name or "Rows" in ds:
            # The file reads to its end without an error: an image object stored without
            # its pixels (a header-only export), or one cut short exactly where they begin.
            # Nothing in the bytes tells the two apart, so both are named.
            raise _error(
                path,
                f"no (7FE0,0010) PixelData in an image object ({sop_name}): it was stored "
                "without its pixels (a header-only export), or the file was cut short "
                "right before them",
                "export the image again with its pixel data, or copy the file again",
            )
        raise _error(
            path,
            f"DICOM object is not an image: no (7FE0,0010) PixelData ({sop_name})",
            "pass an XA/RF image file (not a report, presentation state or DICOMDIR)",
        )
    modality = str(ds.get("Modality", "") or "").upper()
    flat = sop == _SECONDARY_CAPTURE_PREFIX or sop.startswith(_SECONDARY_CAPTURE_PREFIX + ".")
    if sop in _VOLUME_SOP_CLASSES or (modality in _VOLUME_MODALITIES and not flat):
        raise _error(
            path,
            f"3D volume ({sop_name}, Modality {modality or 'unknown'})",
            "a 2D projection cine (XA/RF, DX/CR) is expected",
        )
    spp = _int_element(ds, "SamplesPerPixel", path, default=1)
    photometric = str(ds.get("PhotometricInterpretation", "") or "").strip().upper()
    if not photometric:
        raise _error(
            path,
            "(0028,0004) PhotometricInterpretation is missing (MONOCHROME1 or MONOCHROME2 "
            "expected)",
            "the file is incomplete; export it again with its image pixel attributes",
        )
    if spp != 1 or photometric not in ("MONOCHROME1", "MONOCHROME2"):
        raise _error(
            path,
            f"colour image ((0028,0002) SamplesPerPixel {spp}, (0028,0004) "
            f"PhotometricInterpretation {photometric[:16]})",
            "a grey-level (MONOCHROME1/2) 2D cine is expected",
        )
    rows = _int_element(ds, "Rows", path, default=0)
    cols = _int_element(ds, "Columns", path, default=0)
    if rows <= 0 or cols <= 0:
        raise _error(
            path,
            f"invalid image size (0028,0010) Rows {rows} x (0028,0011) Columns {cols}",
            "the file header is damaged; copy or export the file again",
        )
    bits = _int_element(ds, "BitsAllocated", path, default=0)
    if bits not in (8, 16, 32, 64):
        raise _error(
            path,
            f"unsupported (0028,0100) BitsAllocated {bits}",
            "8, 16 or 32 bits per pixel are supported",
        )
    n_frames = _int_element(ds, "NumberOfFrames", path, default=1)
    if n_frames < 1:
        raise _error(
            path,
            f"(0028,0008) NumberOfFrames is {n_frames}; at least 1 is expected",
            "the file header is damaged; copy or export the file again",
        )
    bits_stored = _int_element(ds, "BitsStored", path, default=bits)
    if not 1 <= bits_stored <= bits:
        raise _error(
            path,
            f"(0028,0101) BitsStored {bits_stored} outside 1..{bits} (BitsAllocated)",
            "the file header is damaged; copy or export the file again",
        )


def _check_decoder(ds: Dataset, path: Path) -> None:
    from pydicom.pixels.decoders.base import get_decoder

    ts = ds.file_meta.get("TransferSyntaxUID") if hasattr(ds, "file_meta") else None
    if not ts:
        raise _error(
            path,
            "no (0002,0010) TransferSyntaxUID in the file meta information",
            "re-export the file as DICOM Part 10",
        )
    ts = UID(str(ts))
    try:
        decoder = get_decoder(ts)
    except NotImplementedError as exc:
        raise _error(
            path,
            f"transfer syntax {ts.name} has no pixel data decoder in pydicom",
            "export the file uncompressed or as JPEG Lossless",
        ) from exc
    if not decoder.is_available:
        remedy = next((r for p, r in _REMEDY_BY_PREFIX if str(ts).startswith(p)), "")
        raise _error(
            path,
            f"no decoder installed for transfer syntax {ts.name}",
            remedy or "install a pydicom pixel data plugin for it",
        )
    if not ts.is_encapsulated and "PixelData" in ds:
        from pydicom.pixels.utils import get_expected_length

        expected = get_expected_length(ds, "bytes")
        got = len(ds.PixelData)
        if got < expected:
            raise _error(
                path,
                f"truncated pixel data: {got} bytes of {expected} expected",
                "the file is incomplete; copy or export it again",
            )


@contextlib.contextmanager
def _silenced_decoders(path: Path) -> Iterator[None]:
    """Keep the pixel decoders' own output off the terminal while they run.

    pydicom's decoders log failures (with tracebacks) on child loggers such as
    ``pydicom.pixels.decoders.base``, whose records a filter on the ``pydicom`` logger
    does not see; they are stopped at the ``pydicom`` logger here. The JPEG codecs of
    python-gdcm print to the C ``stderr`` ("Corrupt JPEG data: ..."), which
    :func:`~mrc.io._quiet.quiet_stderr` redirects. Both are logged, redacted, at DEBUG on
    ``mrc.io``: the failure itself becomes one :class:`SequenceError`. Decodes in other
    threads wait meanwhile (the logger and fd 2 are process-wide).
    """
    pyd = logging.getLogger("pydicom")
    records: list[str] = []

    class _Collect(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            records.append(record.getMessage())

    handler = _Collect(logging.DEBUG)
    with QUIET_LOCK:  # one decode at a time changes the logger (and fd 2): no interleaving
        old_propagate = pyd.propagate
        pyd.addHandler(handler)
        pyd.propagate = False
        try:
            with quiet_stderr(path, records):
                yield
        finally:
            pyd.removeHandler(handler)
            pyd.propagate = old_propagate


def _plugins(ds: Dataset) -> tuple[str, ...]:
    """The pixel decoder plugins installed for the dataset's transfer syntax."""
    from pydicom.pixels.decoders.base import get_decoder

    try:
        ts = UID(str(ds.file_meta.TransferSyntaxUID))
        return tuple(get_decoder(ts).available_plugins)
    except Exception:  # _check_decoder has named the problem already
        return ()


def _pixel_array(ds: Dataset, path: Path) -> np.ndarray:
    """Decode the pixel data, keeping the process alive whatever the bytes hold.

    python-gdcm aborts the whole process (a C++ exception through ``std::terminate``) on
    some damaged JPEG streams. So a syntax Pillow decodes too (JPEG Baseline/Extended,
    JPEG 2000) is decoded by Pillow first, and gdcm runs in a forked child process whose
    crash becomes one :class:`SequenceError`. Where ``os.fork`` does not exist the decoder
    runs in this process.
    """
    plugins = _plugins(ds)
    if "pillow" in plugins:
        try:
            ds.pixel_array_options(decoding_plugin="pillow")
            return ds.pixel_array
        except Exception as exc:  # e.g. 12-bit JPEG, which Pillow does not decode
            LOGGER.debug("%s: Pillow could not decode the pixel data: %s", path, _describe(exc))
        finally:
            ds.pixel_array_options(decoding_plugin="")
    if "gdcm" in plugins and hasattr(os, "fork"):
        ds.pixel_array_options(decoding_plugin="gdcm")
        try:
            return _decode_in_child(ds, path)
        finally:
            ds.pixel_array_options(decoding_plugin="")
    return ds.pixel_array


def _decode_in_child(ds: Dataset, path: Path) -> np.ndarray:
    """``ds.pixel_array`` computed in a forked child and sent back through a pipe.

    The child writes a small JSON header (dtype, shape, or the error) and the raw array;
    the parent reads it into one preallocated array. A child killed by a signal (the
    decoder aborted) gives a :class:`SequenceError` naming the file.
    """
    import json

    r, w = os.pipe()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # fork with threads: the
        pid = os.fork()  # child only decodes and writes to the pipe, then _exit()s
    if pid == 0:  # pragma: no cover - the child
        code = 0
        try:
            os.close(r)
            with os.fdopen(w, "wb") as out:
                try:
                    arr = np.ascontiguousarray(ds.pixel_array)
                    head = {"dtype": arr.dtype.str, "shape": list(arr.shape)}
                except Exception as exc:
                    arr, head = None, {"error": _describe(exc)}
                    code = 1
                raw = json.dumps(head).encode()
                out.write(struct.pack("<I", len(raw)) + raw)
                if arr is not None:
                    out.write(memoryview(arr).cast("B"))
        finally:
            os._exit(code)
    os.close(w)
    arr = None
    head: dict[str, Any] = {}
    try:
        with os.fdopen(r, "rb") as inp:
            size = inp.read(4)
            if len(size) == 4:
                n = struct.unpack("<I", size)[0]
                head = json.loads(inp.read(min(n, 1 << 16)) or b"{}")
            if "shape" in head:
                arr = np.empty(head["shape"], np.dtype(head["dtype"]))
                view = memoryview(arr).cast("B")
                got = 0
                while got < view.nbytes:
                    k = inp.readinto(view[got:])
                    if not k:
                        break
                    got += k
                if got < view.nbytes:
                    arr = None
    finally:
        _, status = os.waitpid(pid, 0)
    if os.WIFSIGNALED(status):
        sig = os.WTERMSIG(status)
        if sig == signal.SIGKILL:  # the kernel's out-of-memory killer, most likely
            raise _error(
                path,
                "the pixel data decoder was killed (signal 9) while decoding, most likely "
                "for lack of memory",
                "close other programs, or lower MRC_MEMORY_LIMIT to refuse such files up front",
            )
        raise _error(
            path,
            f"the pixel data decoder crashed (signal {sig}) on the compressed "
            "(7FE0,0010) PixelData: the data are corrupt",
            "the file is damaged; copy or export it again",
        )
    if arr is None:
        raise RuntimeError(head.get("error", "the decoder returned no pixel data"))
    return arr


def _decode(
    ds: Dataset, path: Path, limit: tuple[int, str]
) -> tuple[np.ndarray, list[str], tuple[float, float]]:
    """Frames (T, H, W) after Modality LUT and MONOCHROME1 inversion, notes, output range.

    The output range is the Modality LUT output of the stored range (used to mirror the
    window of MONOCHROME1 data). The declared size is checked against `limit` first.
    """
    n_frames = _int_element(ds, "NumberOfFrames", path, default=1)
    rows = _int_element(ds, "Rows", path, default=0)
    cols = _int_element(ds, "Columns", path, default=0)
    bits_alloc = _int_element(ds, "BitsAllocated", path, default=0)
    # Decoded bytes per pixel; a non-identity rescale gives float32 besides the stored array.
    per_pixel = bits_alloc // 8 + (4 if "RescaleSlope" in ds or "ModalityLUTSequence" in ds
                                   or "PerFrameFunctionalGroupsSequence" in ds else 0)
    # The file's bytes stay in memory while the frames are decoded.
    held = path.stat().st_size if path.is_file() else 0
    check_decoded_size(
        path,
        n_frames * rows * cols * per_pixel + held,
        what=f"{n_frames} frames of {rows}x{cols} at {bits_alloc} bits",
        limit=limit,
    )
    _check_decoder(ds, path)
    try:
        with _silenced_decoders(path):
            arr = _pixel_array(ds, path)
    except MRCError:
        raise
    except MemoryError as exc:
        raise _out_of_memory(path, "decode the pixel data") from exc
    except Exception as exc:
        LOGGER.debug("%s: pixel decoding failed: %s", path, _describe(exc))
        ts = ds.file_meta.get("TransferSyntaxUID") if hasattr(ds, "file_meta") else None
        ts = UID(str(ts)) if ts else None
        what = (
            "the compressed data are corrupt or truncated"
            if ts is not None and ts.is_encapsulated
            else f"they do not match the image attributes ({_describe(exc)})"
        )
        raise _error(
            path,
            f"cannot decode the (7FE0,0010) PixelData "
            f"({ts.name if ts is not None else 'unknown transfer syntax'}): {what}",
            "the file is damaged; copy or export it again",
        ) from exc
    if arr.ndim == 2:
        arr = arr[np.newaxis]
    if arr.ndim != 3 or arr.shape != (n_frames, rows, cols):
        raise _error(
            path,
            f"decoded pixel data has shape {arr.shape}, expected "
            f"({n_frames}, {rows}, {cols}) from NumberOfFrames, Rows and Columns",
        )
    notes: list[str] = []
    bits_stored = _int_element(ds, "BitsStored", path, default=bits_alloc)
    signed = _int_element(ds, "PixelRepresentation", path, default=0) == 1
    if arr.dtype.kind == "u" and bits_stored < arr.dtype.itemsize * 8:
        # Bits above BitsStored are not pixel data (old files keep overlays there).
        keep = np.array((1 << bits_stored) - 1, arr.dtype)
        if arr.flags.writeable and arr.flags.owndata:  # in place: no second copy in memory
            np.bitwise_and(arr, keep, out=arr)
        else:
            arr = arr & keep
    if arr.dtype.kind in "ui":
        lo_s = -(1 << (bits_stored - 1)) if signed else 0
        hi_s = (1 << (bits_stored - 1)) - 1 if signed else (1 << bits_stored) - 1
    else:
        lo_s, hi_s = float(np.nanmin(arr)), float(np.nanmax(arr))

    rescale = _rescale(ds, n_frames)
    identity = all(s == 1.0 and b == 0.0 for s, b in rescale)
    if "ModalityLUTSequence" in ds:
        from pydicom.pixels.processing import apply_modality_lut

        arr = apply_modality_lut(arr, ds)  # returns a new array; ds is untouched
        lo_o, hi_o = float(arr.min()), float(arr.max())
        notes.append("(0028,3000) ModalityLUTSequence applied")
    elif identity:
        lo_o, hi_o = lo_s, hi_s
    else:
        out = np.empty(arr.shape, np.float32)
        for i, (slope, inter) in enumerate(rescale):
            out[i] = (arr[i].astype(np.float64) * slope + inter).astype(np.float32)
        arr = out
        ends = [v * s + b for s, b in rescale for v in (lo_s, hi_s)]
        lo_o, hi_o = min(ends), max(ends)
        notes.append("rescale slope/intercept applied (float32)")

    if str(ds.PhotometricInterpretation).upper() == "MONOCHROME1":
        if arr.dtype.kind == "u" and identity:
            arr = np.array(hi_s, arr.dtype) - arr
        elif arr.dtype.kind == "i" and identity:
            arr = np.array(-1, arr.dtype) - arr
        else:
            arr = (np.float64(lo_o) + np.float64(hi_o) - arr).astype(arr.dtype)
        notes.append("MONOCHROME1 inverted")
    return np.ascontiguousarray(arr), notes, (float(lo_o), float(hi_o))


def _out_of_memory(path: Path, doing: str) -> SequenceError:
    """The error of a MemoryError raised while trying to `doing` (e.g. "read the file")."""
    return _error(path, f"not enough memory to {doing}",
                  "close other programs or load a shorter sequence")


@contextlib.contextmanager
def _read_failures(path: Path, what: str, remedy: str) -> Iterator[None]:
    """Any failure but an :class:`MRCError` while reading the DICOM `what` ("file" or
    "image") becomes one: out of memory, or "cannot read DICOM `what`" with `remedy`."""
    try:
        yield
    except MRCError:
        raise
    except MemoryError as exc:
        raise _out_of_memory(path, f"read the {what}") from exc
    except Exception as exc:
        raise _error(path, f"cannot read DICOM {what} ({_describe(exc)})", remedy) from exc


def _read_dataset(path: Path, limit: tuple[int, str]) -> Dataset:
    """Read a DICOM file (pydicom warnings logged redacted); SequenceError if not DICOM.

    The file must be a regular file (never a FIFO or a device) no larger than `limit`:
    pydicom reads it whole.
    """
    check_input_path(path)
    size = path.stat().st_size
    if size > limit[0]:
        check_decoded_size(path, size, what=f"a DICOM file of {format_bytes(size)}", limit=limit)
    with (
        _quiet_pydicom(path),
        _silenced_decoders(path),
        _read_failures(path, "file", "the file is damaged or not DICOM; copy or export it again"),
    ):
        try:
            return pydicom.dcmread(path)
        except InvalidDicomError as exc:
            try:
                ds = pydicom.dcmread(path, force=True)
            except Exception:
                ds = None
            if ds is not None and ("PixelData" in ds or "SOPClassUID" in ds):
                return ds
            raise _error(
                path,
                "not a DICOM file (no 'DICM' preamble) and not a known format by extension",
                "supported: DICOM, .mp4/.avi/.mov, .png/.tif/.tiff, .npy/.npz, or a folder",
            ) from exc
        except EOFError as exc:
            raise _error(
                path, "truncated: the file ends inside its header",
                "the file is incomplete; copy or export it again",
            ) from exc


def _parts_from_dataset(
    ds: Dataset, path: Path, *, keep_identifiers: bool, limit: tuple[int, str]
) -> _DicomParts:
    with (
        _quiet_pydicom(path),
        _read_failures(path, "image", "the file is damaged; copy or export it again"),
    ):
        _check_image(ds, path)
        frames, notes, (lo_o, hi_o) = _decode(ds, path, limit)
        n_frames = frames.shape[0]
        spacing, source, rc = _spacing(ds)
        frame_time, ft_source = _frame_time(ds, n_frames)
        window = _window(ds)
        photometric = str(ds.PhotometricInterpretation).upper()
        if window is not None and photometric == "MONOCHROME1":
            window = (lo_o + hi_o - window[0], window[1])
        meta = deidentified_metadata(ds, keep_identifiers=keep_identifiers)
        meta["n_frames"] = int(n_frames)
        meta["frame_time_source"] = ft_source
        meta["pixel_processing"] = notes
        if n_frames > 1:
            r_waves = _r_wave_frames(ds, n_frames, path)
            if r_waves is not None:
                meta["r_wave_frames"] = r_waves
            ecg = _ecg_r_wave_frames(ds, frame_time, n_frames, path)
            if ecg is not None:
                meta["ecg_r_wave_frames"] = ecg
        if rc is not None:
            meta["pixel_spacing_row_col_mm"] = [float(v) for v in rc]
            if abs(rc[0] - rc[1]) > 0.01 * max(rc):
                LOGGER.warning(
                    "%s: non-square pixels %.4g x %.4g mm (row x col); using the mean %.4g mm",
                    path,
                    rc[0],
                    rc[1],
                    spacing,
                )
        inst = _first_float(ds.get("InstanceNumber"))
        t_acq = _parse_tm(ds.get("AcquisitionTime")) or _parse_tm(ds.get("ContentTime"))
        return _DicomParts(
            frames=frames,
            bits_stored=_int_element(
                ds, "BitsStored", path, default=_int_element(ds, "BitsAllocated", path,
                                                             default=8)
            ),
            window=window,
            spacing_mm=spacing,
            spacing_source=source,
            frame_time_ms=frame_time,
            metadata=meta,
            sort_key=(
                inst if inst is not None else math.inf,
                t_acq if t_acq is not None else math.inf,
                _natural_key(path.name),
            ),
            series=str(ds.get("SeriesInstanceUID", "") or ""),
            time_s=t_acq,
        )


def read_dicom(
    path: Path | str, *, keep_identifiers: bool = False, memory_limit: int | str | None = None
) -> _DicomParts:
    """Read one DICOM image file (multi-frame or single-frame).

    Parameters
    ----------
    path : path-like
        A DICOM Part 10 file (or a preamble-less dataset with PixelData).
    keep_identifiers : bool
        Add identifiers to the metadata under ``"identifiers"`` (explicit opt-in).
    memory_limit : int, str or None
        Bytes the decoded frames may take (see :mod:`mrc.io.limits`); checked against the
        declared size before decoding.

    Returns
    -------
    _DicomParts
        Internal record; :func:`mrc.io.load_sequence` turns it into a ``Sequence``.

    Raises
    ------
    SequenceError
        Not DICOM, not an image, colour, volume, no decoder, truncated or corrupt, above
        the memory limit, a damaged integer element (named).
    """
    path = Path(path)
    limit = (
        memory_limit if isinstance(memory_limit, tuple) else resolve_memory_limit(memory_limit)
    )
    ds = _read_dataset(path, limit)
    return _parts_from_dataset(ds, path, keep_identifiers=keep_identifiers, limit=limit)


def read_dicom_series(
    paths: list[Path], *, keep_identifiers: bool = False, memory_limit: int | str | None = None
) -> tuple[_DicomParts, list[Path]]:
    """Read single-frame DICOM files of one series as one cine.

    Files are ordered by (0020,0013) InstanceNumber, then AcquisitionTime/ContentTime,
    then natural file name. All must have the same size and belong to one series.

    Parameters
    ----------
    paths : list of Path
        DICOM files (at least one).
    keep_identifiers : bool
        As in :func:`read_dicom`.
    memory_limit : int, str or None
        As in :func:`read_dicom`, for all the files together.

    Returns
    -------
    (_DicomParts, list of Path)
        The stacked parts (frames (T, H, W)) and the files in frame order.
    """
    limit = (
        memory_limit if isinstance(memory_limit, tuple) else resolve_memory_limit(memory_limit)
    )
    from mrc._progress import progress

    parts: list[tuple[Path, _DicomParts]] = []
    used = 0
    # A series of a few files reads in a blink; one of more than 20 is counted on stderr.
    with progress(len(paths), "mrc: reading DICOM files", unit="file",
                  enabled=len(paths) > 20) as bar:
        for p in paths:
            x = read_dicom(p, keep_identifiers=keep_identifiers, memory_limit=limit)
            used += x.frames.nbytes
            parts.append((p, x))
            if len(paths) > 1:  # the frames, then their stack: twice the frames' bytes
                check_decoded_size(
                    p.parent, 2 * used * len(paths) // len(parts),
                    what=f"{len(paths)} DICOM files like {p.name}", limit=limit,
                )
            bar.advance()
    if len(parts) == 1:
        return parts[0][1], [parts[0][0]]
    multi = [p for p, x in parts if x.frames.shape[0] > 1]
    if multi:
        raise _error(
            multi[0].parent,
            f"folder holds {len(parts)} DICOM files and {multi[0].name} is multi-frame",
            "pass the multi-frame file itself, not its folder",
        )
    series = {x.series for _, x in parts}
    if len(series) > 1:
        first = parts[0]
        other = next(p for p, x in parts if x.series != first[1].series)
        raise _error(
            first[0].parent,
            f"files of {len(series)} different series ((0020,000E) SeriesInstanceUID of "
            f"{first[0].name} and {other.name} differ)",
            "put one series per folder",
        )
    parts.sort(key=lambda px: px[1].sort_key)
    ref_path, ref = parts[0]
    for p, x in parts[1:]:
        if x.frames.shape[1:] != ref.frames.shape[1:] or x.frames.dtype != ref.frames.dtype:
            raise _error(
                ref_path.parent,
                f"frames of different sizes: {ref_path.name} is {ref.frames.shape[1:]} "
                f"{ref.frames.dtype} but {p.name} is {x.frames.shape[1:]} {x.frames.dtype}",
                "put one cine (one image size) per folder",
            )
    frames = np.concatenate([x.frames for _, x in parts], axis=0)
    frame_time = ref.frame_time_ms
    if not isinstance(frame_time, float):
        frame_time = None
        times = [x.time_s for _, x in parts]
        if all(t is not None for t in times):
            rel = (np.asarray(times, np.float64) - times[0]) * 1000.0
            if np.all(np.diff(rel) > 0):
                frame_time = rel
                ref.metadata["frame_time_source"] = "AcquisitionTime/ContentTime differences"
    ref.metadata["n_frames"] = int(frames.shape[0])
    ref.metadata.pop("NumberOfFrames", None)
    ref.metadata["series_files"] = len(parts)
    ref.frames = frames
    ref.frame_time_ms = frame_time
    return ref, [p for p, _ in parts]


def _is_dicom_file(path: Path) -> bool:
    """True for a file with the DICM preamble (cheap check, 132 bytes)."""
    try:
        with path.open("rb") as fh:
            head = fh.read(132)
    except OSError:
        return False
    return len(head) == 132 and head[128:132] == b"DICM"
