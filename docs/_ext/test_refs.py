"""The ``{test}`` role: a reference to the test that asserts a claim, checked at build time.

Write ``{test}`tests/test_x.py::test_name``` (or ``::TestClass::test_name``, or a file
alone). The role checks that the file exists and defines the named function or class,
and warns otherwise (an error under ``-W``), so a renamed or deleted test breaks the
docs build instead of leaving a dangling claim. It renders the name as code, linked to
``parscale_source_url/<path>#L<line>`` when that configuration value is set (e.g. a
repository's ``https://github.com/<owner>/parscale/blob/main``).
"""

from __future__ import annotations

import ast
from functools import cache
from pathlib import Path

from docutils import nodes
from sphinx.util import logging

logger = logging.getLogger(__name__)
ROOT = Path(__file__).resolve().parents[2]


@cache
def _definitions(path: Path) -> dict[str, int]:
    """``"name"`` and ``"Class::method"`` -> line, for a test file."""
    tree = ast.parse(path.read_text(), str(path))
    out: dict[str, int] = {}
    for node in tree.body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            out[node.name] = node.lineno
        if isinstance(node, ast.ClassDef):
            for item in node.body:
                if isinstance(item, ast.FunctionDef | ast.AsyncFunctionDef):
                    out[f"{node.name}::{item.name}"] = item.lineno
    return out


def resolve(target: str) -> tuple[int | None, str | None]:
    """Line of ``target`` (``path[::name]``) and a problem, if any."""
    path, _, name = target.partition("::")
    file = ROOT / path
    if not path.startswith("tests/") or not file.is_file():
        return None, f"no test file {path!r}"
    if not name:
        return 1, None
    line = _definitions(file).get(name)
    if line is None:
        return None, f"{path} defines no {name!r}"
    return line, None


def test_role(name, rawtext, text, lineno, inliner, options=None, content=()):
    """Render ``{test}`path::name``` as code, checked, linked when a source URL is set."""
    target = text.strip()
    line, problem = resolve(target)
    env = inliner.document.settings.env
    if problem:
        logger.warning("test reference %s: %s", target, problem, location=(env.docname, lineno))
    literal = nodes.literal(rawtext, target)
    base = env.config.parscale_source_url
    if base and line:
        path = target.partition("::")[0]
        ref = nodes.reference(rawtext, "", refuri=f"{base.rstrip('/')}/{path}#L{line}")
        ref += literal
        return [ref], []
    return [literal], []


def setup(app):
    """Register the role and its configuration value."""
    app.add_config_value("parscale_source_url", "", "html")
    app.add_role("test", test_role)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
