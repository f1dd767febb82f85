"""Mutation check: does a test fail when the code it guards is changed?

    python tests/mutation_check.py                 # every mutation in MUTATIONS
    python tests/mutation_check.py growth-cap      # one (or several) by name
    python tests/mutation_check.py --list          # the table

Each mutation is a literal search/replace in one source file. The script checks that the
search text occurs exactly once (else the mutation needs re-anchoring: the code moved),
writes the mutated file, runs the mutation's tests with pytest in a child process, and
restores the original text, also on Ctrl-C or SIGTERM. A mutation is *caught* when
pytest fails (exit 1), *survived* when the tests pass; any other pytest exit (collection
error, no tests) is reported as an error. Exit status: 0 when every mutation was caught.

To add one: append a Mutation to MUTATIONS with a search string short enough to survive
reformatting and long enough to be unique. Not collected by pytest (no ``test_`` prefix).
Run it from a work tree nobody else is testing in: the source file is edited in place.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Mutation:
    name: str
    file: str  # relative to the repository root
    search: str  # literal text, must occur exactly once
    replace: str
    tests: tuple[str, ...]  # pytest node ids or files
    why: str


MUTATIONS = [
    Mutation(
        "skip-ledger-not-charged",
        "server/integrators/equilibrium.py",
        search="used[skip] += DRIFT_MARGIN * rates[skip] * dt",
        replace="pass  # mutation: the ledger is never charged",
        tests=("tests/test_ledgers.py", "tests/test_equilibrium_skip.py"),
        why="the reactive skip ledger (accuracy_used) never charged",
    ),
    Mutation(
        "heat-ledger-leaving-charge",
        "server/integrators/auto.py",
        search="spent += np.where(leaving, self.so_far, 0.0)",
        replace="pass  # mutation: leaving an episode charges nothing",
        tests=("tests/test_ledgers.py", "tests/test_system.py", "tests/test_lumped_radiation.py"),
        why="the heat ledger's charge on leaving an episode dropped",
    ),
    Mutation(
        "growth-cap",
        "server/integrators/equilibrium.py",
        search="skip[rows] = (mu <= MAX_SKIP_GROWTH) & (",
        replace="skip[rows] = (",
        tests=(
            "tests/test_ledgers.py",
            "tests/test_equilibrium_skip.py::"
            "test_burnt_out_particles_are_skipped_and_the_answer_stays_within_the_targets",
        ),
        why="the growth cap (MAX_SKIP_GROWTH) removed from the skip decision",
    ),
    Mutation(
        "stefan-boltzmann-x1.01",
        "server/models/material.py",
        search="STEFAN_BOLTZMANN = 5.670374419e-8",
        replace="STEFAN_BOLTZMANN = 1.01 * 5.670374419e-8",
        tests=(
            "tests/test_constants.py",
            "tests/test_lumped_radiation.py",
            "tests/test_heat_verification.py::test_radiation_lumped_limit",
        ),
        why="the Stefan-Boltzmann constant times 1.01",
    ),
]


class Interrupted(Exception):
    pass


def _on_sigterm(signum, frame):  # noqa: ARG001 - signal handler signature
    raise Interrupted


def run_one(m: Mutation, extra: list[str], timeout: float) -> str:
    """Apply ``m``, run its tests, restore; 'caught', 'survived', 'error: ...'."""
    path = ROOT / m.file
    original = path.read_text(encoding="utf-8")
    count = original.count(m.search)
    if count != 1:
        return f"error: search text found {count} times in {m.file} (re-anchor it)"
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    try:
        path.write_text(original.replace(m.search, m.replace), encoding="utf-8")
        with tempfile.TemporaryDirectory(prefix="mutation") as cache:
            env["NUMBA_CACHE_DIR"] = cache  # no compiled kernel of the original
            cmd = [
                sys.executable,
                "-m",
                "pytest",
                "-x",
                "-q",
                "-rf",
                "-p",
                "no:cacheprovider",
                *m.tests,
                *extra,
            ]
            try:
                proc = subprocess.run(
                    cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout
                )
            except subprocess.TimeoutExpired:
                return f"error: the tests took longer than {timeout:.0f} s"
    finally:
        path.write_text(original, encoding="utf-8")
    tail = (proc.stdout.strip().splitlines() or ["(no output)"])[-1]
    failed = [line for line in proc.stdout.splitlines() if line.startswith("FAILED")]
    if proc.returncode == 1 and failed:  # a test failed (not pytest missing, say)
        return "caught: " + failed[0][7:]
    if proc.returncode == 0:
        return "survived: " + tail
    err = (proc.stderr.strip().splitlines() or [""])[-1]
    return f"error: pytest exit {proc.returncode}: {tail} {err}".rstrip()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", help="mutations to run (default: all)")
    parser.add_argument("--list", action="store_true", help="print the table and exit")
    parser.add_argument("--timeout", type=float, default=900.0, help="per mutation, s")
    parser.add_argument(
        "--pytest",
        nargs=argparse.REMAINDER,
        default=[],
        help="extra pytest arguments (the rest of the command line)",
    )
    args = parser.parse_args(argv)
    table = {m.name: m for m in MUTATIONS}
    if args.list:
        for m in MUTATIONS:
            print(
                f"{m.name}: {m.why}\n    {m.file}: {m.search!r} -> {m.replace!r}\n"
                f"    tests: {' '.join(m.tests)}"
            )
        return 0
    unknown = [n for n in args.names if n not in table]
    if unknown:
        parser.error(f"unknown mutation(s) {unknown}; known: {', '.join(table)}")
    signal.signal(signal.SIGTERM, _on_sigterm)
    results = {}
    try:
        for name in args.names or list(table):
            print(f"{name}: {table[name].why} ...", flush=True)
            results[name] = run_one(table[name], args.pytest, args.timeout)
            print(f"    {results[name]}", flush=True)
    except (KeyboardInterrupt, Interrupted):
        print("interrupted: the source file is restored", file=sys.stderr)
        return 130
    caught = sum(r.startswith("caught") for r in results.values())
    print(f"{caught} of {len(results)} mutations caught")
    return 0 if caught == len(results) else 1


if __name__ == "__main__":
    sys.exit(main())
