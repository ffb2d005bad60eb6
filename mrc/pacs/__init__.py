"""PACS access and DICOM out (issue 15).

- :mod:`mrc.pacs.dicomweb`: query (QIDO-RS), retrieve (WADO-RS, cached) and store
  (STOW-RS) over DICOMweb; ``dicomweb:`` addresses for :func:`mrc.io.load_sequence`.
- :mod:`mrc.pacs.deid`: PS3.15 Annex E basic-profile de-identification with consistent
  new UIDs.
- :mod:`mrc.pacs.dicom_out`: the roadmap as a DICOM Segmentation, a burned-in multi-frame
  Secondary Capture and the clinician's review as a Comprehensive SR.
"""

from __future__ import annotations

from mrc.pacs.dicomweb import (
    DicomwebAddress,
    PacsError,
    SeriesInfo,
    find_series,
    load_dicomweb_sequence,
    parse_address,
    retrieve_series,
    store_datasets,
)

__all__ = [
    "DicomwebAddress",
    "PacsError",
    "SeriesInfo",
    "find_series",
    "load_dicomweb_sequence",
    "parse_address",
    "retrieve_series",
    "store_datasets",
]
