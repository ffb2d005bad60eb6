"""DICOM out: the roadmap as a Segmentation, a burned-in Secondary Capture, the review as SR.

- :func:`build_segmentation`: a binary multi-frame DICOM Segmentation (one segment,
  "Blood vessel", one frame per source frame), each frame referencing the source XA/RF
  instance and its frame number (Derivation Image Sequence > Source Image Sequence >
  Referenced Frame Number), Rows/Columns of the source and, when the run knows it, the
  pixel spacing (Pixel Measures). Built with ``highdicom`` from a one-frame view of the
  source (highdicom 0.28 builds a segmentation of a multi-frame image only when it has a
  Frame of Reference, which projection X-ray has not), then given one frame per source
  frame and a second dimension, Temporal Position Index (frame number).
- :func:`build_secondary_capture`: the roadmap burned into the frames, a Multi-frame True
  Colour Secondary Capture for viewers without segmentation support.
- :func:`build_review_sr`: the clinician's grade, comment and flagged frames as a
  Comprehensive SR (``highdicom``), referencing the source instance and the SEG.
- :func:`export_dicom`: all of it for a run file (``OUT.npz``) and its source, written to a
  folder as one set (a fresh folder renamed into place, or every file through a temporary
  name, then renamed, and the files of an earlier set that this one lacks removed) and
  optionally stored on a DICOMweb server (STOW-RS).

Identifiers: the derived objects carry the source's patient and study modules only with
``keep_identifiers=True``; otherwise they are built from :func:`mrc.pacs.deid.deidentify`'s
copy of the source (new UIDs, the same throughout one export; PS3.15 Annex E basic
profile) and say so (Patient Identity Removed = YES). :func:`export_dicom` decides when
not told (:func:`decide_identifiers`): a result stored back on the DICOMweb server its
``dicomweb:`` source came from is filed with the source study; anything else (files only,
another server, a source that is a file) is de-identified.
"""

from __future__ import annotations

import copy
import logging
import os
import re
import urllib.parse
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pydicom
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.sequence import Sequence as DicomSequence
from pydicom.uid import ExplicitVRLittleEndian, generate_uid

from mrc import __version__
from mrc._extras import require
from mrc.errors import InputError, MRCError, SequenceError
from mrc.io.paths import is_dicomweb
from mrc.pacs.deid import Pseudonyms, UIDMap, deidentify, mark_deidentified
from mrc.summary import LOST_TEXT, FrameCounts, count_frames

__all__ = [
    "SET_NAMES",
    "ExportResult",
    "IdentifierDecision",
    "build_review_sr",
    "build_secondary_capture",
    "build_segmentation",
    "decide_identifiers",
    "export_dicom",
    "export_masks",
    "person_name",
    "read_segmentation_masks",
    "read_source_datasets",
]

LOGGER = logging.getLogger("mrc.pacs")
_MANUFACTURER = "MRC"
_MODEL = "MRC roadmap"
_PROJECTION_SOP_CLASSES = frozenset(
    {"1.2.840.10008.5.1.4.1.1.12.1", "1.2.840.10008.5.1.4.1.1.12.1.1",
     "1.2.840.10008.5.1.4.1.1.12.2", "1.2.840.10008.5.1.4.1.1.12.2.1"}
)
_TYPE2_PATIENT_STUDY = ("PatientName", "PatientID", "PatientBirthDate", "PatientSex",
                        "StudyDate", "StudyTime", "ReferringPhysicianName", "StudyID",
                        "AccessionNumber")
_MF_TRUE_COLOR_SC = "1.2.840.10008.5.1.4.1.1.7.4"
_TEMPORAL_POSITION_INDEX = 0x00209128
_FRAME_CONTENT_SEQUENCE = 0x00209111
_FRAME_TIME = 0x00181063
_CODES = {  # (value, scheme, meaning); 99MRC is this project's private coding scheme
    "category": ("91723000", "SCT", "Anatomical structure"),
    "vessel": ("59820001", "SCT", "Blood vessel"),
    "family": ("123110", "DCM", "Artificial Intelligence"),
    "report": ("MRC-REVIEW", "99MRC", "Roadmap review"),
    "grade": ("MRC-GRADE", "99MRC", "Roadmap grade (0-5)"),
    "comment": ("121106", "DCM", "Comment"),
    "flagged": ("MRC-FLAGGED", "99MRC", "Frames with the roadmap off"),
    "lost": ("MRC-LOST", "99MRC", "Frames without a roadmap (tracking lost)"),
    "method": ("MRC-METHOD", "99MRC", "Roadmap method"),
    "observer": ("121008", "DCM", "Person Observer Name"),
    "source": ("121112", "DCM", "Source of Measurement"),
    "seg": ("MRC-SEG", "99MRC", "Roadmap segmentation"),
    "score": ("{score}", "UCUM", "score"),
}
_LOST_RGB = (255, 40, 40)  # the exports' and recordings' red of a lost frame
_PRIVATE_SCHEME = ("99MRC", "MRC roadmap review codes", "MRC project")  # designator, name, org
# Transfer syntaxes whose pixels went through lossy compression -> (0028,2114) method.
# JPEG 2000 and HTJ2K may be either; counted as lossy unless the source says "00".
_LOSSY_SYNTAXES = {
    "1.2.840.10008.1.2.4.50": "ISO_10918_1", "1.2.840.10008.1.2.4.51": "ISO_10918_1",
    "1.2.840.10008.1.2.4.81": "ISO_14495_1", "1.2.840.10008.1.2.4.91": "ISO_15444_1",
    "1.2.840.10008.1.2.4.93": "ISO_15444_2", "1.2.840.10008.1.2.4.203": "ISO_15444_15",
    "1.2.840.10008.1.2.4.100": "ISO_13818_2", "1.2.840.10008.1.2.4.101": "ISO_13818_2",
    **{f"1.2.840.10008.1.2.4.{n}": "ISO_14496_10" for n in range(102, 107)},
    "1.2.840.10008.1.2.4.107": "ISO_23008_2", "1.2.840.10008.1.2.4.108": "ISO_23008_2",
}


def _code(key: str):
    hd = require("pacs", "highdicom")

    value, scheme, meaning = _CODES[key]
    return hd.sr.CodedConcept(value, scheme, meaning)


@contextmanager
def _quiet() -> Iterator[None]:
    """highdicom and pydicom warn (and log) on odd source values (a one-part name, a
    non-conformant UID) quoting them: caught and re-logged redacted."""
    from mrc.io._common import _quiet_pydicom

    with _quiet_pydicom("DICOM export"):
        yield


# --------------------------------------------------------------------------- source


def _source_files(source: str | os.PathLike, timeout_s: float | None) -> tuple[list[Path], str]:
    text = str(source)
    if is_dicomweb(text):
        from mrc.pacs.dicomweb import parse_address, retrieve_series

        address = parse_address(text)
        return retrieve_series(address, timeout_s=timeout_s), address.redacted()
    path = Path(source)
    if path.is_file():
        return [path], str(path)
    if path.is_dir():
        from mrc.io.dicom import _is_dicom_file

        files = sorted(
            p for p in path.iterdir()
            if p.is_file() and not p.name.startswith(".") and p.name.upper() != "DICOMDIR"
            and _is_dicom_file(p)
        )
        if files:
            return files, str(path)
    raise SequenceError(
        f"{path}: source not found, or a folder without DICOM files; give the DICOM file, "
        "folder (or the dicomweb: address) the run was computed from"
    )


def read_source_datasets(
    source: str | os.PathLike, *, timeout_s: float | None = None
) -> list[Dataset]:
    """The headers of the run's source DICOM, in frame order, without pixels.

    A multi-frame file gives one dataset; a folder (or a ``dicomweb:`` series) of
    single-frame instances gives one per frame, ordered as :func:`mrc.io.load_sequence`
    orders them (Instance Number, then time, then name).

    Raises
    ------
    SequenceError
        Not DICOM, not an XA/RF image, unreadable.
    """
    files, shown = _source_files(source, timeout_s)
    if len(files) > 1:
        from mrc.io.dicom import read_dicom_series

        _, files = read_dicom_series(files)  # the loader's frame order
    datasets = []
    for path in files:
        try:
            with _quiet():
                ds = pydicom.dcmread(path, stop_before_pixels=True)
        except Exception as exc:  # pydicom raises many kinds on damaged files
            raise SequenceError(
                f"{shown}: not a readable DICOM file ({type(exc).__name__}); give the DICOM "
                "file the run was computed from"
            ) from exc
        sop_class = str(ds.get("SOPClassUID", ""))
        if sop_class not in _PROJECTION_SOP_CLASSES:
            raise SequenceError(
                f"{shown}: (0008,0016) SOPClassUID is {sop_class or 'missing'}, expected an "
                "X-Ray Angiographic or Radiofluoroscopic image; give the run's DICOM source"
            )
        datasets.append(ds)
    return datasets


def _as_list(source: Dataset | Sequence[Dataset]) -> list[Dataset]:
    return [source] if isinstance(source, Dataset) else list(source)


def _source_for_export(ds: Dataset, keep_identifiers: bool, uids: UIDMap,
                       pseudonyms: Pseudonyms | None) -> Dataset:
    """The source as the derived objects see it: a copy, de-identified unless asked (with
    the patient's pseudonym; the site's key when `pseudonyms` is None)."""
    if keep_identifiers:
        out = copy.deepcopy(ds)
    else:
        out = deidentify(ds, uids, pseudonyms=pseudonyms or Pseudonyms.from_site())
    for kw in _TYPE2_PATIENT_STUDY:  # highdicom reads them; a source may lack some
        if kw not in out:
            setattr(out, kw, None)
    _conform_dates(out)
    return out


def _conform_dates(ds: Dataset) -> None:
    """Old ACR-NEMA style dates and times (``1994.10.16``, ``08:30:00``) in DICOM form, in
    place; a value that still does not parse is emptied (highdicom refuses it)."""
    for elem in ds:
        if elem.VR not in ("DA", "TM") or not elem.value:
            continue
        text = str(elem.value).replace(".", "" if elem.VR == "DA" else ".").strip()
        if elem.VR == "TM":
            text = text.replace(":", "")
        ok = re.fullmatch(r"\d{8}", text) if elem.VR == "DA" else re.fullmatch(
            r"\d{2}(\d{2}(\d{2}(\.\d{1,6})?)?)?", text)
        elem.value = text if ok else None


def _n_frames(ds: Dataset) -> int:
    try:
        return int(ds.get("NumberOfFrames", 1) or 1)
    except (TypeError, ValueError):
        return 1


def _check_masks(masks: np.ndarray, sources: list[Dataset]) -> np.ndarray:
    masks = np.asarray(masks)
    first = sources[0]
    rows, cols = int(first.Rows), int(first.Columns)
    if len(sources) == 1:
        n, what = _n_frames(first), "frames"
    else:
        n, what = len(sources), "single-frame instances"
        if any(_n_frames(d) != 1 or (int(d.Rows), int(d.Columns)) != (rows, cols)
               for d in sources):
            raise InputError(
                f"source: {len(sources)} instances that are not all single frames of "
                f"{rows}x{cols}; give the run's one multi-frame instance or its series"
            )
    if masks.ndim != 3 or masks.shape != (n, rows, cols):
        raise InputError(
            f"masks: shape {masks.shape} does not match the source ({n} {what} of "
            f"{rows}x{cols}); give the source the run was computed from"
        )
    return masks.astype(bool, copy=False)


def _reference(ds: Dataset) -> Dataset:
    ref = Dataset()
    ref.ReferencedSOPClassUID = ds.SOPClassUID
    ref.ReferencedSOPInstanceUID = ds.SOPInstanceUID
    return ref


def _plain(ds: Dataset) -> Dataset:
    """A plain pydicom copy of a highdicom object (its file meta kept), to edit freely."""
    out = Dataset(ds)
    meta = FileMetaDataset(ds.file_meta)
    meta.MediaStorageSOPClassUID = ds.SOPClassUID
    meta.MediaStorageSOPInstanceUID = ds.SOPInstanceUID
    out.file_meta = meta
    out.is_little_endian, out.is_implicit_VR = True, False
    return out


# --------------------------------------------------------------------------- SEG


def build_segmentation(
    source: Dataset,
    masks: np.ndarray,
    *,
    pixel_spacing_mm: float | None = None,
    keep_identifiers: bool = False,
    uids: UIDMap | None = None,
    pseudonyms: Pseudonyms | None = None,
    series_number: int = 9100,
    algorithm_version: str = __version__,
) -> Dataset:
    """The roadmap of every frame as a binary multi-frame DICOM Segmentation.

    Parameters
    ----------
    source : pydicom.dataset.Dataset or list of them
        The source XA/RF instance (header only is enough), or the T single-frame instances
        of the series in frame order (:func:`read_source_datasets`); not modified.
    masks : ndarray, shape (T, H, W), bool or uint8
        The roadmap of every frame (``OUT.npz["masks"]``), T the source's NumberOfFrames.
    pixel_spacing_mm : float, optional
        Written as Pixel Measures > Pixel Spacing when known (the run's spacing).
    keep_identifiers : bool
        Keep the source's patient and study modules and UIDs; otherwise de-identify.
    uids : UIDMap, optional
        Shared by the objects of one export.
    pseudonyms : mrc.pacs.deid.Pseudonyms, optional
        The patient's pseudonymous ID and name when de-identifying; default the site's key
        (``Pseudonyms.from_site()``: ``MRC_PSEUDONYM_KEY`` or the key file).
    series_number : int
        Of the new series.
    algorithm_version : str
        Segmentation Algorithm Identification > Algorithm Version and Software Versions
        (default: this MRC's version, ``mrc.__version__``).

    Returns
    -------
    pydicom.dataset.Dataset
        Frame i (0-based) is the roadmap of source frame i + 1 (Referenced Frame Number);
        :func:`read_segmentation_masks` reads it back as (T, H, W) bool.
    """
    hd = require("pacs", "highdicom")

    uids = uids if uids is not None else UIDMap()
    sources = _as_list(source)
    masks = _check_masks(masks, sources)
    n, rows, cols = masks.shape
    with _quiet():  # copying re-validates a source's odd values (UIDs), quoting them
        srcs = [_source_for_export(d, keep_identifiers, uids, pseudonyms) for d in sources]
        one = copy.deepcopy(srcs[0])
    one.NumberOfFrames = 1
    measures = Dataset()
    measures.PixelSpacing = [pixel_spacing_mm or 1.0] * 2
    group = Dataset()
    group.PixelMeasuresSequence = DicomSequence([measures])
    one.SharedFunctionalGroupsSequence = DicomSequence([group])
    description = hd.seg.SegmentDescription(
        segment_number=1,
        segment_label="roadmap",
        segmented_property_category=_code("category"),
        segmented_property_type=_code("vessel"),
        algorithm_type=hd.seg.SegmentAlgorithmTypeValues.AUTOMATIC,
        algorithm_identification=hd.AlgorithmIdentificationSequence(
            name="MRC", version=algorithm_version, family=_code("family")
        ),
    )
    with _quiet():
        seg = hd.seg.Segmentation(
            source_images=[one],
            pixel_array=np.zeros((1, rows, cols), bool),
            segmentation_type=hd.seg.SegmentationTypeValues.BINARY,
            segment_descriptions=[description],
            series_instance_uid=generate_uid(),
            series_number=series_number,
            sop_instance_uid=generate_uid(),
            instance_number=1,
            manufacturer=_MANUFACTURER,
            manufacturer_model_name=_MODEL,
            software_versions=algorithm_version,
            device_serial_number="0",
            series_description="MRC roadmap",
            content_description="Vascular roadmap of every frame",
            omit_empty_frames=False,
        )
        seg = _plain(seg)
        shared = seg.SharedFunctionalGroupsSequence[0]
        if pixel_spacing_mm is None:
            del shared.PixelMeasuresSequence
        elif "SliceThickness" in shared.PixelMeasuresSequence[0]:
            # Type 1C, required only with a Frame of Reference (PS3.3 C.7.6.16.2.1), which
            # projection X-ray has not: an empty one is an error, a made-up one a lie.
            del shared.PixelMeasuresSequence[0].SliceThickness
        _conform_general_image(seg, srcs[0], laterality=False)
        organisation = seg.DimensionOrganizationSequence[0].DimensionOrganizationUID
        index = Dataset()
        index.DimensionOrganizationUID = organisation
        index.DimensionIndexPointer = _TEMPORAL_POSITION_INDEX
        index.FunctionalGroupPointer = _FRAME_CONTENT_SEQUENCE
        index.DimensionDescriptionLabel = "Temporal Position Index"
        seg.DimensionIndexSequence.append(index)
        template = seg.PerFrameFunctionalGroupsSequence[0]
        items = []
        for i in range(n):
            item = copy.deepcopy(template)
            ref = item.DerivationImageSequence[0].SourceImageSequence[0]
            if len(srcs) == 1:
                ref.ReferencedFrameNumber = i + 1
            else:  # frame i of the run is instance i of the series
                ref.ReferencedSOPClassUID = srcs[i].SOPClassUID
                ref.ReferencedSOPInstanceUID = srcs[i].SOPInstanceUID
                if "NumberOfFrames" in srcs[i]:
                    ref.ReferencedFrameNumber = 1
            content = item.FrameContentSequence[0]
            content.DimensionIndexValues = [1, i + 1]
            content.TemporalPositionIndex = i + 1
            items.append(item)
        seg.PerFrameFunctionalGroupsSequence = DicomSequence(items)
        seg.NumberOfFrames = n
        if len(srcs) > 1:
            seg.SourceImageSequence = DicomSequence([_reference(d) for d in srcs])
            seg.ReferencedSeriesSequence[0].ReferencedInstanceSequence = DicomSequence(
                [_reference(d) for d in srcs])
        packed = np.packbits(masks.reshape(-1), bitorder="little").tobytes()
        seg.PixelData = packed + (b"\x00" if len(packed) % 2 else b"")
        if not keep_identifiers:
            mark_deidentified(seg)
    return seg


def read_segmentation_masks(seg: Dataset | str | os.PathLike) -> np.ndarray:
    """The (T, H, W) bool roadmap of a SEG written by :func:`build_segmentation`.

    Frames are put in source-frame order by their Temporal Position Index (else their
    Referenced Frame Number).
    """
    ds = seg if isinstance(seg, Dataset) else pydicom.dcmread(seg)
    n, rows, cols = _n_frames(ds), int(ds.Rows), int(ds.Columns)
    bits = np.unpackbits(np.frombuffer(ds.PixelData, np.uint8), bitorder="little")
    frames = bits[: n * rows * cols].reshape(n, rows, cols).astype(bool)
    order = [
        int(item.FrameContentSequence[0].TemporalPositionIndex) - 1
        if "TemporalPositionIndex" in item.FrameContentSequence[0]
        else int(item.DerivationImageSequence[0].SourceImageSequence[0].ReferencedFrameNumber)
        - 1
        for item in ds.PerFrameFunctionalGroupsSequence
    ]
    out = np.zeros_like(frames)
    out[order] = frames
    return out


# --------------------------------------------------------------------------- SC


def _conform_general_image(ds: Dataset, src: Dataset, *, laterality: bool) -> None:
    """The Type 2C attributes of General Series and General Image that projection X-ray
    derivatives need (no Image Orientation (Patient)), and the study's description, so
    that every object of one export describes the study alike (dcentvfy). In place.

    (0020,0020) Patient Orientation and, with `laterality` (the SC; the SEG IOD leaves the
    series' Laterality out), (0020,0060) Laterality take the source's value (the same view
    of the same body part), else stay empty (Type 2).
    """
    for kw in ("PatientOrientation", "Laterality")[: 2 if laterality else 1]:
        if kw not in ds or ds[kw].is_empty:
            value = src.get(kw)
            setattr(ds, kw, copy.deepcopy(value) if value else None)
    if "StudyDescription" in src:
        ds.StudyDescription = copy.deepcopy(src.StudyDescription)
    elif "StudyDescription" in ds:
        del ds.StudyDescription


def _lossy_marking(sources: Sequence[Dataset]) -> tuple[str, list[str], list[str]]:
    """(0028,2110) Lossy Image Compression of an image made from the sources' pixels, with
    the (0028,2112) ratios and (0028,2114) methods known (PS3.3 C.7.6.1.1.5: once "01",
    a derived image stays "01")."""
    flag, ratios, methods = "00", [], []
    for src in sources:
        said = str(src.get("LossyImageCompression", "") or "").strip()
        syntax = str(getattr(getattr(src, "file_meta", None), "TransferSyntaxUID", "") or "")
        by_syntax = _LOSSY_SYNTAXES.get(syntax)
        if said == "01" or (by_syntax and said != "00"):
            flag = "01"
            for value in _multi(src.get("LossyImageCompressionRatio")):
                if value not in ratios:
                    ratios.append(value)
            given = _multi(src.get("LossyImageCompressionMethod"))
            for value in given or ([by_syntax] if by_syntax else []):
                if value not in methods:
                    methods.append(value)
    return flag, ratios, methods


def _multi(value: Any) -> list[str]:
    if value is None or value == "":
        return []
    items = value if isinstance(value, list | pydicom.multival.MultiValue) else [value]
    return [str(v) for v in items if str(v).strip()]


def _new_instance(src: Dataset, sop_class: str, series_number: int, modality: str) -> Dataset:
    """A new instance in the (possibly de-identified) source's patient and study."""
    ds = Dataset()
    for kw in ("PatientName", "PatientID", "PatientBirthDate", "PatientSex",
               "PatientIdentityRemoved", "DeidentificationMethod",
               "DeidentificationMethodCodeSequence", "StudyInstanceUID", "StudyDate",
               "StudyTime", "ReferringPhysicianName", "StudyID", "AccessionNumber",
               "IssuerOfPatientID", "SpecificCharacterSet"):
        if kw in src:
            ds[kw] = copy.deepcopy(src[kw])
    for kw in _TYPE2_PATIENT_STUDY:
        if kw not in ds:
            setattr(ds, kw, None)
    ds.SOPClassUID = sop_class
    ds.SOPInstanceUID = generate_uid()
    ds.SeriesInstanceUID = generate_uid()
    ds.SeriesNumber = series_number
    ds.InstanceNumber = 1
    ds.Modality = modality
    ds.Manufacturer = _MANUFACTURER
    ds.SoftwareVersions = __version__
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = sop_class
    meta.MediaStorageSOPInstanceUID = ds.SOPInstanceUID
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds.file_meta = meta
    return ds


def _check_lost(lost: np.ndarray | None, n_frames: int) -> np.ndarray:
    """``lost`` as (T,) bool (all False when None), or one InputError."""
    if lost is None:
        return np.zeros(n_frames, bool)
    out = np.asarray(lost, bool).reshape(-1)
    if out.shape != (n_frames,):
        raise InputError(
            f"lost: expected one flag per frame, shape ({n_frames},), got {np.shape(lost)}"
        )
    return out


def _burn_lost(rgb: np.ndarray) -> None:
    """Burn a red border and :data:`mrc.summary.LOST_TEXT` into one (H, W, 3) frame."""
    import cv2

    h, w = rgb.shape[:2]
    scale = max(0.35, min(1.2, w / 900.0))
    thick = max(1, round(scale * 1.6))
    cv2.rectangle(rgb, (0, 0), (w - 1, h - 1), _LOST_RGB, thick + 1)
    (tw, th), base = cv2.getTextSize(LOST_TEXT, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
    x, y = thick + 4, h - thick - 6 - base
    cv2.rectangle(rgb, (x - 3, y - th - 3), (min(w - 1, x + tw + 3), y + base + 2), (0, 0, 0),
                  cv2.FILLED)
    cv2.putText(rgb, LOST_TEXT, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, _LOST_RGB, thick,
                cv2.LINE_AA)


def build_secondary_capture(
    source: Dataset | Sequence[Dataset],
    frames: np.ndarray,
    masks: np.ndarray,
    *,
    keep_identifiers: bool = False,
    uids: UIDMap | None = None,
    pseudonyms: Pseudonyms | None = None,
    series_number: int = 9101,
    colour: tuple[int, int, int] = (255, 40, 40),
    opacity: float = 0.45,
    lost: np.ndarray | None = None,
) -> Dataset:
    """The roadmap burned into the frames: a Multi-frame True Colour Secondary Capture.

    Parameters
    ----------
    source : pydicom.dataset.Dataset or list of them
        The source instance (header), or the series' single-frame instances in frame
        order; not modified.
    frames : ndarray, shape (T, H, W), uint8
        Display frames (e.g. :func:`mrc.io.sequence.to_display_uint8`).
    masks : ndarray, shape (T, H, W)
        The roadmap of every frame.
    colour, opacity
        The overlay's RGB colour and blending weight.
    lost : ndarray, shape (T,), bool, optional
        Frames without a roadmap (tracking lost): no roadmap is drawn on them, and a red
        border with :data:`mrc.summary.LOST_TEXT` is burned in (Burned In Annotation stays
        NO: it is about text that identifies the patient, and this text does not).
    """
    uids = uids if uids is not None else UIDMap()
    sources = _as_list(source)
    masks = _check_masks(masks, sources)
    lost = _check_lost(lost, masks.shape[0])
    masks = np.where(lost[:, None, None], False, masks.astype(bool))
    frames = np.asarray(frames)
    if frames.shape != masks.shape or frames.dtype != np.uint8:
        raise InputError(
            f"frames: expected uint8 of shape {masks.shape}, got {frames.dtype} {frames.shape}"
        )
    with _quiet():
        srcs = [_source_for_export(d, keep_identifiers, uids, pseudonyms) for d in sources]
        ds = _new_instance(srcs[0], _MF_TRUE_COLOR_SC, series_number, "OT")
        # One 256-entry table per channel: the blend of every grey level with the colour.
        levels = np.arange(256, dtype=np.float64)
        rgb = np.empty((*frames.shape, 3), np.uint8)
        for c in range(3):
            lut = np.clip(np.rint((1 - opacity) * levels + opacity * colour[c]), 0, 255)
            rgb[..., c] = np.where(masks, lut.astype(np.uint8)[frames], frames)
        for i in np.flatnonzero(lost):
            _burn_lost(rgb[i])
        ds.ConversionType = "WSD"
        ds.ImageType = ["DERIVED", "SECONDARY"]
        ds.SeriesDescription = "MRC roadmap (burned in)"
        ds.BurnedInAnnotation = "NO"  # (0028,0301): nothing burned in identifies anyone
        ds.SamplesPerPixel = 3
        ds.PhotometricInterpretation = "RGB"
        ds.PlanarConfiguration = 0
        ds.Rows, ds.Columns = int(masks.shape[1]), int(masks.shape[2])
        ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 8, 8, 7, 0
        ds.NumberOfFrames = int(masks.shape[0])
        frame_time = sources[0].get("FrameTime")
        ds.FrameTime = frame_time if frame_time else 33.0
        ds.FrameIncrementPointer = _FRAME_TIME
        ds.SourceImageSequence = DicomSequence([_reference(d) for d in srcs])
        _conform_general_image(ds, srcs[0], laterality=True)
        # The display frames are the source's pixels: a lossy source makes a lossy SC.
        lossy, ratios, methods = _lossy_marking(sources)
        ds.LossyImageCompression = lossy
        if ratios:
            ds.LossyImageCompressionRatio = ratios
        if methods:
            ds.LossyImageCompressionMethod = methods
        ds.PixelData = rgb.tobytes()
        if not keep_identifiers:
            mark_deidentified(ds)
    return ds


# --------------------------------------------------------------------------- SR


def _review_field(review: Any, name: str, default: Any = None) -> Any:
    if isinstance(review, Mapping):
        return review.get(name, default)
    return getattr(review, name, default)


_PREFIXES = frozenset({"dr", "prof", "professor", "mr", "mrs", "ms", "miss", "mx", "sir",
                       "dame", "rev", "pr", "doc", "drs", "mme", "mlle", "m", "hr", "fr"})
_SUFFIXES = frozenset({"jr", "sr", "ii", "iii", "iv", "v", "phd", "md", "dm", "msc", "bsc",
                       "mba", "frcr", "frcs", "mrcp", "facc", "rn", "do", "dds"})
# Lowercase particles that belong to the family name ("van der Berg", "de la Cruz").
_PARTICLES = frozenset({"van", "von", "der", "den", "de", "del", "della", "di", "da", "dos",
                        "du", "la", "le", "ter", "ten", "zu", "bin", "al"})
_PN_COMPONENTS = ("family", "given", "middle", "prefix", "suffix")


def person_name(value: Any) -> str:
    """A Person Name (PN) value by the component rules of PS3.5 6.2.1.

    Parameters
    ----------
    value : str or mapping
        ``"Dr Jane Grey"`` (prefixes such as Dr, Prof, Mrs at the start, suffixes such as
        Jr, PhD at the end, the last word the family name with its particles, the first
        the given name, the rest middle names), ``"Grey, Jane"`` (family name first), an
        already-split DICOM value ``"Grey^Jane^^Dr"`` (kept as it is), or a mapping with
        keys among ``family``, ``given``, ``middle``, ``prefix``, ``suffix``.

    Returns
    -------
    str
        ``family^given^middle^prefix^suffix``, trailing empty components removed.

    Raises
    ------
    InputError
        More than five components, or one longer than 64 characters.

    Examples
    --------
    >>> person_name("Dr Jane Grey"), person_name("Grey, Jane"), person_name("Grey^Jane")
    ('Grey^Jane^^Dr', 'Grey^Jane', 'Grey^Jane')
    >>> person_name("Prof. Anna Maria van der Berg PhD")
    'van der Berg^Anna^Maria^Prof.^PhD'
    >>> person_name({"family": "Grey", "given": "Jane", "prefix": "Dr"})
    'Grey^Jane^^Dr'
    """
    if isinstance(value, Mapping):
        unknown = set(value) - set(_PN_COMPONENTS)
        if unknown:
            raise InputError(f"person name: unknown components {sorted(unknown)}; expected "
                             f"{', '.join(_PN_COMPONENTS)}")
        parts = [str(value.get(k, "") or "").strip() for k in _PN_COMPONENTS]
    else:
        text = " ".join(str(value or "").split())
        if "^" in text:
            parts = [p.strip() for p in text.split("^")]
        else:
            parts = _split_name(text)
    if len(parts) > 5 or any(len(p) > 64 for p in parts):
        raise InputError(
            f"person name: {len(parts)} components, the longest {max(map(len, parts))} "
            "characters; expected at most 5 (family^given^middle^prefix^suffix) of 64"
        )
    while parts and not parts[-1]:
        parts.pop()
    return "^".join(parts)


def _split_name(text: str) -> list[str]:
    def bare(word: str) -> str:
        return word.strip(".,").lower()

    family, _, rest = text.partition(",")
    words = rest.replace(",", " ").split()
    if words and all(bare(w) in _SUFFIXES for w in words):  # "Jane Grey, MD"
        text = " ".join([family, *words])
    elif "," in text:  # "Family, Given Middle"
        suffix = [w for w in words if bare(w) in _SUFFIXES]
        words = [w for w in words if bare(w) not in _SUFFIXES]
        prefix = [w for w in words if bare(w) in _PREFIXES]
        words = [w for w in words if bare(w) not in _PREFIXES]
        return [family.strip(), " ".join(words[:1]), " ".join(words[1:]), " ".join(prefix),
                " ".join(suffix)]
    words = text.split()
    prefix, suffix = [], []
    while len(words) > 1 and bare(words[0]) in _PREFIXES:
        prefix.append(words.pop(0))
    while len(words) > 1 and bare(words[-1]) in _SUFFIXES:
        suffix.insert(0, words.pop())
    if not words:
        return ["", "", "", " ".join(prefix), " ".join(suffix)]
    start = len(words) - 1
    while start > 1 and words[start - 1] in _PARTICLES:  # lowercase as written
        start -= 1
    family = " ".join(words[start:])
    given, middle = words[:start][:1], words[:start][1:]
    return [family, " ".join(given), " ".join(middle), " ".join(prefix), " ".join(suffix)]


_MONTHS = ("January", "February", "March", "April", "May", "June", "July", "August",
           "September", "October", "November", "December")
_MONTH = r"(?:" + "|".join(f"{m[:3]}(?:{m[3:]})?" for m in _MONTHS) + r"|Sept)\.?"
_DAY, _MON_NUM = r"(?:0?[1-9]|[12]\d|3[01])", r"(?:0?[1-9]|1[0-2])"
_YEAR = r"(?:1[89]\d\d|20\d\d)"
# Any date written in free text: ISO and year first (1995-10-25, 1995.10.25, 1995/10/25),
# day or month first (25.10.1995, 25/10/1995, 10/25/1995), compact (19941013), and with
# the month's name (25 Oct 1995, October 25, 1995, 25th of October 1995).
_DATE_PATTERNS = [
    re.compile(rf"(?<![\w.]){_YEAR}[-./]{_MON_NUM}[-./]{_DAY}(?![\w]|\.\d)"),
    re.compile(rf"(?<![\w.]){_DAY}[-./]{_DAY}[-./]{_YEAR}(?![\w]|\.\d)"),
    re.compile(r"(?<!\w)" + _YEAR + r"(?:0[1-9]|1[0-2])(?:0[1-9]|[12]\d|3[01])(?!\w)"),
    re.compile(rf"(?<!\w){_DAY}(?:st|nd|rd|th)?(?:\s+of)?[\s-]+{_MONTH}[\s,-]+{_YEAR}(?!\w)",
               re.IGNORECASE),
    re.compile(rf"(?<!\w){_MONTH}\s+{_DAY}(?:st|nd|rd|th)?,?\s+{_YEAR}(?!\w)",
               re.IGNORECASE),
]
_SOURCE_DATES = ("StudyDate", "SeriesDate", "AcquisitionDate", "ContentDate",
                 "InstanceCreationDate", "PatientBirthDate", "PerformedProcedureStepStartDate")
_SOURCE_DATETIMES = ("AcquisitionDateTime", "FrameAcquisitionDateTime")


def _date_forms(value: str) -> set[str]:
    """The ways a text may write the DICOM date `value` (``19941013``, ``1994.10.13``):
    with two-digit years and without leading zeros as well."""
    digits = re.sub(r"\D", "", str(value))[:8]
    if len(digits) != 8:
        return set()
    y, m, d = digits[:4], digits[4:6], digits[6:]
    if not (1 <= int(m) <= 12 and 1 <= int(d) <= 31):
        return set()
    forms = {digits, y[2:] + m + d, d + m + y, d + m + y[2:], m + d + y}
    for dd in {d, d.lstrip("0")}:
        for mm in {m, m.lstrip("0")}:
            for yy in (y, y[2:]):
                for sep in "-./ ":
                    forms.update({sep.join((yy, mm, dd)), sep.join((dd, mm, yy)),
                                  sep.join((mm, dd, yy))})
        month = _MONTHS[int(m) - 1]
        for name in (month, month[:3]):
            forms.update({f"{dd} {name} {y}", f"{name} {dd}, {y}", f"{name} {dd} {y}",
                          f"{dd}-{name}-{y}", f"{dd}. {name} {y}", f"{dd} {name} {y[2:]}"})
    return {f for f in forms if len(f) >= 6}


def _scrub(text: str, sources: Dataset | Sequence[Dataset]) -> str:
    """Remove the source's identifying values from free text (a comment may quote them):
    names, IDs, institution, every date in the usual forms, and the source's own dates
    (study, series, acquisition, content, birth) in every form."""
    values: set[str] = set()
    for source in _as_list(sources):
        for kw in ("PatientName", "PatientID", "AccessionNumber", "InstitutionName",
                   "ReferringPhysicianName", "PerformingPhysicianName", "StudyID",
                   "OtherPatientIDs"):
            val = str(source.get(kw, "") or "")
            values.add(val)
            values.update(re.split(r"[\^ ]", val))
        for kw in _SOURCE_DATES:
            values.update(_date_forms(str(source.get(kw, "") or "")))
        for kw in _SOURCE_DATETIMES:
            values.update(_date_forms(str(source.get(kw, "") or "")[:8]))
    for val in sorted((v for v in values if len(v.strip()) >= 3), key=len, reverse=True):
        # a date's digits only where no digit touches them (1.1.94 is not in 11.1.945)
        edge = (r"(?<!\d)", r"(?!\d)") if val[:1].isdigit() else ("", "")
        text = re.sub(edge[0] + re.escape(val.strip()) + edge[1], "[removed]", text,
                      flags=re.IGNORECASE)
    for pattern in _DATE_PATTERNS:
        text = pattern.sub("[removed]", text)
    return text


def _lost_value(counts: FrameCounts) -> str:
    """``"8-12 (5 of 12 frames: 0 live, 5 contrasted)"``: 1-based, as the flagged frames."""
    frames = [f + 1 for f in counts.lost_frames]
    parts: list[list[int]] = []
    for f in frames:
        if parts and parts[-1][1] == f - 1:
            parts[-1][1] = f
        else:
            parts.append([f, f])
    listed = ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in parts) or "none"
    return (f"{listed} ({counts.n_lost} of {counts.n_frames} frames: {counts.n_lost_live} "
            f"live, {counts.n_lost_contrast} contrasted)")


def build_review_sr(
    source: Dataset | Sequence[Dataset],
    review: Any,
    *,
    segmentation: Dataset | None = None,
    keep_identifiers: bool = False,
    uids: UIDMap | None = None,
    pseudonyms: Pseudonyms | None = None,
    series_number: int = 9102,
    counts: FrameCounts | None = None,
) -> Dataset:
    """The clinician's review of a run as a Comprehensive SR referencing the run.

    Parameters
    ----------
    source : pydicom.dataset.Dataset or list of them
        The source instance (header), or the series' instances; not modified.
    review : mrc_viewer.review.Review or mapping
        ``reviewer``, ``grade`` (0-5), ``comment``, ``flagged_frames`` (0-based) and
        ``method`` are read.
    segmentation : pydicom.dataset.Dataset, optional
        The SEG of the same export, referenced from the report.
    keep_identifiers : bool
        As in :func:`build_segmentation`; when False, the comment is also cleared of the
        source's patient name, ID and the like.
    counts : mrc.summary.FrameCounts, optional
        The run's frame counts: the report then lists the frames without a roadmap
        (1-based, "none" when none) and how many of how many they are.
    """
    hd = require("pacs", "highdicom")
    Rel = require("pacs", "highdicom.sr").RelationshipTypeValues

    uids = uids if uids is not None else UIDMap()
    try:
        grade = float(_review_field(review, "grade"))
    except (TypeError, ValueError):
        raise InputError(
            f"review grade: expected a number 0..5, got {_review_field(review, 'grade')!r}"
        ) from None
    if not 0.0 <= grade <= 5.0:
        raise InputError(f"review grade: expected 0..5, got {grade:g}")
    comment = str(_review_field(review, "comment", "") or "")
    if not keep_identifiers:
        comment = _scrub(comment, source)
    flagged = [int(f) for f in _review_field(review, "flagged_frames", []) or []]
    reviewer = person_name(_review_field(review, "reviewer", "") or "") or "unknown"
    method = str(_review_field(review, "method", "") or "mrc")
    sources = _as_list(source)
    with _quiet():
        srcs = [_source_for_export(d, keep_identifiers, uids, pseudonyms) for d in sources]
        items = [
            hd.sr.PnameContentItem(name=_code("observer"), value=reviewer,
                                   relationship_type=Rel.HAS_OBS_CONTEXT),
            hd.sr.NumContentItem(name=_code("grade"), value=grade, unit=_code("score"),
                                 relationship_type=Rel.CONTAINS),
            hd.sr.TextContentItem(name=_code("method"), value=method,
                                  relationship_type=Rel.CONTAINS),
            hd.sr.TextContentItem(
                name=_code("flagged"),
                value=", ".join(str(f + 1) for f in flagged) or "none",
                relationship_type=Rel.CONTAINS,
            ),
            *([] if counts is None else [hd.sr.TextContentItem(
                name=_code("lost"),
                value=_lost_value(counts),
                relationship_type=Rel.CONTAINS,
            )]),
            *(hd.sr.ImageContentItem(
                name=_code("source"), referenced_sop_class_uid=src.SOPClassUID,
                referenced_sop_instance_uid=src.SOPInstanceUID,
                relationship_type=Rel.CONTAINS,
            ) for src in srcs),
        ]
        if comment:
            items.insert(2, hd.sr.TextContentItem(name=_code("comment"), value=comment,
                                                  relationship_type=Rel.CONTAINS))
        evidence = list(srcs)
        if segmentation is not None:
            items.append(hd.sr.ImageContentItem(
                name=_code("seg"), referenced_sop_class_uid=segmentation.SOPClassUID,
                referenced_sop_instance_uid=segmentation.SOPInstanceUID,
                relationship_type=Rel.CONTAINS,
            ))
            evidence.append(segmentation)
        root = hd.sr.ContainerContentItem(name=_code("report"))
        scheme = require("pacs", "highdicom.coding_schemes").CodingSchemeIdentificationItem
        root.ContentSequence = hd.sr.ContentSequence(items)
        sr = hd.sr.ComprehensiveSR(
            evidence=evidence,
            content=root,
            series_instance_uid=generate_uid(),
            series_number=series_number,
            sop_instance_uid=generate_uid(),
            instance_number=1,
            manufacturer=_MANUFACTURER,
            series_description="MRC roadmap review",
            is_complete=True,
            coding_schemes=[scheme(designator=_PRIVATE_SCHEME[0], name=_PRIVATE_SCHEME[1],
                                   responsible_organization=_PRIVATE_SCHEME[2])],
        )
        sr = _plain(sr)
        if "StudyDescription" in srcs[0]:
            sr.StudyDescription = copy.deepcopy(srcs[0].StudyDescription)
        sr.SoftwareVersions = __version__
        if not keep_identifiers:
            mark_deidentified(sr)
    return sr


# --------------------------------------------------------------------------- export


@dataclass(frozen=True)
class ExportResult:
    """What :func:`export_dicom` wrote.

    Attributes
    ----------
    paths : tuple of Path
        The files written (SEG first, then SC and SR when asked).
    datasets : tuple of pydicom.dataset.Dataset
        The same objects in memory.
    deidentified : bool
        True when the objects were de-identified, False when they keep the source's
        patient and study (``decision.keep``).
    stored : int
        Objects stored on the DICOMweb server (0 without `stow_url`).
    notes : tuple of str
        Lines to show the user (what was written; filed with the source study or
        de-identified, and why).
    decision : IdentifierDecision or None
        Why identifiers were kept or not (:func:`decide_identifiers`).
    """

    paths: tuple[Path, ...]
    datasets: tuple[Dataset, ...]
    deidentified: bool
    stored: int
    notes: tuple[str, ...]
    decision: IdentifierDecision | None = None


@dataclass(frozen=True)
class IdentifierDecision:
    """Whether one export keeps the source's patient and study, and why.

    Attributes
    ----------
    keep : bool
        True: the objects carry the source's patient and study modules and UIDs (a PACS
        files them with the source study); False: de-identified.
    reason : str
        ``"asked"`` (`keep_identifiers` given, True or False), ``"same-server"`` (the
        store goes to the server the ``dicomweb:`` source came from), ``"other-server"``
        (it goes to another one), ``"file-source"`` (stored, but the source is a file or
        folder, so nothing says the server holds it), ``"files"`` (no store).
    source_server : str or None
        The normalised DICOMweb root of a ``dicomweb:`` source (no credentials).
    stow_server : str or None
        The normalised root the objects are stored on, None without a store.
    study_uid : str or None
        The source study of a ``dicomweb:`` source (its address).
    """

    keep: bool
    reason: str
    source_server: str | None = None
    stow_server: str | None = None
    study_uid: str | None = None


def _normalise_server(url: str, name: str) -> str:
    """A DICOMweb root in one spelling, to compare two: scheme and host in lower case, no
    default port (80, 443), no credentials, no repeated or trailing slash; the path keeps
    its case (RFC 3986 6.2.2). ``dicomweb:`` in front is allowed.

    Examples
    --------
    >>> _normalise_server("HTTP://Pacs.Example:80//dicom-web/", "stow_url")
    'http://pacs.example/dicom-web'
    """
    text = str(url or "").strip()
    if text.lower().startswith("dicomweb:"):
        text = text[len("dicomweb:"):]
    expected = ("expected a DICOMweb root http(s)://HOST[:PORT]/ROOT, e.g. "
                "http://127.0.0.1:8042/dicom-web")
    try:
        parts = urllib.parse.urlsplit(text)
        port = parts.port
    except ValueError:
        parts, port = None, None
    if parts is None or parts.scheme.lower() not in ("http", "https") or not parts.hostname:
        shown = re.sub(r"//[^/@\s]*@", "//", text)  # never show credentials
        raise InputError(f"{name}: {shown or 'empty'} is not a DICOMweb server URL; {expected}")
    if parts.query or parts.fragment:
        raise InputError(f"{name}: a DICOMweb root has no ?query or #fragment; {expected}")
    scheme = parts.scheme.lower()
    host = parts.hostname.lower()
    host = f"[{host}]" if ":" in host else host
    default = 80 if scheme == "http" else 443
    netloc = host if port in (None, default) else f"{host}:{port}"
    path = re.sub(r"/+", "/", parts.path).rstrip("/")
    return f"{scheme}://{netloc}{path}"


def decide_identifiers(
    source: str | os.PathLike,
    stow_url: str | None,
    keep_identifiers: bool | None = None,
    *,
    name: str = "stow_url",
) -> IdentifierDecision:
    """Keep the source's patient and study, or de-identify: what :func:`export_dicom` does.

    With `keep_identifiers` True or False, that. Left None: kept only when the objects
    are stored (`stow_url`) on the DICOMweb server the ``dicomweb:`` `source` came from
    (the same root once normalised: scheme and host case, default port, trailing slash,
    credentials ignored), so that the result is filed with the source study on the PACS
    that holds it; de-identified for files only, another server, or a source that is a
    file or folder (files and other servers are for sharing).

    Parameters
    ----------
    source : path-like or str
        The run's source: a DICOM file or folder, or a ``dicomweb:`` series address.
    stow_url : str or None
        The DICOMweb root the objects are to be stored on (STOW-RS), None for files only.
    keep_identifiers : bool or None
        The user's explicit choice (``--keep-identifiers`` True, ``--deidentify`` False).
    name : str
        How `stow_url` is named in errors (``--stow`` from the command line).

    Returns
    -------
    IdentifierDecision

    Raises
    ------
    InputError
        `stow_url` is not an http(s) URL (named by `name`).
    SequenceError
        A ``dicomweb:`` source that is not a series address.

    Examples
    --------
    >>> src = "dicomweb:http://127.0.0.1:8042/dicom-web/studies/1.2.3/series/1.2.3.4"
    >>> d = decide_identifiers(src, "http://127.0.0.1:8042/dicom-web/")
    >>> d.keep, d.reason, d.study_uid
    (True, 'same-server', '1.2.3')
    >>> decide_identifiers(src, "http://127.0.0.1:8043/dicom-web").reason
    'other-server'
    >>> decide_identifiers(src, None).keep, decide_identifiers("cine.dcm", None, True).keep
    (False, True)
    """
    stow = _normalise_server(stow_url, name) if stow_url else None
    text = str(source).strip()
    origin = study = None
    if is_dicomweb(text):
        from mrc.pacs.dicomweb import parse_address

        address = parse_address(text)
        origin = _normalise_server(address.base_url, "source")
        study = address.study_uid
    if keep_identifiers is not None:
        return IdentifierDecision(bool(keep_identifiers), "asked", origin, stow, study)
    if stow is None:
        return IdentifierDecision(False, "files", origin, None, study)
    if origin is None:
        return IdentifierDecision(False, "file-source", None, stow, None)
    if origin != stow:
        return IdentifierDecision(False, "other-server", origin, stow, study)
    return IdentifierDecision(True, "same-server", origin, stow, study)


def _decision_notes(decision: IdentifierDecision, seg: Dataset, study_uid: str, out: Path,
                    stored: int, pseudonyms: Pseudonyms | None) -> list[str]:
    """The lines that say which the export did: filed with the source study (where) or
    de-identified (as which pseudonym), and why, with the flag that does the other."""
    server = decision.stow_server
    if decision.keep:
        why = ("as asked (keep_identifiers / --keep-identifiers)" if decision.reason == "asked"
               else "as it is the server the run was loaded from (keep_identifiers=False "
                    "/ --deidentify to de-identify)")
        if stored:
            lines = [f"filed with the source study {study_uid} on {server}: identifiers "
                     f"kept, {why}",
                     f"the files in {out} keep the patient's identifiers too (the PACS's "
                     "copy; de-identify files to share with --deidentify)"]
        else:
            lines = [f"identifiers kept, {why}: the objects belong to the source's patient "
                     f"and study {study_uid}"]
        return lines
    pseudonym = str(seg.get("PatientID", "") or "")
    head = (f"de-identified as {pseudonym}" if pseudonym.startswith("MRC-") else
            "de-identified with an empty Patient ID and Name, the source naming no patient")
    why = {
        "asked": "as asked (keep_identifiers=False / --deidentify)",
        "files": "files are de-identified unless asked (keep_identifiers / "
                 "--keep-identifiers keeps the source's patient and study)",
        "file-source": f"the source is a file, not a series of {server} (keep_identifiers "
                       "/ --keep-identifiers files them with the source study)",
        "other-server": f"{server} is not the server the run was loaded from "
                        f"({decision.source_server}; keep_identifiers / --keep-identifiers "
                        "files them with the source study)",
    }[decision.reason]
    lines = [f"{head} (PS3.15 Annex E basic profile, new UIDs; Patient Identity Removed = "
             f"YES): {why}"]
    if pseudonyms is not None:
        lines.append(pseudonyms.note())
    return lines


#: The files of one export set; a re-export removes those its own set does not contain.
SET_NAMES = ("roadmap-seg.dcm", "roadmap-sc.dcm", "review-sr.dcm")


def _remove_stale(out: Path) -> int:
    """Remove what an interrupted export of `out` left (its process gone): the hidden
    ``.NAME.<pid>.<random>.tmp`` files in `out` and ``.OUT.<pid>.<random>.partial``
    folders beside it. The number removed."""
    import shutil

    from mrc.io.paths import pid_alive

    removed = 0
    candidates = [(p, False) for name in SET_NAMES
                  for p in (out.glob(f".{name}.*.tmp") if out.is_dir() else [])]
    candidates += [(p, True) for p in out.parent.glob(f".{out.name}.*.partial")]
    for path, folder in candidates:
        match = re.search(r"\.(\d+)\.[0-9a-f]+\.(?:tmp|partial)$", path.name)
        if match is None or int(match.group(1)) == os.getpid() or pid_alive(
                int(match.group(1))):
            continue
        try:
            shutil.rmtree(path) if folder else path.unlink()
            removed += 1
        except OSError:
            pass
    return removed


def _save(ds: Dataset, path: Path) -> None:
    with _quiet():
        ds.save_as(path, enforce_file_format=True)


def _write_set(objects: list[tuple[str, Dataset]], out: Path) -> tuple[list[Path], list[str],
                                                                      int]:
    """Write one export set so that `out` holds this set and no file of an earlier one.

    Into a missing or empty `out`: the set is written to a hidden sibling folder
    (``.OUT.<pid>.<random>.partial``) renamed to `out` when complete. Into a folder that
    holds other files: every file of the set is written to a hidden temporary in `out`
    first, then each is renamed into place, then the files of :data:`SET_NAMES` that this
    set does not contain are removed. A failure before the renames leaves `out` as it
    was. Returns (paths, names removed, stale temporaries removed).
    """
    import secrets
    import shutil

    from mrc.io.paths import write_error

    stale = _remove_stale(out)
    tag = f"{os.getpid()}.{secrets.token_hex(4)}"
    names = [name for name, _ in objects]
    fresh = not out.exists() or (out.is_dir() and not any(out.iterdir()))
    if fresh:
        staging = out.parent / f".{out.name}.{tag}.partial"
        try:
            staging.mkdir()
            for name, obj in objects:
                _save(obj, staging / name)
            os.replace(staging, out)  # POSIX: an empty `out` is replaced
        except BaseException as exc:
            shutil.rmtree(staging, ignore_errors=True)
            if isinstance(exc, OSError) and not isinstance(exc, MRCError):
                raise write_error(out, exc, name="--out") from exc
            raise
        return [out / n for n in names], [], stale
    temps: list[tuple[Path, Path]] = []
    try:
        for name, obj in objects:
            tmp = out / f".{name}.{tag}.tmp"
            temps.append((tmp, out / name))
            _save(obj, tmp)
        for tmp, dest in temps:
            os.replace(tmp, dest)
    except BaseException as exc:
        for tmp, _ in temps:
            tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError) and not isinstance(exc, MRCError):
            raise write_error(out, exc, name="--out") from exc
        raise
    removed = []
    for name in SET_NAMES:
        if name not in names and (out / name).is_file():
            try:
                (out / name).unlink()
            except OSError as exc:
                raise write_error(out / name, exc, name="--out") from exc
            removed.append(name)
    return [dest for _, dest in temps], removed, stale


def _load_review(review: Any) -> Any:
    if review is None or not isinstance(review, str | os.PathLike):
        return review
    import json

    path = Path(review)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise InputError(
            f"{path}: cannot read the review ({type(exc).__name__}); give the JSON review "
            "file the app saved"
        ) from exc
    if not isinstance(doc, dict) or doc.get("format") != "mrc-review":
        raise InputError(f"{path}: not an MRC review file (expected format 'mrc-review')")
    return doc


def export_dicom(
    run: str | os.PathLike,
    source: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    keep_identifiers: bool | None = None,
    review: Any = None,
    secondary_capture: bool = False,
    stow_url: str | None = None,
    uid_salt: str | None = None,
    progress: Callable[[str], None] | None = None,
) -> ExportResult:
    """Write a run (``OUT.npz``) as DICOM: SEG, optionally SC and SR; optionally STOW-RS.

    Parameters
    ----------
    run : path-like
        A run written by :func:`mrc.io.runs.save_run`.
    source : path-like or str
        The DICOM file or ``dicomweb:`` series the run was computed from.
    out_dir : path-like
        Folder for ``roadmap-seg.dcm``, ``roadmap-sc.dcm``, ``review-sr.dcm``.
    keep_identifiers : bool or None
        True: keep the source's patient and study (the derived objects join the source's
        study in the PACS); False: de-identify (PS3.15 Annex E basic profile, new UIDs, the
        patient's pseudonym). None (default): decided by :func:`decide_identifiers`, kept
        only when `stow_url` is the DICOMweb server the ``dicomweb:`` `source` came from.
    review : path-like, mapping or Review, optional
        The clinician's review (the app's JSON file or a ``Review``): adds the SR.
    secondary_capture : bool
        Add the burned-in multi-frame Secondary Capture.
    stow_url : str, optional
        DICOMweb root to store the objects on (STOW-RS).
    uid_salt : str, optional
        Makes the new UIDs of a de-identified export repeatable (see ``UIDMap``).
    progress : callable, optional
        Called with a short line per step.

    Returns
    -------
    ExportResult
        Its notes say which it did: ``filed with the source study <uid> on <server>`` or
        ``de-identified as <pseudonym>``, and why (``ExportResult.decision``).
    """
    from mrc.io.paths import check_output_folder
    from mrc.io.runs import load_run

    say = progress or (lambda _line: None)
    out = Path(out_dir)
    decide_identifiers(source, stow_url, keep_identifiers)  # a bad stow_url before any work
    inputs = [run] if is_dicomweb(str(source)) else [run, source]
    check_output_folder(out, inputs=inputs, name="out_dir")
    result, spacing = load_run(run)
    review_doc = _load_review(review)
    return export_masks(result.masks, source, out, pixel_spacing_mm=spacing,
                        keep_identifiers=keep_identifiers, review=review_doc,
                        secondary_capture=secondary_capture, stow_url=stow_url,
                        uid_salt=uid_salt, progress=say, lost=result.lost,
                        contrast_frames=result.contrast_frames,
                        low_confidence=result.low_confidence, fallback=result.fallback)


def export_masks(
    masks: np.ndarray,
    source: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    pixel_spacing_mm: float | None = None,
    keep_identifiers: bool | None = None,
    review: Any = None,
    secondary_capture: bool = False,
    stow_url: str | None = None,
    uid_salt: str | None = None,
    progress: Callable[[str], None] | None = None,
    lost: np.ndarray | None = None,
    contrast_frames: Sequence[int] = (),
    low_confidence: np.ndarray | None = None,
    fallback: np.ndarray | None = None,
) -> ExportResult:
    """:func:`export_dicom` for masks in memory (the app's export step, without a run file).

    Parameters
    ----------
    masks : ndarray, shape (T, H, W)
        The roadmap of every frame of `source`.
    pixel_spacing_mm : float, optional
        Written into the SEG's Pixel Measures.
    source, out_dir, keep_identifiers, review, secondary_capture, stow_url, uid_salt, progress
        As in :func:`export_dicom` (`review` may be a ``Review`` or a mapping).
    lost : ndarray, shape (T,), bool, optional
        The run's frames without a roadmap (``RunResult.lost``): their SEG frames are
        empty, the SC burns in "NO ROADMAP (tracking lost)", the SR and the notes count
        them (:func:`mrc.summary.count_frames`, with `contrast_frames`, `low_confidence`
        and `fallback`).
    """
    from mrc.io.paths import check_output_folder

    out = Path(out_dir)
    decision = decide_identifiers(source, stow_url, keep_identifiers)
    inputs = [] if is_dicomweb(str(source)) else [source]
    check_output_folder(out, inputs=inputs, name="out_dir")
    with _quiet():
        masks = np.asarray(masks)
        counts = None
        if lost is not None:
            counts = count_frames(_check_lost(lost, masks.shape[0]),
                                  contrast_frames=contrast_frames,
                                  low_confidence=low_confidence, fallback=fallback)
        return _export(masks, pixel_spacing_mm, source, out,
                       decision=decision, review=_load_review(review),
                       secondary_capture=secondary_capture, stow_url=stow_url,
                       uid_salt=uid_salt, say=progress or (lambda _line: None),
                       counts=counts)


def _export(masks, spacing, source, out: Path, *, decision: IdentifierDecision,
            review: Any, secondary_capture: bool, stow_url: str | None,
            uid_salt: str | None, say: Callable[[str], None],
            counts: FrameCounts | None = None) -> ExportResult:
    review_doc = review
    keep_identifiers = decision.keep
    ds = read_source_datasets(source)
    uids = UIDMap(salt=uid_salt) if uid_salt else UIDMap()
    masks = np.asarray(masks)
    lost = np.zeros(masks.shape[0], bool)
    if counts is not None:
        lost[list(counts.lost_frames)] = True
        masks = np.where(lost[:, None, None], False, masks.astype(bool))  # no roadmap
    pseudonyms = None if keep_identifiers else Pseudonyms.from_site()
    seg = build_segmentation(ds, masks, pixel_spacing_mm=spacing,
                             keep_identifiers=keep_identifiers, uids=uids,
                             pseudonyms=pseudonyms)
    objects: list[tuple[str, Dataset]] = [("roadmap-seg.dcm", seg)]
    say(f"segmentation: {masks.shape[0]} frames")
    if secondary_capture:
        from mrc.io import load_sequence
        from mrc.io.sequence import to_display_uint8

        if is_dicomweb(str(source)):
            from mrc.pacs.dicomweb import load_dicomweb_sequence  # from the cache just filled

            seq = load_dicomweb_sequence(str(source))
        else:
            seq = load_sequence(source)
        frames = to_display_uint8(seq.frames, seq.window)
        objects.append(("roadmap-sc.dcm", build_secondary_capture(
            ds, frames, masks, keep_identifiers=keep_identifiers, uids=uids,
            pseudonyms=pseudonyms, lost=lost)))
        say("secondary capture: burned-in roadmap")
    if review_doc is not None:
        objects.append(("review-sr.dcm", build_review_sr(
            ds, review_doc, segmentation=seg, keep_identifiers=keep_identifiers, uids=uids,
            pseudonyms=pseudonyms, counts=counts)))
        say("structured report: the review")
    written, removed, stale = _write_set(objects, out)
    paths = tuple(written)
    stored = 0
    if stow_url:
        from mrc.pacs.dicomweb import store_datasets

        stored = store_datasets(stow_url, [obj for _, obj in objects])
    notes = [f"wrote {', '.join(p.name for p in paths)} to {out}"]
    if removed:
        notes.append(f"removed {', '.join(removed)} of an earlier export (not in this set)")
    if stale:
        notes.append(f"removed {stale} temporary file(s) of an interrupted export")
    if counts is not None:
        marked = ["their SEG frames are empty"]
        if secondary_capture:
            marked.append(f"the SC says {LOST_TEXT}")
        if review_doc is not None:
            marked.append("the SR lists them")
        notes.append(f"{counts.lost_text()}" + (
            f": {', '.join(marked)}" if counts.n_lost else ""))
    notes += _decision_notes(decision, seg, str(ds[0].get("StudyInstanceUID", "") or "?"),
                             out, stored, pseudonyms)
    if stored:
        notes.append(f"stored {stored} objects on {decision.stow_server} (STOW-RS)")
    return ExportResult(paths, tuple(obj for _, obj in objects), not keep_identifiers,
                        stored, tuple(notes), decision)
