"""Sphinx configuration of the fbmpc-gym documentation (furo theme, MyST Markdown pages).

Build with ``make docs``; the site lands in ``docs/_build/html``. ``tests/test_docs.py``
builds it with warnings as errors and checks every internal link.
"""

from __future__ import annotations

import sys
from pathlib import Path

import fbmpc_gym

sys.path.insert(0, str(Path(__file__).parent / "_ext"))

project = "fbmpc-gym"
author = "fbmpc-gym developers"
copyright = "fbmpc-gym developers, BSD-3-Clause"  # noqa: A001 - Sphinx's name
release = version = fbmpc_gym.__version__

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "markdown_docstrings",  # _ext/: the docstrings' Markdown headings, tables and |x|
]

source_suffix = {".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "_ext"]

# MyST: `[text](page.md#a-heading)` links resolve to headings down to level 4 (the pages
# write their formulas in Unicode, so no math extension).
myst_heading_anchors = 4

# The API reference: each object once, on the page of the module that defines it (the
# packages re-export names; the re-exports are not documented twice).
autodoc_default_options = {
    "members": True,
    "ignore-module-all": True,
    "member-order": "bysource",
}
autodoc_typehints = "description"
add_module_names = False

highlight_language = "none"  # plain blocks are shell commands; ```python blocks are highlighted
html_theme = "furo"
html_title = f"fbmpc-gym {release}"
html_static_path = ["_static"]
html_css_files = ["fbmpc.css"]
html_show_sourcelink = False
