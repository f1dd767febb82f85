"""CVODE's warm continuation across coupling steps (server/integrators/cvode.py).

CVODE continues from its own history when a batch starts exactly where the last
solve ended and the boundary data change the right-hand side by less than a small
fraction of the tolerance; anything else starts cold. Checked here: it is used when
it should be and not otherwise, and it stays within the tolerance of the exact
propagator on the same semi-discrete system.
"""

import numpy as np
import pytest
from parscale.server.system import ParticleSystem

from tests.support.scenes import make_system

DT = 1e-3
N = 6


def drive(system, steps, boundary_of_step):
    ids = np.arange(N)
    warm = cold = 0
    for k in range(steps):
        report = system.advance(ids, DT, boundary_of_step(k)).report
        warm += report.counters.get("warm", 0)
        cold += report.counters.get("solves", 0) - report.counters.get("warm", 0)
    return warm, cold


def constant(k):
    return {"T_fluid": np.full(N, 300.0), "h_fluid": np.full(N, 100.0)}


def jumping(k):
    """T_fluid jumping by 40 K every step: far beyond the tolerance over a step."""
    return {"T_fluid": np.full(N, 300.0 + 40.0 * (k % 2)), "h_fluid": np.full(N, 100.0)}


def drifting(k):
    """T_fluid drifting by 1e-7 K per step: within a small part of the tolerance."""
    return {"T_fluid": np.full(N, 300.0 + 1e-7 * k), "h_fluid": np.full(N, 100.0)}


@pytest.mark.parametrize(
    ("boundary", "expect_warm"), [(constant, True), (drifting, True), (jumping, False)]
)
def test_continues_only_across_small_changes_and_stays_within_tolerance(boundary, expect_warm):
    rtol = 1e-6
    cv = make_system(20, N, integrator="cvode", rtol=rtol, atol=rtol)
    ex = make_system(20, N, integrator="exact")
    warm, cold = drive(cv, 200, boundary)
    drive(ex, 200, boundary)
    if expect_warm:
        # the first step is cold and steps past dt (a fresh start); with data that then
        # change, the second starts cold from the interpolated state, the rest are warm
        assert (warm, cold) == ((199, 1) if boundary is constant else (198, 2))
    else:
        assert warm == 0 and cold == 200
    err = np.abs(cv.store.T - ex.store.T).max()
    assert err < 200 * rtol * 800.0, err  # within rtol |T| per step
    if expect_warm:  # and far better than a cold restart
        assert err < 1e-3, err


def test_outside_changes_start_cold():
    """A reset, a resize, a different set of particles and a checkpoint break the chain."""
    system = make_system(20, N, integrator="cvode")
    ids = np.arange(N)

    def is_warm(step_ids=ids, **bc):
        data = {k: v[: step_ids.size] for k, v in constant(0).items()}
        return system.advance(step_ids, DT, {**data, **bc}).report.counters["warm"]

    assert is_warm() == 0 and is_warm() == 1
    assert is_warm(T_reset=np.full(N, 700.0)) == 0 and is_warm() == 1
    assert is_warm(radius=np.full(N, 4e-3)) == 0 and is_warm() == 1
    assert is_warm(ids[:3]) == 0 and is_warm(ids[3:]) == 0 and is_warm() == 0
    assert is_warm() == 1
    system.export_state()
    assert is_warm() == 0 and is_warm() == 1


def test_warm_is_cheaper_and_more_accurate_than_cold_restarts():
    """The point of it: one internal step per coupling step instead of a restart."""
    rtol = 1e-6
    ex = make_system(20, N, integrator="exact")
    drive(ex, 300, constant)
    results = {}
    for label in ("warm", "cold"):
        cv = make_system(20, N, integrator="cvode", rtol=rtol, atol=rtol)
        rhs = 0
        for k in range(300):
            if label == "cold":
                cv.integrator.export_memory()  # forget the history every step
            rhs += cv.advance(np.arange(N), DT, constant(k)).report.counters["rhs"]
        results[label] = (rhs, np.abs(cv.store.T - ex.store.T).max())
    (rhs_w, err_w), (rhs_c, err_c) = results["warm"], results["cold"]
    # steady data: CVODE steps past the coupling times with its own step size and
    # interpolates back (measured 65 vs 1896 rhs over 300 steps), within its tolerance
    assert 15 * rhs_w <= rhs_c, results  # measured 29x fewer right-hand sides
    assert err_w < 10 * rtol * 800.0, results
    assert 5 * err_w <= err_c, results  # measured 6.2e-4 vs 4.6e-3 K: 7.4x closer


def test_data_changing_after_a_steady_stretch_starts_cold_and_stays_accurate():
    """After unchanged data CVODE's own time may lie past the coupling time; the first
    step with new data must then start from the state it returned, not its history."""
    rtol = 1e-6
    cv = make_system(20, N, integrator="cvode", rtol=rtol, atol=rtol)
    ex = make_system(20, N, integrator="exact")
    ids = np.arange(N)
    data = [constant(0)] * 20 + [jumping(1)] + [constant(0)] * 5
    warm = []
    for bc in data:
        warm.append(cv.advance(ids, DT, bc).report.counters["warm"])
        ex.advance(ids, DT, bc)
    assert warm[0] == 0 and all(warm[1:20]) and warm[20] == 0 and warm[21] == 0
    # a few rtol |T| (measured 2.9e-3 K = 3.6 rtol |T|, most of it from the large steps
    # CVODE takes in the initial transient while the data are steady)
    assert np.abs(cv.store.T - ex.store.T).max() < 10 * rtol * 800.0


def test_the_unchanged_data_shortcut_only_where_the_constants_follow_the_data():
    """Review finding: porous step constants may depend on the start state (wet porosity,
    Knudsen and D(T) diffusivities, composition): there the jump is always checked."""
    from parscale.server.models.heat import HeatConduction

    from tests.test_drying import drying_scene
    from tests.test_porous import RICH, scene

    assert HeatConduction.constants_follow_state is False
    assert ParticleSystem(drying_scene(11)).model.constants_follow_state is True
    # RICH: Knudsen diffusion in 50 nm pores and a heat equation (T-dependent constants)
    assert ParticleSystem(scene(RICH)).model.constants_follow_state is True


def test_single_particle_mean_is_not_overwritten_by_the_next_step():
    """Review finding: the exact path's T_mean was a view of a reused buffer."""
    system = make_system(20, 1, integrator="exact")
    first = system.advance([0], DT, {"T_fluid": np.array([300.0])}, outputs=["T_mean"]).outputs[
        "T_mean"
    ]
    kept = first.copy()
    system.advance(
        [0], DT, {"T_fluid": np.array([900.0]), "h_fluid": np.array([100.0])}, outputs=["T_mean"]
    )
    np.testing.assert_array_equal(first, kept)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_a_batch_cvode_cannot_finish_fails_particle_by_particle(n):
    """Too few internal steps allowed: every particle fails alone, state and time kept."""
    from parscale.server.scene import Scene

    scene = Scene.from_dict(
        {
            "grid": {"nodes": 8},
            "material": {"density": 1000.0, "heat_capacity": 300.0, "conductivity": 1.0},
            "boundary": {"kind": "flux"},
            "solver": {"integrator": "cvode", "rtol": 1e-10, "atol": 1e-10, "max_steps": 10},
        }
    )
    system = ParticleSystem(scene)
    system.add(np.arange(n), 5e-3, 800.0)
    res = system.advance(
        np.arange(n), 100.0, {"T_fluid": np.full(n, 300.0), "h_fluid": np.full(n, 1e3)}
    )
    np.testing.assert_array_equal(res.failed_ids, np.arange(n))
    assert [m.split(":")[0] for m in res.report.messages] == [f"row {i}" for i in range(n)]
    np.testing.assert_array_equal(system.store.T, 800.0)
    np.testing.assert_array_equal(system.store.time, 0.0)
