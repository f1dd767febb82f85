"""Issue #26: under CURVE a routing id belongs to the key that first used it."""

import shutil
import subprocess
import sys
import time

import numpy as np
import pytest
import zmq
import zmq.auth
from parscale.protocol.codec import decode_reply, encode_request
from parscale.protocol.errors import ErrorCode
from parscale.protocol.messages import PROTOCOL_VERSION, Op, Request
from parscale.server.handler import RequestHandler

from tests.support.scenes import make_system
from tests.support.server import ServerProcess

pytestmark = pytest.mark.integration  # real servers over loopback sockets


@pytest.fixture(scope="module")
def keys(tmp_path_factory):
    root = tmp_path_factory.mktemp("curve-own")
    for name in ("server", "alice", "bob"):
        subprocess.run(
            [sys.executable, "-m", "parscale.server.cli", "keys", root / "keys", name],
            check=True,
            capture_output=True,
            timeout=60,
        )
    allowed = root / "allowed"
    allowed.mkdir()
    for name in ("alice", "bob"):
        shutil.copy(root / "keys" / f"{name}.key", allowed)
    return root / "keys", allowed


def curve_dealer(ctx, address, key_dir, name, identity):
    server_public, _ = zmq.auth.load_certificate(key_dir / "server.key")
    public, secret = zmq.auth.load_certificate(key_dir / f"{name}.key_secret")
    sock = ctx.socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.curve_serverkey, sock.curve_publickey, sock.curve_secretkey = server_public, public, secret
    sock.setsockopt(zmq.ROUTING_ID, identity)
    sock.connect(address)
    return sock


def answer(sock, timeout_ms):
    if not sock.poll(timeout_ms):
        return None
    return decode_reply(sock.recv_multipart())


def test_another_key_cannot_take_a_routing_id_or_read_its_cached_reply(tmp_path, keys):
    key_dir, allowed = keys
    server = ServerProcess(
        tmp_path,
        extra=["--curve-secret-key", key_dir / "server.key_secret", "--curve-allowed", allowed],
    )
    ctx = zmq.Context()
    socks = []
    try:
        alice = curve_dealer(ctx, server.address, key_dir, "alice", b"alice")
        socks.append(alice)
        alice.send_multipart(encode_request(Request(Op.HELLO, 1, {"protocol": PROTOCOL_VERSION})))
        assert answer(alice, 10000).ok
        alice.send_multipart(
            encode_request(
                Request(
                    Op.ADD,
                    2,
                    {},
                    {
                        "ids": np.array([1, 2]),
                        "radius": np.full(2, 1e-3),
                        "T_initial": np.full(2, 800.0),
                    },
                )
            )
        )
        assert answer(alice, 10000).ok
        secret_step = encode_request(
            Request(
                Op.STEP, 3, {"t": 0.0, "dt": 1e-3, "outputs": ["T_mean"]}, {"ids": np.array([1, 2])}
            )
        )
        alice.send_multipart(secret_step)
        mine = answer(alice, 10000)
        assert mine.ok
        # bob, allowed too, connects under alice's routing id while she is connected
        bob = curve_dealer(ctx, server.address, key_dir, "bob", b"alice")
        socks.append(bob)
        bob.send_multipart(secret_step)
        assert answer(bob, 1500) is None  # not handed over: nothing read
        alice.send_multipart(encode_request(Request(Op.PING, 4)))
        assert answer(alice, 10000).ok  # she keeps her replies
        bob.close()
        alice.close()
        time.sleep(0.5)  # both gone; bob comes back first
        bob = curve_dealer(ctx, server.address, key_dir, "bob", b"alice")
        socks.append(bob)
        bob.send_multipart(secret_step)
        reply = answer(bob, 10000)
        assert reply is not None and not reply.ok, "bob got alice's cached reply"
        assert reply.error.code == ErrorCode.INVALID_VALUE
        assert reply.error.field == "identity" and "another CURVE key" in reply.error.message
        assert "T_mean" not in reply.arrays
        bob.send_multipart(encode_request(Request(Op.STATS, 5)))
        assert answer(bob, 10000).error.field == "identity"  # refused whatever he asks
        bob.close()
        time.sleep(0.5)
        alice = curve_dealer(ctx, server.address, key_dir, "alice", b"alice")
        socks.append(alice)
        alice.send_multipart(secret_step)  # her retry: from her cache
        again = answer(alice, 10000)
        assert again.ok and again.arrays["T_mean"].tolist() == mine.arrays["T_mean"].tolist()
        assert server.alive()
    finally:
        for sock in socks:
            sock.close()
        ctx.term()
        server.stop()


def test_handler_refuses_a_second_key_before_the_cache():
    handler = RequestHandler(make_system(6, n=2))
    frames = encode_request(Request(Op.GET, 1, {"fields": ["T_mean"]}, {"ids": np.arange(2)}))
    assert decode_reply(handler.handle(b"alice", frames, "KEY-A")).ok
    hits = handler.cache.hits
    reply = decode_reply(handler.handle(b"alice", frames, "KEY-B"))
    assert reply.error.code == ErrorCode.INVALID_VALUE and reply.error.field == "identity"
    assert reply.req == 1 and handler.cache.hits == hits
    assert decode_reply(handler.handle(b"alice", frames, "KEY-A")).ok
    assert handler.cache.hits == hits + 1
