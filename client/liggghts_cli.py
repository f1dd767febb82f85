"""``parscale liggghts``: run a LIGGGHTS input script whose ``fix parscale`` line couples it.

The input script holds one extra line, ``fix ID all parscale couple_every N``
(:mod:`parscale.client.liggghts_fix`); every ``run`` it makes is then coupled to the
server every ``N`` steps, with the script's own commands between runs. Under ``mpirun -np
K parscale liggghts ...`` every rank couples its own atoms.

Process layout. LIGGGHTS ends its whole process with ``exit(1)`` on any ``ERROR`` (no
exception reaches Python), so the command never loads LIGGGHTS itself:

* the **parent** (the ``parscale liggghts`` command) checks the options, creates the
  output directory, starts the **worker** ``python -m parscale.client.liggghts_cli
  liggghts ... --worker`` and waits for it, forwarding SIGINT/SIGTERM;
* the **worker** builds the fix's shim if needed, connects to the server (``hello`` first,
  so a wrong address fails before the expensive DEM set-up), opens LIGGGHTS with
  ``-screen DIR/liggghts.screen``, registers the fix style and runs the input file; then
  writes ``DIR/results.npz`` and ``DIR/summary.txt``;
* if the worker dies, the parent reports its exit code (or signal) and the last ``ERROR``
  message of the screen file, and exits non-zero.

Exit codes: 0 done; 1 LIGGGHTS died (its ``ERROR``, or a signal such as a segfault);
2 a parscale-side error (bad option, server unreachable or refusing a request, input
without the fix or the heat fixes the coupling needs); 3 an unexpected error in the worker
(traceback on stderr).

Without the ``parscale`` entry point the same command is
``python -m parscale.client.liggghts_cli liggghts IN_FILE ...``.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
from pathlib import Path

from parscale.protocol.messages import DEFAULT_ENDPOINT

SCREEN = "liggghts.screen"
LOG = "log.liggghts"
RESULTS = "results.npz"
SUMMARY = "summary.txt"

#: Exit codes of the command.
EXIT_OK, EXIT_LIGGGHTS, EXIT_PARSCALE, EXIT_BUG = 0, 1, 2, 3

DESCRIPTION = """\
Run a LIGGGHTS 3.8 input script (libliggghts.so.3, Debian package libliggghts3) coupled
to a parscale server by one line in it:

    fix ps all parscale couple_every N

after 'fix ... heat/gran/conduction' and before the first run (ParScale's 'fix ID all
couple/pascal couple_every N' is read the same way). The fix switches LIGGGHTS' own
temperature update off and every N steps of every run pushes each atom's mean contact heat
(heatFlux), heatSource and, where the script defines them, heatTransCoeff / heatFluid to
the server, and writes the server's surface temperature into Temp; the per-atom fixes
Tsurf, Tmean and Tcentre hold the surface, mean and centre temperature for dumps
('dump ... f_Tsurf f_Tmean f_Tcentre'). 'set ... property/atom Temp T' between runs
resets those atoms' profiles to T. Inserted atoms are added, lost ones removed. Under
'mpirun -np K parscale liggghts ...' each rank couples its own atoms.

The fix is a small C++ shim compiled at first use (needs g++, libliggghts-dev and
libopenmpi-dev). LIGGGHTS runs in a worker process; if it dies, this command reports the
last ERROR of DIR/liggghts.screen and exits with code 1. Output: DIR/results.npz (all
ranks' atoms in id order: ids, radius, x, Temp, T_surface, T_mean, T_centre, Q_imposed,
Temp0/t0, history_* per exchange), DIR/summary.txt, DIR/liggghts.screen, DIR/log.liggghts.
"""


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register the ``liggghts`` subcommand.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        What ``ArgumentParser.add_subparsers()`` returned.

    Returns
    -------
    argparse.ArgumentParser
        The subcommand's parser; its ``func`` default is :func:`run`.

    """
    p = subparsers.add_parser(
        "liggghts",
        help="run a LIGGGHTS input file coupled to a parscale server",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("in_file", type=Path, metavar="IN_FILE", help="LIGGGHTS input script")
    p.add_argument(
        "--server",
        default=DEFAULT_ENDPOINT,
        metavar="ADDR",
        help=f"server endpoint (default {DEFAULT_ENDPOINT})",
    )
    p.add_argument("--couple-every", type=int, help=argparse.SUPPRESS)
    p.add_argument("--steps", type=int, help=argparse.SUPPRESS)
    p.add_argument(
        "--out",
        type=Path,
        default=Path("results-liggghts"),
        metavar="DIR",
        help="output directory (default ./results-liggghts)",
    )
    p.add_argument(
        "--lumped",
        action="store_true",
        help="no server: keep LIGGGHTS' own lumped temperature update; the fix only "
        "copies Temp into Tsurf/Tmean/Tcentre (a reference run of the same script)",
    )
    p.add_argument(
        "--var",
        nargs=2,
        action="append",
        default=[],
        metavar=("NAME", "VALUE"),
        help="pass '-var NAME VALUE' to LIGGGHTS (repeatable)",
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=60.0,
        metavar="S",
        help="seconds to wait for each server reply (default 60)",
    )
    p.add_argument(
        "--library",
        default="libliggghts.so.3",
        metavar="LIB",
        help="LIGGGHTS shared library (default libliggghts.so.3)",
    )
    p.add_argument(
        "--vtk-every",
        type=int,
        default=0,
        metavar="K",
        help="every K-th exchange, write the atoms (id, radius, surface, mean and "
        "centre temperature) as a ParaView series DIR/paraview/particles.pvd (one "
        "series per rank under MPI: paraview-rankR; needs parscale[io]; default 0: none)",
    )
    p.add_argument(
        "--allow-material-mismatch",
        action="store_true",
        help="run even if LIGGGHTS' particle density or heat capacity differs from the "
        "server scene's (a warning instead of an error)",
    )
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run the ``liggghts`` subcommand (parent, or worker with ``--worker``).

    Parameters
    ----------
    args : argparse.Namespace
        Parsed options of :func:`add_parser`'s parser.

    Returns
    -------
    int
        Exit code (0 done, 1 LIGGGHTS died, 2 parscale-side error, 3 bug).

    """
    problem = _check(args)
    if problem:
        print(f"parscale liggghts: error: {problem}", file=sys.stderr)
        return EXIT_PARSCALE
    if args.worker:
        return _work(args)
    return _supervise(args)


def _check(args: argparse.Namespace) -> str:
    if args.couple_every is not None or args.steps is not None:
        return (
            "--couple-every and --steps are gone: the coupling now runs inside the input "
            "script's own runs; add 'fix ps all parscale couple_every N' to it (after the "
            "heat/gran fix, before the first run)"
        )
    if not args.in_file.is_file():
        return f"input file {str(args.in_file)!r} not found"
    if args.vtk_every < 0:
        return f"--vtk-every must be >= 0, got {args.vtk_every}"
    return ""


def _worker_argv(args: argparse.Namespace) -> list[str]:
    argv = [
        sys.executable,
        "-m",
        "parscale.client.liggghts_cli",
        "liggghts",
        str(args.in_file.resolve()),
        "--server",
        args.server,
        "--out",
        str(args.out.resolve()),
        "--timeout",
        repr(args.timeout),
        "--library",
        args.library,
        "--worker",
    ]
    for name, value in args.var:
        argv += ["--var", name, value]
    if args.lumped:
        argv.append("--lumped")
    if args.allow_material_mismatch:
        argv.append("--allow-material-mismatch")
    if args.vtk_every:
        argv += ["--vtk-every", str(args.vtk_every)]
    return argv


def _mpi_rank() -> int:
    """The rank of this process under mpirun (0 without it), from the launcher's environment."""
    for name in ("OMPI_COMM_WORLD_RANK", "PMI_RANK", "PMIX_RANK"):
        if os.environ.get(name, "").isdigit():
            return int(os.environ[name])
    return 0


def _supervise(args: argparse.Namespace) -> int:
    args.out.mkdir(parents=True, exist_ok=True)
    screen = args.out / SCREEN
    if _mpi_rank() == 0:  # LIGGGHTS' rank 0 writes the screen file
        screen.unlink(missing_ok=True)  # never report a stale ERROR of an earlier run
    proc = subprocess.Popen(_worker_argv(args))
    forwarded = {}

    def forward(signum, _frame):
        proc.send_signal(signum)

    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            forwarded[sig] = signal.signal(sig, forward)
        except ValueError:  # not the main thread: no forwarding
            pass
    try:
        rc = proc.wait()
    finally:
        for sig, handler in forwarded.items():
            signal.signal(sig, handler)
    if rc == EXIT_OK:
        return EXIT_OK
    return _report(rc, screen, proc.pid)


def _report(rc: int, screen: Path, pid: int) -> int:
    from parscale.client.liggghts import last_error

    error = last_error(screen)
    if rc in (EXIT_PARSCALE, EXIT_BUG) and error is None:
        return rc  # the worker has said what went wrong
    how = f"was killed by signal {signal.Signals(-rc).name}" if rc < 0 else f"exited with code {rc}"
    text = error if error is not None else f"no ERROR line in {screen}{_tail(screen)}"
    print(
        f"parscale liggghts: error: LIGGGHTS (worker pid {pid}) {how}; "
        f"its screen file {screen} says:\n{text}",
        file=sys.stderr,
    )
    return EXIT_LIGGGHTS


def _tail(screen: Path, lines: int = 5) -> str:
    try:
        tail = screen.read_text(errors="replace").splitlines()[-lines:]
    except OSError:
        return " (no screen file)"
    return "; its last lines:\n" + "\n".join(tail)


def _work(args: argparse.Namespace) -> int:
    from parscale.client import Client, ClientTimeout, ParscaleError
    from parscale.client import liggghts_native as native
    from parscale.client.liggghts import (
        Liggghts,
        LiggghtsError,
        check_fresh_server,
        reads_restart,
    )

    args.out.mkdir(parents=True, exist_ok=True)
    client = None
    restoring = 0
    try:
        native.build()  # before the server and LIGGGHTS: a missing compiler fails first
        if not args.lumped:
            client = Client(
                args.server,
                timeout=args.timeout,
                name=f"liggghts {args.in_file.name} rank {_mpi_rank()} pid {os.getpid()}",
            )
            restoring = check_fresh_server(client, restart=reads_restart(args.in_file))
        lmp = Liggghts(
            args.out / SCREEN,
            args.out / LOG,
            [a for name, value in args.var for a in ("-var", name, value)],
            library=args.library,
        )
        from parscale.client.liggghts_fix import FixCoupling

        coupling = FixCoupling(
            lmp,
            client,
            allow_material_mismatch=args.allow_material_mismatch,
            after_coupling=_paraview_frames(args),
            restoring=restoring,
        )
        lmp.file(args.in_file)
        if coupling.runs == 0:
            raise LiggghtsError(
                f"{args.in_file} has no 'fix ID all parscale couple_every N' line before its "
                "last run: nothing was coupled. Add it after the heat/gran fix"
            )
        from parscale.client.liggghts_results import gather, summary

        merged = gather(coupling, args.out / RESULTS)
        if merged is not None:
            text = summary(coupling, merged)
            (args.out / SUMMARY).write_text(text)
            print(text, end="", flush=True)
        lmp.close()
        coupling.shim.parscale_finalize()
    except (
        ParscaleError,
        ClientTimeout,
        LiggghtsError,
        native.NativeBuildError,
        ValueError,
    ) as exc:  # noqa: E501
        print(f"parscale liggghts: error: {exc}", file=sys.stderr)
        return EXIT_PARSCALE
    except Exception:  # unexpected: traceback, distinct exit code
        import traceback

        traceback.print_exc()
        return EXIT_BUG
    finally:
        if client is not None:
            client.close()
    return EXIT_OK


def _paraview_frames(args: argparse.Namespace):
    """The ``--vtk-every`` frame writer (None: off); without meshio, a warning and None."""
    if args.vtk_every <= 0:
        return None
    from parscale.client.vtk_series import INSTALL_IO, VtkSeries, meshio_available

    if not meshio_available():
        print(
            f"parscale liggghts: warning: no ParaView series ({INSTALL_IO})",
            file=sys.stderr,
            flush=True,
        )
        return None
    series, count = {}, [0]

    def frame(coupling) -> None:
        if count[0] % args.vtk_every == 0:
            name = "paraview" if coupling.nprocs == 1 else f"paraview-rank{coupling.rank}"
            writer = series.setdefault(name, VtkSeries(args.out / name))
            lmp = coupling.lmp
            writer.write(
                coupling.time,
                lmp.positions(),
                {
                    "id": lmp.ids().astype("int64"),
                    "radius": lmp.atom_vector("radius").copy(),
                    "T_surface": lmp.fix_vector("Tsurf").copy(),
                    "T_mean": lmp.fix_vector("Tmean").copy(),
                    "T_centre": lmp.fix_vector("Tcentre").copy(),
                },
            )
        count[0] += 1

    return frame


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point: ``python -m parscale.client.liggghts_cli liggghts ...``."""
    parser = argparse.ArgumentParser(prog="parscale")
    add_parser(parser.add_subparsers(dest="command", metavar="COMMAND", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
