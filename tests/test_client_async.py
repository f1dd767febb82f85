"""Client.step_start: send now, fetch the outputs later, over a real server."""

import threading

import numpy as np
import pytest
import zmq
from parscale.client import Client, ClientTimeout, ErrorCode, ParscaleError
from parscale.protocol.codec import decode_request, encode_reply
from parscale.protocol.messages import PROTOCOL_VERSION, Op, Reply

pytestmark = pytest.mark.integration

OUT = ["T_surface", "T_centre", "T_mean", "Q_surface"]


def test_started_steps_give_what_steps_give(server):
    """Alternating step_start/result and step on two equal particle sets: equal outputs;
    the caller's arrays changed right after sending do not change what was sent."""
    rng = np.random.default_rng(3)
    a, b = np.arange(50), np.arange(100, 150)
    with Client(server.address) as c:
        c.add(np.concatenate([a, b]), 1e-3, 600.0)
        t = 0.0
        for _ in range(6):
            T_fluid = rng.uniform(300.0, 900.0, 50)
            pending = c.step_start(t, 1e-3, a, outputs=OUT, T_fluid=T_fluid, Q_contact=0.01)
            sent = T_fluid.copy()
            T_fluid[:] = 1e6  # the DEM reuses its buffer at once
            started = pending.result()
            assert pending.done() and c.last_step_info["methods"]
            stepped = c.step(t, 1e-3, b, outputs=OUT, T_fluid=sent, Q_contact=0.01)
            for name in OUT:
                np.testing.assert_array_equal(started[name], stepped[name])
            assert started["failed_ids"].size == 0
            t += 1e-3
        got = c.get(np.concatenate([a, b]), ["time"])["time"]
    np.testing.assert_allclose(got, 6e-3, rtol=1e-12)


def test_another_request_receives_the_pending_step_first(server):
    with Client(server.address) as c:
        c.add([1, 2], 1e-3, 500.0)
        pending = c.step_start(0.0, 1e-3, [1, 2], outputs=["T_mean", "time"])
        got = c.get([1, 2], ["time"])  # the step was applied first
        np.testing.assert_allclose(got["time"], 1e-3)
        assert pending.done()
        np.testing.assert_allclose(pending.result()["time"], 1e-3)
        assert pending.result() is pending.result()  # fetched once


def test_a_refused_started_step_raises_at_result(server):
    with Client(server.address) as c:
        c.add([1], 1e-3, 500.0)
        pending = c.step_start(0.5, 1e-3, [1])  # wrong time
        assert c.ping()["time"] > 0  # the client goes on
        with pytest.raises(ParscaleError) as info:
            pending.result()
        assert info.value.code == ErrorCode.TIME_MISMATCH and info.value.ids == [1]


def test_a_started_step_times_out_at_result():
    ctx = zmq.Context()
    router = ctx.socket(zmq.ROUTER)  # answers hello, then nothing
    port = router.bind_to_random_port("tcp://127.0.0.1")

    def hello_only():
        ident, *frames = router.recv_multipart()
        req = decode_request(frames, 1 << 20)
        router.send_multipart(
            [
                ident,
                *encode_reply(
                    Reply(
                        Op.HELLO,
                        req.req,
                        True,
                        {"server": "parscale", "protocol": PROTOCOL_VERSION, "scene": {}},
                        {},
                    )
                ),
            ]
        )

    thread = threading.Thread(target=hello_only)
    thread.start()
    with Client(f"tcp://127.0.0.1:{port}", timeout=0.3, retries=1, context=ctx) as c:
        thread.join()
        pending = c.step_start(0.0, 1e-3, [1], T_fluid=300.0)
        assert not pending.done()
        with pytest.raises(ClientTimeout):
            pending.result()
    router.close(0)
    ctx.term()
