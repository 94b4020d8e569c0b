"""Sphinx configuration of the API reference (``python -m sphinx -W -b html docs/api out/api``).

Sphinx with autodoc and napoleon: autodoc imports the package, so the reference lists exactly
the names ``rti_tube.__all__`` and ``rti_tube.studies.__all__`` export, re-exports included; the
numpydoc-style docstrings (Parameters, Returns, Attributes with shapes and units) are read by
napoleon, which ships with Sphinx. No extension or theme fetches anything: the build runs
offline, and ``-W`` turns every warning (a broken docstring, a duplicate description) into an
error. docs/README.md says why Sphinx rather than mkdocs.
"""

from __future__ import annotations

import os

os.environ.setdefault("MPLBACKEND", "Agg")

project = "rti_tube"
author = "rti_tube developers"
extensions = ["sphinx.ext.autodoc", "sphinx.ext.napoleon"]
root_doc = "index"
exclude_patterns = ["_build"]
html_theme = "alabaster"
html_static_path: list[str] = []

napoleon_google_docstring = False
napoleon_numpy_docstring = True
napoleon_use_ivar = True          # "Attributes" as a field list: no second description of a documented attribute
napoleon_use_rtype = False
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_default_options = {"members": True, "show-inheritance": False}
autoclass_content = "class"
