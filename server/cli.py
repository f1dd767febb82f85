"""The ``parscale`` command line."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from parscale.protocol.errors import ParscaleError

DESCRIPTION = """\
parscale resolves what happens inside DEM particles: radial temperature profiles,
heat flows and stored energy, integrated per particle in batches.

  parscale run CASE.toml --out DIR      stand-alone run of a case file
  parscale run --example cooled_sphere  run a built-in example (see 'parscale examples')
  parscale examples                     list the built-in examples
"""


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="parscale", description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    run = sub.add_parser(
        "run", help="run a stand-alone case (scene + particles + time + boundary values)",
        description="Run a case file and write DIR/results.npz (times, ids, xi, T, T_mean, "
        "T_surface, T_centre, Q_surface), DIR/summary.txt and, with matplotlib, DIR/plot.png.")
    src = run.add_mutually_exclusive_group(required=True)
    src.add_argument("case", nargs="?", type=Path, help="case TOML file")
    src.add_argument("--example", metavar="NAME", help="a built-in example case instead")
    run.add_argument("--out", type=Path, default=Path("results"), metavar="DIR",
                     help="output directory (default: ./results)")
    run.add_argument("--integrator", choices=("auto", "exact", "cvode"),
                     help="override the scene's solver.integrator")
    run.add_argument("--no-plot", action="store_true", help="do not write plot.png")
    run.add_argument("--quiet", action="store_true", help="no progress bar")

    sub.add_parser("examples", help="list the built-in example cases")
    return parser


def _run(args: argparse.Namespace) -> int:
    from parscale.server.case import Case, example_path, run_case
    from parscale.server.plots import plot_results

    path = example_path(args.example) if args.example else args.case
    case = Case.from_file(path)
    results = run_case(case, args.out, integrator=args.integrator,
                       progress=None if args.quiet else sys.stderr)
    print((args.out / "summary.txt").read_text(), end="")
    if not args.no_plot:
        png = plot_results(results, args.out / "plot.png")
        print(f"plot: {png}" if png else "plot: skipped (pip install 'parscale[plot]')")
    print(f"results: {args.out / 'results.npz'}")
    return 0


def _examples() -> int:
    from parscale.server.case import EXAMPLES_DIR

    for path in sorted(EXAMPLES_DIR.glob("*.toml")):
        first = path.read_text().splitlines()[0].lstrip("# ").strip()
        print(f"{path.stem:16s} {first}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``parscale`` command."""
    parser = _build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "run":
            return _run(args)
        if args.command == "examples":
            return _examples()
    except ParscaleError as exc:
        print(f"parscale: error: {exc}", file=sys.stderr)
        return 2
    parser.print_help()
    return 1


if __name__ == "__main__":
    sys.exit(main())
