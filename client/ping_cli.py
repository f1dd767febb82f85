"""``parscale ping``: check that a parscale server answers."""

from __future__ import annotations

import argparse
import sys

from parscale.client.client import Client, ClientTimeout
from parscale.protocol.messages import DEFAULT_ENDPOINT


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register the ``ping`` subcommand on ``subparsers``; returns its parser."""
    ping = subparsers.add_parser(
        "ping", help="check that a server answers (exit 0) or not (exit 1)"
    )
    ping.add_argument(
        "--server",
        default=DEFAULT_ENDPOINT,
        metavar="ADDR",
        help=f"server endpoint (default {DEFAULT_ENDPOINT})",
    )
    ping.add_argument("--timeout", type=float, default=3.0, metavar="S", help="seconds to wait")
    ping.set_defaults(func=run)
    return ping


def run(args: argparse.Namespace) -> int:
    """Ping ``args.server``: 0 if it answered (its scene printed), 1 if not."""
    try:
        with Client(args.server, timeout=args.timeout, name="parscale ping") as client:
            client.ping()
            info, shared = client.scene, client.server_info.get("shared_memory")
    except ClientTimeout as exc:
        print(f"parscale: {exc}", file=sys.stderr)
        return 1
    print(
        f"{args.server}: parscale server, {info.get('nodes')} nodes "
        f"({info.get('scheme', 'fv')}), "
        f"{info.get('surface')} surface; shared memory for clients on its machine: "
        f"{'offered' if shared else 'off'}"
    )
    return 0
