"""``parscale liggghts``: run a LIGGGHTS input coupled to a parscale server.

Process layout. LIGGGHTS ends its whole process with ``exit(1)`` on any ``ERROR`` (no
exception reaches Python), so the command never loads LIGGGHTS itself:

* the **parent** (the ``parscale liggghts`` command) checks the options, creates the
  output directory, starts the **worker** ``python -m parscale.client.liggghts_cli
  liggghts ... --worker`` and waits for it, forwarding SIGINT/SIGTERM;
* the **worker** connects to the server (``hello`` first, so a wrong address fails before
  the expensive DEM set-up), loads ``libliggghts.so.3`` with ctypes, runs the input file
  with ``-screen DIR/liggghts.screen``, then couples (:class:`LiggghtsCoupling`) and writes
  ``DIR/results.npz`` and ``DIR/summary.txt``;
* if the worker dies, the parent reports its exit code (or signal) and the last ``ERROR``
  message of the screen file, and exits non-zero.

Exit codes: 0 done; 1 LIGGGHTS died (its ``ERROR``, or a signal such as a segfault);
2 a parscale-side error (bad option, server unreachable or refusing a request, input
without the fixes the coupling needs); 3 an unexpected error in the worker (traceback on
stderr).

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
Run a LIGGGHTS 3.8 input file (libliggghts.so.3, Debian package libliggghts3) as a DEM
client of a parscale server. The input sets up atoms, materials and
'fix heat/gran/conduction'; the command then switches LIGGGHTS' own temperature update off
('fix_modify ste_heattransfer integrate stop'), defines the per-atom fixes heatFluid,
heatTransCoeff, heatAv and TempMin unless the input did (fix ID = property name), restarts
the step counter at 0, and every N steps pushes the N-step mean contact heat flow
(heatFlux), heatFluid and heatTransCoeff of every atom to the server and writes the
server's surface, mean and centre temperatures back into Temp, heatAv and TempMin.
Inserted atoms are added to the server, lost ones removed.

LIGGGHTS runs in a worker process; if it dies, this command reports the last ERROR of
DIR/liggghts.screen and exits with code 1. Output: DIR/results.npz (ids, radius, x, Temp,
T_mean, T_centre, Q_contact, Q_imposed, Temp0/t0 in ids order, the start state
ids0/radius0/Temp_ids0 and history_* per coupling step), DIR/summary.txt,
DIR/liggghts.screen, DIR/log.liggghts (the input and the set-up; the coupling chunks'
one-column thermo lines go to the screen only).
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
    p.add_argument(
        "--couple-every", type=int, required=True, metavar="N", help="DEM steps per coupling step"
    )
    p.add_argument(
        "--steps",
        type=int,
        metavar="S",
        help="DEM steps to run after the input file, a multiple of N (default 100 N)",
    )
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
        help="no server: keep LIGGGHTS' own lumped temperature update (a "
        "reference run with the same chunks and fixes)",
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
        help="every K-th coupling step, write the atoms (id, radius, surface, mean "
        "and centre temperature) as a ParaView series DIR/paraview/particles.pvd "
        "(needs parscale[io]; default 0: none)",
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
    if not args.in_file.is_file():
        return f"input file {str(args.in_file)!r} not found"
    if args.couple_every < 1:
        return f"--couple-every must be >= 1, got {args.couple_every}"
    if args.steps is None:
        args.steps = 100 * args.couple_every
    if args.steps < 0 or args.steps % args.couple_every:
        return (
            f"--steps must be a non-negative multiple of --couple-every "
            f"({args.couple_every}), got {args.steps}"
        )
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
        "--couple-every",
        str(args.couple_every),
        "--steps",
        str(args.steps),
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


def _supervise(args: argparse.Namespace) -> int:
    args.out.mkdir(parents=True, exist_ok=True)
    screen = args.out / SCREEN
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
    import numpy as np
    from parscale.client import Client, ClientTimeout, ParscaleError
    from parscale.client.liggghts import (
        Liggghts,
        LiggghtsCoupling,
        LiggghtsError,
        check_fresh_server,
    )

    args.out.mkdir(parents=True, exist_ok=True)
    client = None
    try:
        if not args.lumped:
            client = Client(
                args.server,
                timeout=args.timeout,
                name=f"liggghts {args.in_file.name} pid {os.getpid()}",
            )
            check_fresh_server(client)
        lmp = Liggghts(
            args.out / SCREEN,
            args.out / LOG,
            [a for name, value in args.var for a in ("-var", name, value)],
            library=args.library,
        )
        lmp.file(args.in_file)
        coupling = LiggghtsCoupling(
            lmp, client, args.couple_every, allow_material_mismatch=args.allow_material_mismatch
        )
        coupling.setup()
        for warning in coupling.warnings:
            print(f"parscale liggghts: warning: {warning}", file=sys.stderr, flush=True)
        coupling.run(args.steps, after_coupling=_paraview_frames(args))
        np.savez(args.out / RESULTS, **coupling.results())
        summary = coupling.summary()
        (args.out / SUMMARY).write_text(summary)
        print(summary, end="", flush=True)
        lmp.close()
    except (ParscaleError, ClientTimeout, LiggghtsError, ValueError) as exc:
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
    series, count = VtkSeries(args.out / "paraview"), [0]

    def frame(coupling) -> None:
        if count[0] % args.vtk_every == 0:
            series.write(coupling.time, coupling.lmp.positions(), coupling.particle_fields())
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
