"""Issue #26: everything a client can make the server hold is bounded by configuration.

Each test drives one bound past its limit against a real ``parscale serve`` and reads
the server's resident memory from /proc/<pid>/status.
"""

import time

import numpy as np
import pytest
import zmq
from parscale.client import Client, ErrorCode, ParscaleError
from parscale.protocol.codec import decode_reply, encode_request
from parscale.protocol.messages import Op, Request
from parscale.server.clients import ReplyCache, SegmentTable

from tests.support.server import ServerProcess

pytestmark = pytest.mark.integration  # real servers over loopback sockets

N, NODES = 10_000, 20  # a T_profile reply: N * NODES * 8 = 1.6 MB


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


def dealer(ctx: zmq.Context, address: str, identity: bytes | None = None, **opts) -> zmq.Socket:
    sock = ctx.socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.RCVTIMEO, 20000)
    if identity is not None:
        sock.setsockopt(zmq.ROUTING_ID, identity)
    for name, value in opts.items():
        sock.setsockopt(getattr(zmq, name), value)
    sock.connect(address)
    return sock


def get_profile(req: int) -> list:
    return encode_request(
        Request(Op.GET, req, {"fields": ["T_profile"]}, {"ids": np.arange(N, dtype=np.int64)})
    )


@pytest.fixture
def big_server(tmp_path, request):
    server = ServerProcess(tmp_path, nodes=NODES, extra=list(request.param))
    with Client(server.address, timeout=20) as c:
        c.add(np.arange(N), 1e-3, 800.0)
        c.get(np.arange(N), ["T_profile"])  # the first big reply's buffers
    yield server
    server.stop()


@pytest.mark.parametrize("big_server", [["--reply-cache-mb", "16"]], indirect=True)
def test_reply_cache_is_bounded_in_bytes_over_all_clients(big_server):
    """The probe: 30 new identities x 8 ``get T_profile`` at 1e4 particles (+367 MB)."""
    pid = big_server.proc.pid
    before = rss_mb(pid)
    ctx = zmq.Context()
    socks = [dealer(ctx, big_server.address, b"probe-%02d" % i) for i in range(30)]
    try:
        for sock in socks:
            for req in range(1, 9):
                sock.send_multipart(get_profile(req))
                assert decode_reply(sock.recv_multipart()).ok
        grown = rss_mb(pid) - before
        with Client(big_server.address, timeout=20) as c:
            stats = c.stats()
    finally:
        for sock in socks:
            sock.close()
        ctx.term()
    cache = stats["reply_cache"]
    assert (
        cache["bytes"] <= 16 * 2**20 == cache["max_bytes"] == stats["limits"]["reply_cache_bytes"]
    )
    assert cache["evicted"] >= 240 - 10  # at most 10 of 1.6 MB fit in 16 MB
    print(f"reply cache: RSS +{grown:.1f} MB, {cache}")
    # 240 replies of 1.6 MB would be 384 MB; the bound is 16 MB plus a reply in flight
    assert grown < 64, f"server RSS grew by {grown:.0f} MB"


@pytest.mark.parametrize(
    "big_server",
    [
        ["--send-queue-mb", "6", "--reply-cache-mb", "8"],
        ["--send-hwm", "4", "--reply-cache-mb", "8"],
    ],
    indirect=True,
    ids=["bytes", "messages"],
)
def test_a_client_that_never_reads_holds_a_bounded_queue(big_server):
    """The probe: 300 requests for 1.6 MB replies, never read (+233 MB)."""
    pid = big_server.proc.pid
    before = rss_mb(pid)
    ctx = zmq.Context()
    sock = dealer(ctx, big_server.address, b"sleeper", RCVHWM=1, RCVBUF=1 << 16)
    try:
        for req in range(1, 301):
            sock.send_multipart(get_profile(req))
        with Client(big_server.address, timeout=20) as c:
            deadline = time.monotonic() + 60
            while c.stats()["requests"].get("get", 0) < 301 and time.monotonic() < deadline:
                time.sleep(0.2)
            grown = rss_mb(pid) - before
            stats = c.stats()
            assert {stats["limits"]["send_hwm"], stats["limits"]["send_queue_bytes"]} & {
                4,
                6 * 2**20,
            }
            np.testing.assert_array_equal(c.get([0, 1], ["T_mean"])["T_mean"], 800.0)
    finally:
        sock.close()
        ctx.term()
    assert stats["requests"]["get"] >= 301
    assert "not reading its replies" in big_server.log()
    # 6 MB or 4 queued replies of 1.6 MB, the cache's 8 MB; kernel buffers are not ours
    print(f"never-reading client: RSS +{grown:.1f} MB")
    assert grown < 48, f"server RSS grew by {grown:.0f} MB"


def test_identities_beyond_max_clients_are_refused(tmp_path):
    server = ServerProcess(tmp_path, extra=["--max-clients", "20"])
    ctx = zmq.Context()
    socks = []
    try:
        before = rss_mb(server.proc.pid)
        refused = 0
        for i in range(200):
            sock = dealer(ctx, server.address, b"id-%04d" % i)
            socks.append(sock)
            sock.send_multipart(encode_request(Request(Op.PING, 7)))
            reply = decode_reply(sock.recv_multipart())
            if not reply.ok:
                assert reply.error.code == ErrorCode.TOO_LARGE, reply.error
                assert reply.error.field == "clients" and "--max-clients" in reply.error.message
                assert reply.req == 7
                refused += 1
        assert refused == 180
        assert rss_mb(server.proc.pid) - before < 16
        for sock in socks[:5]:  # gone clients make room (here: the held ones)
            sock.send_multipart(encode_request(Request(Op.PING, 8)))
            assert decode_reply(sock.recv_multipart()).ok
    finally:
        for sock in socks:
            sock.close()
        ctx.term()
        server.stop()


def test_particles_beyond_max_particles_are_refused(tmp_path):
    server = ServerProcess(tmp_path, extra=["--max-particles", "100"])
    try:
        with Client(server.address, timeout=10) as c:
            c.add(np.arange(60), 1e-3, 800.0)
            with pytest.raises(ParscaleError) as info:
                c.add(np.arange(60, 120), 1e-3, 800.0)
            assert info.value.code == ErrorCode.TOO_LARGE and info.value.field == "ids"
            assert c.stats()["particles"] == 60
            assert c.stats()["limits"]["max_particles"] == 100
    finally:
        server.stop()


def test_reply_cache_unit_bounds():
    class R:
        def __init__(self, nbytes):
            self.arrays = {"a": np.zeros(nbytes, np.uint8)}

    cache = ReplyCache(per_client=3, max_bytes=10_000)
    for i in range(10):
        cache.put(b"a", i, R(1000), b"d")
    assert cache.summary()["replies"] == 3 and cache.get(b"a", 9, b"d") is not None
    for i in range(10):
        cache.put(bytes([i]), 1, R(2000), b"d")
    assert cache.bytes <= 10_000 and cache.get(b"a", 9, b"d") is None  # oldest first
    assert cache.get(bytes([9]), 1, b"d") is not None
    cache.put(b"big", 1, R(20_000), b"d")  # never kept
    assert cache.get(b"big", 1, b"d") is None and cache.bytes <= 10_000
    for i in range(10):
        cache.forget(bytes([i]))
    assert cache.bytes == 0 and cache.summary()["replies"] == 0


def test_segments_beyond_their_total_are_refused():
    table = SegmentTable(True, 1 << 20, max_total_bytes=1 << 16)
    if not table.enabled:
        pytest.skip("no /dev/shm")
    with pytest.raises(ParscaleError) as info:
        table.attach(b"x", "/dev/shm/parscale-" + "0" * 32, 1 << 15, 1 << 15 + 1)
    assert info.value.code == ErrorCode.TOO_LARGE and info.value.field == "request_bytes"
