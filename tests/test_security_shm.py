"""Issue #26: a client that truncates its shared-memory file cannot crash the server.

The server reads and writes a client's segment through its file descriptor (pread /
pwrite) and never maps it, so no access can fault (SIGBUS).
"""

import mmap
import os
import secrets

import numpy as np
import pytest
import zmq
from parscale.client import Client, ErrorCode
from parscale.protocol.codec import decode_reply, encode_request
from parscale.protocol.messages import PROTOCOL_VERSION, Op, Request
from parscale.protocol.segment import ALIGN, SEGMENT_DIR, Segment

from tests.support.server import ServerProcess

pytestmark = [
    pytest.mark.integration,
    pytest.mark.skipif(SEGMENT_DIR is None, reason="no /dev/shm"),
]


def _dealer(ctx: zmq.Context, address: str) -> zmq.Socket:
    sock = ctx.socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.RCVTIMEO, 10000)
    sock.connect(address)
    return sock


def _call(sock: zmq.Socket, request: Request, area=None, reply_area=None):
    sock.send_multipart(encode_request(request, area))
    return decode_reply(sock.recv_multipart(), area=reply_area)


@pytest.mark.parametrize("size_after", [0, 16])  # ids: 32 bytes at offset 0
def test_truncating_the_segment_after_attach_is_refused_not_a_crash(tmp_path, size_after):
    server = ServerProcess(tmp_path)
    ctx = zmq.Context()
    path = str(SEGMENT_DIR / f"parscale-{secrets.token_hex(16)}")
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
    sock = _dealer(ctx, server.address)
    try:
        with Client(server.address, timeout=10) as honest:
            honest.add(np.arange(4), 1e-3, 800.0)
            assert _call(sock, Request(Op.HELLO, 1, {"protocol": PROTOCOL_VERSION})).ok
            size = 1 << 16
            os.ftruncate(fd, 2 * size)
            mapping = memoryview(mmap.mmap(fd, 2 * size))  # this client's
            reply = _call(
                sock,
                Request(Op.ATTACH, 2, {"path": path, "request_bytes": size, "reply_bytes": size}),
            )
            assert reply.ok, reply
            ids = {"ids": np.arange(4, dtype=np.int64)}
            reply = _call(
                sock,
                Request(Op.GET, 3, {"fields": ["T_mean"]}, ids),
                mapping[:size],
                mapping[size:],
            )
            assert reply.ok and reply.arrays["T_mean"].tolist() == [800.0] * 4
            os.ftruncate(fd, size_after)  # the hostile part
            reply = _call(
                sock,
                Request(Op.GET, 4, {"fields": ["T_mean"]}, ids),
                memoryview(bytearray(2 * size)),
            )  # declares offsets, as before
            assert not reply.ok and reply.error.code == ErrorCode.INVALID_VALUE
            assert "shrank" in reply.error.message and reply.error.field == "ids"
            assert _call(sock, Request(Op.PING, 5)).ok
            np.testing.assert_array_equal(honest.get(np.arange(4), ["T_mean"])["T_mean"], 800.0)
            assert server.alive()
    finally:
        sock.close()
        os.close(fd)
        if os.path.exists(path):
            os.unlink(path)
        ctx.term()
        server.stop()
    assert "SIGBUS" not in server.log()


def test_file_area_write_after_truncation_does_not_fault(tmp_path):
    """The reply direction: pwrite past the end grows the file again, no fault."""
    path = str(SEGMENT_DIR / f"parscale-{secrets.token_hex(16)}")
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.ftruncate(fd, 2 * ALIGN * 16)
        held = Segment.open_file(path, ALIGN * 16, ALIGN * 16, 1 << 20)
        os.ftruncate(fd, 0)
        with pytest.raises(Exception) as info:
            held.request_area.read(0, 64, "T_fluid")
        assert info.value.code == ErrorCode.INVALID_VALUE and info.value.field == "T_fluid"
        held.reply_area.write(64, np.arange(8, dtype=np.uint8))
        assert os.fstat(fd).st_size == ALIGN * 16 + 72
        assert os.pread(fd, 8, ALIGN * 16 + 64) == bytes(range(8))
        held.close()
        with pytest.raises(Exception) as info:  # never a reused descriptor number
            held.request_area.read(0, 8, "ids")
        assert "detached" in info.value.message
    finally:
        os.close(fd)
