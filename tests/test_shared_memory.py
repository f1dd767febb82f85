"""Arrays through a shared-memory segment (protocol/README.md 2.5): codec, server, client.

The codec and handler tests map real segment files in /dev/shm; the client tests run a
real ``parscale serve`` and compare a sharing client with one sending frames, bit for bit.
"""

import os
import time
from pathlib import Path

import numpy as np
import pytest
from parscale.client import Client, ErrorCode, ParscaleError
from parscale.protocol.codec import decode_reply, decode_request, encode_reply, encode_request
from parscale.protocol.messages import Op, Reply, Request
from parscale.protocol.segment import ALIGN, SEGMENT_DIR, Segment
from parscale.server.clients import SegmentTable
from parscale.server.handler import RequestHandler

from tests.support.scenes import make_system
from tests.support.server import ServerProcess

pytestmark = pytest.mark.skipif(SEGMENT_DIR is None, reason="no /dev/shm on this machine")
OUT = ["T_surface", "T_centre", "T_mean", "Q_surface"]


def leftover_segments() -> set[str]:
    return {p.name for p in SEGMENT_DIR.glob("parscale-*")}


@pytest.fixture
def segment():
    seg = Segment.create(1 << 16, 1 << 16)
    yield seg
    seg.unlink()
    seg.close()


def step_request(req: int, ids: np.ndarray, t: float, T_fluid: np.ndarray) -> Request:
    return Request(
        Op.STEP,
        req,
        {"t": t, "dt": 1e-3, "outputs": OUT},
        {"ids": ids, "T_fluid": T_fluid, "Q_contact": np.full(ids.size, 0.01)},
    )


# -- codec ----------------------------------------------------------------------------


def test_arrays_in_an_area_round_trip_as_copies(segment):
    arrays = {
        "ids": np.arange(5, dtype=np.int64),
        "radius": np.full(5, 1e-3),
        "T_initial": np.linspace(300, 400, 5 * 7).reshape(5, 7),
    }
    frames = encode_request(Request(Op.ADD, 4, {}, arrays), segment.request_area)
    assert len(frames) == 1  # the header alone
    got = decode_request([bytes(frames[0])], area=segment.request_area)
    for name, a in arrays.items():
        assert got.arrays[name].dtype == a.dtype and got.arrays[name].shape == a.shape
        np.testing.assert_array_equal(got.arrays[name], a)
        assert not got.arrays[name].flags.writeable
    np.frombuffer(segment.request_area, np.uint8)[:] = 0xFF  # the peer writes again
    np.testing.assert_array_equal(got.arrays["radius"], 1e-3)  # what was read is a copy
    header = decode_request([bytes(frames[0])], area=segment.request_area)  # (all NaN now)
    assert np.isnan(header.arrays["radius"]).all()


def test_offsets_are_aligned_and_too_large_arrays_go_as_frames(segment):
    arrays = {"a": np.arange(3, dtype=np.int32), "b": np.arange(5.0), "c": np.zeros(0)}
    frames = encode_reply(Reply(Op.GET, 1, arrays=arrays), segment.reply_area)
    import msgpack

    specs = msgpack.unpackb(frames[0])["arrays"]
    assert [s[3] for s in specs] == [0, ALIGN, 2 * ALIGN]
    big = {"T_profile": np.zeros((1 << 13) + 1)}  # 8 B more than the area
    framed = encode_reply(Reply(Op.GET, 2, arrays=big), segment.reply_area)
    assert len(framed) == 2
    np.testing.assert_array_equal(decode_reply(framed).arrays["T_profile"], 0.0)


@pytest.mark.parametrize(
    "spec, code, field",
    [
        (["ids", "<i8", [2], 0], ErrorCode.MALFORMED, "ids"),  # no area given
    ],
)
def test_an_offset_without_a_segment_is_malformed(spec, code, field):
    import msgpack

    header = msgpack.packb({"v": 1, "op": "remove", "req": 1, "arrays": [spec]})
    with pytest.raises(ParscaleError) as info:
        decode_request([header])
    assert info.value.code == code and info.value.field == field
    assert "no shared-memory segment is attached" in info.value.message


@pytest.mark.parametrize(
    "spec, frames, code",
    [
        (["ids", "<i8", [2], 3], 0, ErrorCode.MALFORMED),  # not aligned
        (["ids", "<i8", [2], -64], 0, ErrorCode.MALFORMED),  # negative
        (["ids", "<i8", [2], "0"], 0, ErrorCode.MALFORMED),  # not an int
        (["ids", "<i8", [2], 1 << 16], 0, ErrorCode.SHAPE_MISMATCH),  # past the end
        (["ids", "<i8", [8193], 0], 0, ErrorCode.SHAPE_MISMATCH),  # runs past the end
        (["ids", "<i8", [1 << 40], 0], 0, ErrorCode.TOO_LARGE),  # declared too large
        (["ids", "<i8", [2], 0], 1, ErrorCode.MALFORMED),  # and a frame too many
        (["ids", "<i8", [2], 0, 0], 0, ErrorCode.MALFORMED),  # five entries
        (["ids", "<i8", [0, 1 << 62], 0], 0, ErrorCode.TOO_LARGE),  # 0 bytes, huge shape
        (["ids", "<i8", [0, 1 << 62]], 1, ErrorCode.TOO_LARGE),  # the same, framed
    ],
)
def test_bad_offsets_are_refused_before_anything_is_read(segment, spec, frames, code):
    import msgpack

    header = msgpack.packb({"v": 1, "op": "remove", "req": 1, "arrays": [spec]})
    with pytest.raises(ParscaleError) as info:
        decode_request(
            [header, *([b"\0" * 16] * frames)], max_bytes=1 << 30, area=segment.request_area
        )
    assert info.value.code == code, info.value


# -- segment files ----------------------------------------------------------------------


def test_the_server_maps_only_a_clients_segment_file(segment, tmp_path):
    def refused(path, request_bytes=1 << 16, reply_bytes=1 << 16, field="path"):
        with pytest.raises(ParscaleError) as info:
            Segment.open(path, request_bytes, reply_bytes, max_bytes=1 << 20)
        assert info.value.code == ErrorCode.INVALID_VALUE and info.value.field == field
        return info.value.message

    assert "bytes, not" in refused(segment.path, 1 << 16, 1 << 15)  # wrong size
    refused(segment.path, 0, 1 << 16, field="request_bytes")  # (an area of 0 bytes)
    refused(segment.path, 1 << 16, ALIGN - 1, field="reply_bytes")
    refused(segment.path, -1, 1 << 16, field="request_bytes")
    refused(segment.path, 1 << 16, 1 << 21, field="reply_bytes")  # beyond the limit
    refused(segment.path, True, 1 << 16, field="request_bytes")
    refused(str(tmp_path / Path(segment.path).name))  # another directory
    refused(str(SEGMENT_DIR / "parscale-xyz"))  # not a client's name
    refused(str(SEGMENT_DIR / ".." / "shm" / Path(segment.path).name))
    refused(7)
    missing = str(SEGMENT_DIR / ("parscale-" + "ab" * 16))
    assert "another machine" in refused(missing)
    link = SEGMENT_DIR / ("parscale-" + "cd" * 16)
    link.symlink_to(segment.path)
    try:
        refused(str(link))  # no symlinks
    finally:
        link.unlink()
    fifo = SEGMENT_DIR / ("parscale-" + "ef" * 16)
    os.mkfifo(fifo)
    try:
        fd = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)  # (a reader, so that open returns)
        assert "not a regular file" in refused(str(fifo), ALIGN, ALIGN)
        os.close(fd)
    finally:
        fifo.unlink()
    if os.geteuid() == 0:  # root can chown
        os.chown(segment.path, 12345, -1)
        assert "owned by uid 12345" in refused(segment.path)
        os.chown(segment.path, 0, -1)
    opened = Segment.open(segment.path, 1 << 16, 1 << 16, max_bytes=1 << 20)
    assert not Path(segment.path).exists()  # the server removed the name
    np.frombuffer(segment.request_area, np.uint8)[:4] = [1, 2, 3, 4]
    assert bytes(opened.request_area[:4]) == b"\x01\x02\x03\x04"  # the same memory
    opened.close()


def test_a_sparse_file_gets_its_pages_before_it_is_mapped():
    """A client that only truncated its file (shm_open + ftruncate): the server allocates
    the pages itself, so writing the reply area later cannot hit a full /dev/shm."""
    path = SEGMENT_DIR / ("parscale-" + "12" * 16)
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.ftruncate(fd, 1 << 20)
        assert os.fstat(fd).st_blocks == 0
        opened = Segment.open(str(path), 1 << 19, 1 << 19, max_bytes=1 << 20)
        assert os.fstat(fd).st_blocks * 512 >= 1 << 20
        opened.close()
    finally:
        os.close(fd)
        path.unlink(missing_ok=True)


def test_unlinking_leaves_the_mappings(segment):
    other = Segment.open(segment.path, 1 << 16, 1 << 16, max_bytes=1 << 20)
    assert not Path(segment.path).exists()
    np.frombuffer(other.reply_area, np.uint8)[-1] = 7
    assert segment.reply_area[-1] == 7
    other.close()
    other.close()  # idempotent


def test_closing_under_a_live_view_does_not_raise(segment):
    other = Segment.open(segment.path, 1 << 16, 1 << 16, max_bytes=1 << 20)
    held = np.frombuffer(other.reply_area, np.float64)  # someone still looks at it
    segment.reply_area[:8] = np.float64(2.5).tobytes()
    other.close()  # no BufferError
    assert held[0] == 2.5  # unmapped only when it goes


# -- handler (no sockets) ------------------------------------------------------------


def drive(handler: RequestHandler, request: Request, area_in=None, area_out=None) -> Reply:
    frames = handler.handle(b"dem", [bytes(f) for f in encode_request(request, area_in)])
    handler.after_reply()
    return decode_reply([bytes(f) for f in frames], area=area_out), len(frames)


def test_a_shared_step_equals_a_framed_one_and_a_retry_comes_as_frames(segment):
    n = 300
    shared, framed = (RequestHandler(make_system(8, n, T0=700.0)) for _ in range(2))
    reply, _ = drive(
        shared,
        Request(
            Op.ATTACH, 1, {"path": segment.path, "request_bytes": 1 << 16, "reply_bytes": 1 << 16}
        ),
    )
    assert reply.ok and reply.params == {"request_bytes": 1 << 16, "reply_bytes": 1 << 16}
    rng = np.random.default_rng(1)
    ids = rng.permutation(n)
    for k in range(3):
        request = step_request(10 + k, ids, k * 1e-3, rng.uniform(300, 900, n))
        got, count = drive(shared, request, segment.request_area, segment.reply_area)
        want, _ = drive(framed, request)
        assert count == 1 and got.ok
        for name in (*OUT, "failed_ids"):
            np.testing.assert_array_equal(got.arrays[name], want.arrays[name])
    retried, count = drive(shared, request, segment.request_area, segment.reply_area)
    assert count > 1 and shared.cache.hits == 1  # frames: the area may hold newer data
    for name in OUT:
        np.testing.assert_array_equal(retried.arrays[name], want.arrays[name])
    np.testing.assert_array_equal(shared.system.store.T, framed.system.store.T)
    assert shared.segments.summary() == {"enabled": True, "segments": 1, "bytes": 1 << 17}


def test_a_framed_request_gets_a_framed_reply_and_empty_arrays_share(segment):
    """The reply area only answers a request that came through the request area: a client
    that dropped its segment sends frames and can read the reply."""
    handler = RequestHandler(make_system(6, 4, T0=650.0))
    drive(
        handler,
        Request(
            Op.ATTACH, 1, {"path": segment.path, "request_bytes": 1 << 16, "reply_bytes": 1 << 16}
        ),
    )
    get = Request(Op.GET, 2, {"fields": ["T_mean"]}, {"ids": np.arange(4)})
    reply, count = drive(handler, get)  # frames in, frames out
    assert count == 2 and reply.ok
    np.testing.assert_allclose(reply.arrays["T_mean"], 650.0)
    empty = Request(Op.GET, 3, {"fields": ["T_mean"]}, {"ids": np.zeros(0, np.int64)})
    reply, count = drive(handler, empty, segment.request_area, segment.reply_area)
    assert count == 1 and reply.ok and reply.arrays["T_mean"].shape == (0,)


def test_after_detach_offsets_are_refused_and_nothing_changes(segment):
    handler = RequestHandler(make_system(6, 4))
    drive(
        handler,
        Request(
            Op.ATTACH, 1, {"path": segment.path, "request_bytes": 1 << 16, "reply_bytes": 1 << 16}
        ),
    )
    assert drive(handler, Request(Op.DETACH, 2))[0].ok
    before = handler.system.store.T.copy()
    reply, _ = drive(
        handler, step_request(3, np.arange(4), 0.0, np.full(4, 900.0)), segment.request_area
    )
    assert not reply.ok and reply.error.code == ErrorCode.MALFORMED
    np.testing.assert_array_equal(handler.system.store.T, before)
    handler.forget(b"dem")  # (nothing left to unmap)
    assert handler.segments.summary()["segments"] == 0


@pytest.mark.integration
def test_a_server_without_shared_memory_refuses_attach(segment):
    handler = RequestHandler(make_system(6, 1), segments=SegmentTable(enabled=False))
    assert drive(handler, Request(Op.HELLO, 1, {"protocol": 1}))[0].params["shared_memory"] is False
    reply, _ = drive(
        handler,
        Request(
            Op.ATTACH, 2, {"path": segment.path, "request_bytes": 1 << 16, "reply_bytes": 1 << 16}
        ),
    )
    assert reply.error.code == ErrorCode.INVALID_VALUE and reply.error.field == "path"


# -- client and server over real sockets ------------------------------------------------


def run_pair(address: str, n: int, steps: int, first_id: int = 0, **share):
    """A sharing client and a framed one stepping equal particle sets on one server."""
    rng = np.random.default_rng(5)
    a, b = np.arange(n) + first_id, np.arange(n) + first_id + 10 * n
    with (
        Client(address, name="shares", **share) as c,
        Client(address, shared_memory=False, name="frames") as f,
    ):
        c.add(a, 1e-3, 700.0)
        f.add(b, 1e-3, 700.0)
        for k in range(steps):
            T_fluid = rng.uniform(300.0, 900.0, n)
            pending = c.step_start(k * 1e-3, 1e-3, a, outputs=OUT, T_fluid=T_fluid, Q_contact=0.01)
            sent = T_fluid.copy()
            T_fluid[:] = 1e6  # the caller reuses its buffer
            framed = f.step(k * 1e-3, 1e-3, b, outputs=OUT, T_fluid=sent, Q_contact=0.01)
            shared = pending.result()
            for name in OUT:
                np.testing.assert_array_equal(shared[name], framed[name])
        profiles = c.get(a, ["T_profile"])["T_profile"], f.get(b, ["T_profile"])["T_profile"]
        np.testing.assert_array_equal(*profiles)
        stats = c.stats()
        assert c.shares_memory and not f.shares_memory
    return stats


@pytest.mark.integration
def test_a_client_shares_memory_by_itself_and_gets_what_frames_get(tmp_path):
    server = ServerProcess(tmp_path, nodes=12)
    try:
        before = leftover_segments()
        stats = run_pair(server.address, 6000, 4)
        shared = stats["shared_memory"]
        assert shared["enabled"] and shared["segments"] == 1
        assert shared["bytes"] == 2 << 20  # two areas of 1 MiB (profiles: 576 kB)
        assert leftover_segments() <= before  # no name left behind
        with Client(server.address) as c:
            deadline = time.monotonic() + 5
            while c.stats()["shared_memory"]["segments"] and time.monotonic() < deadline:
                time.sleep(0.05)  # (the closed client's detach)
            assert c.stats()["shared_memory"]["segments"] == 0
        assert "shares memory" in server.log()
    finally:
        assert server.stop() == 0


@pytest.mark.integration
def test_small_messages_stay_frames_and_ipc_shares_too(tmp_path):
    server = ServerProcess(tmp_path, nodes=6, bind=f"ipc://{tmp_path}/ps.sock")
    try:
        with Client(server.address) as c:
            c.add(np.arange(100), 1e-3, 500.0)
            c.step(0.0, 1e-3, np.arange(100), T_fluid=900.0)
            assert not c.shares_memory  # 100 particles: not worth it
        with Client(server.address, shared_memory=True) as c:
            c.step(1e-3, 1e-3, np.arange(100), T_fluid=900.0)
            assert c.shares_memory  # asked for: from the first request
        run_pair(server.address, 3000, 2, first_id=1000, shared_memory=True)
    finally:
        server.stop()


@pytest.mark.integration
def test_required_sharing_with_a_server_that_refuses_raises(tmp_path):
    server = ServerProcess(tmp_path, nodes=6, extra=["--no-shared-memory"])
    try:
        with pytest.raises(ParscaleError) as info:
            Client(server.address, shared_memory=True)
        assert info.value.field == "shared_memory" and "does not offer" in info.value.message
        with Client(server.address) as c:  # by default: frames, silently
            c.add(np.arange(5000), 1e-3, 500.0)
            c.step(0.0, 1e-3, np.arange(5000), T_fluid=900.0)
            assert not c.shares_memory
        import subprocess
        import sys

        ping = subprocess.run(
            [sys.executable, "-m", "parscale.server.cli", "ping", "--server", server.address],
            capture_output=True,
            text=True,
            timeout=20,
        )
        assert "shared memory for clients on its machine: off" in ping.stdout
    finally:
        server.stop()


@pytest.mark.integration
def test_a_restarted_server_gets_the_request_again_as_frames(tmp_path):
    """The new server knows no segment: the client resends the refused request as frames,
    then shares a new segment."""
    n = 5000
    first = ServerProcess(tmp_path, nodes=6, name="first")
    address = first.address
    with Client(address, timeout=20.0) as c:
        c.add(np.arange(n), 1e-3, 500.0)
        assert c.shares_memory
        first.stop()
        second = ServerProcess(tmp_path, nodes=6, bind=address, name="second")
        try:
            c.add(np.arange(n), 1e-3, 500.0)  # refused by segment, then as frames
            assert not c.shares_memory
            out = c.step(0.0, 1e-3, np.arange(n), outputs=["T_mean"], T_fluid=500.0)
            assert c.shares_memory  # attached anew
            np.testing.assert_allclose(out["T_mean"], 500.0, rtol=1e-12)
            assert "no shared-memory segment is attached" in second.log()
        finally:
            second.stop()


@pytest.mark.integration
def test_a_reply_too_large_for_the_area_comes_as_frames_then_the_area_grows(tmp_path):
    server = ServerProcess(tmp_path, nodes=12)
    n = 12_000  # profiles: 1.15 MB, areas of 1 MiB
    try:
        with Client(server.address) as c, Client(server.address, shared_memory=False) as f:
            ids = np.arange(n)
            c.add(ids, 1e-3, np.linspace(300.0, 900.0, n))
            assert c.stats()["shared_memory"]["bytes"] == 2 << 20
            framed = f.get(ids, ["T_profile"])["T_profile"]
            first = c.get(ids, ["T_profile"])["T_profile"]  # did not fit: as frames
            again = c.get(ids, ["T_profile"])["T_profile"]  # through a larger segment
            assert c.stats()["shared_memory"] == {
                "enabled": True,
                "segments": 1,
                "bytes": (1 << 20) + (2 << 20),
            }
            np.testing.assert_array_equal(first, framed)
            np.testing.assert_array_equal(again, framed)
            assert server.log().count("shares memory") == 2
    finally:
        server.stop()


def test_hostile_offsets_and_area_contents_change_nothing(segment):
    """Random specs with offsets (aligned or not, inside, across or past the end, any dtype
    and length) over random area bytes (NaN, inf, huge): never an exception out of the
    handler, and a refused request leaves the particles as they were."""
    import msgpack
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    handler = RequestHandler(make_system(6, 8))
    drive(
        handler,
        Request(
            Op.ATTACH, 1, {"path": segment.path, "request_bytes": 1 << 16, "reply_bytes": 1 << 16}
        ),
    )
    area = np.frombuffer(segment.request_area, np.uint8)
    names = {
        "step": ["ids", "T_fluid", "h_fluid", "Q_contact", "T_reset"],
        "set": ["ids", "T_fluid", "T_reset"],
        "add": ["ids", "radius", "T_initial"],
        "remove": ["ids"],
        "get": ["ids"],
    }
    req = iter(range(10, 10**9))

    @settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))
    @given(data=st.data())
    def run(data):
        op = data.draw(st.sampled_from(sorted(names)))
        fill = data.draw(st.sampled_from(["ids", "floats", "bytes"]))
        if fill == "ids":
            area.view(np.int64)[:] = np.resize(np.arange(8), area.size // 8)
        elif fill == "floats":
            area.view(np.float64)[:] = data.draw(
                st.sampled_from([300.0, np.nan, np.inf, -1.0, 1e308, 5e-324])
            )
        else:
            area[:] = np.frombuffer(data.draw(st.binary(min_size=64, max_size=64)) * 1024, np.uint8)
        specs = []
        for name in data.draw(
            st.lists(st.sampled_from(names[op]), min_size=1, max_size=4, unique=True)
        ):
            shape = data.draw(
                st.sampled_from(
                    [[0], [1], [8], [9], [1 << 13], [1 << 20], [8, 6], [0, 1 << 62], [1 << 62, 0]]
                )
            )
            dtype = (
                "<i8"
                if name == "ids"
                else data.draw(st.sampled_from(["<f8", "<f8", "<f8", "<i8", "<f4"]))
            )
            offset = data.draw(
                st.sampled_from([0, 64, 128, 4096, (1 << 16) - 64, 1 << 16, 3, -64, 1 << 40])
            )
            specs.append([name, dtype, shape, offset])
        params = (
            {"t": 0.0, "dt": 1e-3, "outputs": ["T_mean"]}
            if op == "step"
            else {"fields": ["T_mean"]}
            if op == "get"
            else {}
        )
        header = msgpack.packb(
            {"v": 1, "op": op, "req": next(req), "params": params, "arrays": specs}
        )
        store = handler.system.store
        before = [
            a.copy()
            for a in (
                store.ids,
                store.T,
                store.time,
                *(store.boundary(k) for k in store.boundary_names),
            )
        ]
        frames = handler.handle(b"dem", [header])
        handler.after_reply()
        reply = decode_reply([bytes(f) for f in frames], area=segment.reply_area)
        if not reply.ok:
            after = [
                store.ids,
                store.T,
                store.time,
                *(store.boundary(k) for k in store.boundary_names),
            ]
            for a, b in zip(before, after, strict=True):
                np.testing.assert_array_equal(a, b)

    run()


@pytest.mark.integration
def test_after_a_timeout_the_area_of_the_unanswered_request_is_never_written_again():
    """A server too slow for the client's timeout reads the request's arrays late: it must
    find them as sent, not the next request's (the client attaches a new segment)."""
    import threading

    import zmq
    from parscale.client import ClientTimeout
    from parscale.protocol.messages import PROTOCOL_VERSION

    n = 5000
    ctx = zmq.Context()
    router = ctx.socket(zmq.ROUTER)
    port = router.bind_to_random_port("tcp://127.0.0.1")
    seen: dict[float, np.ndarray] = {}

    def slow_server():
        segment = None
        while router.poll(1500):  # hello, attach, step A, attach, step B
            ident, *frames = router.recv_multipart()
            req = (
                decode_request(frames, area=None if segment is None else segment.request_area)
                if len(frames) > 1 or b"step" not in frames[0]
                else None
            )
            if req is None:  # a step: answer late, then read its arrays
                time.sleep(0.8)
                req = decode_request(frames, area=segment.request_area)
                seen[req.params["t"]] = req.arrays["T_fluid"].copy()
                params, arrays = (
                    {"methods": {}, "solve_time": 0.0},
                    {"T_mean": req.arrays["T_fluid"], "failed_ids": np.zeros(0, np.int64)},
                )
            elif req.op is Op.ATTACH:
                if segment is not None:
                    segment.close()
                p = req.params
                segment = Segment.open(p["path"], p["request_bytes"], p["reply_bytes"], 1 << 30)
                params, arrays = (
                    {"request_bytes": p["request_bytes"], "reply_bytes": p["reply_bytes"]},
                    {},
                )
            else:
                params, arrays = (
                    {
                        "server": "parscale",
                        "protocol": PROTOCOL_VERSION,
                        "scene": {},
                        "shared_memory": True,
                    },
                    {},
                )
            router.send_multipart(
                [
                    ident,
                    *encode_reply(
                        Reply(req.op, req.req, True, params, arrays),
                        segment.reply_area if arrays else None,
                    ),
                ]
            )
        segment.close()

    thread = threading.Thread(target=slow_server)
    thread.start()
    try:
        with Client(f"tcp://127.0.0.1:{port}", timeout=0.3, context=ctx) as c:
            ids = np.arange(n)
            with pytest.raises(ClientTimeout):
                c.step(0.0, 1e-3, ids, outputs=["T_mean"], T_fluid=np.full(n, 301.0))
            assert not c.shares_memory
            c.timeout = 5.0
            out = c.step(1.0, 1e-3, ids, outputs=["T_mean"], T_fluid=np.full(n, 302.0))
            assert c.shares_memory  # a new segment
            np.testing.assert_array_equal(out["T_mean"], 302.0)  # not the late reply
    finally:
        thread.join(10)
        router.close(0)
        ctx.term()
    np.testing.assert_array_equal(seen[0.0], 301.0)  # as sent, though read late
    np.testing.assert_array_equal(seen[1.0], 302.0)


@pytest.mark.integration
def test_a_coupled_mock_dem_run_is_the_same_through_shared_memory(tmp_path):
    """Two ranks x ~2500 particles of a touching lattice (contact heat flows), coupled
    every 4 DEM steps: the server's final profiles equal a framed run's bit for bit."""
    from parscale.client.coupling import Coupling
    from parscale.client.mock_dem import Box, MockDEM

    k, R, gap = 17, 1e-3, 1.98e-3
    grid = (np.arange(k) + 0.5) * gap
    x = np.stack(np.meshgrid(grid, grid, grid, indexing="ij"), -1).reshape(-1, 3)
    T0 = np.random.default_rng(2).uniform(300.0, 900.0, len(x))
    results = {}
    for share in (True, False):
        server = ServerProcess(tmp_path, nodes=8, name=f"server-{share}")
        try:
            dem = MockDEM(Box((k * gap,) * 3), dt=1e-5, density=2500.0, frozen=True)
            dem.insert(x, R, T=T0, conductivity=2.0, T_fluid=300.0, h_fluid=50.0)
            clients = [
                Client(server.address, shared_memory=share, name=f"rank{r}") for r in range(2)
            ]
            try:
                coupling = Coupling(dem, clients, couple_every=4)
                coupling.run(40)
                assert all(c.shares_memory == share for c in clients)
                assert np.abs(dem.Q_contact).max() > 0
                results[share] = clients[0].get(dem.ids, ["T_profile"])["T_profile"]
            finally:
                for c in clients:
                    c.close()
        finally:
            server.stop()
    np.testing.assert_array_equal(results[True], results[False])


class ThreadServer:
    """A real RequestHandler behind a ROUTER socket in a thread; ``delays[op]`` s of
    sleep before serving that op once (a server busy with others)."""

    def __init__(self, handler: RequestHandler) -> None:
        import threading

        import zmq

        self.handler, self.delays = handler, {}
        self.ctx = zmq.Context()
        self.router = self.ctx.socket(zmq.ROUTER)
        self.address = f"tcp://127.0.0.1:{self.router.bind_to_random_port('tcp://127.0.0.1')}"
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._serve)
        self.thread.start()

    def _serve(self) -> None:
        from parscale.protocol.codec import peek_header

        while not self.done.is_set():
            if self.router.poll(20):
                identity, *frames = self.router.recv_multipart()
                op, _ = peek_header(frames)
                if op in self.delays:
                    time.sleep(self.delays.pop(op))
                self.router.send_multipart([identity, *self.handler.handle(identity, frames)])
                self.handler.after_reply()

    def stop(self) -> None:
        self.done.set()
        self.thread.join(10)
        self.router.close(0)
        self.ctx.term()
        self.handler.segments.close()


@pytest.mark.integration
def test_after_a_timeout_small_requests_go_as_frames_and_the_server_unmaps():
    from parscale.client import ClientTimeout

    n = 5000
    server = ThreadServer(RequestHandler(make_system(6, n, T0=500.0)))
    try:
        with Client(server.address, timeout=0.3) as c:
            server.delays["step"] = 0.8
            with pytest.raises(ClientTimeout):
                c.step(0.0, 1e-3, np.arange(n), outputs=["T_mean"], T_fluid=900.0)
            c.timeout = 5.0
            got = c.get([1, 2], ["time"])["time"]  # frames: the step was applied
            np.testing.assert_allclose(got, 1e-3, rtol=1e-12)
            assert not c.shares_memory
            assert server.handler.segments.summary()["segments"] == 0  # (its detach)
    finally:
        server.stop()


@pytest.mark.integration
def test_an_attach_that_timed_out_leaves_no_segment_in_use():
    """The server mapped the new segment, the client never heard: both stop using either
    (before the fix the client wrote its ids to the old area, the server read the new
    one's zeros)."""
    from parscale.client import ClientTimeout
    from parscale.server.system import ParticleSystem

    from tests.support.scenes import make_scene

    n = 12_000
    server = ThreadServer(RequestHandler(ParticleSystem(make_scene(12))))
    ids = np.arange(n)
    T0 = np.linspace(300.0, 900.0, n)
    try:
        with Client(server.address, timeout=0.3) as c:
            c.add(ids, 1e-3, T0)  # shares 1 MiB + 1 MiB
            assert c.shares_memory
            c.get(ids, ["T_profile"])  # 1.15 MB: came as frames
            server.delays["attach"] = 0.8  # the larger segment's attach
            with pytest.raises(ClientTimeout):
                c.get(ids[[5, 9]], ["T_mean"])
            c.timeout = 5.0
            got = c.get(ids[[5, 9]], ["T_mean"])["T_mean"]
            np.testing.assert_allclose(got, T0[[5, 9]], rtol=1e-12)
            assert not c.shares_memory
            assert server.handler.segments.summary()["segments"] == 0
    finally:
        server.stop()
