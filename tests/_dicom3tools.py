"""dicom3tools' verifiers, ``dciodvfy`` and ``dcentvfy`` (issue 27), for the export tests.

``dicom3tools_missing()`` gives the reason to skip when Debian's ``dicom3tools`` is not
installed ('make test' installs it as root, as CI does); ``verifier_errors(tool, *paths)``
runs one verifier and returns its "Error" lines (warnings are not counted);
``inherited_uids(dciodvfy, source)`` the source's own non-conformant UIDs, which objects
that keep the source's identifiers must pass on as they are.
"""

from __future__ import annotations

import re
import shutil
import subprocess

__all__ = ["dicom3tools_missing", "find_dicom3tools", "inherited_uids", "verifier_errors"]

TOOLS = ("dciodvfy", "dcentvfy")


def find_dicom3tools() -> dict[str, str | None]:
    """Tool name -> its path, None when not found."""
    return {name: shutil.which(name) for name in TOOLS}


def dicom3tools_missing() -> str | None:
    """Why the verifiers cannot run here, or None when they can."""
    missing = [name for name, path in find_dicom3tools().items() if path is None]
    if not missing:
        return None
    return (f"dicom3tools is not installed ({', '.join(missing)} not found; Debian package "
            "'dicom3tools', which 'make test' installs as root)")


def verifier_errors(tool: str, *paths) -> list[str]:
    """The "Error" lines of a dicom3tools verifier (its warnings are not counted)."""
    done = subprocess.run([tool, *(["-new"] if tool.endswith("dciodvfy") else []),
                           *map(str, paths)], capture_output=True, text=True, timeout=120,
                          check=False)
    return [line for line in (done.stdout + done.stderr).splitlines()
            if line.startswith("Error")]


def inherited_uids(dciodvfy: str, source) -> set[str]:
    """The source's own non-conformant UIDs (the catheter file's 999.999... ones): with
    identifiers kept the objects must reference the source by them, as they are."""
    return {m for line in verifier_errors(dciodvfy, source)
            for m in re.findall(r"\[UI\] = <([^>]+)>|UID = <([^>]+)>", line)
            for m in m if m}
