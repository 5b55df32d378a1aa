"""Sphinx configuration of the API reference (``make docs``: ``out/docs/index.html``).

Built from the docstrings (reST field lists, ``:param x:``) with autodoc, from real imports of
the packages: nothing is mocked. ``tests/test_docs.py`` builds it with ``-W --keep-going``.
"""

import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MPLBACKEND", "Agg")

import piezo_env  # noqa: E402

project = "piezo-lab"
author = "piezo-lab contributors"
copyright = "piezo-lab contributors, MIT licence"
release = version = piezo_env.__version__

extensions = ["sphinx.ext.autodoc", "sphinx.ext.viewcode"]
autodoc_default_options = {"members": True, "show-inheritance": True}
autodoc_member_order = "bysource"
autodoc_typehints = "signature"
autodoc_preserve_defaults = True
# only this lab's docstrings (an undocumented override, e.g. Env.step, does not pull in Gymnasium's Markdown ones)
autodoc_inherit_docstrings = False
# ``x`` in the docstrings: code, not the reST default (a cross-reference title in italics)
default_role = "code"
nitpicky = False

html_theme = "alabaster"
html_title = f"piezo-lab {release} API"
html_static_path = []
templates_path = []
exclude_patterns = []
