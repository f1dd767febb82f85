"""Generate the performance page's results from the benchmarks' ``results.json`` files.

Every script in ``bench/`` writes ``OUT/<name>/results.json`` (``bench/run_all.py``
runs them all into ``bench/out/``). A results file may carry
``verdicts: [{"target", "value", "limit", "pass"}, ...]``; this module renders one
section per benchmark of ``bench/run_all.py``'s suite: what it measures (the suite's
one-line description and the script's docstring summary) and its verdicts, or "not yet
measured" when no results file exists.

Results are looked for in ``docs/performance/<name>/results.json`` (results committed
with the docs, say from a reference machine) and then in ``bench/out/<name>/results.json``
(a local run); the first found is shown, with its path. Nothing is measured at build time.

Run ``python docs/_ext/bench_results.py`` to print the generated Markdown.
"""

from __future__ import annotations

import ast
import json
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
BENCH = ROOT / "bench"
#: Where results are looked for, in order.
RESULT_DIRS = (ROOT / "docs" / "performance", BENCH / "out")


def suite() -> dict[str, tuple[str, str]]:
    """``name -> (script, what it measures)`` from ``bench/run_all.py``, else the scripts.

    The probes ``run_all.py`` lists (``PROBES``: design measurements, no verdicts) are
    left out.
    """
    tables: dict[str, dict[str, tuple[str, str]]] = {"SUITE": {}, "PROBES": {}}
    run_all = BENCH / "run_all.py"
    if run_all.exists():
        for node in ast.parse(run_all.read_text()).body:
            target = (
                node.targets[0]
                if isinstance(node, ast.Assign) and node.targets
                else getattr(node, "target", None)
            )
            if isinstance(target, ast.Name) and target.id in tables and node.value:
                try:
                    tables[target.id] = {
                        k: tuple(v) for k, v in ast.literal_eval(node.value).items()
                    }
                except ValueError:
                    pass
    out = tables["SUITE"]
    known = {s for s, _ in (*out.values(), *tables["PROBES"].values())}
    for script in sorted(BENCH.glob("*.py")):
        if script.stem.startswith("bench_") and script.name not in known:
            out[script.stem.removeprefix("bench_")] = (script.name, "")
    return out


def summary(script: str) -> str:
    """The first paragraph of a bench script's docstring, on one line."""
    path = BENCH / script
    if not path.exists():
        return ""
    doc = ast.get_docstring(ast.parse(path.read_text())) or ""
    return " ".join(doc.split("\n\n")[0].split())


def find_results(name: str) -> Path | None:
    """The results file of benchmark ``name``, or None."""
    for folder in RESULT_DIRS:
        path = folder / name / "results.json"
        if path.is_file():
            return path
    return None


def _fmt(value: Any) -> str:
    if isinstance(value, bool):
        return "pass" if value else "**FAIL**"
    if isinstance(value, float):
        return f"{value:.4g}"
    if value is None:
        return ""
    return str(value).replace("|", "\\|")


def _verdicts(results: dict[str, Any]) -> list[str]:
    rows = results.get("verdicts")
    if not isinstance(rows, list) or not rows:
        return ["This results file has no `verdicts` list yet."]
    lines = ["| target | value | limit | verdict |", "|---|---|---|---|"]
    for row in rows:
        if not isinstance(row, dict):
            continue
        lines.append(
            "| "
            + " | ".join(_fmt(row.get(k)) for k in ("target", "value", "limit"))
            + f" | {_fmt(bool(row.get('pass')))} |"
        )
    return lines


def render() -> tuple[str, list[str]]:
    """Markdown sections, one per benchmark, and problems (unreadable results files)."""
    out, problems = [], []
    for name, (script, what) in suite().items():
        out += [f"### `{name}`: `bench/{script}`", ""]
        text = what[:1].upper() + what[1:] + "." if what else summary(script)
        if text:
            out += [text, ""]
        path = find_results(name)
        if path is None:
            out += ["*Not yet measured* (no `results.json`).", ""]
            continue
        try:
            results = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            problems.append(f"{path}: unreadable results file: {exc}")
            continue
        shown = path.relative_to(ROOT)
        mode = results.get("mode")
        out += [f"From `{shown}`" + (f" ({mode} run)" if mode else "") + ":", ""]
        out += [*_verdicts(results), ""]
    return "\n".join(out), problems


def setup(app):
    """Register the generator for the ``bench-results`` block."""
    import generated_blocks

    generated_blocks.register("bench-results", render)
    app.setup_extension("generated_blocks")
    return {"parallel_read_safe": True, "parallel_write_safe": True}


if __name__ == "__main__":
    text, found = render()
    print(text)
    for problem in found:
        print("PROBLEM:", problem)
