"""Sphinx configuration of the MRC API reference (``make docs``; warnings are errors)."""

from __future__ import annotations

import mrc

project = "MRC"
author = "MRC developers"
copyright = "MRC developers, BSD-3-Clause"
version = release = mrc.__version__

extensions = ["sphinx.ext.autodoc", "sphinx.ext.viewcode", "numpydoc"]
exclude_patterns = ["_build"]
html_theme = "alabaster"
html_static_path: list[str] = []

# The reference documents each public module's __all__, in the order written there.
autodoc_default_options = {"members": True, "member-order": "bysource", "undoc-members": False}
autodoc_typehints = "none"  # the numpydoc Parameters sections give the types
autodoc_mock_imports: list[str] = []

# numpydoc: the docstrings' own sections; class members are documented by autodoc once.
numpydoc_show_class_members = False
numpydoc_class_members_toctree = False
numpydoc_xref_param_type = False
