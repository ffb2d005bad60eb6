"""``mrc pacs`` and ``mrc export-dicom``: DICOMweb query/retrieve and DICOM out (issue 15)."""

from __future__ import annotations

import argparse

__all__ = ["add_pacs_parsers"]


def add_pacs_parsers(sub: argparse._SubParsersAction) -> None:
    """Register ``mrc pacs`` and ``mrc export-dicom`` (not yet: this module is being written)."""
