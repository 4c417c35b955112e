"""Sphinx configuration of the mpic_fenicsx documentation (MyST Markdown pages)."""

from __future__ import annotations

import importlib.metadata

from mpi4py import MPI  # noqa: F401  (initialise MPI before dolfinx is imported by autodoc)

project = "mpic_fenicsx"
author = "mpic_fenicsx developers"
copyright = "2026, mpic_fenicsx developers"
try:
    release = importlib.metadata.version("mpic_fenicsx")
except importlib.metadata.PackageNotFoundError:  # pragma: no cover
    release = "0+unknown"
version = release

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
]

source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
root_doc = "index"
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store"]

# MyST: $...$ / $$...$$ maths, ::: fences, heading anchors for cross-page links.
myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence", "deflist"]
myst_heading_anchors = 3

# Google-style docstrings.
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_rtype = False

autodoc_default_options = {"members": True, "show-inheritance": True}
autodoc_member_order = "bysource"
autodoc_typehints = "description"

html_theme = "alabaster"
html_title = "mpic_fenicsx"
