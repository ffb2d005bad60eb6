"""Recording files (mrc_viewer/record/sinks.py): their default names."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import pytest

from mrc_viewer.record.sinks import default_recording_path

NOW = dt.datetime(2024, 5, 6, 7, 8, 9, tzinfo=dt.UTC)


@pytest.mark.parametrize(
    ("sequence", "methods", "stem"),
    [
        ("seq 1", ["mrc", "static"], "seq_1-mrc+static"),
        (".hidden", ["mrc"], "hidden-mrc"),  # never a hidden file
        ("a/b", ["gated"], "a_b-gated"),
        ("x" * 200, ["mrc"], "x" * 120),
    ],
)
def test_default_recording_path(sequence: str, methods: list[str], stem: str) -> None:
    assert default_recording_path(sequence, methods, now=NOW) == Path(
        f"recordings/{stem}-20240506T070809Z.rrd")
