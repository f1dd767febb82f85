"""A sharded ``parscale serve`` under ``mpirun -np K`` on ephemeral loopback ports."""

import os
import shutil

import pytest
from parscale.client.client import Client

from tests.support.server import ServerProcess

MPIRUN = shutil.which("mpirun")


def mpi_available() -> bool:
    """Whether ``mpirun`` and mpi4py are installed (the ``parscale[mpi]`` extra)."""
    try:
        import mpi4py  # noqa: F401
    except ImportError:
        return False
    return MPIRUN is not None


#: Skip a test where MPI is not installed.
needs_mpi = pytest.mark.skipif(
    not mpi_available(), reason="needs mpirun and mpi4py (parscale[mpi])"
)


def mpirun(ranks: int) -> list[str]:
    """``mpirun`` for ``ranks`` processes on this machine, oversubscribed, as any user."""
    return [
        MPIRUN,
        "--oversubscribe",
        "--bind-to",
        "none",
        *(["--allow-run-as-root"] if os.geteuid() == 0 else []),
        "-np",
        str(ranks),
    ]


class ShardedServer(ServerProcess):
    """``mpirun -np K parscale serve``; every shard binds an ephemeral loopback port.

    ``endpoints``: every shard's endpoint, in rank order, from ``hello``.
    """

    def __init__(self, tmp_path, shards, **kw):
        kw.setdefault("log_level", "INFO")
        kw.setdefault("startup_timeout", 60.0)
        super().__init__(tmp_path, launcher=mpirun(shards), **kw)
        with Client(self.address, timeout=30) as c:
            self.endpoints = c.server_info["shards"]["endpoints"]
        assert len(self.endpoints) == shards

    def shutdown(self, timeout=60.0) -> int:
        """Stop every shard with a ``shutdown`` request; returns mpirun's exit code."""
        with Client(self.endpoints[0], timeout=30) as c:
            c.shutdown()
        code = self.proc.wait(timeout)
        self._log.close()
        return code
