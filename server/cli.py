"""The ``parscale`` command line."""

from __future__ import annotations

import argparse
import importlib
import math
import os
import sys
from pathlib import Path

# One BLAS thread per process unless the user says otherwise (PARSCALE_BLAS_THREADS): the
# batched products are small, and on a machine shared with the DEM, threaded BLAS measured
# 4x slower (bench/README.md). Must be set before numpy is imported.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, os.environ.get("PARSCALE_BLAS_THREADS", "1"))

from parscale.protocol.errors import ErrorCode, ParscaleError  # noqa: E402
from parscale.protocol.messages import DEFAULT_ENDPOINT  # noqa: E402
from parscale.server.allocator import retain_freed_memory  # noqa: E402
from parscale.server.integrators import SELECTABLE as INTEGRATORS  # noqa: E402

DESCRIPTION = """\
parscale resolves what happens inside DEM particles: radial temperature profiles,
heat flows and stored energy, integrated per particle in batches.

  parscale demo --out DIR               a coupled run: server + mock DEM, end to end
  parscale run CASE.toml --out DIR      stand-alone run of a case file
  parscale run --example cooled_sphere  run a built-in example (see 'parscale examples')
  parscale examples                     list the built-in examples
  parscale verify [--quick] --out DIR   run the verification cases on this install
  parscale serve --scene SCENE.toml     start the coupling server for DEM clients
  parscale ping [--server ADDR]         check that a server answers
  parscale keys DIR NAME                write a CURVE keypair (for serve --curve-*)
  parscale compile                      compile the kernels into numba's cache
  parscale mock-dem --server ADDR       a small Python DEM coupled to a server
  parscale liggghts IN --server ADDR --couple-every N
                                        run a LIGGGHTS input coupled to a server
"""


#: Subcommands that run a client (each module has ``add_parser(subparsers)``, which sets
#: the ``func`` it runs): imported by name when the parser is built, so the server
#: package has no import edge to the client package.
CLIENT_COMMANDS = (
    "parscale.client.demo_cli",
    "parscale.client.ping_cli",
    "parscale.client.mock_dem_cli",
    "parscale.client.liggghts_cli",
)


def _spin_ms(text: str) -> float:
    """``--spin``: milliseconds, 0 to 1000."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not 0.0 <= value <= 1000.0:
        raise argparse.ArgumentTypeError(f"expected milliseconds in [0, 1000], got {text!r}")
    return value


def _positive(kind: type) -> object:
    """An argparse type: a number of ``kind`` > 0."""

    def parse(text: str) -> float | int:
        try:
            value = kind(text)
        except ValueError:
            value = 0
        if not value > 0 or not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"expected a {kind.__name__} > 0, got {text!r}")
        return value

    return parse


def _threads_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--threads",
        type=_positive(int),
        metavar="N",
        help="threads of the compiled loops over particles (default: every core this "
        "process may run on; results are the same for any N)",
    )


def _use_threads(args: argparse.Namespace) -> int:
    """Set ``--threads`` (or the default) before anything is stepped; returns the count."""
    from parscale.server.threads import set_threads

    try:
        return set_threads(args.threads)
    except ValueError as exc:
        raise ParscaleError(ErrorCode.CONFIG, str(exc), "threads") from None


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="parscale",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    run = sub.add_parser(
        "run",
        help="run a stand-alone case (scene + particles + time + boundary values)",
        description="Run a case file and write DIR/results.npz or DIR/results.h5 (times, ids, "
        "xi, T, T_mean, T_surface, T_centre, Q_surface), DIR/summary.txt and, with "
        "matplotlib, DIR/plot.png.",
    )
    src = run.add_mutually_exclusive_group(required=True)
    src.add_argument("case", nargs="?", type=Path, help="case TOML file")
    src.add_argument("--example", metavar="NAME", help="a built-in example case instead")
    run.add_argument(
        "--out",
        type=Path,
        default=Path("results"),
        metavar="DIR",
        help="output directory (default: ./results)",
    )
    run.add_argument(
        "--integrator", choices=INTEGRATORS, help="override the scene's solver.integrator"
    )
    run.add_argument(
        "--format",
        choices=("auto", "npz", "hdf5"),
        help="results.npz (in memory, written at the end) or results.h5 "
        "(streamed, bounded memory; needs parscale[io]); default: the case's "
        "[output] format, else auto = npz up to 256 MiB of results",
    )
    run.add_argument("--no-plot", action="store_true", help="do not write plot.png")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    _threads_option(run)

    run.set_defaults(func=_run)

    sub.add_parser("examples", help="list the built-in example cases").set_defaults(
        func=lambda args: _examples()
    )

    verify = sub.add_parser(
        "verify",
        help="run the verification cases on this install (exit 1 on a failure)",
        description="Run the verification cases (the cooled sphere against Crank's series, "
        "Wen's reaction against Wen's table, the energy balance, a coupled mock-DEM run) "
        "and write DIR/verification.md (error against tolerance, pass/fail), "
        "DIR/verification.json and, with matplotlib, one figure per case.",
    )
    verify.add_argument(
        "--out",
        type=Path,
        default=Path("verification"),
        metavar="DIR",
        help="output directory (default: ./verification)",
    )
    verify.add_argument(
        "--quick",
        action="store_true",
        help="only the checks that take seconds (no convergence orders)",
    )
    verify.add_argument(
        "--case",
        action="append",
        metavar="NAME",
        help="run only this case (repeatable): cooled_sphere, wen_reaction, "
        "energy_balance, coupled_mock_dem",
    )
    verify.add_argument("--quiet", action="store_true", help="no progress lines")
    verify.set_defaults(func=_verify)

    serve = sub.add_parser(
        "serve",
        help="start the coupling server (ZeroMQ ROUTER) for DEM clients",
        description="Hold the particles of one scene and integrate them for DEM clients that "
        "connect over ZeroMQ (protocol: protocol/README.md). Stops on SIGTERM, SIGINT or a "
        "'shutdown' request, writing a last checkpoint first if --checkpoint is given "
        "(format: server/CHECKPOINT.md).",
    )
    scene = serve.add_mutually_exclusive_group(required=True)
    scene.add_argument("--scene", type=Path, help="scene TOML file")
    scene.add_argument("--example", metavar="NAME", help="use the scene of a built-in example case")
    scene.add_argument(
        "--restore",
        type=Path,
        metavar="FILE",
        help="start from a checkpoint: its scene, particles, times and held "
        "boundary values (instead of --scene/--example)",
    )
    serve.add_argument(
        "--checkpoint",
        type=Path,
        metavar="FILE",
        help="checkpoint file: written atomically every --checkpoint-every "
        "steps, at stop, and on a 'checkpoint' request without a path",
    )
    serve.add_argument(
        "--checkpoint-every",
        type=int,
        default=0,
        metavar="K",
        help="write --checkpoint after every K step requests (default 0: "
        "only on request and at stop)",
    )
    serve.add_argument(
        "--bind",
        default=DEFAULT_ENDPOINT,
        metavar="ADDR",
        help=f"endpoint to bind (default {DEFAULT_ENDPOINT}; loopback only unless "
        "you say otherwise; ipc:///path works too)",
    )
    serve.add_argument(
        "--integrator", choices=INTEGRATORS, help="override the scene's solver.integrator"
    )
    serve.add_argument(
        "--max-message-mb",
        type=float,
        default=1024.0,
        metavar="MB",
        help="largest message accepted (default 1024)",
    )
    serve.add_argument(
        "--heartbeat",
        type=float,
        default=2.0,
        metavar="S",
        help="ZMTP heartbeat interval in s (default 2; timeout 5x)",
    )
    serve.add_argument(
        "--client-timeout",
        type=float,
        default=300.0,
        metavar="S",
        help="forget a client's cached replies after S s of silence (default 300)",
    )
    serve.add_argument(
        "--curve-secret-key",
        type=Path,
        metavar="FILE",
        help="switch CURVE authentication + encryption on with this server "
        "secret certificate (NAME.key_secret from 'parscale keys'); for TCP "
        "beyond the local machine. Needs --curve-allowed",
    )
    serve.add_argument(
        "--curve-allowed",
        type=Path,
        metavar="DIR",
        help="directory of the client public keys (*.key) the server admits; "
        "any other client gets no reply",
    )
    serve.add_argument(
        "--spin",
        type=_spin_ms,
        default=0.0,
        metavar="MS",
        help="after each message, busy-poll for MS milliseconds before "
        "sleeping (default 0): a DEM coupling every few ms then meets a "
        "server that is awake; keeps a core busy, so only for a server with "
        "a core of its own",
    )
    serve.add_argument(
        "--no-shared-memory",
        action="store_true",
        help="refuse 'attach': clients on this machine then send their arrays "
        "as ZeroMQ frames too (default: they may share a /dev/shm segment, "
        "checked to be this user's file)",
    )
    limits = serve.add_argument_group(
        "limits",
        "bounds on what clients can make the server hold (docs/security.md); "
        "beyond one a request gets a TOO_LARGE refusal or, for queues, its reply is dropped",
    )
    limits.add_argument(
        "--reply-cache-mb",
        type=_positive(float),
        default=64.0,
        metavar="MB",
        help="array bytes of all cached replies, oldest dropped first (default 64)",
    )
    limits.add_argument(
        "--max-clients",
        type=_positive(int),
        default=1024,
        metavar="N",
        help="routing ids held at once (default 1024)",
    )
    limits.add_argument(
        "--max-particles",
        type=_positive(int),
        default=10_000_000,
        metavar="N",
        help="particles held (default 1e7)",
    )
    limits.add_argument(
        "--send-hwm",
        type=_positive(int),
        default=256,
        metavar="N",
        help="replies queued per client that does not read them; later "
        "ones are dropped (default 256)",
    )
    limits.add_argument(
        "--send-queue-mb",
        type=_positive(float),
        default=64.0,
        metavar="MB",
        help="bytes of large replies (>= 64 kB) queued per client that does "
        "not read them; later ones are dropped (default 64)",
    )
    limits.add_argument(
        "--recv-hwm",
        type=_positive(int),
        default=256,
        metavar="N",
        help="requests queued per client before its connection is no longer read (default 256)",
    )
    limits.add_argument(
        "--shared-memory-mb",
        type=_positive(float),
        default=4096.0,
        metavar="MB",
        help="all attached shared-memory segments together (default 4096)",
    )
    serve.add_argument(
        "--rebalance-every",
        type=int,
        default=0,
        metavar="N",
        help="under mpirun (several shards): balance the shards' work after every N step "
        "requests of rank 0 (default 0: never; docs/cluster.md)",
    )
    serve.add_argument(
        "--mpi-poll-ms",
        type=_positive(float),
        default=1.0,
        metavar="MS",
        help="under mpirun: a shard waiting for ZeroMQ messages looks at MPI every MS (>= 1) "
        "milliseconds (default 1): the latency another shard's claim can wait, against "
        "the CPU an idle shard spends",
    )
    serve.add_argument(
        "--log-level",
        default="INFO",
        choices=("DEBUG", "INFO", "WARNING", "ERROR"),
        help="stderr log level",
    )
    _threads_option(serve)
    serve.set_defaults(func=_serve)

    sub.add_parser(
        "compile",
        help="compile the numba kernels into the cache (NUMBA_CACHE_DIR), e.g. at image build",
    ).set_defaults(func=_compile)

    keys = sub.add_parser(
        "keys",
        help="write a CURVE keypair: DIR/NAME.key (public) and DIR/NAME.key_secret",
        description="Write a new CURVE keypair with zmq.auth. Give the server its "
        "NAME.key_secret (serve --curve-secret-key) and every client the server's NAME.key; "
        "copy each client's NAME.key into the server's --curve-allowed directory.",
    )
    keys.add_argument("dir", type=Path, metavar="DIR", help="directory to write to")
    keys.add_argument("name", metavar="NAME", help="base name, e.g. server or rank0")
    keys.set_defaults(func=_keys)

    for module in CLIENT_COMMANDS:  # the client side: imported by name, not by the server
        importlib.import_module(module).add_parser(sub)
    return parser


def _run(args: argparse.Namespace) -> int:
    from parscale.server.case import Case, example_path, run_case
    from parscale.server.plots import plot_results

    _use_threads(args)

    path = example_path(args.example) if args.example else args.case
    case = Case.from_file(path)
    results = run_case(
        case,
        args.out,
        integrator=args.integrator,
        progress=None if args.quiet else sys.stderr,
        fmt=args.format,
    )
    print((args.out / "summary.txt").read_text(), end="")
    if not args.no_plot:
        png = plot_results(results, args.out / "plot.png")
        print(f"plot: {png}" if png else "plot: skipped (pip install 'parscale[plot]')")
    return 0


def _serve(args: argparse.Namespace) -> int:
    import logging

    from parscale.server import mpi_env
    from parscale.server.checkpoint import restore_system
    from parscale.server.handler import RequestHandler
    from parscale.server.service import Service

    if mpi_env.mpi_world_size() > 1:  # under mpirun / srun: one shard per rank
        from parscale.server.mpi_shards import serve_sharded

        options, kwargs = _service_options(args), _handler_kwargs(args)
        return serve_sharded(args, options, kwargs, lambda: _new_system(args))
    logging.basicConfig(
        level=args.log_level,
        stream=sys.stderr,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    threads = _use_threads(args)
    log = logging.getLogger("parscale.server")
    log.info("compiled loops on %d threads", threads)
    # before the socket: the first step does not stall (a cold numba cache compiles here)
    log.info("kernels compiled or loaded: %s", _describe_compile(_compile_kernels()))
    # everything is read and checked before the socket is bound: a bad file starts nothing
    kwargs = _handler_kwargs(args)
    if args.restore:
        system = restore_system(args.restore, args.integrator)
        logging.getLogger("parscale.server").info(
            "restored %d particles (%d steps served before) from %s",
            system.n,
            system.steps,
            args.restore,
        )
    else:
        system = _new_system(args)
    options = _service_options(args)
    handler = RequestHandler(system, **kwargs)
    service = Service(handler, options)
    service.install_signal_handlers()
    service.serve_forever()
    if not handler.final_checkpoint():
        print(
            f"parscale: error: the last checkpoint could not be written to {args.checkpoint} "
            "(see the log); the previous one there, if any, is unchanged",
            file=sys.stderr,
        )
        return 1
    return 0


def _new_system(args: argparse.Namespace):
    """The empty system of ``serve --scene`` or ``--example``."""
    from parscale.server.case import Case, example_path
    from parscale.server.scene import Scene
    from parscale.server.system import ParticleSystem

    scene = (
        Case.from_file(example_path(args.example)).scene
        if args.example
        else Scene.from_file(args.scene)
    )
    return ParticleSystem(scene, args.integrator)


def _service_options(args: argparse.Namespace):
    """The transport settings of ``serve``."""
    from parscale.server.service import ServiceOptions

    return ServiceOptions(
        bind=args.bind,
        max_message_bytes=int(args.max_message_mb * 2**20),
        heartbeat_interval=args.heartbeat,
        heartbeat_timeout=5 * args.heartbeat,
        client_timeout=args.client_timeout,
        curve_secret_key=args.curve_secret_key,
        curve_allowed=args.curve_allowed,
        spin=args.spin / 1000.0,
        send_hwm=args.send_hwm,
        recv_hwm=args.recv_hwm,
        send_queue_bytes=int(args.send_queue_mb * 2**20),
    )


def _handler_kwargs(args: argparse.Namespace) -> dict:
    """What ``serve`` gives its :class:`RequestHandler` besides the system."""
    from parscale.server.checkpoint import Checkpointer
    from parscale.server.clients import ClientTable, ReplyCache, SegmentTable

    max_bytes = int(args.max_message_mb * 2**20)
    return dict(
        clients=ClientTable(timeout=args.client_timeout, max_clients=args.max_clients),
        cache=ReplyCache(max_bytes=int(args.reply_cache_mb * 2**20)),
        max_bytes=max_bytes,
        checkpointer=Checkpointer(args.checkpoint, args.checkpoint_every),
        segments=SegmentTable(
            not args.no_shared_memory, max_bytes, int(args.shared_memory_mb * 2**20)
        ),
        max_particles=args.max_particles,
    )


def _compile_kernels() -> dict[str, float]:
    """Compile (or load from numba's cache) every kernel family; seconds per family."""
    from parscale.server.integrators import modal_kernels, rodas4_kernels, ros2_kernels
    from parscale.server.system import compile_step_kernels

    return {
        "step checks": compile_step_kernels(),
        "exact heat (modal)": modal_kernels.compile_kernels(),
        "ros2": ros2_kernels.compile_kernels(),
        "rosenbrock (RODAS4)": rodas4_kernels.compile_kernels(),
    }


def _describe_compile(times: dict[str, float]) -> str:
    """``"name 1.23 s, ...; total 2.34 s"`` of :func:`_compile_kernels`."""
    parts = ", ".join(f"{name} {seconds:.2f} s" for name, seconds in times.items())
    return f"{parts}; total {sum(times.values()):.2f} s"


def _compile(args: argparse.Namespace) -> int:
    print(f"compiled (or loaded from the cache): {_describe_compile(_compile_kernels())}")
    return 0


def _keys(args: argparse.Namespace) -> int:
    from parscale.server.security import write_keypair

    public, secret = write_keypair(args.dir, args.name)
    print(f"public key: {public}\nsecret key: {secret} (keep it private)")
    return 0


def _verify(args: argparse.Namespace) -> int:
    from parscale.server.verify import main as verify_main

    return verify_main(args)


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
    retain_freed_memory()  # each step's temporaries reuse the last step's pages
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 1
    try:
        return func(args)
    except ParscaleError as exc:
        print(f"parscale: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
