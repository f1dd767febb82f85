"""``parscale demo``: a complete coupled run, a server and the mock DEM against it."""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import time
from pathlib import Path

from parscale.client.mock_dem_cli import add_parser as add_mock_dem_parser
from parscale.client.mock_dem_cli import run as run_mock_dem

#: mock-dem options of the demo (later options given by the user win).
DEMO_DEFAULTS = (
    "--steps",
    "20000",
    "--couple-every",
    "20",
    "--ranks",
    "2",
    "--h",
    "1000",
    "--insert",
    "40@0.05",
    "--vtk-every",
    "20",
)


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register the ``demo`` subcommand on ``subparsers``; returns its parser."""
    demo = subparsers.add_parser(
        "demo",
        help="start a server and couple the mock DEM to it (a complete coupled run)",
        description="Start 'parscale serve' on a free loopback port with the scene of a built-in "
        "example, run 'parscale mock-dem' against it, then shut the server down. Writes "
        "DIR/mock_dem.npz, DIR/mock_dem.png, DIR/server.log and, with parscale[io], the "
        "ParaView series DIR/paraview/particles.pvd.",
    )
    demo.add_argument(
        "--out",
        type=Path,
        default=Path("demo"),
        metavar="DIR",
        help="output directory (default: ./demo)",
    )
    demo.add_argument(
        "--example",
        default="heated_bed",
        metavar="NAME",
        help="example whose scene the server runs (default: heated_bed)",
    )
    demo.add_argument(
        "mock_dem_args",
        nargs=argparse.REMAINDER,
        help="further options for mock-dem (see 'parscale mock-dem --help')",
    )
    demo.set_defaults(func=run)
    return demo


def run(args: argparse.Namespace) -> int:
    """Start a server, run the mock DEM against it, stop the server; the mock DEM's exit code."""
    args.out.mkdir(parents=True, exist_ok=True)
    log_path = args.out / "server.log"
    with open(log_path, "w") as log:
        server = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "parscale.server.cli",
                "serve",
                "--example",
                args.example,
                "--bind",
                "tcp://127.0.0.1:*",
                "--log-level",
                "INFO",
            ],
            stdout=subprocess.DEVNULL,
            stderr=log,
        )
    try:
        address = None
        deadline = time.monotonic() + 30
        while address is None and time.monotonic() < deadline and server.poll() is None:
            match = re.search(r"listening on (\S+)", log_path.read_text())
            address = match.group(1) if match else time.sleep(0.05)
        if address is None:
            print(
                f"parscale: error: the server did not start; see {log_path}:\n"
                f"{log_path.read_text()}",
                file=sys.stderr,
            )
            return 1
        print(f"server: {address} (scene of example {args.example!r}, log {log_path})")
        extra = [a for a in args.mock_dem_args if a != "--"]
        parser = argparse.ArgumentParser(prog="parscale")
        add_mock_dem_parser(parser.add_subparsers(dest="command"))
        mock_args = parser.parse_args(
            ["mock-dem", "--server", address, "--out", str(args.out), *DEMO_DEFAULTS, *extra]
        )
        return run_mock_dem(mock_args)
    finally:
        server.terminate()
        try:
            server.wait(10)
        except subprocess.TimeoutExpired:
            server.kill()
