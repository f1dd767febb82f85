"""The import layers of DESIGN.md: client -> protocol <- server; numerics free of sockets."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: folder -> import prefixes its modules may not use
FORBIDDEN = {
    "protocol": ("parscale.server", "parscale.client", "zmq"),
    "server": ("parscale.client",),  # the CLI names client commands, never imports them
    "server/models": ("zmq", "parscale.client"),
    "server/integrators": ("zmq", "parscale.client"),
    "server/bindings": ("zmq", "parscale.client"),
    "server/store.py": ("zmq", "parscale.client"),
    "server/system.py": ("zmq", "parscale.client"),
    "server/scene.py": ("zmq", "parscale.client"),
    # the sharded server's logic and checkpoints: neither MPI nor sockets (mpi_link.py is
    # the one module that talks MPI)
    "server/shards.py": ("zmq", "mpi4py", "parscale.client"),
    "server/shard_checkpoint.py": ("zmq", "mpi4py", "parscale.client"),
}


def imports(path: Path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module
            yield from (f"{node.module}.{a.name}" for a in node.names)


#: (file, prefix) pairs allowed despite FORBIDDEN, each with its reason
ALLOWED = {
    # the verification runner checks a coupled mock-DEM run too; that one case imports the
    # client inside its function (nothing of the client loads with the server)
    ("server/verify_cases.py", "parscale.client"),
}


@pytest.mark.parametrize("where", sorted(FORBIDDEN))
def test_layer_does_not_import_what_it_must_not(where):
    target = ROOT / where
    files = [target] if target.suffix == ".py" else sorted(target.rglob("*.py"))
    assert files
    bad = [
        f"{f.relative_to(ROOT)}: {name}"
        for f in files
        for name in imports(f)
        if name.startswith(FORBIDDEN[where])
        and not any(
            f.relative_to(ROOT).as_posix() == file and name.startswith(prefix)
            for file, prefix in ALLOWED
        )
    ]
    assert not bad, "forbidden imports:\n" + "\n".join(bad)


def test_only_the_shard_modules_import_mpi():
    users = sorted(
        f.relative_to(ROOT).as_posix()
        for folder in ("protocol", "server", "client")
        for f in (ROOT / folder).rglob("*.py")
        if any(name.startswith("mpi4py") for name in imports(f))
    )
    assert users == [
        "client/mock_dem_cli.py",  # under mpirun only, inside the function that runs it
        "client/mpi_coupling.py",
        "server/mpi_link.py",
        "server/mpi_shards.py",
    ]
