"""Sphinx configuration of the parscale documentation.

Build with ``make -C docs html`` (warnings are errors) or
``sphinx-build -W --keep-going -b html docs docs/_build/html``.
"""

import logging
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "_ext"))

project = "parscale"
author = "the parscale developers"
copyright = "the parscale developers, GPL-3.0-or-later"  # noqa: A001

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.mathjax",
    "numpydoc",
    "scene_reference",
    "bench_results",
    "test_refs",
]

source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
root_doc = "index"
exclude_patterns = ["_build", "_ext", "performance/*.json", "performance/*/report.md", "README.md"]

myst_enable_extensions = ["dollarmath", "amsmath", "deflist", "colon_fence"]
myst_heading_anchors = 3

autodoc_member_order = "bysource"
autodoc_typehints = "none"
numpydoc_show_class_members = False
numpydoc_xref_param_type = False
numpydoc_validation_checks: set[str] = set()

try:
    import pydata_sphinx_theme  # noqa: F401
except ImportError:  # the docs extra installs it; plain Sphinx still builds
    html_theme = "alabaster"
else:
    html_theme = "pydata_sphinx_theme"
    html_theme_options = {"navigation_with_keys": False, "show_toc_level": 2}
html_title = "parscale"
html_static_path: list[str] = []


class _QuietEmptyGlob(logging.Filter):
    """Drop the warning that the index's trailing ``*`` glob matched nothing.

    Pages other engineers add (security.md, mutation.md, ...) join the toctree through
    that glob; until one exists it matches nothing, which is not an error.
    """

    def filter(self, record: logging.LogRecord) -> bool:
        return "toctree glob pattern '*' didn't match" not in record.getMessage()


def setup(app):
    """Install the filter on the logger of Sphinx's toctree directive."""
    logging.getLogger("sphinx.sphinx.directives.other").addFilter(_QuietEmptyGlob())
