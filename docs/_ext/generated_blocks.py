"""Blocks of a page generated from the code at build time.

A page writes a fenced block naming a generator::

    ```{generated} scene-keys
    ```

and this extension replaces the block with the generator's Markdown before the page is
parsed (so generated headings join the page's table of contents). A generator returns
``(markdown, problems)``; each problem becomes a Sphinx warning, an error under ``-W``.
A block whose generator is unknown is a warning too.
"""

from __future__ import annotations

import re
from collections.abc import Callable

from sphinx.util import logging

logger = logging.getLogger(__name__)

_GENERATORS: dict[str, Callable[[], tuple[str, list[str]]]] = {}
_BLOCK = re.compile(r"^```\{generated\}[ \t]+([\w-]+)[ \t]*\n```[ \t]*$", re.MULTILINE)


def register(name: str, generator: Callable[[], tuple[str, list[str]]]) -> None:
    """Make ``generator`` fill the blocks named ``name``."""
    _GENERATORS[name] = generator


def _fill(app, docname: str, source: list[str]) -> None:
    def replace(match: re.Match) -> str:
        name = match[1]
        if name not in _GENERATORS:
            logger.warning(
                "unknown generated block %r (known: %s)",
                name,
                ", ".join(sorted(_GENERATORS)),
                location=docname,
            )
            return ""
        text, problems = _GENERATORS[name]()
        for problem in problems:
            logger.warning("%s: %s", name, problem, location=docname)
        return text

    source[0] = _BLOCK.sub(replace, source[0])


def setup(app):
    """Connect the block filler to ``source-read``."""
    app.connect("source-read", _fill)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
