"""Sphinx configuration of the po4ncpa documentation (MyST Markdown pages, furo theme).

Build: ``python -m sphinx -W -b html docs docs/_build/html`` from the repository root.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # the packages of this checkout, not another installed copy

project = "po4ncpa"
author = "the po4ncpa contributors"
copyright = "the po4ncpa contributors"
release = version = "0.1.0"

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
exclude_patterns = ["_build", "_templates"]
templates_path = ["_templates"]
myst_enable_extensions = ["colon_fence", "dollarmath"]
myst_heading_anchors = 3

html_theme = "furo"
html_title = "po4ncpa"

autosummary_generate = True
# the API pages are generated afresh at every build, so that a module taken out of api.md leaves
# no stale page behind
shutil.rmtree(Path(__file__).resolve().parent / "generated", ignore_errors=True)
# a package page documents its own docstring; its members are documented in their modules
autodoc_default_options = {"members": True, "show-inheritance": True, "ignore-module-all": True}
autodoc_member_order = "bysource"
autodoc_typehints = "description"
# methods inherited from Gymnasium / Stable-Baselines3 / torch keep their own documentation there
autodoc_inherit_docstrings = False
napoleon_google_docstring = True
napoleon_numpy_docstring = True
