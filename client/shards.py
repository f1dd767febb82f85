"""Finding one's shard of a sharded server (``mpirun -np K parscale serve``).

The ``hello`` reply of a sharded server carries ``shards``: this shard's ``rank``, the
job's ``size`` K and every shard's ``endpoints``. A DEM rank talks to one shard, one
``step`` per coupling step as with a single server; any shard serves any particle (the
server moves particles between its shards), so the choice only decides locality:
:func:`pick_shard` takes a shard on the DEM rank's own node when there is one, else
``rank % K``.
"""

from __future__ import annotations

import re
import socket
from collections.abc import Mapping, Sequence
from typing import Any

from parscale.client.client import Client

_HOST = re.compile(r"tcp://(?P<host>\[[^\]]+\]|[^:/]+):")


def shard_endpoints(server_info: Mapping[str, Any]) -> list[str]:
    """Every shard's endpoint from a ``hello`` reply (``[]`` from a single server)."""
    shards = server_info.get("shards") or {}
    return [str(e) for e in shards.get("endpoints", [])]


def _local_hosts() -> set[str]:
    names = {"localhost", socket.gethostname(), socket.getfqdn()}
    try:
        names.update(socket.gethostbyname_ex(socket.gethostname())[2])
    except OSError:
        pass
    return names


def is_local(endpoint: str, local_hosts: set[str] | None = None) -> bool:
    """Whether ``endpoint`` is on this machine (``ipc://``, loopback or this host's names)."""
    if endpoint.startswith(("ipc://", "inproc://")):
        return True
    match = _HOST.match(endpoint)
    if match is None:
        return False
    host = match["host"].strip("[]")
    return (
        host.startswith("127.")
        or host == "::1"
        or host in (local_hosts if local_hosts is not None else _local_hosts())
    )


def pick_shard(endpoints: Sequence[str], rank: int, local_hosts: set[str] | None = None) -> str:
    """The endpoint DEM rank ``rank`` should talk to.

    Among the shards on this machine (if any), the ``rank % L``-th of those L; otherwise
    the ``rank % K``-th of all K.
    """
    if not endpoints:
        raise ValueError("no shard endpoints: the server is not sharded")
    local = [e for e in endpoints if is_local(e, local_hosts)]
    pool = local or list(endpoints)
    return pool[rank % len(pool)]


def connect_shard(address: str, rank: int, **client_kwargs: Any) -> Client:
    """A :class:`Client` of DEM rank ``rank``, connected to its shard.

    Connects to ``address`` (any shard, or a single server); if the server is sharded and
    another shard is this rank's (:func:`pick_shard`), connects there instead.
    """
    client = Client(address, **client_kwargs)
    endpoints = shard_endpoints(client.server_info)
    if not endpoints:
        return client
    target = pick_shard(endpoints, rank)
    if target == address:
        return client
    client.close()
    return Client(target, **client_kwargs)
