"""Upload names (mrc_viewer/app/uploads.py): how an upload is stored."""

from __future__ import annotations

import pytest

from mrc_viewer.app.uploads import safe_name


@pytest.mark.parametrize(
    ("name", "stored"),
    [
        ("a b.npy", "a_b.npy"),
        ("/tmp/gradio/abc/run 1.dcm", "run_1.dcm"),  # the file's own name, no folder
        (".hidden.png", "hidden.png"),
        ("\u00e9", "upload"),
        ("", "upload"),
    ],
)
def test_upload_stored_names(name: str, stored: str) -> None:
    assert safe_name(name) == stored
