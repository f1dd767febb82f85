"""ParticleSystem: validation names field and ids and changes nothing; corner cases."""

import numpy as np
import pytest
from conftest import make_system
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.server.integrators.base import BatchIntegrator, StepResult


def snapshot(system):
    s = system.store
    return (s.ids.copy(), s.T.copy(), s.time.copy(), s.Q_surface.copy(),
            {k: s.boundary(k).copy() for k in s.boundary_names})


def assert_unchanged(system, snap):
    ids, T, time, Q, bc = snap
    s = system.store
    np.testing.assert_array_equal(s.ids, ids)
    np.testing.assert_array_equal(s.T, T)
    np.testing.assert_array_equal(s.time, time)
    np.testing.assert_array_equal(s.Q_surface, Q)
    for k in bc:
        np.testing.assert_array_equal(s.boundary(k), bc[k])


@pytest.mark.parametrize("call, code, field, ids", [
    (lambda s: s.advance([0, 1, 2], 1e-3, {"T_fluid": [300.0, np.nan, 300.0]}),
     ErrorCode.INVALID_VALUE, "T_fluid", [1]),
    (lambda s: s.advance([0, 1, 2], 1e-3, {"h_fluid": [1.0, -2.0, -3.0]}),
     ErrorCode.INVALID_VALUE, "h_fluid", [1, 2]),
    (lambda s: s.advance([0, 1, 2], 1e-3, {"T_fluid": [300.0, 300.0]}),
     ErrorCode.SHAPE_MISMATCH, "T_fluid", []),
    (lambda s: s.advance([0, 7], 1e-3), ErrorCode.UNKNOWN_ID, "ids", [7]),
    (lambda s: s.advance([0, 0], 1e-3), ErrorCode.DUPLICATE_ID, "ids", [0]),
    (lambda s: s.advance([0], 1e-3, {"T_wall": 300.0}), ErrorCode.UNKNOWN_FIELD, "T_wall", []),
    (lambda s: s.advance([0], -1e-3), ErrorCode.INVALID_VALUE, "dt", []),
    (lambda s: s.advance([0], float("nan")), ErrorCode.INVALID_VALUE, "dt", []),
    (lambda s: s.advance([0], 1e-3, outputs=["T_max"]), ErrorCode.UNKNOWN_FIELD, "T_max", []),
    (lambda s: s.advance([0, 1], 1e-3, t=[1e-3, 0.5]), ErrorCode.TIME_MISMATCH, "t", [1]),
    (lambda s: s.advance([0], 1e-3, {"T_reset": 0.0}), ErrorCode.INVALID_VALUE, "T_reset", [0]),
    (lambda s: s.add([5, 6], [1e-3, -1e-3], 300.0), ErrorCode.INVALID_VALUE, "radius", [6]),
    (lambda s: s.add([5], 1e-3, np.inf), ErrorCode.INVALID_VALUE, "T_initial", [5]),
    (lambda s: s.add([2], 1e-3, 300.0), ErrorCode.DUPLICATE_ID, "ids", [2]),
    (lambda s: s.remove([1, 9]), ErrorCode.UNKNOWN_ID, "ids", [9]),
])
def test_bad_input_is_refused_and_changes_nothing(call, code, field, ids):
    system = make_system(8, n=3)
    system.advance([0, 1, 2], 1e-3, {"T_fluid": 350.0, "h_fluid": 20.0})
    snap = snapshot(system)
    with pytest.raises(ParscaleError) as info:
        call(system)
    err = info.value
    assert (err.code, err.field, err.ids) == (code, field, ids)
    assert field in str(err)
    assert_unchanged(system, snap)


def test_boundary_values_hold_and_reset_acts_once():
    system = make_system(8, n=2, T0=500.0)
    system.advance([0, 1], 1e-3, {"T_fluid": [300.0, 400.0], "h_fluid": 50.0})
    system.advance([1], 1e-3, {"T_reset": 320.0})
    assert system.store.boundary("T_fluid")[1] == 400.0
    np.testing.assert_allclose(system.store.time, [1e-3, 2e-3])
    T1 = system.store.T[1]
    assert np.all(T1 > 320.0 - 1e-9) and T1[-1] > 320.0 and np.all(T1 < 400.0)  # reset, then heated


def test_subset_steps_and_per_particle_time():
    system = make_system(8, n=4)
    system.advance([3, 1], 1e-3, {"h_fluid": 100.0, "T_fluid": 300.0})
    out = system.outputs([0, 1, 2, 3], ["time", "T_surface"])
    np.testing.assert_array_equal(out["time"], [0, 1e-3, 0, 1e-3])
    assert out["T_surface"][1] < 800.0 and out["T_surface"][0] == 800.0
    system.advance([1], 1e-3, t=1e-3)                       # matching time accepted


class FailOdd(BatchIntegrator):
    """Integrator that returns garbage for every other particle."""

    name = "fail-odd"

    def _step(self, T, radius, bc, dt):
        T_new = T - 1.0
        T_new[1::2] = np.nan
        return StepResult(T_new, np.zeros(T.shape[0]), np.ones(T.shape[0], bool))


def test_failed_particles_keep_their_state_and_time_while_others_advance():
    system = make_system(6, n=4, T0=500.0)
    system.integrator = FailOdd(system.model, system.scene.solver)
    res = system.advance(np.arange(4), 1e-3)
    np.testing.assert_array_equal(res.ok, [True, False, True, False])
    np.testing.assert_array_equal(res.failed_ids, [1, 3])
    np.testing.assert_array_equal(system.store.T[1], 500.0)
    np.testing.assert_array_equal(system.store.T[0], 499.0)
    np.testing.assert_array_equal(system.store.time, [1e-3, 0, 1e-3, 0])


def test_empty_batch_and_zero_dt():
    system = make_system(6, n=2)
    rep = system.integrator.advance(np.zeros((0, 6)), np.zeros(0), {}, 1e-3)
    assert rep.ok.size == 0
    T = system.store.T.copy()
    bc = {k: system.store.boundary(k) for k in system.store.boundary_names}
    rep = system.integrator.advance(T, system.store.radius, bc, 0.0)
    np.testing.assert_array_equal(T, system.store.T)


def test_auto_reports_its_choice():
    system = make_system(8, n=3)
    res = system.advance(np.arange(3), 1e-3, {"h_fluid": 10.0})
    assert res.report.method == "exact"
    # h per particle changing every step, many particles: building propagators does not pay
    n = 2000
    many = make_system(8, n=n)
    rng = np.random.default_rng(1)
    res = many.advance(np.arange(n), 1e-3, {"h_fluid": rng.uniform(1, 100, n)})
    assert res.report.method == "cvode"
    assert many.stats()["methods"] == {"cvode": n}
    assert make_system(8, emissivity=0.5).advance([0], 1e-3).report.method == "cvode"


def test_auto_builds_recurring_classes_for_continuous_radii():
    """300 distinct radii with steady h: CVODE for the first step, exact from then on."""
    rng = np.random.default_rng(5)
    n = 300
    system = make_system(8, n=n, radius=rng.uniform(5e-4, 2e-3, n), h_fluid=50.0)
    methods = [system.advance(np.arange(n), 1e-3).report.method for _ in range(4)]
    assert methods == ["cvode", "exact", "exact", "exact"]
