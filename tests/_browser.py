"""Headless Chromium for the browser tests (the app's and the reader page's).

See /work/shared/notes/browser-testing.md for the launch flags and init scripts.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pytest

CHROMIUM = Path("/usr/lib/chromium/chromium")

#: The ``pytestmark`` of a browser test module: marked ``browser``, skipped when
#: ``MRC_SKIP_BROWSER=1`` or when Chromium is not installed at :data:`CHROMIUM`.
BROWSER_MARKS = [
    pytest.mark.browser,
    pytest.mark.skipif(
        os.environ.get("MRC_SKIP_BROWSER") == "1",
        reason="MRC_SKIP_BROWSER=1: browser tests switched off",
    ),
    pytest.mark.skipif(
        not CHROMIUM.is_file(),
        reason=f"Chromium not installed at {CHROMIUM} (apt-get install chromium)",
    ),
]


def launch_chromium(pw: Any, *args: str) -> Any:
    """Headless Chromium at :data:`CHROMIUM`, without ``/dev/shm``, plus the flags ``args``.

    Parameters
    ----------
    pw : playwright.sync_api.Playwright
        The object ``sync_playwright()`` yields.
    *args : str
        More command-line flags (e.g. ``--disable-quic``).

    Returns
    -------
    playwright.sync_api.Browser
        To be closed by the caller.
    """
    return pw.chromium.launch(
        executable_path=str(CHROMIUM), headless=True, args=["--disable-dev-shm-usage", *args]
    )
