"""``parscale verify``: the verification cases, run on the user's own install.

Each case (``server/verify_cases.py``) integrates a scene with parscale and compares
it with a reference that is not the code under test (Crank's series and Wen's table
from :mod:`parscale.server.references_heat` and :mod:`parscale.server.references_porous`,
or a balance the scheme must close), under the tolerance the test suite asserts for
the same quantity. The run writes ``DIR/verification.md`` (the table), ``DIR/verification.json``
and, with matplotlib, one figure per case, and exits non-zero when a check fails.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TextIO


@dataclass(frozen=True)
class Check:
    """One compared quantity: ``error`` against ``tolerance`` (same unit)."""

    quantity: str
    error: float
    tolerance: float
    unit: str
    test: str  # the test that asserts the same tolerance

    @property
    def passed(self) -> bool:
        """Whether the error is within the tolerance (a NaN error fails)."""
        return bool(self.error <= self.tolerance)


@dataclass
class CaseResult:
    """What one verification case found."""

    name: str
    title: str
    checks: list[Check] = field(default_factory=list)
    figure: str | None = None
    caption: str = ""
    seconds: float = 0.0

    @property
    def passed(self) -> bool:
        """Whether every check passed."""
        return all(c.passed for c in self.checks)


#: A case: (output directory, quick?, progress stream) -> result.
CaseFn = Callable[[Path, bool, "TextIO | None"], CaseResult]


def table(results: list[CaseResult]) -> str:
    """The Markdown table of every check: error against tolerance, pass or fail."""
    rows = [
        "| case | quantity | error | tolerance | unit | result | asserted by |",
        "|---|---|---:|---:|---|---|---|",
    ]
    for r in results:
        for c in r.checks:
            rows.append(
                f"| {r.title} | {c.quantity} | {c.error:.3g} | {c.tolerance:.3g} | "
                f"{c.unit} | {'pass' if c.passed else '**FAIL**'} | `{c.test}` |"
            )
    return "\n".join(rows) + "\n"


def report(results: list[CaseResult], quick: bool, seconds: float) -> str:
    """``verification.md``: the table, then each figure with its caption."""
    n_checks = sum(len(r.checks) for r in results)
    n_failed = sum(not c.passed for r in results for c in r.checks)
    lines = [
        f"# parscale verify{' --quick' if quick else ''}",
        "",
        f"{n_checks - n_failed} of {n_checks} checks passed in {seconds:.1f} s.",
        "",
        table(results),
    ]
    for r in results:
        if r.figure:
            lines += [f"![{r.title}]({r.figure})", "", f"*{r.caption}*", ""]
    return "\n".join(lines)


def run_verification(
    out: Path,
    *,
    quick: bool = False,
    cases: list[str] | None = None,
    progress: TextIO | None = sys.stderr,
) -> list[CaseResult]:
    """Run the verification cases and write their report to ``out``.

    Parameters
    ----------
    out : Path
        Output directory (created): ``verification.md``, ``verification.json``, figures.
    quick : bool
        Only the checks that run in seconds (the full run adds the convergence orders).
    cases : list of str, optional
        Names of the cases to run (default: all, see ``CASES``).
    progress : file, optional
        Where progress lines go (``None``: silent).

    Returns
    -------
    list of CaseResult

    """
    from parscale.server.verify_cases import CASES

    names = list(CASES) if cases is None else cases
    unknown = [n for n in names if n not in CASES]
    if unknown:
        raise ValueError(f"unknown verification case(s) {unknown}; known: {list(CASES)}")
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    results = []
    for k, name in enumerate(names, 1):
        if progress is not None:
            progress.write(f"[{k}/{len(names)}] {name} ...\n")
            progress.flush()
        t0 = time.perf_counter()
        result = CASES[name](out, quick, progress)
        result.seconds = time.perf_counter() - t0
        results.append(result)
        if progress is not None:
            progress.write(
                f"[{k}/{len(names)}] {name}: {'pass' if result.passed else 'FAIL'} "
                f"({result.seconds:.1f} s)\n"
            )
            progress.flush()
    seconds = time.perf_counter() - start
    (out / "verification.md").write_text(report(results, quick, seconds))
    (out / "verification.json").write_text(
        json.dumps(
            {
                "quick": quick,
                "seconds": seconds,
                "passed": all(r.passed for r in results),
                "cases": [
                    {
                        **asdict(r),
                        "passed": r.passed,
                        "checks": [{**asdict(c), "passed": c.passed} for c in r.checks],
                    }
                    for r in results
                ],
            },
            indent=2,
        )
    )
    return results


def main(args) -> int:
    """``parscale verify``: run, print the table, exit 0 only if every check passed."""
    results = run_verification(
        args.out,
        quick=args.quick,
        cases=args.case or None,
        progress=None if args.quiet else sys.stderr,
    )
    print(table(results), end="")
    if not any(r.figure for r in results):
        print("figures: skipped (pip install 'parscale[plot]')")
    failed = [c.quantity for r in results for c in r.checks if not c.passed]
    print(f"report: {args.out / 'verification.md'}")
    if failed:
        print(
            f"parscale verify: {len(failed)} check(s) FAILED: {'; '.join(failed)}", file=sys.stderr
        )
        return 1
    print("parscale verify: all checks passed")
    return 0
