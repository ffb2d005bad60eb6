"""Optional dependencies: which extra of ``pip install mrc[...]`` brings which module.

``pip install mrc`` gives the engine, the loaders, the phantom, the metrics and the ``mrc``
command. The recordings, the app, the PACS clients, the batch runner and the suite's
figures come with extras; a command that needs one which is not installed stops with one
line naming it (:class:`MissingExtraError`, an :class:`~mrc.errors.MRCError` that the
command-line tools print as ``mrc: error: ...``).

>>> require("viewer", "math").pi > 3  # any importable module comes back as itself
True
"""

from __future__ import annotations

import importlib
from types import ModuleType

from mrc.errors import MRCError

__all__ = ["COMMAND_EXTRAS", "EXTRAS", "MissingExtraError", "require", "require_command"]

# What each extra is for, as the one-line message says it.
EXTRAS: dict[str, str] = {
    "viewer": "Rerun review recordings (mrc-viewer run, export)",
    "app": "the browser app (mrc-viewer app)",
    "pacs": "DICOMweb and DICOM SEG/SR out (mrc pacs, export-dicom, dicomweb: inputs)",
    "batch": "batch runs on Dask and their Parquet table (mrc batch, --jobs)",
    "plots": "the figures of mrc evaluate-suite",
    "study": "reader studies and their database (mrc study, mrc-viewer study)",
}

# The extras a command needs before it starts any work (a long run must not fail at its end).
COMMAND_EXTRAS: dict[str, tuple[tuple[str, str], ...]] = {
    "batch": (("batch", "distributed"), ("batch", "pyarrow")),
    "evaluate-suite": (("plots", "matplotlib"),),
    "export-dicom": (("pacs", "highdicom"),),
    "pacs": (("pacs", "dicomweb_client"),),
    "study": (("study", "sqlalchemy"),),
}


class MissingExtraError(MRCError, ImportError):
    """A module of an optional extra is not installed; the message names the extra."""


def require(extra: str, module: str) -> ModuleType:
    """Import ``module`` of the optional ``extra``, or say in one line how to install it.

    Parameters
    ----------
    extra : str
        The extra of ``pip install mrc[extra]`` that brings the module (a key of
        :data:`EXTRAS`).
    module : str
        The dotted module name, e.g. ``"highdicom.sr"``.

    Returns
    -------
    module
        The imported module.

    Raises
    ------
    MissingExtraError
        The module (or its top-level package) is not installed. A module that is installed
        but fails to import for another reason raises as it would without this helper.
    """
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        top = module.split(".", 1)[0]
        if exc.name is None or exc.name.split(".", 1)[0] != top:
            raise  # a dependency of an installed package is broken: not a missing extra
        what = f" ({EXTRAS[extra]})" if extra in EXTRAS else ""
        raise MissingExtraError(
            f"this needs the {extra!r} extra{what}, which is not installed (no module "
            f"{exc.name!r}); install it with: pip install 'mrc[{extra}]'",
            name=exc.name,
        ) from None


def require_command(command: str | None) -> None:
    """Check up front that the extras of ``mrc COMMAND`` are installed (see :func:`require`)."""
    for extra, module in COMMAND_EXTRAS.get(command or "", ()):
        require(extra, module)
