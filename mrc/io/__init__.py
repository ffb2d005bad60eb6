"""Reading 2D grey-level cines: DICOM XA/RF, videos, image folders, arrays, phantoms.

The one entry point is :func:`load_sequence`; it returns a :class:`Sequence` whose
``metadata`` holds no patient identifier (see :func:`deidentified_metadata`).
"""

from mrc.io.dicom import deidentified_metadata
from mrc.io.images import check_mask, load_mask
from mrc.io.loader import SUPPORTED_FORMATS, load_sequence
from mrc.io.sequence import Sequence, frame_timestamps_ms, to_display_uint8, to_tracking_uint8

__all__ = [
    "SUPPORTED_FORMATS",
    "Sequence",
    "check_mask",
    "deidentified_metadata",
    "frame_timestamps_ms",
    "load_mask",
    "load_sequence",
    "to_display_uint8",
    "to_tracking_uint8",
]
