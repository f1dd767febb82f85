"""The coupling server over real ZeroMQ sockets, each test on its own free loopback port."""

import os
import signal
import subprocess
import sys
import time

import msgpack
import numpy as np
import pytest
import zmq
from parscale.client import Client, ClientTimeout
from parscale.protocol.codec import decode_reply, encode_request
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.protocol.messages import Op, Request
from parscale.protocol.segment import SEGMENT_DIR
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem

from tests.support.server import ServerProcess

pytestmark = pytest.mark.integration

OUT = ["T_surface", "T_centre", "T_mean", "Q_surface"]


def fingerprint(client, ids):
    """Everything about the particles' state that a client can see."""
    got = client.get(ids, ["T_profile", "time", "Q_surface", "radius"])
    return {k: v.copy() for k, v in got.items()}


def test_round_trip_of_every_operation(server):
    with Client(server.address, timeout=10, name="tester") as c:
        assert c.server_info["server"] == "parscale" and c.scene["nodes"] == 12
        assert c.ping()["time"] > 0
        assert c.add([1, 2, 3], [1e-3, 2e-3, 3e-3], [400.0, 500.0, 600.0]) == 3
        out = c.step(0.0, 1e-2, [3, 1], T_fluid=[300.0, 350.0], h_fluid=50.0, outputs=OUT)
        assert set(out) == {*OUT, "failed_ids"} and out["failed_ids"].size == 0
        assert out["T_surface"][0] < 600.0 and out["T_surface"][1] < 400.0
        assert c.set([2], T_reset=[310.0]) == 1
        prof = c.get([2, 3], ["T_profile", "time"])
        assert prof["T_profile"].shape == (2, 12)
        np.testing.assert_array_equal(prof["T_profile"][0], 310.0)
        np.testing.assert_array_equal(prof["time"], [0.0, 1e-2])
        assert c.remove([1]) == 1
        s = c.stats()
        assert s["particles"] == 2 and s["steps"] == 1 and s["methods"] == {"exact": 2}
        assert {"solve_time", "transport_time", "socket_time"} <= set(s)
        c.shutdown()
    server.proc.wait(10)
    assert server.proc.returncode == 0
    assert "parscale server stopped" in server.log()


def test_results_identical_to_driving_the_core(server):
    rng = np.random.default_rng(7)
    ids = np.arange(40)
    radius = rng.uniform(5e-4, 3e-3, ids.size)
    direct = ParticleSystem(Scene.from_file(server.scene_path))
    direct.add(ids, radius, 700.0)
    with Client(server.address) as c:
        c.add(ids, radius, 700.0)
        t = 0.0
        for _ in range(20):
            bc = {"T_fluid": rng.uniform(300, 900, ids.size), "Q_contact": rng.normal(0, 0.01, 40)}
            remote = c.step(t, 1e-3, ids, outputs=OUT, **bc)
            local = direct.advance(ids, 1e-3, bc, outputs=OUT).outputs
            t += 1e-3
            for k in OUT:
                np.testing.assert_array_equal(remote[k], local[k])


def test_steps_and_reads_after_their_reply_are_identical_to_the_core(server):
    """Two radius classes: every reply of the exact step, and every profile another client
    reads right after it, equals the core's bit for bit; the fused modal step leaves no
    work past its reply (deferred_steps stays 0)."""
    rng = np.random.default_rng(9)
    ids = np.arange(60)
    radius = np.where(ids < 25, 1e-3, 2e-3)  # two blocks (classes interleaved: gathered)
    direct = ParticleSystem(Scene.from_file(server.scene_path))
    direct.add(ids, radius, 700.0)
    with Client(server.address) as c, Client(server.address) as other:
        c.add(ids, radius, 700.0)
        before = c.stats()["deferred_steps"]
        t = 0.0
        for k in range(12):
            bc = {"T_fluid": rng.uniform(300, 900, ids.size), "Q_contact": rng.normal(0, 0.01, 60)}
            remote = c.step(t, 1e-3, ids, outputs=OUT, **bc)
            local = direct.advance(ids, 1e-3, bc, outputs=OUT, defer=True).outputs
            t += 1e-3
            for name in OUT:
                np.testing.assert_array_equal(remote[name], local[name])
            if k % 3 == 0:  # another client reads right after the reply
                got = other.get(ids, ["T_profile", "time"])
                np.testing.assert_array_equal(
                    got["T_profile"], direct.outputs(ids, ["T_profile"])["T_profile"]
                )
                np.testing.assert_array_equal(got["T_profile"][:, -1], remote["T_surface"])
        s = c.stats()
    assert s["deferred_steps"] - before == 0


def test_clients_step_disjoint_sets_and_particles_migrate(server):
    """Two DEM 'ranks' step their own particles; ids 5..9 move from rank A to rank B."""
    ids = np.arange(20)
    direct = ParticleSystem(Scene.from_file(server.scene_path))
    direct.add(ids, 1e-3, 500.0)
    with Client(server.address, name="A") as a, Client(server.address, name="B") as b:
        a.add(ids, 1e-3, 500.0)
        own = {"A": np.arange(10), "B": np.arange(10, 20)}
        t = 0.0
        for step in range(30):
            if step == 15:  # migration: nothing to tell the server, B simply sends them now
                own = {"A": np.arange(5), "B": np.arange(5, 20)}
            for client, key in ((a, "A"), (b, "B")):
                client.step(t, 1e-3, own[key], T_fluid=900.0, outputs=["T_mean"])
            direct.advance(ids, 1e-3, {"T_fluid": 900.0})
            t += 1e-3
        got = a.get(ids, ["T_profile", "time"])
    np.testing.assert_allclose(got["time"], 30e-3, rtol=1e-12)  # every particle stepped 30x
    np.testing.assert_array_equal(got["T_profile"], direct.store.T)


def test_time_mismatch_is_refused_for_those_ids(server):
    with Client(server.address) as c:
        c.add([1, 2], 1e-3, 400.0)
        c.step(0.0, 1e-3, [1])
        before = fingerprint(c, [1, 2])
        with pytest.raises(ParscaleError) as info:
            c.step(0.0, 1e-3, [1, 2])
        assert info.value.code == ErrorCode.TIME_MISMATCH and info.value.ids == [1]
        after = fingerprint(c, [1, 2])
        for k in before:
            np.testing.assert_array_equal(before[k], after[k])


def raw_dealer(address):
    ctx = zmq.Context.instance()
    sock = ctx.socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(address)
    return sock


def recv(sock, timeout=5000):
    assert sock.poll(timeout), "no reply"
    return decode_reply(sock.recv_multipart())


def test_retried_request_is_answered_from_cache_not_applied_twice(server):
    with Client(server.address) as c:
        c.add([1], 1e-3, 400.0)
    sock = raw_dealer(server.address)
    hello = Request(Op.HELLO, 1, {"protocol": 1})
    sock.send_multipart(encode_request(hello))
    assert recv(sock).ok
    step = Request(
        Op.STEP, 2, {"t": 0.0, "dt": 1e-3, "outputs": ["T_mean", "time"]}, {"ids": np.array([1])}
    )
    frames = encode_request(step)
    sock.send_multipart(frames)
    assert sock.poll(5000)
    first_bytes = sock.recv_multipart()
    first = decode_reply(first_bytes)
    for _ in range(2):  # the retries after a "lost" reply
        sock.send_multipart(frames)
        assert sock.poll(5000)
        assert sock.recv_multipart() == first_bytes  # the cached bytes, not a recomputation
    assert first.ok and first.arrays["time"][0] == 1e-3
    # a refused request is cached too: its retry gets the same error, nothing changes
    wrong_t = encode_request(
        Request(Op.STEP, 3, {"t": 5.0, "dt": 1e-3, "outputs": []}, {"ids": np.array([1])})
    )
    sock.send_multipart(wrong_t)
    refused = sock.recv_multipart() if sock.poll(5000) else None
    sock.send_multipart(wrong_t)
    assert sock.poll(5000) and sock.recv_multipart() == refused
    assert decode_reply(refused).error.code == ErrorCode.TIME_MISMATCH
    with Client(server.address) as c:
        assert c.get([1], ["time"])["time"][0] == 1e-3  # applied once
        assert c.stats()["cache_hits"] == 3
    # the cache holds the last 8 replies per client: after 8 newer requests, a retry of
    # request 2 is a new request, and the time check refuses it (still applied once)
    for req in range(4, 12):
        sock.send_multipart(encode_request(Request(Op.PING, req)))
        assert recv(sock).ok
    sock.send_multipart(frames)
    late = recv(sock)
    assert not late.ok and late.error.code == ErrorCode.TIME_MISMATCH and late.error.ids == [1]
    with Client(server.address) as c:
        assert c.get([1], ["time"])["time"][0] == 1e-3
    sock.close()


HOSTILE = [
    [b"\xff\xfe garbage"],
    [b""],
    [],
    [msgpack.packb([1, 2, 3])],
    [
        msgpack.packb(
            {
                "v": 1,
                "op": "step",
                "req": 5,
                "params": {},
                "arrays": [["ids", "<i8", [2**40, 2**40]]],
            }
        ),
        b"\x00" * 16,
    ],
    [
        msgpack.packb(
            {"v": 1, "op": "add", "req": 6, "params": {}, "arrays": [["ids", ">c16", [1]]]}
        ),
        b"\x00" * 16,
    ],
    [
        msgpack.packb(
            {
                "v": 1,
                "op": "get",
                "req": 7,
                "params": {"fields": ["T_mean"]},
                "arrays": [["ids", "<i8", [3]]],
            }
        ),
        b"\x00" * 7,
    ],  # truncated
    [
        msgpack.packb(
            {
                "v": 1,
                "op": "get",
                "req": 8,
                "params": {"fields": ["T_mean"]},
                "arrays": [["ids", "<i8", [1]]],
            }
        )
    ],  # frame missing
    [msgpack.packb({"v": 99, "op": "ping", "req": 9, "params": {}, "arrays": []})],
    [msgpack.packb({"v": 1, "op": "explode", "req": 10, "params": {}, "arrays": []})],
    [
        msgpack.packb(
            {
                "v": 1,
                "op": "step",
                "req": 11,
                "params": {"t": 0.0, "dt": 1e-3, "outputs": ["T_mean"]},
                "arrays": [["ids", "<i8", [1]], ["T_fluid", "<f8", [1]]],
            }
        ),
        np.array([1], "<i8").tobytes(),
        np.array([np.nan]).tobytes(),
    ],
    [
        msgpack.packb(
            {
                "v": 1,
                "op": "step",
                "req": 12,
                "params": {"t": 0.0, "dt": 1e-3, "outputs": ["T_mean"]},
                "arrays": [["ids", "<i8", [2]], ["h_fluid", "<f8", [2]]],
            }
        ),
        np.array([1, 2], "<i8").tobytes(),
        np.array([1.0, -5.0]).tobytes(),
    ],
]


def test_hostile_messages_get_errors_and_change_nothing(server):
    with Client(server.address) as c:
        c.add([1, 2], 1e-3, 400.0)
        c.step(0.0, 1e-3, [1, 2])
        before = fingerprint(c, [1, 2])
    sock = raw_dealer(server.address)
    rng = np.random.default_rng(3)
    messages = HOSTILE + [
        [rng.bytes(int(rng.integers(1, 200))) for _ in range(rng.integers(1, 4))]
        for _ in range(200)
    ]
    answered = 0
    for frames in messages:
        if not frames:
            continue  # ZeroMQ cannot send an empty multipart message
        sock.send_multipart(frames)
        if sock.poll(2000):
            reply = decode_reply(sock.recv_multipart())
            assert not reply.ok and reply.error.code in ErrorCode.__members__.values()
            answered += 1
    assert answered >= len(HOSTILE) - 1
    assert server.alive()
    with Client(server.address) as c:
        after = fingerprint(c, [1, 2])
        assert c.stats()["particles"] == 2
    for k in before:
        np.testing.assert_array_equal(before[k], after[k])
    sock.close()


def test_named_error_codes_for_hostile_cases(server):
    sock = raw_dealer(server.address)
    codes = {}
    for frames in HOSTILE[4:]:
        sock.send_multipart(frames)
        reply = recv(sock)
        codes[reply.req] = (reply.error.code, reply.error.field, reply.error.ids)
    assert codes[5][0] == ErrorCode.TOO_LARGE
    assert codes[6][0] == ErrorCode.SHAPE_MISMATCH and codes[6][1] == "ids"
    assert codes[7][0] == ErrorCode.SHAPE_MISMATCH
    assert codes[9][0] == ErrorCode.VERSION_MISMATCH
    assert codes[10][0] == ErrorCode.UNKNOWN_OPERATION
    assert codes[11] == (ErrorCode.UNKNOWN_ID, "ids", [1]) or codes[11][0] == ErrorCode.UNKNOWN_ID
    sock.close()


def test_version_mismatch_is_refused_at_hello(server):
    sock = raw_dealer(server.address)
    sock.send_multipart(encode_request(Request(Op.HELLO, 1, {"protocol": 2})))
    reply = recv(sock)
    assert not reply.ok and reply.error.code == ErrorCode.VERSION_MISMATCH
    assert reply.error.field == "protocol"
    sock.close()


CLIENT_LOOP = """
import sys, numpy as np
from parscale.client import Client
c = Client(sys.argv[1])
ids = np.arange(100, 200)
c.add(ids, 1e-3, 600.0)
t = 0.0
print("ready", flush=True)
while True:
    c.step(t, 1e-3, ids, T_fluid=300.0)
    t += 1e-3
"""


def test_client_killed_mid_run_does_not_disturb_the_others(server):
    victim = subprocess.Popen(
        [sys.executable, "-c", CLIENT_LOOP, server.address], stdout=subprocess.PIPE, text=True
    )
    try:
        assert victim.stdout.readline().strip() == "ready"
        time.sleep(0.3)
        os.kill(victim.pid, signal.SIGKILL)
        victim.wait(5)
    finally:
        if victim.poll() is None:
            victim.kill()
    with Client(server.address, timeout=10) as c:
        c.add([1], 1e-3, 400.0)
        for k in range(10):
            c.step(k * 1e-3, 1e-3, [1])
        assert c.get([1], ["time"])["time"][0] == pytest.approx(1e-2)
        assert c.stats()["particles"] == 101
    assert server.alive()


def test_sigterm_stops_cleanly(server):
    server.proc.send_signal(signal.SIGTERM)
    assert server.proc.wait(10) == 0
    assert "parscale server stopped" in server.log()


def test_ipc_endpoint_and_ping_command(tmp_path):
    address = f"ipc://{tmp_path}/parscale.sock"
    srv = ServerProcess(tmp_path, bind=address)
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "parscale.server.cli", "ping", "--server", address],
            capture_output=True,
            text=True,
            timeout=20,
        )
        assert proc.returncode == 0 and "12 nodes (spectral)" in proc.stdout
        offered = "offered" if SEGMENT_DIR is not None else "off"  # (no /dev/shm: off)
        assert f"shared memory for clients on its machine: {offered}" in proc.stdout
    finally:
        srv.stop()
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "parscale.server.cli",
            "ping",
            "--server",
            address,
            "--timeout",
            "0.5",
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 1


def test_client_timeout_is_raised():
    ctx = zmq.Context()
    router = ctx.socket(zmq.ROUTER)  # a peer that never answers
    port = router.bind_to_random_port("tcp://127.0.0.1")
    with pytest.raises(ClientTimeout):
        Client(f"tcp://127.0.0.1:{port}", timeout=0.3, retries=1, context=ctx)
    router.close(0)
    ctx.term()


def test_stats_report_the_accuracy_ledger_of_auto(tmp_path):
    """A scene with solver.accuracy: the server's stats carry the target and the largest
    error bound its skipping and lumping has spent, within the target."""
    scene = """
[grid]
nodes = 8
[material]
density = 1000.0
heat_capacity = 300.0
conductivity = 1.0
emissivity = 0.5
[boundary]
h_fluid = 100.0
T_fluid = 600.0
T_radiation = 600.0
[solver]
accuracy = 0.1
"""
    server = ServerProcess(tmp_path, scene_toml=scene)
    try:
        with Client(server.address, timeout=10) as c:
            c.add(np.arange(6), [1e-5, 1e-5, 1e-5, 1e-5, 1e-5, 5e-3], 600.0)
            for k in range(5):
                c.step(k * 1e-3, 1e-3, np.arange(6), T_fluid=600.0 + k)
            acc = c.stats()["accuracy"]
        assert acc["target"] == 0.1 and 0.0 <= acc["bound_mean"] <= acc["bound_max"] <= 0.1
        assert acc["cheap"] >= 5
    finally:
        server.stop()


def test_a_spinning_server_serves_stops_and_sleeps_when_idle(tmp_path):
    """--spin 5: busy-polls 5 ms after each message, then blocks: a second without
    messages costs (almost) no CPU; SIGTERM stops it cleanly while it spins."""
    import os

    def cpu_seconds(pid: int) -> float:
        fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    srv = ServerProcess(tmp_path, extra=["--spin", "5"])
    try:
        with Client(srv.address) as c:
            c.add(np.arange(50), 1e-3, 500.0)
            t = 0.0
            for _ in range(20):
                out = c.step(t, 1e-3, np.arange(50), outputs=["T_mean"], T_fluid=300.0)
                t += 1e-3
            assert (out["T_mean"] < 500.0).all()
            time.sleep(0.3)
            before = cpu_seconds(srv.proc.pid)
            time.sleep(1.0)
            assert cpu_seconds(srv.proc.pid) - before < 0.2  # asleep, not spinning
            c.ping()  # and spinning again
        assert srv.stop() == 0
    finally:
        srv.stop()
    proc = subprocess.run(
        [sys.executable, "-m", "parscale.server.cli", "serve", "--spin", "-1"],
        capture_output=True,
        text=True,
        timeout=20,
    )
    assert proc.returncode == 2 and "--spin: expected milliseconds" in proc.stderr
