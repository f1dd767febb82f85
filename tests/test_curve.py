"""CURVE authentication and encryption (``parscale serve --curve-*``, ``parscale keys``)."""

import shutil
import subprocess
import sys

import numpy as np
import pytest
import zmq.auth
from parscale.client import Client, ClientTimeout
from parscale.protocol.errors import ErrorCode, ParscaleError

from tests.support.server import ServerProcess

pytestmark = pytest.mark.integration


def parscale(*args, check=True):
    proc = subprocess.run(
        [sys.executable, "-m", "parscale.server.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert not check or proc.returncode == 0, proc.stderr
    return proc


@pytest.fixture(scope="module")
def keys(tmp_path_factory):
    """server, alice (allowed) and mallory (not allowed) keypairs, and the allow-list."""
    root = tmp_path_factory.mktemp("curve")
    for name in ("server", "alice", "mallory"):
        out = parscale("keys", root / "keys", name).stdout
        assert f"{name}.key_secret" in out
    allowed = root / "allowed"
    allowed.mkdir()
    shutil.copy(root / "keys" / "alice.key", allowed)
    return root / "keys", allowed


@pytest.fixture
def curve_server(tmp_path, keys):
    key_dir, allowed = keys
    srv = ServerProcess(
        tmp_path,
        extra=["--curve-secret-key", key_dir / "server.key_secret", "--curve-allowed", allowed],
    )
    yield srv
    srv.stop()


def alice(address, key_dir, **kw):
    return Client(
        address,
        curve_server_key=key_dir / "server.key",
        curve_secret_key=key_dir / "alice.key_secret",
        **kw,
    )


def test_keys_command_writes_a_private_keypair_and_never_overwrites(keys):
    key_dir, _ = keys
    public, secret = zmq.auth.load_certificate(key_dir / "alice.key_secret")
    assert len(public) == 40 and len(secret) == 40
    assert zmq.auth.load_certificate(key_dir / "alice.key") == (public, None)
    assert (key_dir / "alice.key_secret").stat().st_mode & 0o077 == 0
    again = parscale("keys", key_dir, "alice", check=False)
    assert again.returncode == 2 and "exists already" in again.stderr
    assert zmq.auth.load_certificate(key_dir / "alice.key_secret") == (public, secret)


def test_allowed_client_works_others_get_no_reply(curve_server, keys):
    key_dir, _ = keys
    with alice(curve_server.address, key_dir, timeout=10) as c:
        c.add([1, 2], 1e-3, 400.0)
        out = c.step(0.0, 1e-3, [1, 2], outputs=["time"])
        np.testing.assert_allclose(out["time"], 1e-3)
    # an unknown key: the handshake is refused (ZAP), no request is ever read
    with pytest.raises(ClientTimeout):
        Client(
            curve_server.address,
            timeout=1.0,
            curve_server_key=key_dir / "server.key",
            curve_secret_key=key_dir / "mallory.key_secret",
        )
    # no CURVE at all: the security mechanisms differ, refused the same way
    with pytest.raises(ClientTimeout):
        Client(curve_server.address, timeout=1.0)
    assert curve_server.alive()
    # the server kept serving: raw Z85 keys work as well as certificate files
    server_public, _ = zmq.auth.load_certificate(key_dir / "server.key")
    public, secret = zmq.auth.load_certificate(key_dir / "alice.key_secret")
    with Client(
        curve_server.address,
        timeout=10,
        curve_server_key=server_public,
        curve_secret_key=secret,
        curve_public_key=public,
    ) as c:
        np.testing.assert_allclose(c.get([1, 2], ["time"])["time"], 1e-3)
        assert c.stats()["steps"] == 1  # nothing of the refused ones arrived
    log = curve_server.log()
    assert "CURVE on: server public key " + server_public.decode() in log
    assert "DENIED" in log  # the authenticator refused mallory


def test_server_refuses_an_incomplete_curve_configuration(tmp_path, keys):
    key_dir, allowed = keys
    scene = tmp_path / "scene.toml"
    scene.write_text(
        "[grid]\nnodes = 4\n[material]\ndensity = 1.0\nheat_capacity = 1.0\nconductivity = 1.0\n"
    )
    base = ("serve", "--scene", scene, "--bind", "tcp://127.0.0.1:*")
    cases = [
        (["--curve-allowed", allowed], "curve_secret_key"),
        (
            ["--curve-secret-key", key_dir / "server.key", "--curve-allowed", allowed],
            "holds only a public key",
        ),
        (
            ["--curve-secret-key", key_dir / "server.key_secret", "--curve-allowed", tmp_path],
            "found none",
        ),
    ]
    for extra, text in cases:
        proc = parscale(*base, *extra, check=False)
        assert proc.returncode == 2 and "[CONFIG]" in proc.stderr and text in proc.stderr


def test_client_refuses_incomplete_curve_keys(keys):
    key_dir, _ = keys
    cases = [
        ({"curve_server_key": key_dir / "server.key"}, "curve_secret_key"),
        ({"curve_secret_key": key_dir / "alice.key_secret"}, "curve_server_key"),
        (
            {"curve_server_key": key_dir / "server.key", "curve_secret_key": key_dir / "alice.key"},
            "curve_secret_key",
        ),
        (
            {
                "curve_server_key": key_dir / "nothing.key",
                "curve_secret_key": key_dir / "alice.key_secret",
            },
            "curve_server_key",
        ),
    ]
    for kw, field in cases:
        with pytest.raises(ParscaleError) as info:
            Client("tcp://127.0.0.1:9", **kw)
        assert info.value.code == ErrorCode.INVALID_VALUE and info.value.field == field
