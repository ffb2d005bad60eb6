"""Reading 2D grey-level cines: DICOM XA/RF, videos, image folders, arrays, phantoms.

The one entry point is :func:`load_sequence`; it returns a :class:`Sequence` whose
``metadata`` holds no patient identifier (see :func:`deidentified_metadata`). Inputs are
checked before they are opened and the decoded size before decoding (:mod:`mrc.io.limits`);
outputs are checked before any work with :func:`check_output_file` and
:func:`check_output_folder` (:mod:`mrc.io.paths`). See docs/HARDENING.md.
"""

from mrc.io.dicom import deidentified_metadata
from mrc.io.images import check_mask, load_mask
from mrc.io.limits import ENV_VAR as MEMORY_LIMIT_ENV
from mrc.io.limits import resolve_memory_limit
from mrc.io.loader import MIN_RUN_FRAMES, SUPPORTED_FORMATS, check_run_frames, load_sequence
from mrc.io.paths import (
    OutputError,
    check_input_path,
    check_output_file,
    check_output_files,
    check_output_folder,
)
from mrc.io.sequence import Sequence, frame_timestamps_ms, to_display_uint8, to_tracking_uint8

__all__ = [
    "MEMORY_LIMIT_ENV",
    "MIN_RUN_FRAMES",
    "SUPPORTED_FORMATS",
    "OutputError",
    "Sequence",
    "check_input_path",
    "check_mask",
    "check_output_file",
    "check_output_files",
    "check_output_folder",
    "check_run_frames",
    "deidentified_metadata",
    "frame_timestamps_ms",
    "load_mask",
    "load_sequence",
    "resolve_memory_limit",
    "to_display_uint8",
    "to_tracking_uint8",
]
