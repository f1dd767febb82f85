"""The wire protocol: round trips of every op, framing checks, hostile input, docs drift.

Everything here is bytes in, bytes out: no sockets. The README's generated blocks
(field table, op tables, worked example) are rebuilt from the code and compared
verbatim, so the protocol document cannot drift from the implementation.
"""

from __future__ import annotations

import ast
import json
import re
import tracemalloc
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from parscale.protocol import codec
from parscale.protocol.codec import (
    MAX_ERROR_IDS,
    MAX_HEADER_BYTES,
    WIRE_DTYPES,
    ZERO_COPY_BYTES,
    decode_reply,
    decode_request,
    encode_reply,
    encode_request,
    peek_header,
)
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.protocol.fields import BOUNDARY_FIELDS, OUTPUT_FIELDS
from parscale.protocol.messages import (
    OPS,
    PROTOCOL_VERSION,
    Op,
    OpSpec,
    Reply,
    Request,
    check_version,
    error_reply,
    validate_request,
)

PROTOCOL_DIR = Path(__file__).resolve().parent.parent / "protocol"
README = PROTOCOL_DIR / "README.md"
M = 5  # radial nodes in the samples


# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------


def wire(frames) -> list[bytes]:
    """What a socket delivers: every frame as its own bytes object."""
    return [bytes(f) for f in frames]


def header_frames(header: dict, *frames: bytes) -> list[bytes]:
    return [msgpack.packb(header, use_bin_type=True), *frames]


def good_header(**overrides) -> dict:
    h = {
        "v": PROTOCOL_VERSION,
        "op": "remove",
        "req": 3,
        "params": {},
        "arrays": [["ids", "<i8", [2]]],
    }
    h.update(overrides)
    return h


def raises(code: ErrorCode, fn, *args, field: str | None = ..., **kw) -> ParscaleError:
    with pytest.raises(ParscaleError) as info:
        fn(*args, **kw)
    err = info.value
    assert err.code == code, f"expected {code.name}, got {err!r}"
    if field is not ...:
        assert err.field == field, f"expected field {field!r}, got {err!r}"
    return err


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return (
        a.dtype == b.dtype
        and a.shape == b.shape
        and np.ascontiguousarray(a).tobytes() == np.ascontiguousarray(b).tobytes()
    )


IDS = np.array([7, 42, -3], dtype=np.int64)
PROFILE = np.linspace(300.0, 400.0, 3 * M).reshape(3, M)
BOUNDARY = {name: np.array([300.0, 1.5, -2.25]) + k for k, name in enumerate(BOUNDARY_FIELDS)}

REQUESTS: dict[Op, Request] = {
    Op.HELLO: Request(Op.HELLO, 0, {"protocol": PROTOCOL_VERSION, "client": "liggghts rank 3"}),
    Op.ADD: Request(
        Op.ADD, 1, {"time": 0.5}, {"ids": IDS, "radius": np.full(3, 1e-3), "T_initial": PROFILE}
    ),
    Op.REMOVE: Request(Op.REMOVE, 2, arrays={"ids": IDS}),
    Op.STEP: Request(
        Op.STEP, 3, {"t": 0.5, "dt": 1e-3, "outputs": list(OUTPUT_FIELDS)}, {"ids": IDS, **BOUNDARY}
    ),
    Op.GET: Request(Op.GET, 4, {"fields": ["T_profile", "time"]}, {"ids": IDS}),
    Op.SET: Request(Op.SET, 5, arrays={"ids": IDS, "T_reset": np.full(3, 310.0)}),
    Op.CHECKPOINT: Request(Op.CHECKPOINT, 8, {"name": "run.npz"}),
    Op.STATS: Request(Op.STATS, 6),
    Op.PING: Request(Op.PING, 7),
    Op.SHUTDOWN: Request(Op.SHUTDOWN, 2**63 - 1),
    Op.ATTACH: Request(
        Op.ATTACH,
        9,
        {
            "path": "/dev/shm/parscale-" + "0f" * 16,
            "request_bytes": 1 << 20,
            "reply_bytes": 1 << 21,
        },
    ),
    Op.DETACH: Request(Op.DETACH, 10),
}

OUTPUTS = {
    name: (PROFILE if f.shape == "n,M" else np.array([1.0, 2.0, 3.0]) * (k + 1))
    for k, (name, f) in enumerate(OUTPUT_FIELDS.items())
}

REPLIES: dict[Op, Reply] = {
    Op.HELLO: Reply(
        Op.HELLO,
        0,
        params={
            "server": "parscale",
            "protocol": PROTOCOL_VERSION,
            "scene": {"nodes": M, "boundary": {"kind": "flux"}},
        },
    ),
    Op.ADD: Reply(Op.ADD, 1, params={"n": 3}),
    Op.REMOVE: Reply(Op.REMOVE, 2, params={"n": 3}),
    Op.STEP: Reply(
        Op.STEP,
        3,
        params={"methods": {"exact": 2, "cvode": 1}, "solve_time": 1e-4},
        arrays={**OUTPUTS, "failed_ids": np.array([42], dtype=np.int64)},
    ),
    Op.GET: Reply(Op.GET, 4, arrays={"T_profile": PROFILE, "time": np.full(3, 0.5)}),
    Op.SET: Reply(Op.SET, 5, params={"n": 3}),
    Op.CHECKPOINT: Reply(
        Op.CHECKPOINT,
        8,
        params={"path": "/var/tmp/run.npz", "particles": 3, "bytes": 2048, "seconds": 0.01},
    ),
    Op.STATS: Reply(Op.STATS, 6, params={"particles": 3, "steps": 10, "methods": {}}),
    Op.PING: Reply(Op.PING, 7),
    Op.SHUTDOWN: Reply(Op.SHUTDOWN, 2**63 - 1),
    Op.ATTACH: Reply(Op.ATTACH, 9, params={"request_bytes": 1 << 20, "reply_bytes": 1 << 21}),
    Op.DETACH: Reply(Op.DETACH, 10),
}


# ---------------------------------------------------------------------------
# round trips
# ---------------------------------------------------------------------------


def test_samples_cover_every_op():
    assert set(REQUESTS) == set(Op) == set(REPLIES) == set(OPS)


@pytest.mark.parametrize("op", list(Op))
def test_request_round_trip(op):
    sent = REQUESTS[op]
    validate_request(sent)
    got = decode_request(wire(encode_request(sent)))
    assert (got.op, got.req, got.v, got.params) == (
        sent.op,
        sent.req,
        PROTOCOL_VERSION,
        sent.params,
    )
    assert list(got.arrays) == list(sent.arrays)
    for name, arr in sent.arrays.items():
        assert same_bits(got.arrays[name], arr), name
        assert not got.arrays[name].flags.writeable
    assert validate_request(got) is OPS[op]


@pytest.mark.parametrize("op", list(Op))
def test_reply_round_trip(op):
    sent = REPLIES[op]
    got = decode_reply(wire(encode_reply(sent)))
    assert (got.op, got.req, got.ok, got.error, got.params) == (
        op,
        sent.req,
        True,
        None,
        sent.params,
    )
    assert list(got.arrays) == list(sent.arrays)
    for name, arr in sent.arrays.items():
        assert same_bits(got.arrays[name], arr), name
    assert got.raise_for_error() is got


@pytest.mark.parametrize("code", list(ErrorCode))
def test_error_reply_round_trip(code):
    err = ParscaleError(code, "expected x, got y", "T_fluid", [4, 5])
    got = decode_reply(wire(encode_reply(error_reply(Op.STEP, 9, err))))
    assert not got.ok and got.op is Op.STEP and got.req == 9
    assert got.error.to_dict() == err.to_dict()
    with pytest.raises(ParscaleError) as info:
        got.raise_for_error()
    assert info.value.code == code


def test_error_reply_to_unreadable_request_and_unknown_op():
    got = decode_reply(encode_reply(error_reply("", -1, ParscaleError(ErrorCode.MALFORMED, "x"))))
    assert (got.op, got.req, got.error.field) == ("", -1, None)
    got = decode_reply(
        encode_reply(error_reply("stpe", 2, ParscaleError(ErrorCode.UNKNOWN_OPERATION, "x", "op")))
    )
    assert got.op == "stpe" and not isinstance(got.op, Op)


def test_error_ids_are_cut_to_the_limit():
    err = ParscaleError(ErrorCode.UNKNOWN_ID, "not held", "ids", np.arange(MAX_ERROR_IDS + 5))
    got = decode_reply(encode_reply(error_reply(Op.REMOVE, 1, err))).error
    assert got.ids == list(range(MAX_ERROR_IDS))
    assert f"of {MAX_ERROR_IDS + 5}" in got.message


@pytest.mark.parametrize("dtype", list(WIRE_DTYPES))
@pytest.mark.parametrize("shape", [(), (0,), (4,), (0, 5), (3, 0), (2, 3), (2, 3, 4), (0, 0, 0)])
def test_every_wire_dtype_and_shape(dtype, shape):
    rng = np.random.default_rng(0)
    arr = (rng.random(shape) * 100).astype(dtype)
    got = decode_request(wire(encode_request(Request(Op.PING, 0, arrays={"a": arr}))))
    assert got.arrays["a"].dtype.str == dtype
    assert same_bits(got.arrays["a"], arr)


@pytest.mark.parametrize("dtype", [">f8", ">f4", ">i8", ">i4"])
def test_big_endian_input_travels_little_endian(dtype):
    arr = np.array([1.5, -2.0, 3.25, 1e300 if "f8" in dtype else 7]).astype(dtype)
    frames = encode_request(Request(Op.PING, 0, arrays={"a": arr}))
    got = decode_request(wire(frames)).arrays["a"]
    assert got.dtype.str == dtype.replace(">", "<")
    np.testing.assert_array_equal(got, arr)
    assert bytes(frames[1]) == arr.astype(dtype.replace(">", "<")).tobytes()


@pytest.mark.parametrize(
    "view",
    [
        lambda a: a[::2],
        lambda a: a.T,
        lambda a: np.asfortranarray(a),
        lambda a: a[:, 1::3],
    ],
)
def test_non_contiguous_input(view):
    arr = view(np.arange(60.0).reshape(6, 10))
    got = decode_request(wire(encode_request(Request(Op.PING, 0, arrays={"a": arr}))))
    np.testing.assert_array_equal(got.arrays["a"], arr)
    assert got.arrays["a"].flags.c_contiguous


def test_large_arrays_are_zero_copy_small_ones_bytes():
    big = np.arange(ZERO_COPY_BYTES // 8, dtype=np.float64)
    small = np.arange(ZERO_COPY_BYTES // 8 - 1, dtype=np.float64)
    frames = encode_request(Request(Op.PING, 0, arrays={"big": big, "small": small}))
    assert isinstance(frames[0], bytes) and isinstance(frames[2], bytes)
    assert isinstance(frames[1], memoryview) and len(frames[1]) == big.nbytes
    assert np.shares_memory(np.frombuffer(frames[1], dtype=np.float64), big)
    decoded = decode_request(frames).arrays["big"]  # decoding a memoryview is zero-copy too
    assert np.shares_memory(decoded, big) and not decoded.flags.writeable


def test_decode_accepts_bytearray_and_memoryview_frames_read_only():
    frames = encode_request(REQUESTS[Op.REMOVE])
    got = decode_request([bytearray(frames[0]), memoryview(bytearray(frames[1]))])
    assert not got.arrays["ids"].flags.writeable
    np.testing.assert_array_equal(got.arrays["ids"], IDS)


def test_request_accepts_op_name_and_rejects_unknown():
    assert Request("step", 1).op is Op.STEP
    raises(ErrorCode.UNKNOWN_OPERATION, Request, "stpe", 1, field="op")


def test_numpy_scalars_in_params_are_unwrapped():
    reply = Reply(
        Op.STATS,
        1,
        params={
            "particles": np.int64(3),
            "t": np.float64(0.5),
            "ok": np.bool_(True),
            "shape": (1, 2),
        },
    )
    got = decode_reply(encode_reply(reply)).params
    assert got == {"particles": 3, "t": 0.5, "ok": True, "shape": [1, 2]}
    assert type(got["particles"]) is int


# ---------------------------------------------------------------------------
# encode refuses what cannot travel
# ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "value",
    [
        np.zeros(3, np.float16),
        np.zeros(3, np.complex128),
        np.zeros(3, np.int16),
        np.zeros(3, np.uint64),
        np.array([None, 1]),
        np.zeros(3, "U3"),
        np.zeros((1, 1, 1, 1)),
        [[1.0], [1.0, 2.0]],
    ],
)
def test_encode_refuses_arrays_that_cannot_travel(value):
    raises(
        ErrorCode.SHAPE_MISMATCH,
        encode_request,
        Request(Op.PING, 0, arrays={"bad": value}),
        field="bad",
    )


@pytest.mark.parametrize(
    "params, field",
    [
        ({"x": object()}, "x"),
        ({"x": b"raw"}, "x"),
        ({"x": {1: 2}}, "x"),
        ({"x": 2**64}, "x"),
        ({"x": [[[[[[[[[[1]]]]]]]]]]}, "x[0][0][0][0][0][0][0][0]"),
    ],
)
def test_encode_refuses_params_that_cannot_travel(params, field):
    raises(ErrorCode.INVALID_VALUE, encode_request, Request(Op.PING, 0, params), field=field)


@pytest.mark.parametrize("req", [-1, True, 1.0, "1", 2**64])
def test_encode_refuses_bad_request_ids(req):
    raises(ErrorCode.MALFORMED, encode_request, Request(Op.PING, req), field="req")


def test_encode_reply_needs_error_exactly_when_not_ok():
    raises(ErrorCode.MALFORMED, encode_reply, Reply(Op.PING, 0, ok=False), field="error")
    err = ParscaleError(ErrorCode.INTERNAL, "x")
    raises(ErrorCode.MALFORMED, encode_reply, Reply(Op.PING, 0, ok=True, error=err), field="error")
    raises(ErrorCode.MALFORMED, encode_reply, Reply(Op.PING, -1), field="req")


def test_encode_refuses_oversized_header():
    req = Request(Op.PING, 0, {"x": "a" * MAX_HEADER_BYTES})
    raises(ErrorCode.TOO_LARGE, encode_request, req, field="header")


# ---------------------------------------------------------------------------
# hostile input: framing is checked before content, every failure is a ParscaleError
# ---------------------------------------------------------------------------

IDS_FRAME = IDS[:2].tobytes()


@pytest.mark.parametrize("frames", [b"\x80", "abc", 5, None, [], (), {"a": 1}])
def test_not_a_list_of_frames(frames):
    raises(ErrorCode.MALFORMED, decode_request, frames)


@pytest.mark.parametrize("bad", ["text", 12, None, object(), [1, 2]])
def test_frame_not_bytes_like(bad):
    raises(ErrorCode.MALFORMED, decode_request, [bad])
    raises(ErrorCode.MALFORMED, decode_request, [header_frames(good_header())[0], bad])


@pytest.mark.parametrize(
    "header_bytes",
    [
        b"",
        b"\xc1",
        b"\x85\xa1v",
        b"\xff" * 10,
        msgpack.packb(good_header()) + b"\x00",
        b"\xc7\x01\x05a",  # extension type
        b"\x81\xc4\x01k\x01",  # bin map key
        b"\x91" * 5000 + b"\xc0",  # nested beyond msgpack's stack
        b"\xdd\xff\xff\xff\xff",  # array claiming 2**32 - 1 items
        b"\x81\xa1\xff\x01",  # invalid utf-8
    ],
)
def test_undecodable_header(header_bytes):
    raises(ErrorCode.MALFORMED, decode_request, [header_bytes], field="header")


@pytest.mark.parametrize("header", [[1, 2], 5, "step", None, 1.5, True])
def test_header_not_a_map(header):
    raises(ErrorCode.MALFORMED, decode_request, header_frames(header), field="header")


def test_header_too_long():
    frames = [b"\x00" * (MAX_HEADER_BYTES + 1)]
    raises(ErrorCode.TOO_LARGE, decode_request, frames, field="header")


@pytest.mark.parametrize(
    "key, value",
    [
        ("v", "1"),
        ("v", 1.0),
        ("v", True),
        ("v", None),
        ("v", [1]),
        ("op", 3),
        ("op", None),
        ("op", b""),
        ("op", ["step"]),
        ("req", "3"),
        ("req", -1),
        ("req", 1.0),
        ("req", True),
        ("req", None),
        ("params", [1]),
        ("params", "x"),
        ("arrays", {"ids": 1}),
        ("arrays", "ids"),
    ],
)
def test_header_wrong_types(key, value):
    frames = header_frames(good_header(**{key: value}), IDS_FRAME)
    raises(ErrorCode.MALFORMED, decode_request, frames, field=key)


@pytest.mark.parametrize("missing", ["v", "op", "req"])
def test_header_missing_key(missing):
    h = good_header()
    del h[missing]
    raises(ErrorCode.MALFORMED, decode_request, header_frames(h, IDS_FRAME), field=missing)


def test_header_unknown_key_and_defaults():
    raises(
        ErrorCode.MALFORMED,
        decode_request,
        header_frames(good_header(param={}), IDS_FRAME),
        field="param",
    )
    got = decode_request(header_frames({"v": 1, "op": "ping", "req": 0}))
    assert (got.params, got.arrays) == ({}, {})


@pytest.mark.parametrize(
    "params, field",
    [
        ({"x": b""}, "x"),
        ({"x": {"y": [b""]}}, "x.y[0]"),
        ({"x": [[[[[[[[[[1]]]]]]]]]]}, None),
    ],
)
def test_params_content_types(params, field):
    err = raises(
        ErrorCode.MALFORMED, decode_request, header_frames(good_header(params=params), IDS_FRAME)
    )
    if field is not None:
        assert err.field == field


@pytest.mark.parametrize(
    "entry",
    [
        "ids",
        ["ids", "<i8"],
        ["ids", "<i8", [2], 0],
        [1, "<i8", [2]],
        ["", "<i8", [2]],
        [None, "<i8", [2]],
    ],
)
def test_array_triple_malformed(entry):
    raises(
        ErrorCode.MALFORMED,
        decode_request,
        header_frames(good_header(arrays=[entry]), IDS_FRAME),
        field="arrays",
    )


def test_duplicate_array_names():
    h = good_header(arrays=[["ids", "<i8", [2]], ["ids", "<i8", [2]]])
    raises(ErrorCode.MALFORMED, decode_request, header_frames(h, IDS_FRAME, IDS_FRAME), field="ids")


@pytest.mark.parametrize(
    "dtype", [">f8", "<f2", "|O", "<c16", "float64", "f8", "<u8", "|V8", "<M8[s]", "", 8, None]
)
def test_dtype_outside_whitelist(dtype):
    h = good_header(arrays=[["ids", dtype, [2]]])
    err = raises(ErrorCode.SHAPE_MISMATCH, decode_request, header_frames(h, IDS_FRAME), field="ids")
    assert "<f8" in err.message and repr(dtype) in err.message


@pytest.mark.parametrize(
    "shape", [[-1], [2, -3], [1, 1, 1, 2], 2, "2", [2.0], [True, 2], None, [[2]]]
)
def test_bad_shape(shape):
    h = good_header(arrays=[["ids", "<i8", shape]])
    raises(ErrorCode.SHAPE_MISMATCH, decode_request, header_frames(h, IDS_FRAME), field="ids")


@pytest.mark.parametrize("shape", [[2**40, 2**40], [2**62, 2**62, 2**62], [2**64 - 1]])
def test_huge_declared_shape_refused_before_allocating(shape):
    h = good_header(arrays=[["ids", "<i8", shape]])
    frames = header_frames(h, IDS_FRAME)
    tracemalloc.start()
    try:
        err = raises(ErrorCode.TOO_LARGE, decode_request, frames, field="ids")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20
    assert str(np.prod(shape, dtype=object) * 8) in err.message


def test_max_bytes_counts_all_arrays():
    frames = encode_request(REQUESTS[Op.ADD])  # 3 * 8 + 3 * 8 + 3 * M * 8 bytes
    total = 48 + 24 * M
    decode_request(frames, max_bytes=total)
    err = raises(
        ErrorCode.TOO_LARGE, decode_request, frames, max_bytes=total - 1, field="T_initial"
    )
    assert str(total) in err.message
    raises(ErrorCode.TOO_LARGE, decode_reply, encode_reply(REPLIES[Op.STEP]), max_bytes=10)


def test_truncated_and_padded_frames():
    frames = wire(encode_request(REQUESTS[Op.ADD]))
    for name_index, name in ((1, "ids"), (3, "T_initial")):
        for cut in (frames[name_index][:-1], frames[name_index][:0], frames[name_index] + b"\0"):
            bad = list(frames)
            bad[name_index] = cut
            err = raises(ErrorCode.SHAPE_MISMATCH, decode_request, bad, field=name)
            assert f"expected {len(frames[name_index])} bytes" in err.message
            assert f"got {len(cut)}" in err.message


def test_extra_and_missing_frames():
    frames = wire(encode_request(REQUESTS[Op.STEP]))
    raises(ErrorCode.MALFORMED, decode_request, [*frames, b""], field="arrays")
    raises(ErrorCode.MALFORMED, decode_request, frames[:-1], field="arrays")
    raises(ErrorCode.MALFORMED, decode_request, frames[:1], field="arrays")
    raises(ErrorCode.MALFORMED, decode_request, header_frames(good_header(arrays=[]), IDS_FRAME))


def test_framing_is_checked_before_the_operation():
    h = good_header(op="no-such-op")
    raises(ErrorCode.MALFORMED, decode_request, header_frames(h))  # missing frame first
    err = raises(
        ErrorCode.UNKNOWN_OPERATION, decode_request, header_frames(h, IDS_FRAME), field="op"
    )
    assert "'no-such-op'" in err.message and "step" in err.message
    err = raises(
        ErrorCode.UNKNOWN_OPERATION,
        decode_request,
        header_frames(good_header(op="stpe"), IDS_FRAME),
    )
    assert "did you mean 'step'" in err.message


def test_version_is_returned_and_checked():
    frames = header_frames(good_header(v=2), IDS_FRAME)
    got = decode_request(frames)
    assert got.v == 2
    err = raises(ErrorCode.VERSION_MISMATCH, check_version, got.v, field="v")
    assert f"expected protocol version {PROTOCOL_VERSION}, got 2" in err.message
    check_version(PROTOCOL_VERSION)
    for bad in (True, 1.0, "1", None):
        raises(ErrorCode.VERSION_MISMATCH, check_version, bad)
    raises(ErrorCode.VERSION_MISMATCH, lambda: check_version(0, field="protocol"), field="protocol")


def test_foreign_version_that_does_not_parse_is_a_version_mismatch():
    frames = header_frames({"v": 2, "op": "step", "req": 1, "shiny": True})
    err = raises(ErrorCode.VERSION_MISMATCH, decode_request, frames, field="v")
    assert "shiny" in err.message
    frames = header_frames({"v": 2, "op": "checkpoint2", "req": 1})
    raises(ErrorCode.VERSION_MISMATCH, decode_request, frames)


@pytest.mark.parametrize(
    "header, field",
    [
        ({"v": 1, "op": "ping", "req": 0}, "ok"),
        ({"v": 1, "op": "ping", "req": 0, "ok": 1}, "ok"),
        ({"v": 1, "op": "ping", "req": -1, "ok": True}, "req"),
        ({"v": 1, "op": "ping", "req": -2, "ok": False, "error": {}}, "req"),
        ({"v": 1, "op": "ping", "req": 0, "ok": False}, "error"),
        ({"v": 1, "op": "ping", "req": 0, "ok": False, "error": "boom"}, "error"),
        ({"v": 1, "op": "ping", "req": 0, "ok": False, "error": {"code": 1}}, "error"),
        (
            {
                "v": 1,
                "op": "ping",
                "req": 0,
                "ok": True,
                "error": ParscaleError(ErrorCode.INTERNAL, "x").to_dict(),
            },
            "error",
        ),
        (
            {
                "v": 1,
                "op": "ping",
                "req": 0,
                "ok": False,
                "error": {**ParscaleError(ErrorCode.INTERNAL, "x").to_dict(), "code": "1"},
            },
            "error.code",
        ),
        (
            {
                "v": 1,
                "op": "ping",
                "req": 0,
                "ok": False,
                "error": {**ParscaleError(ErrorCode.INTERNAL, "x").to_dict(), "ids": [1.5]},
            },
            "error.ids",
        ),
        (
            {
                "v": 1,
                "op": "ping",
                "req": 0,
                "ok": False,
                "error": {**ParscaleError(ErrorCode.INTERNAL, "x").to_dict(), "field": 3},
            },
            "error.field",
        ),
    ],
)
def test_malformed_reply_headers(header, field):
    raises(ErrorCode.MALFORMED, decode_reply, header_frames(header), field=field)


def test_unknown_error_code_becomes_internal():
    error = {**ParscaleError(ErrorCode.INTERNAL, "x").to_dict(), "code": 555}
    got = decode_reply(header_frames({"v": 1, "op": "ping", "req": 0, "ok": False, "error": error}))
    assert got.error.code == ErrorCode.INTERNAL


def test_peek_header_never_raises():
    assert peek_header(encode_request(REQUESTS[Op.STEP])) == ("step", 3)
    assert peek_header(header_frames(good_header(op="zz", req=-4))) == ("zz", -1)
    for junk in ([b"\xc1"], [], None, b"abc", [object()], header_frames([1])):
        assert peek_header(junk) == ("", -1)


# hypothesis: whatever the bytes, decoding returns or raises ParscaleError


def _decodes_or_refuses(frames) -> None:
    for decode in (decode_request, decode_reply):
        try:
            decode(frames, max_bytes=1 << 16)
        except ParscaleError:
            pass


@settings(
    max_examples=300, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow]
)
@given(st.lists(st.binary(max_size=64), min_size=0, max_size=5))
def test_random_frames(frames):
    _decodes_or_refuses(frames)


_scalars = (
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=8)
    | st.binary(max_size=4)
)
_keys = st.text(max_size=6) | st.integers(-9, 9)
_values = st.recursive(
    _scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(_keys, inner, max_size=4),
    max_leaves=12,
)
_shapes = st.lists(st.integers(-2, 2**33) | st.floats(0, 4) | st.booleans(), max_size=4)
_triples = st.lists(
    st.tuples(
        st.sampled_from(["ids", "T_fluid", "", 3]),
        st.sampled_from([*WIRE_DTYPES, ">f8", "x", 1]),
        _shapes,
    ).map(list),
    max_size=3,
)
_headers = st.fixed_dictionaries(
    {},
    optional={
        "v": st.sampled_from([1, 1, 2, "1", True]),
        "op": st.sampled_from([*(o.value for o in Op), "x", 3]),
        "req": st.integers(-3, 2**64 - 1) | st.booleans(),
        "ok": st.booleans() | st.integers(0, 1),
        "params": _values,
        "arrays": _triples | _values,
        "error": _values,
        "extra": _values,
    },
)


@settings(
    max_examples=200, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow]
)
@given(_headers, st.lists(st.binary(max_size=48), max_size=4))
def test_random_headers(header, frames):
    _decodes_or_refuses([msgpack.packb(header, use_bin_type=True), *frames])


@settings(max_examples=300, deadline=None, database=None)
@given(st.sampled_from(list(Op)), st.data())
def test_mutated_valid_messages(op, data):
    frames = wire(encode_request(REQUESTS[op]))
    head = bytearray(frames[0])
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(head) - 1))
        head[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(head)))
    _decodes_or_refuses([bytes(head[:cut] if data.draw(st.booleans()) else head), *frames[1:]])


# ---------------------------------------------------------------------------
# validate_request against the op table
# ---------------------------------------------------------------------------


def test_op_table_shape():
    assert set(OPS) == set(Op) and all(isinstance(s, OpSpec) for s in OPS.values())
    assert all(o.value == o.name.lower() for o in Op)
    for op in (Op.STEP, Op.SET):
        assert [a.name for a in OPS[op].arrays] == ["ids", *BOUNDARY_FIELDS]
    assert set(OPS[Op.GET].params[0].choices) == set(OUTPUT_FIELDS)
    assert [a.name for a in OPS[Op.STEP].reply_arrays] == [*OUTPUT_FIELDS, "failed_ids"]
    profile = next(a for a in OPS[Op.GET].reply_arrays if a.name == "T_profile")
    assert profile.ndims == (2,)


def _with(op: Op, params=None, arrays=None, drop=()) -> Request:
    base = REQUESTS[op]
    p = {k: v for k, v in {**base.params, **(params or {})}.items() if k not in drop}
    a = {k: v for k, v in {**base.arrays, **(arrays or {})}.items() if k not in drop}
    return Request(op, base.req, p, a)


@pytest.mark.parametrize(
    "request_, code, field, text",
    [
        (_with(Op.STEP, drop=["dt"]), ErrorCode.MISSING_FIELD, "dt", "requires parameter"),
        (_with(Op.STEP, drop=["ids"]), ErrorCode.MISSING_FIELD, "ids", "requires array"),
        (_with(Op.HELLO, drop=["protocol"]), ErrorCode.MISSING_FIELD, "protocol", ""),
        (_with(Op.ADD, drop=["T_initial"]), ErrorCode.MISSING_FIELD, "T_initial", ""),
        (_with(Op.STEP, {"dtt": 1.0}), ErrorCode.UNKNOWN_FIELD, "dtt", "did you mean 'dt'"),
        (
            _with(Op.STEP, arrays={"T_fuild": np.ones(3)}),
            ErrorCode.UNKNOWN_FIELD,
            "T_fuild",
            "did you mean 'T_fluid'",
        ),
        (_with(Op.PING, {"x": 1}), ErrorCode.UNKNOWN_FIELD, "x", "expected: none"),
        (_with(Op.REMOVE, arrays={"T_reset": np.ones(3)}), ErrorCode.UNKNOWN_FIELD, "T_reset", ""),
        (_with(Op.STEP, {"t": "0"}), ErrorCode.INVALID_VALUE, "t", "expected float, got str"),
        (_with(Op.STEP, {"dt": True}), ErrorCode.INVALID_VALUE, "dt", "got bool"),
        (_with(Op.STEP, {"dt": float("nan")}), ErrorCode.INVALID_VALUE, "dt", "finite"),
        (_with(Op.STEP, {"t": float("inf")}), ErrorCode.INVALID_VALUE, "t", "finite"),
        (_with(Op.STEP, {"outputs": "T_mean"}), ErrorCode.INVALID_VALUE, "outputs", "list[str]"),
        (
            _with(Op.STEP, {"outputs": ["T_surf"]}),
            ErrorCode.UNKNOWN_FIELD,
            "outputs",
            "did you mean 'T_surface'",
        ),
        (
            _with(Op.GET, {"fields": ["T_mean", "T_mean"]}),
            ErrorCode.INVALID_VALUE,
            "fields",
            "T_mean repeated",
        ),
        (_with(Op.HELLO, {"protocol": 1.0}), ErrorCode.INVALID_VALUE, "protocol", "expected int"),
        (_with(Op.HELLO, {"client": 3}), ErrorCode.INVALID_VALUE, "client", "expected str"),
        (
            _with(Op.STEP, arrays={"ids": IDS.astype(np.float64)}),
            ErrorCode.SHAPE_MISMATCH,
            "ids",
            "expected dtype <i8 (int64), got <f8",
        ),
        (
            _with(Op.STEP, arrays={"ids": IDS.astype(np.int32)}),
            ErrorCode.SHAPE_MISMATCH,
            "ids",
            "got <i4",
        ),
        (
            _with(Op.STEP, arrays={"T_fluid": np.ones((3, 1))}),
            ErrorCode.SHAPE_MISMATCH,
            "T_fluid",
            "expected shape (n,), got (3, 1)",
        ),
        (
            _with(Op.ADD, arrays={"T_initial": np.ones((3, 2, 2))}),
            ErrorCode.SHAPE_MISMATCH,
            "T_initial",
            "(n,) or (n,M)",
        ),
        (
            _with(Op.ADD, arrays={"radius": [1.0, 2.0, 3.0]}),
            ErrorCode.SHAPE_MISMATCH,
            "radius",
            "expected an ndarray",
        ),
    ],
)
def test_validate_request_refusals(request_, code, field, text):
    err = raises(code, validate_request, request_, field=field)
    assert text in err.message


def test_validate_request_accepts_variants():
    validate_request(_with(Op.ADD, arrays={"T_initial": np.full(3, 300.0)}))
    validate_request(_with(Op.ADD, drop=["time"]))
    validate_request(_with(Op.HELLO, drop=["client"]))
    validate_request(_with(Op.STEP, {"t": 0, "outputs": []}, drop=list(BOUNDARY_FIELDS)))
    empty = {"ids": np.zeros(0, np.int64), "T_fluid": np.zeros(0)}
    validate_request(decode_request(encode_request(_with(Op.SET, arrays=empty, drop=["T_reset"]))))


# ---------------------------------------------------------------------------
# purity and docs drift
# ---------------------------------------------------------------------------


def test_protocol_package_is_pure():
    """No sockets, no ZeroMQ, no server: only the segment module maps files (os, mmap)."""
    allowed = {
        "__future__",
        "collections",
        "dataclasses",
        "difflib",
        "enum",
        "math",
        "typing",
        "msgpack",
        "numpy",
        "parscale",
    }
    allowed_in = {"segment.py": {"contextlib", "mmap", "os", "pathlib", "re", "secrets", "stat"}}
    for path in PROTOCOL_DIR.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = (
                [a.name for a in node.names]
                if isinstance(node, ast.Import)
                else [node.module or ""]
                if isinstance(node, ast.ImportFrom)
                else []
            )
            for name in names:
                assert name.split(".")[0] in allowed | allowed_in.get(path.name, set()), (
                    f"{path.name} imports {name}"
                )


def render_fields() -> str:
    rows = [
        "| name | direction | unit | shape | meaning | LIGGGHTS name |",
        "|---|---|---|---|---|---|",
    ]
    for direction, table in (
        ("client → server", BOUNDARY_FIELDS),
        ("server → client", OUTPUT_FIELDS),
    ):
        for f in table.values():
            shape = f"({f.shape})" if f.shape != "n" else "(n,)"
            rows.append(
                f"| `{f.name}` | {direction} | {f.unit} | {shape} | {f.doc} | {f.liggghts} |"
            )
    return "\n".join(rows)


def render_op(spec: OpSpec) -> str:
    def table(title, items, reply, is_array):
        if not items:
            return [f"*{title}:* none", ""]
        present = ("always", "if requested") if reply else ("yes", "no")
        head = (
            "| array | dtype | shape | {} | unit | meaning |"
            if is_array
            else "| key | type | {} | unit | meaning |"
        ).format("present" if reply else "required")
        rows = [f"*{title}:*", "", head, "|" + "---|" * (head.count("|") - 1)]
        for x in items:
            need = present[0] if x.required else present[1]
            if is_array:
                rows.append(
                    f"| `{x.name}` | `{x.dtype}` | {x.shape} | {need} | {x.unit} | {x.doc} |"
                )
            else:
                doc = x.doc + (f"; items from: {', '.join(x.choices)}" if x.choices else "")
                rows.append(f"| `{x.name}` | {x.kind.value} | {need} | {x.unit} | {doc} |")
        return [*rows, ""]

    out = [spec.doc, ""]
    out += table("request params", spec.params, False, False)
    out += table("request arrays", spec.arrays, False, True)
    out += table("reply params", spec.reply_params, True, False)
    out += table("reply arrays", spec.reply_arrays, True, True)
    return "\n".join(out).rstrip()


def _hexdump(data: bytes) -> str:
    return "\n".join(f"{i:04x}  {data[i : i + 16].hex(' ')}" for i in range(0, len(data), 16))


EXAMPLE_REQUEST = Request(
    Op.STEP,
    17,
    {"t": 0.0, "dt": 0.001, "outputs": ["T_surface"]},
    {
        "ids": np.array([7, 42], np.int64),
        "T_fluid": np.array([350.0, 350.0]),
        "h_fluid": np.array([25.0, 40.0]),
    },
)
EXAMPLE_REPLY = Reply(
    Op.STEP,
    17,
    params={"methods": {"exact": 2}, "solve_time": 0.00025},
    arrays={"T_surface": np.array([300.5, 301.25]), "failed_ids": np.zeros(0, np.int64)},
)


def render_example(message) -> str:
    encode = encode_request if isinstance(message, Request) else encode_reply
    frames = wire(encode(message))
    header = msgpack.unpackb(frames[0])
    names = ["header"] + [a[0] for a in header["arrays"]]
    out = ["```json", json.dumps(header), "```", "", "```text"]
    for i, (name, frame) in enumerate(zip(names, frames, strict=True)):
        out += [f"frame {i} ({name}, {len(frame)} bytes)", _hexdump(frame) or "(empty)", ""]
    out[-1] = "```"
    return "\n".join(out)


def generated_blocks() -> dict[str, str]:
    blocks = {
        "fields": render_fields(),
        "example-request": render_example(EXAMPLE_REQUEST),
        "example-reply": render_example(EXAMPLE_REPLY),
    }
    blocks.update({f"op:{op.value}": render_op(spec) for op, spec in OPS.items()})
    return blocks


def readme_blocks(text: str) -> dict[str, str]:
    pattern = re.compile(r"<!-- BEGIN GENERATED (\S+) -->\n(.*?)\n<!-- END GENERATED \1 -->", re.S)
    return {m.group(1): m.group(2) for m in pattern.finditer(text)}


def test_readme_generated_blocks_match_the_code():
    found = readme_blocks(README.read_text(encoding="utf-8"))
    for name, expected in generated_blocks().items():
        assert found.get(name) == expected, (
            f"protocol/README.md block {name!r} is out of date; replace it with:\n\n"
            f"<!-- BEGIN GENERATED {name} -->\n{expected}\n<!-- END GENERATED {name} -->"
        )
    assert set(found) == set(generated_blocks())


def test_readme_lists_every_field_with_its_unit():
    text = README.read_text(encoding="utf-8")
    for f in [*BOUNDARY_FIELDS.values(), *OUTPUT_FIELDS.values()]:
        assert re.search(rf"^\| `{f.name}` \|[^\n]*\| {re.escape(f.unit)} \|", text, re.M), f.name


def test_readme_lists_every_error_code_op_and_dtype():
    text = README.read_text(encoding="utf-8")
    for code in ErrorCode:
        assert re.search(rf"^\| {int(code)} \| `{code.name}` \|", text, re.M), code.name
    for op in Op:
        assert f"### `{op.value}`" in text, op.value
    for dtype in WIRE_DTYPES:  # a "|" inside a table cell is escaped in markdown
        assert f"| `{dtype.replace('|', chr(92) + '|')}` |" in text, dtype
    assert f"PROTOCOL_VERSION = {PROTOCOL_VERSION}" in text
    for constant in (
        "DEFAULT_MAX_BYTES",
        "MAX_HEADER_BYTES",
        "MAX_NDIM",
        "ZERO_COPY_BYTES",
        "MAX_ERROR_IDS",
        "MAX_ELEMENTS",
    ):
        assert f"{constant} = {getattr(codec, constant)}" in text, constant


if __name__ == "__main__":  # print the generated README blocks
    for block_name, block in generated_blocks().items():
        print(
            f"<!-- BEGIN GENERATED {block_name} -->\n{block}\n<!-- END GENERATED {block_name} -->\n"
        )
