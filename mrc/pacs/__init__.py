"""PACS access and DICOM out (issue 15; docs/PACS.md).

- :mod:`mrc.pacs.dicomweb`: query (QIDO-RS), retrieve (WADO-RS, cached) and store
  (STOW-RS) over DICOMweb; ``dicomweb:`` addresses for :func:`mrc.sources.open_sequence`.
- :mod:`mrc.pacs.deid`: PS3.15 Annex E basic-profile de-identification with consistent
  new UIDs.
- :mod:`mrc.pacs.dicom_out`: the roadmap as a DICOM Segmentation, a burned-in multi-frame
  Secondary Capture and the clinician's review as a Comprehensive SR.
"""

from __future__ import annotations

from mrc.pacs.dicom_out import (
    ExportResult,
    build_review_sr,
    build_secondary_capture,
    build_segmentation,
    export_dicom,
    export_masks,
    read_segmentation_masks,
    read_source_datasets,
)
from mrc.pacs.dicomweb import (
    DicomwebAddress,
    PacsError,
    SeriesInfo,
    configured_server,
    find_series,
    load_dicomweb_sequence,
    parse_address,
    retrieve_series,
    store_datasets,
)

__all__ = [
    "DicomwebAddress",
    "ExportResult",
    "PacsError",
    "SeriesInfo",
    "build_review_sr",
    "build_secondary_capture",
    "build_segmentation",
    "configured_server",
    "export_dicom",
    "export_masks",
    "find_series",
    "load_dicomweb_sequence",
    "parse_address",
    "read_segmentation_masks",
    "read_source_datasets",
    "retrieve_series",
    "store_datasets",
]
