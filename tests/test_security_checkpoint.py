"""Issue #26: no path from the wire; checkpoints only inside the operator's directory.

Reproductions against a real ``parscale serve`` over loopback ZeroMQ.
"""

import numpy as np
import pytest
from parscale.client import Client, ErrorCode, ParscaleError
from parscale.protocol.messages import Op
from parscale.server.checkpoint import read_checkpoint

from tests.support.server import ServerProcess

pytestmark = pytest.mark.integration  # real servers over loopback sockets


def _refused(client: Client, params: dict, code: ErrorCode, field: str) -> ParscaleError:
    with pytest.raises(ParscaleError) as info:
        client.call(Op.CHECKPOINT, params)
    assert info.value.code == code and info.value.field == field, info.value
    return info.value


def test_checkpoint_request_cannot_write_a_file_the_client_names(tmp_path):
    """The probe: ids spelling a line of text, then checkpoint to ~/.ssh/authorized_keys."""
    home = tmp_path / "home" / ".ssh"
    home.mkdir(parents=True)
    victim = home / "authorized_keys"
    victim.write_bytes(b"ssh-ed25519 AAAA honest@host\n")
    store = tmp_path / "ckpt"
    store.mkdir()
    notes = store / "notes.npz"  # in the directory, but not a checkpoint
    notes.write_bytes(b"the operator's own file\n")
    line = b"ssh-ed25519 AAAAC3Nza evil@attacker\n".ljust(40, b" ")
    ids = np.frombuffer(line, "<i8")
    server = ServerProcess(tmp_path, extra=["--checkpoint", str(store / "own.npz")])
    try:
        with Client(server.address, timeout=10) as c:
            c.add(ids, 1e-3, 800.0)
            _refused(c, {"path": str(victim)}, ErrorCode.UNKNOWN_FIELD, "path")
            for bad in (
                str(victim),
                "../home/.ssh/authorized_keys",
                "a/b.npz",
                "..",
                ".hidden.npz",
                "authorized_keys",
                "x.npz\0",
            ):
                err = _refused(c, {"name": bad}, ErrorCode.INVALID_VALUE, "name")
                assert "expected a plain file name" in err.message
            err = _refused(c, {"name": "notes.npz"}, ErrorCode.INVALID_VALUE, "name")
            assert "not replaced" in err.message
            assert c.checkpoint()["path"] == str(store / "own.npz")
            mid = c.checkpoint("mid.npz")
            assert mid["path"] == str(store / "mid.npz")
            assert c.checkpoint("mid.npz")["path"] == mid["path"]  # its own file: replaced
            assert server.alive()
    finally:
        server.stop()
    assert victim.read_bytes() == b"ssh-ed25519 AAAA honest@host\n"
    assert notes.read_bytes() == b"the operator's own file\n"
    assert sorted(p.name for p in store.iterdir()) == ["mid.npz", "notes.npz", "own.npz"]
    assert sorted(read_checkpoint(store / "mid.npz").state.ids) == sorted(ids)


def test_a_server_without_checkpoint_writes_no_file(tmp_path):
    server = ServerProcess(tmp_path)
    try:
        with Client(server.address, timeout=10) as c:
            _refused(c, {}, ErrorCode.INVALID_VALUE, "name")
            _refused(c, {"name": "x.npz"}, ErrorCode.INVALID_VALUE, "name")
    finally:
        server.stop()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.toml", "server.log"]


def test_stale_temporary_files_are_removed_at_start(tmp_path):
    """Killed writes leave ``.NAME.<hex>.tmp``; a restarted server removes them, only them."""
    store = tmp_path / "ckpt"
    store.mkdir()
    stale = [store / ".own.ckpt.0123456789ab.tmp", store / ".mid.npz.abcdef012345.tmp"]
    kept = [store / ".notes.tmp", store / ".own.ckpt.xyz.tmp", store / "data.0123456789ab.tmp"]
    for path in stale + kept:
        path.write_bytes(b"x" * 1000)
    server = ServerProcess(tmp_path, extra=["--checkpoint", str(store / "own.ckpt")])
    try:
        with Client(server.address, timeout=10) as c:
            assert c.stats()["checkpoint"]["stale_removed"] == 2
    finally:
        server.stop()
    assert not any(p.exists() for p in stale)
    assert all(p.exists() for p in kept)
