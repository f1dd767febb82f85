"""Issue #26: exactly-once at any time magnitude; absurd values refused with field and ids."""

import numpy as np
import pytest
from parscale.client import Client, ErrorCode, ParscaleError
from parscale.protocol.fields import BOUNDARY_FIELDS, INITIAL_FIELDS
from parscale.server.checkpoint import Checkpointer
from parscale.server.clock import RESOLUTION

from tests.support.scenes import make_system
from tests.support.server import ServerProcess

pytestmark = pytest.mark.integration  # real servers over loopback sockets


def refused(call, *args, **kw) -> ParscaleError:
    with pytest.raises(ParscaleError) as info:
        call(*args, **kw)
    return info.value


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("inputs")
    server = ServerProcess(
        tmp,
        scene_toml="""
[grid]
nodes = 8
[material]
density = 1000.0
heat_capacity = 300.0
conductivity = 1.0
emissivity = 0.9
[boundary]
T_fluid = 300.0
h_fluid = 1.0
""",
    )
    with Client(server.address, timeout=10) as c:
        yield c
    server.stop()


def test_a_repeated_step_is_refused_at_large_times(served):
    """The probe: add at time 2000 s, two step(2000, 1e-6) calls both applied."""
    c = served
    c.add([1], 1e-3, [800.0], time=2000.0)
    c.step(2000.0, 1e-6, [1])
    err = refused(c.step, 2000.0, 1e-6, [1])
    assert err.code == ErrorCode.TIME_MISMATCH and err.field == "t" and err.ids == [1]
    assert c.get([1], ["time"])["time"][0] == 2000.0 + 1e-6
    c.step(2000.0 + 1e-6, 1e-6, [1])  # the next one is fine
    for k in range(2, 200):  # a k dt client stays matched
        c.step(2000.0 + k * 1e-6, 1e-6, [1])


def test_a_step_the_time_cannot_resolve_is_refused(served):
    """The probe: at time = 1e300 a particle's time never advanced."""
    c = served
    err = refused(c.add, [2], 1e-3, [800.0], time=1e300)
    assert err.code == ErrorCode.INVALID_VALUE and err.field == "time" and err.ids == [2]
    c.add([3], 1e-3, [800.0], time=1e11)
    err = refused(c.step, 1e11, 1e-6, [3])  # 1e-6 s is below 1e11's resolution
    assert err.code == ErrorCode.INVALID_VALUE and err.field == "dt" and err.ids == [3]
    dt = 2 * RESOLUTION * 1e11
    c.step(1e11, dt, [3])
    assert c.get([3], ["time"])["time"][0] == 1e11 + dt > 1e11


@pytest.mark.parametrize("dt", [5e-324, 1e-300, 0.0, -1e-3])
def test_dt_below_the_floor_is_refused(served, dt):
    err = refused(served.step, 0.0, dt, [])
    assert err.code == ErrorCode.INVALID_VALUE and err.field == "dt"


def test_absurd_temperatures_are_refused_with_field_and_ids(served):
    c = served
    err = refused(c.add, [10, 11], 1e-3, [800.0, 1e308])
    assert (err.code, err.field, err.ids) == (ErrorCode.INVALID_VALUE, "T_initial", [11])
    c.add([10, 11], 1e-3, 800.0)
    before = c.get([10, 11], ["energy", "T_profile"])
    for name, value in (
        ("T_reset", 1e308),
        ("T_fluid", 1e30),
        ("T_radiation", 1e5),
        ("h_fluid", 1e300),
        ("Q_contact", 1e300),
        ("q_source", -1e300),
    ):
        err = refused(c.step, 0.0, 1e-3, [10, 11], **{name: np.array([300.0, value])})
        assert (err.code, err.field, err.ids) == (ErrorCode.INVALID_VALUE, name, [11]), err
        assert "expected" in err.message
        err = refused(c.set, [10, 11], **{name: np.array([300.0, value])})
        assert err.field == name and err.ids == [11]
    after = c.get([10, 11], ["energy", "T_profile"])
    for k in before:  # nothing changed
        np.testing.assert_array_equal(before[k], after[k])
    assert np.isfinite(after["energy"]).all()


def test_every_boundary_field_and_initial_value_declares_bounds():
    for field in [*BOUNDARY_FIELDS.values(), *INITIAL_FIELDS.values()]:
        assert field.minimum is not None and field.maximum is not None, field.name
        assert field.minimum < field.maximum and field.bounds_text()
    assert BOUNDARY_FIELDS["T_fluid"].exclusive_minimum
    assert BOUNDARY_FIELDS["T_fluid"].bounds_text() == "0 < T_fluid <= 10000 K"


def test_an_empty_step_does_not_count_toward_checkpoint_every(tmp_path):
    from parscale.protocol.codec import decode_reply, encode_request
    from parscale.protocol.messages import Op, Request
    from parscale.server.handler import RequestHandler

    handler = RequestHandler(
        make_system(6, n=2), checkpointer=Checkpointer(tmp_path / "c.npz", every=2)
    )
    for req in range(1, 6):
        frames = encode_request(
            Request(
                Op.STEP, req, {"t": 0.0, "dt": 1e-3, "outputs": []}, {"ids": np.zeros(0, np.int64)}
            )
        )
        assert decode_reply(handler.handle(b"c", frames)).ok
        handler.after_reply()
    assert handler.checkpointer.since == 0 and not (tmp_path / "c.npz").exists()
