"""Faults against a real ``parscale serve`` process, each with the outcome that
protocol/README.md §9 ("Failure semantics") defines for it.

Clients that are killed or hung run as their own processes (WORKER below); the test
process watches their stdout, signals them, and checks the server's particle state
through a fresh client.
"""

import json
import os
import select
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zmq
from parscale.client import Client
from parscale.protocol.codec import decode_reply, encode_request
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.protocol.messages import Op, Request
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem

from tests.support.server import ServerProcess

pytestmark = pytest.mark.integration

DT = 1e-3

#: A DEM rank in its own process. mode "loop": make cfg["steps"] steps, then idle; mode
#: "stdin": one step per line read. Prints "sending t" before a step and "done t" (new
#: time), "error CODE" or "timeout" after it.
WORKER = r"""
import json, sys, time
import numpy as np
from parscale.client import Client, ClientTimeout, ParscaleError
cfg = json.loads(sys.argv[1])
c = Client(cfg["address"], timeout=cfg["timeout"], retries=cfg["retries"], name=cfg["name"])
ids = np.asarray(cfg["ids"], np.int64)
t = cfg["t"]
def step():
    global t
    print("sending", repr(t), flush=True)
    try:
        c.step(t, cfg["dt"], ids, T_fluid=350.0, outputs=["T_mean"])
    except ParscaleError as e:
        print("error", e.code.name, flush=True)
        return
    except ClientTimeout:
        print("timeout", flush=True)
        return
    t += cfg["dt"]
    print("done", repr(t), flush=True)
print("ready", flush=True)
if cfg["mode"] == "loop":
    for _ in range(cfg["steps"]):
        step()
    time.sleep(3600)
for _ in sys.stdin:
    step()
"""


def start_worker(address, ids, *, mode, name="worker", t=0.0, timeout=30.0, retries=0, steps=0):
    cfg = {
        "address": address,
        "ids": [int(i) for i in ids],
        "mode": mode,
        "name": name,
        "t": t,
        "dt": DT,
        "timeout": timeout,
        "retries": retries,
        "steps": steps,
    }
    proc = subprocess.Popen(
        [sys.executable, "-c", WORKER, json.dumps(cfg)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        bufsize=0,
    )
    assert read_line(proc, 20) == "ready"
    return proc


def read_line(proc, timeout=20.0) -> str:
    """The worker's next stdout line (unbuffered pipe, so select sees every byte)."""
    ready, _, _ = select.select([proc.stdout], [], [], timeout)
    assert ready, f"worker said nothing within {timeout} s"
    return proc.stdout.readline().decode().strip()


def command(proc, timeout=20.0) -> str:
    """Make a stdin-mode worker step once; return its outcome line."""
    proc.stdin.write(b"step\n")
    assert read_line(proc, timeout).startswith("sending")
    return read_line(proc, timeout)


def stop_worker(proc):
    if proc.poll() is None:
        proc.send_signal(signal.SIGCONT)
        proc.kill()
    proc.wait(10)


def state(client, ids):
    """Everything a client can see of the particles' state, as a copy."""
    got = client.get(ids, ["T_profile", "time", "Q_surface", "radius"])
    return {k: v.copy() for k, v in got.items()}


def assert_same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def client_names(client):
    return [c["name"] for c in client.stats()["clients"]]


# ---------------------------------------------------------------------------
# (a) a client killed while its step is in flight
# ---------------------------------------------------------------------------


@pytest.fixture
def slow_server(tmp_path):
    """A server whose steps of 20000 particles of 24 FV nodes take ~0.5 s."""
    srv = ServerProcess(tmp_path, nodes=24, scheme="fv")
    yield srv
    srv.stop()


@pytest.mark.parametrize("delay", [0.0, 0.05])
def test_client_killed_mid_step_is_applied_once_or_not_at_all(slow_server, delay):
    """SIGKILL of a DEM rank while its third step is in flight (delay 0: maybe not sent
    yet; 0.05 s: sent, and the server is still integrating 20000 particles)."""
    server = slow_server
    rng = np.random.default_rng(11)
    ids = np.arange(20_000)
    with Client(server.address, timeout=30) as c:
        c.add(ids, rng.uniform(5e-4, 3e-3, ids.size), 700.0)
    victim = start_worker(server.address, ids, mode="loop", name="victim", steps=3)
    try:
        while (line := read_line(victim)) != f"sending {2 * DT!r}":  # two steps acknowledged
            assert line.split()[0] in ("sending", "done"), line
        time.sleep(delay)
        os.kill(victim.pid, signal.SIGKILL)
        victim.wait(10)
    finally:
        stop_worker(victim)
    with Client(server.address, timeout=30) as c:
        times = c.get(ids, ["time"])["time"]
        # all or nothing, and at most once: every id at the same time, 2 or 3 steps done
        assert np.unique(times).size == 1
        t = float(times[0])
        assert t in (pytest.approx(2 * DT), pytest.approx(3 * DT))
        if delay > 0:  # the request had reached the server: applied exactly once
            assert t == pytest.approx(3 * DT)
        out = c.step(t, DT, ids, outputs=["time"])  # the survivors carry on from there
        np.testing.assert_allclose(out["time"], t + DT, rtol=1e-12)
        assert c.stats()["particles"] == ids.size
    assert server.alive()
    if delay > 0:  # the reply had nowhere to go: logged, dropped, the server went on
        deadline = time.monotonic() + 5
        while "gone before its reply" not in server.log() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert "gone before its reply" in server.log()


# ---------------------------------------------------------------------------
# (b) a client hung (SIGSTOP) past the heartbeat and client timeouts
# ---------------------------------------------------------------------------


def test_hung_client_is_dropped_and_works_again_after_sigcont(tmp_path):
    srv = ServerProcess(tmp_path, extra=["--heartbeat", "0.2", "--client-timeout", "1.0"])
    hung_ids, own_ids = np.arange(100, 110), np.arange(10)
    hung = None
    try:
        with Client(srv.address, timeout=10, name="other") as other:
            other.add(np.concatenate([own_ids, hung_ids]), 1e-3, 500.0)
            hung = start_worker(
                srv.address, hung_ids, mode="stdin", name="hung", timeout=5, retries=1
            )
            assert command(hung) == f"done {DT!r}"
            assert "hung" in client_names(other)
            hung.send_signal(signal.SIGSTOP)
            # the other client keeps the server busy (no idle poll) while the hung one
            # goes past its heartbeat timeout (1 s) and client timeout (1 s)
            t, start, dropped = 0.0, time.monotonic(), None
            while time.monotonic() - start < 15:
                for _ in range(20):
                    other.step(t, DT, own_ids, outputs=["T_mean"])
                    t += DT
                if "hung" not in client_names(other):
                    dropped = time.monotonic() - start
                    break
            assert dropped is not None, "the hung client was never dropped from the table"
            # the server counts the 1 s from the hung client's last request, which came
            # before the SIGSTOP that starts this clock (by its reply and a stats call)
            assert 1.0 - 0.2 <= dropped < 5.0
            assert "(hung) silent for" in srv.log()
            hung.send_signal(signal.SIGCONT)
            # defined outcome: its next request works, as a new client's (the DEALER
            # reconnects by itself; the step is applied once, at the right time) and at
            # the first attempt: well within the worker's 5 s timeout, so no retry
            start = time.monotonic()
            assert command(hung) == f"done {2 * DT!r}"
            assert time.monotonic() - start < 4.0
            np.testing.assert_allclose(other.get(hung_ids, ["time"])["time"], 2 * DT, rtol=1e-12)
            np.testing.assert_allclose(other.get(own_ids, ["time"])["time"], t, rtol=1e-12)
        assert srv.alive()
    finally:
        if hung is not None:
            stop_worker(hung)
        srv.stop()


# ---------------------------------------------------------------------------
# (c) a client reconnecting with a new DEALER socket
# ---------------------------------------------------------------------------


def _step_frames(req, ids, t=0.0):
    return encode_request(
        Request(Op.STEP, req, {"t": t, "dt": DT, "outputs": ["T_mean", "time"]}, {"ids": ids})
    )


def _send_and_lose_reply(client, frames):
    """Send raw frames on the client's socket; wait for the reply and 'lose' it."""
    client.socket.send_multipart(frames)
    assert client.socket.poll(10_000), "no reply"
    return client.socket.recv_multipart()


def test_retry_after_reconnect_with_stable_routing_id_is_answered_from_cache(server):
    ids = np.arange(5)
    with Client(server.address, timeout=10, routing_id=b"dem-job7-rank3") as c:
        c.add(ids, 1e-3, 400.0)
        frames = _step_frames(10**17, ids)
        lost = _send_and_lose_reply(c, frames)
        hits = c.stats()["cache_hits"]
        c.reconnect()  # a new DEALER, the same routing id
        c.socket.send_multipart(frames)  # the retry, same request id
        assert c.socket.poll(10_000)
        again = c.socket.recv_multipart()
        assert again == lost  # the cached reply, byte for byte
        assert decode_reply(again).ok
        np.testing.assert_allclose(c.get(ids, ["time"])["time"], DT, rtol=1e-12)  # once
        assert c.stats()["cache_hits"] == hits + 1
        out = c.step(DT, DT, ids, outputs=["time"])  # and the client goes on normally
        np.testing.assert_allclose(out["time"], 2 * DT, rtol=1e-12)


def test_retry_after_reconnect_without_routing_id_is_a_new_request(server):
    ids = np.arange(5)
    with Client(server.address, timeout=10) as c:
        c.add(ids, 1e-3, 400.0)
        frames = _step_frames(10**17, ids)
        assert decode_reply(_send_and_lose_reply(c, frames)).ok
        before = state(c, ids)
        c.reconnect()  # a new DEALER: a new routing id
        c.socket.send_multipart(frames)
        assert c.socket.poll(10_000)
        retry = decode_reply(c.socket.recv_multipart())
        # applied as a new request, and the time check stops the double step
        assert not retry.ok and retry.error.code == ErrorCode.TIME_MISMATCH
        assert retry.error.field == "t" and retry.error.ids == ids.tolist()
        assert_same(before, state(c, ids))
        np.testing.assert_allclose(before["time"], DT, rtol=1e-12)


def test_restarted_client_with_the_same_routing_id_gets_fresh_replies(server):
    """A DEM rank restarted under its stable routing id while the server still holds the
    old connection (half-open, or the old process hung): the new socket takes the id
    over, and its request ids do not collide with the old process's cached replies."""
    ids = np.arange(3)
    rid = b"dem-job7-rank0"
    old = Client(server.address, timeout=10, routing_id=rid)
    try:
        old.add(ids, 1e-3, 400.0)
        old.step(0.0, DT, ids)
        with Client(server.address, timeout=5, routing_id=rid) as new:  # old still open
            out = new.step(DT, DT, ids, outputs=["time", "T_mean"])
            np.testing.assert_allclose(out["time"], 2 * DT, rtol=1e-12)
            assert out["T_mean"].shape == (3,)
            assert new.stats()["cache_hits"] == 0
    finally:
        old.close()


# ---------------------------------------------------------------------------
# (d) two clients stepping the same particles in the same step
# ---------------------------------------------------------------------------


def test_two_clients_stepping_the_same_particles_one_wins(server):
    ids = np.arange(50)
    fluid = {"A": 900.0, "B": 310.0}  # tells from the state whose step was applied
    rounds = 25
    direct = ParticleSystem(Scene.from_file(server.scene_path))
    direct.add(ids, 1e-3, 500.0)
    outcome = {"A": [], "B": []}
    with Client(server.address, name="A") as a, Client(server.address, name="B") as b:
        a.add(ids, 1e-3, 500.0)
        barrier = threading.Barrier(2)

        def rank(client, key):
            for k in range(rounds):
                barrier.wait(10)
                try:
                    client.step(k * DT, DT, ids, T_fluid=fluid[key], outputs=["T_mean"])
                    outcome[key].append(None)
                except ParscaleError as err:
                    outcome[key].append(err)
                barrier.wait(10)

        threads = [
            threading.Thread(target=rank, args=(cl, key)) for cl, key in ((a, "A"), (b, "B"))
        ]
        for th in threads:
            th.start()
        for th in threads:
            th.join(60)
        for k in range(rounds):
            errors = [outcome[key][k] for key in "AB"]
            assert sum(e is None for e in errors) == 1, f"round {k}: {errors}"
            lost = next(e for e in errors if e is not None)
            assert lost.code == ErrorCode.TIME_MISMATCH and lost.ids == ids.tolist()
            winner = "A" if errors[0] is None else "B"
            direct.advance(ids, DT, {"T_fluid": fluid[winner]})
        got = a.get(ids, ["T_profile", "time"])
        np.testing.assert_allclose(got["time"], rounds * DT, rtol=1e-12)  # never twice
        np.testing.assert_array_equal(got["T_profile"], direct.store.T)  # winners only

        # overlapping, not equal, sets: the later request is refused as a whole
        a.step(rounds * DT, DT, ids[:30])
        with pytest.raises(ParscaleError) as info:
            b.step(rounds * DT, DT, ids[20:])
        assert info.value.code == ErrorCode.TIME_MISMATCH and info.value.ids == list(range(20, 30))
        times = a.get(ids, ["time"])["time"]
        np.testing.assert_allclose(times[:30], (rounds + 1) * DT, rtol=1e-12)
        np.testing.assert_allclose(times[30:], rounds * DT, rtol=1e-12)  # nothing of B's


# ---------------------------------------------------------------------------
# a client that stops reading its replies
# ---------------------------------------------------------------------------


def test_client_that_stops_reading_does_not_block_the_server(server):
    """A client pipelines thousands of requests and reads none of the replies: once its
    queue is full the server drops its replies (logged) instead of blocking on it."""
    ids = np.arange(200)
    with Client(server.address) as c:
        c.add(ids, 1e-3, 400.0)
    flood = zmq.Context.instance().socket(zmq.DEALER)
    flood.setsockopt(zmq.LINGER, 0)
    flood.connect(server.address)
    try:
        n = 6000
        for req in range(1, n + 1):
            flood.send_multipart(
                encode_request(Request(Op.GET, req, {"fields": ["T_profile"]}, {"ids": ids}))
            )
        time.sleep(1.0)
        with Client(server.address, timeout=5) as c:  # served while the flooder is stuck
            assert c.ping()
        deadline = time.monotonic() + 60
        while "not reading its replies" not in server.log() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert "not reading its replies" in server.log()
        received = 0  # drain what did arrive
        while flood.poll(1000):
            flood.recv_multipart()
            received += 1
        assert 0 < received < n
        flood.send_multipart(
            encode_request(Request(Op.GET, n, {"fields": ["T_profile"]}, {"ids": ids}))
        )
        assert flood.poll(5000)  # a retry gets the cached reply
        reply = decode_reply(flood.recv_multipart())
        assert reply.ok and reply.req == n and reply.arrays["T_profile"].shape == (200, 12)
    finally:
        flood.close()
    assert server.alive()


def test_the_service_loop_survives_a_handler_that_raises():
    """handle() never raises by design; should a bug make it, the message goes unanswered
    and the service keeps serving the next ones."""
    from parscale.client import ClientTimeout
    from parscale.server.handler import RequestHandler
    from parscale.server.service import Service, ServiceOptions

    from tests.support.scenes import make_system

    class Flaky(RequestHandler):
        def handle(self, identity, frames):
            if b"ping" in bytes(frames[0]) and not getattr(self, "raised", False):
                self.raised = True
                raise RuntimeError("a bug")
            return super().handle(identity, frames)

    service = Service(
        Flaky(make_system(6, 2)), ServiceOptions(bind="tcp://127.0.0.1:*", poll_interval=0.02)
    )
    thread = threading.Thread(target=service.serve_forever)
    thread.start()
    try:
        with Client(service.endpoint, timeout=0.5) as c:
            with pytest.raises(ClientTimeout):
                c.ping()  # the bug: no reply
            assert c.ping()["time"] > 0  # served again
            assert c.stats()["particles"] == 2
    finally:
        service.stop()
        thread.join(10)
    assert not thread.is_alive()
