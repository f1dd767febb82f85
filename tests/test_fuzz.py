"""Fuzzing the server: every operation at the handler level, and a soak over a real socket.

Handler level (no sockets): hypothesis builds requests for every op from the op table,
valid or mutated (unknown, duplicate and negative ids; wrong lengths, dtypes and
dimensions; NaN, inf, negative, huge and tiny values; parameters of any msgpack type;
missing and unknown names; bad framing; foreign versions; reused request ids) and
sends the bytes to ``RequestHandler.handle``. Whatever comes in, the reply decodes,
echoes the request id, is ``ok`` or a structured error with a known code other than
INTERNAL, and a refused request leaves the particle state bit for bit unchanged.

Soak (real ``parscale serve``): at least 10,000 malformed or mutated messages,
pipelined over one DEALER; every one is answered with an error, and the state read
back with ``get`` is unchanged.
"""

from __future__ import annotations

import hashlib
import math
import time

import msgpack
import numpy as np
import pytest
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from parscale.client import Client
from parscale.protocol.codec import WIRE_DTYPES, decode_reply, decode_request, encode_request
from parscale.protocol.errors import ErrorCode
from parscale.protocol.fields import OUTPUT_FIELDS
from parscale.protocol.messages import OPS, Op, Request
from parscale.server.bindings import HeatBinding
from parscale.server.handler import RequestHandler
from parscale.server.system import ParticleSystem

from tests.support.scenes import make_scene
from tests.support.server import ServerProcess

NODES = 6
HELD = np.array([0, 7, 14, 21, 28, 35], np.int64)  # ids 0, 7, 14 at t = 1 ms, the rest at 0
READ_ONLY = {
    Op.HELLO,
    Op.GET,
    Op.STATS,
    Op.PING,
    Op.SHUTDOWN,
    Op.CHECKPOINT,
    Op.ATTACH,
    Op.DETACH,
}  # (attach and detach map and unmap memory, never particles)
# the ops that may change particle state when they succeed: add, remove, step, set
assert READ_ONLY | {Op.ADD, Op.REMOVE, Op.STEP, Op.SET} == set(Op)


def new_handler() -> RequestHandler:
    system = ParticleSystem(make_scene(NODES, T_fluid=300.0, h_fluid=50.0))
    system.add(HELD, np.linspace(5e-4, 3e-3, HELD.size), 500.0)
    system.advance(HELD[:3], 1e-3, {"T_fluid": 800.0})
    return RequestHandler(system, max_bytes=1 << 16)


def checksum(system: ParticleSystem) -> str:
    """Digest of every per-particle array of the store (ids, radius, time, T, Q_surface,
    held boundary values), in store order."""
    s = system.store
    h = hashlib.sha256(str(s.n).encode())
    for arr in (
        s.ids,
        s.radius,
        s.time,
        s.T,
        s.Q_surface,
        *(s.boundary(name) for name in s.boundary_names),
    ):
        h.update(np.ascontiguousarray(arr).tobytes())
    return h.hexdigest()


def wire(frames) -> list[bytes]:
    return [bytes(f) for f in frames]


# ---------------------------------------------------------------------------
# strategies
# ---------------------------------------------------------------------------
#
# Hypothesis shrinks integers towards 0 and draws the bounds often, so every "how
# likely" below is a choice from a list (near uniform): valid requests stay common
# enough that the success paths (add, step, set, remove) are exercised too.


def sometimes(p: float) -> st.SearchStrategy[bool]:
    """True with probability about ``p`` (in twentieths); the likely value comes first,
    where hypothesis shrinks to."""
    k = min(max(1, round(20 * p)), 19)
    choices = [True] * k + [False] * (20 - k)
    return st.sampled_from(choices if k >= 10 else choices[::-1])


_SPECIAL = [math.nan, math.inf, -math.inf, 0.0, -0.0, -1.0, 5e-324, 1e-300, 1e300, 1.7e308]
_any_float = st.sampled_from(_SPECIAL) | st.floats(allow_nan=True, allow_infinity=True)
_junk = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | _any_float | st.text(max_size=6),
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner, max_size=3)
    ),
    max_leaves=6,
)
_names = st.lists(st.sampled_from([*OUTPUT_FIELDS, "T_surf", "", "ids"]), max_size=5)

#: Plausible values per array (in range); the special floats are mixed in on purpose.
_ARRAY_VALUES = {
    "radius": st.floats(1e-4, 1e-2),
    "T_initial": st.floats(250.0, 1000.0),
    "T_fluid": st.floats(250.0, 1000.0),
    "h_fluid": st.floats(0.0, 1000.0),
    "Q_contact": st.floats(-1.0, 1.0),
    "Q_imposed": st.floats(-1.0, 1.0),
    "T_wall": st.floats(250.0, 1000.0),
    "T_radiation": st.floats(250.0, 1000.0),
    "q_source": st.floats(-1e6, 1e6),
    "T_reset": st.floats(250.0, 1000.0),
}


def _plausible_param(draw, name: str, times: list[float], checkpoint_dir) -> object:
    if name == "protocol":
        return draw(st.sampled_from([1] * 6 + [0, 2, -1, 2**63]))
    if name in ("t", "time"):
        if times and draw(sometimes(0.85)):
            return draw(st.sampled_from(times))
        return draw(st.sampled_from([0.0, 1e-3, 1e-3 + 1e-15, -1e-3, 1e300]) | _any_float)
    if name == "dt":
        return draw(
            st.floats(1e-6, 10.0)
            if draw(sometimes(0.9))
            else st.sampled_from(_SPECIAL) | st.integers(-2, 2)
        )
    if name in ("outputs", "fields"):
        return draw(
            st.lists(st.sampled_from(list(OUTPUT_FIELDS)), max_size=4, unique=True)
            if draw(sometimes(0.9))
            else _names
        )
    if name == "name":  # a checkpoint name (the handler has no checkpoint directory)
        return draw(
            st.sampled_from(
                [
                    "fuzz.npz",
                    "no/such/dir.npz",
                    "a\x00b.npz",
                    "..",
                    str(checkpoint_dir / "fuzz.npz"),
                ]
            )
        )
    return draw(st.text(max_size=10))


def _params(draw, op: Op, times: list[float], checkpoint_dir) -> dict:
    params = {}
    for p in OPS[op].params:
        if not draw(sometimes(0.95 if p.required else 0.5)):
            continue  # missing
        if draw(sometimes(0.08)):  # a value of any type
            junk = draw(_junk)
            params[p.name] = [junk] if p.name == "name" and isinstance(junk, str) else junk
        else:
            params[p.name] = _plausible_param(draw, p.name, times, checkpoint_dir)
    if draw(sometimes(0.1)):
        params[draw(st.sampled_from(["dtt", "bogus", "ids", "T_fluid"]))] = draw(_junk)
    return params


def _array_bytes(draw, name: str, dtype: str, shape: tuple[int, ...]) -> bytes:
    size = math.prod(shape)
    dt = np.dtype(dtype)
    if dt.kind == "f":
        plausible = _ARRAY_VALUES.get(name, st.floats(-1e3, 1e3))
        element = plausible if draw(sometimes(0.7)) else plausible | st.sampled_from(_SPECIAL)
        values = draw(st.lists(element, min_size=size, max_size=size))
        with np.errstate(over="ignore"):
            return np.array(values, np.float64).astype(dt).tobytes()
    if dt.kind == "b":
        return np.array(draw(st.lists(st.booleans(), min_size=size, max_size=size)), dt).tobytes()
    info = np.iinfo(dt)
    return np.array(
        draw(st.lists(st.integers(int(info.min), int(info.max)), min_size=size, max_size=size)), dt
    ).tobytes()


def _ids(draw, op: Op, system: ParticleSystem, n: int) -> tuple[np.ndarray, list[float]]:
    """``n`` ids: mostly held ones of one time (new ones for add), else unknown, negative,
    huge or repeated; and the times of the ids chosen (for a plausible ``t``)."""
    s = system.store
    held = [int(i) for i in s.ids]
    kind = draw(st.sampled_from(["plausible"] * 7 + ["any", "duplicates", "mixed-times"]))
    if op is Op.ADD and kind == "plausible":
        fresh = max(held, default=-1) + 1
        return np.arange(fresh, fresh + n, dtype=np.int64), []
    if kind == "plausible" and held:
        group = s.time == draw(st.sampled_from(sorted(set(s.time.tolist()))))
        pool = [int(i) for i in s.ids[group]]
        chosen = draw(st.permutations(pool))[:n]
    elif kind == "mixed-times" and held:
        chosen = draw(st.permutations(held))[:n]
    elif kind == "duplicates" and held:
        chosen = draw(st.lists(st.sampled_from(held), min_size=n, max_size=n))
    else:
        chosen = draw(
            st.lists(
                st.integers(-(2**63), 2**63 - 1)
                | st.integers(-3, 40)
                | st.sampled_from(held or [0]),
                min_size=n,
                max_size=n,
            )
        )
    ids = np.array(chosen, np.int64)
    times = sorted({float(t) for t in s.time[np.isin(s.ids, ids)]})
    return ids, times


def _arrays(draw, op: Op, system: ParticleSystem):
    """[(name, dtype, shape, frame bytes)] of one request, valid or not; the ids' times."""
    n = draw(st.integers(0, 5))
    out, times = [], []
    for a in OPS[op].arrays:
        if not draw(sometimes(0.95 if a.required else 0.25)):
            continue
        dtype = a.dtype if not draw(sometimes(0.1)) else draw(st.sampled_from(list(WIRE_DTYPES)))
        length = n if not draw(sometimes(0.15)) else max(0, n + draw(st.sampled_from([-1, 1, 3])))
        shape: tuple[int, ...] = (length,)
        if a.name == "T_initial" and draw(st.booleans()):
            shape = (length, NODES if draw(sometimes(0.8)) else NODES + 1)
        elif draw(sometimes(0.05)):
            shape = draw(st.sampled_from([(), (length, 1), (1, length, 1)]))
        if a.name == "ids" and dtype == "<i8" and shape == (length,):
            ids, times = _ids(draw, op, system, length)
            shape, frame = ids.shape, ids.tobytes()
        else:
            frame = _array_bytes(draw, a.name, dtype, shape)
        out.append((a.name, dtype, shape, frame))
    if draw(sometimes(0.1)):  # an undeclared array
        name = draw(st.sampled_from(["T_fuild", "bogus", "T_profile", "time"]))
        if name not in {x[0] for x in out}:
            out.append((name, "<f8", (n,), np.full(n, 300.0).tobytes()))
    return out, times


@st.composite
def messages(draw, op: Op, system: ParticleSystem, checkpoint_dir, reqs: list[int]):
    """(frames, req) of one request for ``op``, valid or mutated."""
    op_name = (
        op.value if not draw(sometimes(0.05)) else draw(st.sampled_from(["explode", "STEP", ""]))
    )
    req = draw(
        st.sampled_from(reqs) if reqs and draw(sometimes(0.15)) else st.integers(0, 2**64 - 1)
    )
    arrays, times = _arrays(draw, op, system)
    header = {
        "v": 1 if not draw(sometimes(0.05)) else draw(st.sampled_from([2, 0, "1", True])),
        "op": op_name,
        "req": req,
        "params": _params(draw, op, times, checkpoint_dir),
        "arrays": [[name, dtype, list(shape)] for name, dtype, shape, _ in arrays],
    }
    if draw(sometimes(0.05)):
        header["extra"] = 1
    frames = [msgpack.packb(header, use_bin_type=True), *(f for *_, f in arrays)]
    framing = draw(st.sampled_from(["none"] * 17 + ["drop", "add", "cut"]))
    if framing == "drop" and len(frames) > 1:
        frames.pop()  # a frame missing
    elif framing == "add":
        frames.append(b"\x00" * 8)  # one too many
    elif framing == "cut" and len(frames) > 1 and frames[-1]:
        frames[-1] = frames[-1][:-1]  # truncated
    return frames, req


# ---------------------------------------------------------------------------
# the property
# ---------------------------------------------------------------------------


def check_one(
    handler: RequestHandler, identity: bytes, frames: list[bytes], req: int, op: Op
) -> None:
    system = handler.system
    before, hits = checksum(system), handler.cache.hits
    out = handler.handle(identity, frames)  # never raises
    reply = decode_reply(wire(out))  # always decodable
    assert reply.req == req
    after = checksum(system)
    if not reply.ok:
        assert reply.error.code in ErrorCode.__members__.values()
        assert reply.error.code != ErrorCode.INTERNAL, reply.error
        assert after == before, f"refused ({reply.error}) but the state changed"
    from_cache = handler.cache.hits > hits  # a reused req: the earlier reply, whatever op
    if from_cache or op in READ_ONLY or reply.op not in (Op.ADD, Op.REMOVE, Op.STEP, Op.SET):
        assert after == before, "a cached reply or a read-only op changed the state"
    s = system.store
    assert np.isfinite(s.T).all() and (s.T > 0).all() and np.isfinite(s.time).all()
    if reply.ok and reply.op is Op.STEP and not from_cache:
        failed = set(reply.arrays["failed_ids"].tolist())
        assert failed <= set(decode_request(frames).arrays["ids"].tolist())


def test_checkpoint_path_with_a_nul_byte_is_refused_as_invalid(tmp_path):
    """Found by the fuzz below: such a path raised ValueError and escaped as INTERNAL."""
    handler = new_handler()
    frames = encode_request(Request(Op.CHECKPOINT, 1, {"name": "a\x00b.npz"}))
    reply = decode_reply(wire(handler.handle(b"\x00\x01", wire(frames))))
    assert reply.error.code == ErrorCode.INVALID_VALUE and reply.error.field == "name"


@pytest.fixture(scope="module")
def checkpoint_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz-checkpoints")


FUZZ = settings(
    max_examples=120,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


@pytest.mark.parametrize("op", list(Op), ids=lambda o: o.value)
@FUZZ
@given(data=st.data())
def test_every_operation_survives_mutated_requests(op, data, checkpoint_dir):
    handler = new_handler()
    reqs: list[int] = []
    for _ in range(data.draw(st.integers(1, 4))):
        frames, req = data.draw(messages(op, handler.system, checkpoint_dir, reqs))
        reqs.append(req)
        identity = data.draw(st.sampled_from([b"\x00\x01", b"\x00\x02"]))
        check_one(handler, identity, frames, req, op)


@FUZZ
@given(data=st.data())
def test_random_sequences_of_operations(data, checkpoint_dir):
    """Mixed ops against one server: a success changes the state the next request sees."""
    handler = new_handler()
    reqs: list[int] = []
    for _ in range(data.draw(st.integers(2, 8))):
        op = data.draw(st.sampled_from([o for o in Op if o is not Op.SHUTDOWN]))
        frames, req = data.draw(messages(op, handler.system, checkpoint_dir, reqs))
        reqs.append(req)
        check_one(handler, b"\x00\x01", frames, req, op)


# ---------------------------------------------------------------------------
# soak: a real server and >= 10,000 malformed or mutated messages
# ---------------------------------------------------------------------------

SOAK_MESSAGES = 12_000
SOAK_WINDOW = 200  # requests in flight at once: pipelined, under every HWM


def _templates(held: np.ndarray) -> list[list[bytes]]:
    """Valid-looking messages that can never change state: every step, add, remove and
    set carries ids the server does not hold, or a wrong time (the mutations then
    break them further)."""
    unknown = np.arange(10**12, 10**12 + 4)
    ok_ids = held[:4]
    reqs = [
        Request(
            Op.STEP,
            1,
            {"t": 123.0, "dt": 1e-3, "outputs": ["T_mean"]},
            {"ids": ok_ids, "T_fluid": np.full(4, 350.0)},
        ),
        Request(
            Op.STEP,
            1,
            {"t": 0.0, "dt": 1e-3, "outputs": ["T_surface"]},
            {"ids": unknown, "h_fluid": np.full(4, 10.0)},
        ),
        Request(Op.SET, 1, {}, {"ids": unknown, "T_reset": np.full(4, 400.0)}),
        Request(Op.REMOVE, 1, {}, {"ids": unknown}),
        Request(
            Op.ADD,
            1,
            {"time": 0.0},
            {
                "ids": np.concatenate([unknown[:2], held[:2]]),
                "radius": np.full(4, 1e-3),
                "T_initial": np.full(4, 300.0),
            },
        ),
        Request(Op.GET, 1, {"fields": ["T_profile", "time"]}, {"ids": unknown}),
        Request(
            Op.STEP,
            1,
            {"t": 0.0, "dt": 1e-3, "outputs": []},
            {"ids": held[20:24], "T_fluid": np.array([350.0, np.nan, 350.0, -np.inf])},
        ),
        Request(Op.HELLO, 1, {"protocol": 2}),
    ]
    return [wire(encode_request(r)) for r in reqs]


#: Every BIG_EVERY-th message declares 1.25 MB of arrays, beyond the server's 1 MB.
BIG_EVERY = 97
BIG = wire(
    encode_request(
        Request(
            Op.STEP,
            1,
            {"t": 0.0, "dt": 1e-3, "outputs": []},
            {"ids": np.arange(10**12, 10**12 + 2**17)},
        )
    )
)


def _mutate(rng: np.random.Generator, frames: list[bytes], req: int) -> list[bytes]:
    """One of: header bytes flipped, header cut, frame cut/padded/dropped/added, garbage,
    a random header, a header key changed, or nothing (the template's own defect: wrong
    time, unknown or held ids, NaN, foreign version). The request id is set first, so that each
    message has its own (the reply cache would otherwise answer some)."""
    header = msgpack.unpackb(frames[0])
    header["req"] = req
    kind = rng.integers(0, 10)  # 8, 9: as they are
    if kind == 6:  # a key of the header replaced
        key = rng.choice(["v", "op", "params", "arrays"])
        header[str(key)] = [None, 3.5, "x", [[1, 2, 3]], {"t": "0"}, -1][rng.integers(0, 6)]
    head = msgpack.packb(header, use_bin_type=True)
    rest = list(frames[1:])
    if kind == 0:  # bytes flipped (the req bytes kept)
        b = bytearray(head)
        for _ in range(rng.integers(1, 5)):
            i = int(rng.integers(0, len(b)))
            b[i] = int(rng.integers(0, 256))
        head = bytes(b)
    elif kind == 1:
        head = head[: int(rng.integers(0, len(head)))]
    elif kind == 2 and rest:
        i = int(rng.integers(0, len(rest)))
        rest[i] = (
            rest[i][: int(rng.integers(0, len(rest[i])))]
            if rng.integers(0, 2)
            else rest[i] + rng.bytes(int(rng.integers(1, 9)))
        )
    elif kind == 3 and rest:
        rest.pop(int(rng.integers(0, len(rest))))
    elif kind == 4:
        rest.append(rng.bytes(int(rng.integers(0, 16))))
    elif kind == 5:
        return [rng.bytes(int(rng.integers(1, 64))) for _ in range(rng.integers(1, 4))]
    elif kind == 7:  # a random, well-formed header
        head = msgpack.packb(
            {
                "v": 1,
                "op": str(rng.choice(["step", "get", "add", "zzz"])),
                "req": req,
                "params": {"t": float(rng.normal())},
                "arrays": [
                    [
                        "ids",
                        str(rng.choice(list(WIRE_DTYPES))),
                        [int(rng.choice([3, 2**10, 2**40]))],
                    ]
                ],
            }
        )
    return [head, *rest]


@pytest.mark.integration
def test_soak_malformed_messages_over_a_socket(tmp_path):  # ~6 s: not marked slow
    """>= 10,000 malformed or mutated messages, pipelined: every one is answered with a
    structured error; only messages beyond the transport limit are dropped (by ZeroMQ,
    which closes that connection); the particle state is unchanged afterwards."""
    server = ServerProcess(tmp_path, extra=["--max-message-mb", "1"])
    try:
        _soak(server)
    finally:
        server.stop()


def _soak(server):
    rng = np.random.default_rng(2024)
    held = np.arange(40)
    with Client(server.address, timeout=30) as c:
        c.add(held, np.linspace(5e-4, 3e-3, held.size), 500.0)
        c.step(0.0, 1e-3, held[:20], T_fluid=800.0)
        fields = [f for f in OUTPUT_FIELDS if f not in HeatBinding.missing_outputs]  # a heat scene
        before = {k: v.copy() for k, v in c.get(held, fields).items()}
    templates = _templates(held)
    ctx = zmq.Context.instance()
    sock = ctx.socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(server.address)
    sent = answered = unreadable = 0
    codes: dict[str, int] = {}
    ok_ops: dict[str, int] = {}
    start = time.perf_counter()
    try:
        while sent < SOAK_MESSAGES or sent > answered:
            while sent < SOAK_MESSAGES and sent - answered < SOAK_WINDOW:
                template = BIG if sent % BIG_EVERY == 0 else templates[sent % len(templates)]
                sock.send_multipart(_mutate(rng, template, 10_000 + sent))
                sent += 1
            if not sock.poll(10_000):
                break  # the rest were dropped
            reply = decode_reply(sock.recv_multipart())
            answered += 1
            unreadable += reply.req == -1
            if reply.ok:  # a mutation that made a valid read
                ok_ops[str(reply.op)] = ok_ops.get(str(reply.op), 0) + 1
            else:
                codes[reply.error.code.name] = codes.get(reply.error.code.name, 0) + 1
    finally:
        sock.close()
    # beyond the transport limit (--max-message-mb 1 -> 2 MB a frame): ZeroMQ drops the
    # message and the connection, the server never sees it and keeps serving
    big = ctx.socket(zmq.DEALER)
    big.setsockopt(zmq.LINGER, 0)
    big.connect(server.address)
    oversized = 3
    for req in range(oversized):
        big.send_multipart(
            encode_request(Request(Op.GET, req, {"fields": ["time"]}, {"ids": np.arange(2**19)}))
        )
    transport_drops = oversized - sum(
        1 for _ in iter(lambda: big.poll(2000), 0) if big.recv_multipart()
    )
    big.close()
    elapsed = time.perf_counter() - start
    print(
        f"soak: {sent} sent, {answered} answered ({unreadable} with req -1, ok: {ok_ops}), "
        f"{sent - answered} dropped; {oversized} oversized sent, {transport_drops} dropped by "
        f"the transport; {elapsed:.1f} s; errors {codes}"
    )
    assert sent >= 10_000
    assert answered == sent  # no drops below the transport limit
    assert sum(codes.values()) + sum(ok_ops.values()) == answered
    assert set(ok_ops) <= {"hello", "get", "stats", "ping"}  # read-only, and rare
    assert sum(ok_ops.values()) < answered / 1000
    assert "INTERNAL" not in codes
    for code in (
        "MALFORMED",
        "SHAPE_MISMATCH",
        "TIME_MISMATCH",
        "UNKNOWN_ID",
        "DUPLICATE_ID",
        "VERSION_MISMATCH",
        "INVALID_VALUE",
        "TOO_LARGE",
        "UNKNOWN_OPERATION",
        "MISSING_FIELD",
        "UNKNOWN_FIELD",
    ):
        assert codes.get(code, 0) > 0, (code, codes)  # every category the mutations aim at
    assert 0 < unreadable < answered
    assert transport_drops == oversized
    assert server.alive()
    with Client(server.address, timeout=30) as c:
        after = c.get(held, fields)
        assert c.stats()["particles"] == held.size
    for k in fields:
        np.testing.assert_array_equal(before[k], after[k], err_msg=k)
