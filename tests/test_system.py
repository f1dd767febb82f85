"""ParticleSystem: validation names field and ids and changes nothing; corner cases."""

import numpy as np
import pytest
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.server.integrators.base import BatchIntegrator, StepResult

from tests.support.scenes import make_system


def snapshot(system):
    s = system.store
    return (
        s.ids.copy(),
        s.T.copy(),
        s.time.copy(),
        s.Q_surface.copy(),
        {k: s.boundary(k).copy() for k in s.boundary_names},
    )


def assert_unchanged(system, snap):
    ids, T, time, Q, bc = snap
    s = system.store
    np.testing.assert_array_equal(s.ids, ids)
    np.testing.assert_array_equal(s.T, T)
    np.testing.assert_array_equal(s.time, time)
    np.testing.assert_array_equal(s.Q_surface, Q)
    for k in bc:
        np.testing.assert_array_equal(s.boundary(k), bc[k])


@pytest.mark.parametrize(
    "call, code, field, ids",
    [
        (
            lambda s: s.advance([0, 1, 2], 1e-3, {"T_fluid": [300.0, np.nan, 300.0]}),
            ErrorCode.INVALID_VALUE,
            "T_fluid",
            [1],
        ),
        (
            lambda s: s.advance([0, 1, 2], 1e-3, {"h_fluid": [1.0, -2.0, -3.0]}),
            ErrorCode.INVALID_VALUE,
            "h_fluid",
            [1, 2],
        ),
        (
            lambda s: s.advance([0, 1, 2], 1e-3, {"T_fluid": [300.0, 300.0]}),
            ErrorCode.SHAPE_MISMATCH,
            "T_fluid",
            [],
        ),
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
    ],
)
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
    system.advance([1], 1e-3, t=1e-3)  # matching time accepted


class FailOdd(BatchIntegrator):
    """Integrator that returns garbage for every other particle."""

    name = "fail-odd"

    def _step(self, T, radius, bc, dt, ctx):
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
    # h per particle changing every step, many particles: building propagators does not
    # pay; ros2 integrates them (CVODE those whose step spans many diffusion times)
    n = 2000
    many = make_system(8, n=n)
    rng = np.random.default_rng(1)
    res = many.advance(np.arange(n), 1e-3, {"h_fluid": rng.uniform(1, 100, n)})
    assert res.report.method == "ros2"
    assert many.stats()["methods"] == {"ros2": n}
    tiny = make_system(8, n=n, radius=1e-5)  # dt = 33 diffusion times
    res = tiny.advance(np.arange(n), 1e-3, {"h_fluid": rng.uniform(1, 100, n)})
    assert res.report.method == "cvode"
    assert make_system(8, emissivity=0.5).advance([0], 1e-3).report.method == "ros2"


def test_auto_builds_recurring_classes_for_continuous_radii():
    """300 distinct radii with steady h: ros2 for the first step, exact from then on."""
    rng = np.random.default_rng(5)
    n = 300
    system = make_system(8, n=n, radius=rng.uniform(5e-4, 2e-3, n), h_fluid=50.0)
    methods = [system.advance(np.arange(n), 1e-3).report.method for _ in range(4)]
    assert methods == ["ros2", "exact", "exact", "exact"]


@pytest.mark.parametrize("order", ["C", "F"])
def test_node_spread_of_few_and_many_rows(order):
    """auto's node spread (max - min over the nodes) of some rows: gathered for few rows,
    reduced over the whole state for many; the same numbers either way."""
    from parscale.server.integrators.auto import node_spread

    rng = np.random.default_rng(2)
    T = np.asarray(rng.uniform(300.0, 900.0, (400, 12)), order=order)
    for rows in (np.array([3, 17, 250]), np.arange(0, 400, 2), slice(10, 20), slice(0, 300)):
        expected = T[rows].max(axis=1) - T[rows].min(axis=1)
        np.testing.assert_array_equal(node_spread(T, rows), expected)


def test_auto_with_an_accuracy_target_builds_recurring_classes_too():
    """The same with solver.accuracy and half the particles small enough to lump: the first
    step lumps them and resolves the others without an exact path; the classes recur, so
    from the next step on everyone takes the exact path (the resolved sub-batch's classes
    do not count as the step's)."""
    from parscale.server.scene import Scene
    from parscale.server.system import ParticleSystem

    rng = np.random.default_rng(5)
    n = 300
    radius = np.concatenate([rng.uniform(1e-4, 2e-4, n // 2), rng.uniform(3e-3, 5e-3, n // 2)])
    system = ParticleSystem(
        Scene.from_dict(
            {
                "grid": {"nodes": 8},
                "boundary": {"h_fluid": 10.0, "T_fluid": 300.0},
                "material": {"density": 1000.0, "heat_capacity": 300.0, "conductivity": 1.0},
                "solver": {"accuracy": 0.05},
            }
        )
    )
    system.add(np.arange(n), radius, 305.0)
    methods = [system.advance(np.arange(n), 1e-3).report.methods for _ in range(3)]
    assert methods[0] == {"lumped": n // 2, "ros2": n // 2}
    assert methods[1:] == [{"exact": n}] * 2


def test_auto_lumps_particles_within_the_accuracy_target_and_stays_within_it():
    """Three quarters of the particles at tiny Biot number take the lumped model; every output
    stays within solver.accuracy of the fully resolved run, with data changing every step."""
    from parscale.server.scene import Scene
    from parscale.server.system import ParticleSystem

    rng = np.random.default_rng(9)
    n = 40
    radius = np.where(np.arange(n) % 4 != 0, 2e-4, 5e-3)  # Bi 2e-4 and 5e-3 at h = 1
    T0 = rng.uniform(300, 900, n)

    def system(integrator, accuracy=None):
        data = {
            "grid": {"nodes": 16},
            "material": {"density": 1000.0, "heat_capacity": 300.0, "conductivity": 1.0},
            "boundary": {"h_fluid": 1.0},
            "solver": {"integrator": integrator, **({"accuracy": accuracy} if accuracy else {})},
        }
        s = ParticleSystem(Scene.from_dict(data))
        s.add(np.arange(n), radius, T0)
        return s

    target = 0.1
    mixed, resolved = system("auto", target), system("exact")
    names = ["T_surface", "T_centre", "T_mean", "energy"]
    lumped_steps = 0
    for _ in range(100):  # h per particle, new every step: no exact path, so auto looks
        bc = {
            "T_fluid": rng.uniform(300, 900, n),
            "Q_contact": rng.normal(0, 1e-6, n),
            "h_fluid": rng.uniform(0.8, 1.2, n),
        }
        a = mixed.advance(np.arange(n), 1e-2, bc, outputs=names)
        b = resolved.advance(np.arange(n), 1e-2, bc, outputs=names)
        lumped_steps += a.report.methods.get("lumped", 0)
        for k in ("T_surface", "T_centre", "T_mean"):
            assert np.abs(a.outputs[k] - b.outputs[k]).max() <= target, k
    # the small particles always (their bound is ~0.02 K), a big one only while its drive is
    # small enough for its bound to fit the target
    assert 100 * 3 * n // 4 <= lumped_steps < 0.85 * 100 * n
    assert a.report.methods["lumped"] >= 3 * n // 4 and a.report.methods["exact"] > 0
    # with the classes cached (h held), the exact path is cheaper than the look: everyone
    # takes it (within the target of the resolved run: the state keeps what lumping left)
    bc = {"T_fluid": rng.uniform(300, 900, n), "h_fluid": 1.0}
    for _ in range(3):
        a = mixed.advance(np.arange(n), 1e-2, bc, outputs=names)
        b = resolved.advance(np.arange(n), 1e-2, bc, outputs=names)
    assert a.report.methods == {"exact": n}
    for k in ("T_surface", "T_centre", "T_mean"):
        np.testing.assert_allclose(a.outputs[k], b.outputs[k], rtol=0, atol=0.1)


def test_lumped_model_conserves_energy_and_matches_the_exact_mean():
    system = make_system(
        10, n=3, radius=np.array([1e-4, 2e-4, 3e-4]), T0=800.0, integrator="lumped"
    )
    E0 = system.outputs(np.arange(3), ["energy"])["energy"]
    total = np.zeros(3)
    for _ in range(50):
        res = system.advance(
            np.arange(3),
            1e-2,
            {"T_fluid": 300.0, "h_fluid": 50.0, "Q_contact": 1e-3},
            outputs=["Q_surface"],
        )
        total += res.outputs["Q_surface"] * 1e-2
    dE = system.outputs(np.arange(3), ["energy"])["energy"] - E0
    np.testing.assert_allclose(dE, total, rtol=1e-10)
    # lumped with the Bi/5 correction against the exponential of the exact lumped ODE
    R, C = 1e-4, 1000.0 * 300.0 * 4 / 3 * np.pi * 1e-12
    h_eff = 50.0 / (1 + 50.0 * R / 1.0 / 5)
    k = h_eff * 4 * np.pi * R**2 / C
    T_inf = 300.0 + 1e-3 / (1 + 50.0 * R / 5) / (h_eff * 4 * np.pi * R**2)
    expected = T_inf + (800.0 - T_inf) * np.exp(-k * 0.5)
    assert system.outputs([0], ["T_mean"])["T_mean"][0] == pytest.approx(expected, rel=1e-12)


def test_auto_skips_particles_in_equilibrium_until_their_data_change():
    from parscale.server.scene import Scene
    from parscale.server.system import ParticleSystem

    # radiating (nonlinear): auto looks for cheap particles every step
    scene = Scene.from_dict(
        {
            "grid": {"nodes": 12, "scheme": "fv"},
            "material": {
                "density": 1000.0,
                "heat_capacity": 300.0,
                "conductivity": 1.0,
                "emissivity": 0.5,
            },
            "boundary": {"h_fluid": 20.0, "T_fluid": 400.0, "T_radiation": 400.0},
            "solver": {"accuracy": 0.05},
        }
    )
    s = ParticleSystem(scene)
    s.add(np.arange(4), 5e-3, [400.0, 400.01, 420.0, 400.0])
    E0 = s.outputs(np.arange(4), ["energy"])["energy"]
    res = s.advance(np.arange(4), 1e-2, {"Q_contact": [0.0, 0.0, 0.0, 1e-3]})
    assert res.report.methods["skipped"] == 2  # ids 0 and 1
    np.testing.assert_array_equal(s.store.T[:2], [[400.0] * 12, [400.01] * 12])
    np.testing.assert_array_equal(res.outputs["Q_surface"][:2], 0.0)
    dE = s.outputs(np.arange(4), ["energy"])["energy"] - E0
    np.testing.assert_allclose(dE, res.outputs["Q_surface"] * 1e-2, rtol=1e-10, atol=1e-15)
    res = s.advance(np.arange(4), 1e-2, {"T_fluid": 500.0, "T_radiation": 500.0})  # integrated
    assert "skipped" not in res.report.methods
    np.testing.assert_array_equal(s.store.time, 2e-2)


def test_a_block_requested_in_another_order_steps_through_views_and_answers_in_that_order():
    """ids of a contiguous block of rows in a shuffled order: the block is stepped in row
    order (views) and every per-particle result comes back in the order of the request,
    bit for bit what stepping in row order gives, failed ids included."""
    rng = np.random.default_rng(3)
    n = 12
    a, b = make_system(6, n=n, T0=500.0), make_system(6, n=n, T0=500.0)
    b.integrator = FailOdd(b.model, b.scene.solver)
    a.integrator = FailOdd(a.model, a.scene.solver)
    order = rng.permutation(n)
    T_fluid = rng.uniform(300.0, 700.0, n)
    names = ["T_surface", "T_mean", "Q_surface", "time", "T_profile"]
    ra = a.advance(np.arange(n), 1e-3, {"T_fluid": T_fluid}, outputs=names)
    rb = b.advance(order, 1e-3, {"T_fluid": T_fluid[order]}, outputs=names)
    np.testing.assert_array_equal(rb.ids, order)
    np.testing.assert_array_equal(rb.ok, ra.ok[order])
    np.testing.assert_array_equal(rb.failed_ids, order[~ra.ok[order]])
    np.testing.assert_array_equal(rb.report.ok, rb.ok)
    for name in names:
        np.testing.assert_array_equal(rb.outputs[name], ra.outputs[name][order], err_msg=name)
    np.testing.assert_array_equal(b.store.T, a.store.T)


def test_rows_of_one_propagator_class_are_kept_together_and_results_do_not_change():
    """Radii alternating between two classes: after a step the store holds each class as
    one block (stepped through views, no gathers); the outputs, asked in id order, equal
    those of a system whose particles were added class by class, over steps with data
    changing every step; a get by id still finds every particle."""
    from parscale.server.system import GROUP_MIN_ROWS

    rng = np.random.default_rng(4)
    n = 2 * GROUP_MIN_ROWS
    radius = np.where(np.arange(n) % 2 == 0, 1e-3, 4e-3)
    T0 = rng.uniform(400.0, 800.0, n)
    mixed = make_system(10, n=0)
    mixed.add(np.arange(n), radius, T0)
    by_class = make_system(10, n=0)
    first = np.argsort(radius, kind="stable")
    by_class.add(first, radius[first], T0[first])
    ids = np.arange(n)
    names = ["T_surface", "T_centre", "T_mean", "Q_surface", "energy"]
    for step in range(5):
        bc = {"T_fluid": rng.uniform(300.0, 700.0, n), "h_fluid": rng.choice([20.0, 20.0], n)}
        ra = mixed.advance(ids, 1e-3, bc, outputs=names)
        rb = by_class.advance(ids, 1e-3, bc, outputs=names)
        if step == 0:
            runs = np.count_nonzero(np.diff(mixed.store.radius)) + 1
            assert runs == 2, "the classes should now be blocks"
        for name in names:
            np.testing.assert_allclose(
                ra.outputs[name], rb.outputs[name], rtol=1e-13, atol=1e-13, err_msg=name
            )
    np.testing.assert_array_equal(mixed.outputs(ids, ["radius"])["radius"], radius)
    assert ra.report.counters["classes"] == 2


def test_auto_keeps_lumped_and_resolved_rows_apart_and_stays_within_its_accuracy():
    """A large mixed batch (3/4 at Bi 1e-3, 1/4 at Bi 0.5, interleaved by id), h per
    particle new every step (no exact path: the resolved rows take ros2): the store is
    sorted into a lumped and a resolved block, and every output stays within
    solver.accuracy of the exact propagator over steps with fluctuating fluid temperatures."""
    from parscale.server.scene import Scene
    from parscale.server.system import GROUP_MIN_ROWS, ParticleSystem

    rng = np.random.default_rng(6)
    n = 2 * GROUP_MIN_ROWS
    radius = np.where(np.arange(n) % 4 != 0, 1e-5, 5e-3)

    def system(integrator, accuracy=None):
        s = ParticleSystem(
            Scene.from_dict(
                {
                    "grid": {"nodes": 20},
                    "boundary": {"h_fluid": 100.0},
                    "material": {"density": 1000.0, "heat_capacity": 300.0, "conductivity": 1.0},
                    "solver": {
                        "integrator": integrator,
                        **({"accuracy": accuracy} if accuracy else {}),
                    },
                }
            )
        )
        s.add(np.arange(n), radius, 600.0)
        return s

    auto, exact = system("auto", 0.1), system("exact")
    ids = np.arange(n)
    names = ["T_surface", "T_centre", "T_mean"]
    worst = 0.0
    for k in range(60):
        bc = {
            "T_fluid": 600.0 + 5.0 * np.sin(0.05 * k) + rng.normal(0, 0.5, n),
            "h_fluid": rng.uniform(95.0, 105.0, n),
        }
        a = auto.advance(ids, 1e-3, bc, outputs=names)
        b = exact.advance(ids, 1e-3, bc, outputs=names)
        worst = max(worst, max(np.abs(a.outputs[m] - b.outputs[m]).max() for m in names))
    assert worst <= 0.1
    small = auto.store.radius < 1e-4  # interleaved by id: n runs before the sort
    assert np.count_nonzero(np.diff(small)) < 8, "lumped and resolved rows should be blocks"
    assert a.report.methods.get("lumped", 0) + a.report.methods.get("skipped", 0) >= 3 * n // 4
    assert a.report.methods["ros2"] == n // 4

    assert auto.stats()["accuracy"]["bound_max"] <= 0.1


def test_auto_takes_ros2_for_nonlinear_scenes_unless_it_would_take_many_steps():
    """Radiation: a DEM-sized step goes to ros2; a step spanning many diffusion times goes
    to CVODE; after ros2 took more than ROS2_MAX_STEPS internal steps, CVODE runs ROS2_RETRY
    steps before ros2 is tried again, twice as many if the retry is still slow."""
    from parscale.server.integrators.auto import ROS2_MAX_STEPS, ROS2_RETRY

    system = make_system(8, n=3, radius=1e-3, T0=900.0, emissivity=0.8, h_fluid=20.0)
    assert system.advance(np.arange(3), 1e-3).report.method == "ros2"
    assert system.advance(np.arange(3), 100.0).report.method == "cvode"  # tau ~ 0.3 s
    auto = system.integrator
    auto._state[:3] = (ROS2_MAX_STEPS + 1, 0, ROS2_RETRY)
    methods = [system.advance(np.arange(3), 1e-3).report.method for _ in range(ROS2_RETRY + 1)]
    assert methods == ["cvode"] * ROS2_RETRY + ["ros2"]
    assert auto._state[0] <= ROS2_MAX_STEPS
    np.testing.assert_array_equal(auto.export_memory()["auto_choice"][1:3], [0, ROS2_RETRY])
    auto._state[:3] = (ROS2_MAX_STEPS + 1, ROS2_RETRY, ROS2_RETRY)  # a retry still slow:
    assert auto._ros2_rows(np.full(3, 1e-3), 1e-3).all()
    assert auto._state[2] == 2 * ROS2_RETRY  # waits twice as long


def test_a_profile_hot_inside_is_not_lumped_although_its_ends_agree():
    """Centre and surface at T_fluid, a hot shell in between (heated, then cooled from the
    surface): replacing it by a parabola would cost the shell's excess, so auto resolves
    it, and the outputs match the exact propagator."""
    from parscale.server.scene import Scene
    from parscale.server.system import ParticleSystem

    def system(integrator, accuracy=None):
        s = ParticleSystem(
            Scene.from_dict(
                {
                    "grid": {"nodes": 12},
                    "boundary": {"h_fluid": 1.0, "T_fluid": 500.0},
                    "material": {"density": 1000.0, "heat_capacity": 300.0, "conductivity": 1.0},
                    "solver": {
                        "integrator": integrator,
                        **({"accuracy": accuracy} if accuracy else {}),
                    },
                }
            )
        )
        xi = np.linspace(0.0, 1.0, 12)
        s.add([0, 1], [1e-4, 1e-4], np.stack([500.0 + 5.0 * np.sin(np.pi * xi)] * 2))
        return s

    auto, exact = system("auto", 0.1), system("exact")
    a = auto.advance([0, 1], 1e-6, outputs=["T_centre", "T_surface", "T_mean"])
    b = exact.advance([0, 1], 1e-6, outputs=["T_centre", "T_surface", "T_mean"])
    assert a.report.methods == {"exact": 2}
    for name in ("T_centre", "T_surface", "T_mean"):
        np.testing.assert_allclose(a.outputs[name], b.outputs[name], atol=1e-9)


def test_auto_splits_a_nonlinear_batch_between_ros2_and_cvode_by_diffusion_time():
    """Radiation, large and tiny particles interleaved: the large take ros2, the tiny ones
    (a coupling step of many diffusion times) CVODE, each group as a block of the sorted
    store; the outputs match CVODE at a tight tolerance and energy closes."""
    from parscale.server.system import GROUP_MIN_ROWS

    n = 2 * GROUP_MIN_ROWS
    radius = np.where(np.arange(n) % 2 == 0, 5e-3, 2e-5)  # tau 7.5 s and 1.2e-4 s
    kw = dict(T0=1000.0, emissivity=0.8, h_fluid=20.0, T_radiation=900.0)
    auto = make_system(10, n=0, **kw)
    tight = make_system(10, n=0, integrator="cvode", rtol=1e-9, atol=1e-9, **kw)
    for s in (auto, tight):
        s.add(np.arange(n), radius, 1000.0)
    ids = np.arange(n)
    E0 = auto.outputs(ids, ["energy"])["energy"]
    heat = np.zeros(n)
    rng = np.random.default_rng(3)
    for _ in range(20):
        bc = {"T_fluid": 1000.0 + rng.normal(0.0, 2.0, n)}
        a = auto.advance(ids, 2e-3, bc, outputs=["T_mean", "T_surface", "Q_surface"])
        b = tight.advance(ids, 2e-3, bc, outputs=["T_mean", "T_surface"])
        heat += a.outputs["Q_surface"] * 2e-3
        assert a.report.methods == {"ros2": n // 2, "cvode": n // 2}
        for name in ("T_mean", "T_surface"):
            np.testing.assert_allclose(a.outputs[name], b.outputs[name], atol=1e-2)  # 10 rtol T
    assert np.count_nonzero(np.diff(auto.store.radius)) == 1  # two blocks
    np.testing.assert_allclose(auto.outputs(ids, ["energy"])["energy"] - E0, heat, rtol=1e-9)


@pytest.mark.parametrize("case", ["block", "gathered", "two radii interleaved"])
def test_exact_failures_keep_their_start_state_in_every_chunk(case):
    """Particles the exact step would drive to T <= 0 fail alone, in any block and layout."""
    n = 2 * 2048 + 7  # across the blocks of the threads, and of numpy's old chunks
    radius = (
        np.where(np.arange(n) % 2 == 0, 5e-3, 1e-3) if case == "two radii interleaved" else 5e-3
    )
    ids = np.arange(n) if case != "gathered" else np.arange(0, n, 2)
    bad = ids[[0, 3, ids.size // 2, -1]]  # first, second and last chunk
    q = np.zeros(ids.size)
    q[np.isin(ids, bad)] = -1e9  # W: far more than the heat held
    systems = [make_system(20, n, radius=radius, T0=500.0, integrator="exact") for _ in range(2)]
    res = systems[0].advance(ids, 1e-3, {"Q_contact": q})
    ref = systems[1].advance(ids, 1e-3, {"Q_contact": np.where(q < 0, 0.0, q)})
    np.testing.assert_array_equal(res.failed_ids, np.sort(bad))
    assert ref.ok.all()
    held = systems[0].outputs(ids, ["T_profile", "time"])
    good = ~np.isin(ids, bad)
    np.testing.assert_array_equal(held["T_profile"][~good], 500.0)
    np.testing.assert_array_equal(held["time"], np.where(good, 1e-3, 0.0))
    expected = systems[1].outputs(ids, ["T_profile"])["T_profile"]
    np.testing.assert_allclose(held["T_profile"][good], expected[good], rtol=1e-14)
    np.testing.assert_allclose(res.outputs["T_mean"][good], ref.outputs["T_mean"][good], rtol=1e-14)


def node_steps(monkeypatch) -> None:
    """Make the exact propagator step node temperatures (no modal state in the store)."""
    from parscale.server.integrators.exact import ExactIntegrator

    monkeypatch.setattr(ExactIntegrator, "modal_step", lambda self, *args: None)


@pytest.mark.parametrize(
    ("kind", "integrator"), [("flux", "exact"), ("dirichlet", "exact"), ("flux", "auto")]
)
def test_modal_steps_of_the_store_match_steps_of_node_temperatures(kind, integrator, monkeypatch):
    """The exact step of the store's modal state gives the node-temperature step's states,
    heat flows, means and failures to round-off (two classes, interleaved rows)."""
    n = 2048 + 5
    radius = np.where(np.arange(n) % 3 == 0, 2e-3, 5e-3)
    rng = np.random.default_rng(3)
    data = [
        {"T_fluid": rng.uniform(300.0, 900.0, n), "h_fluid": np.full(n, 80.0)}
        if kind == "flux"
        else {"T_wall": rng.uniform(300.0, 900.0, n)}
        for _ in range(6)
    ]
    if kind == "flux":  # one particle driven below 0 K
        data[3]["Q_contact"] = np.where(np.arange(n) == 7, -1e9, 0.0)
    runs = {}
    for label in ("modal", "nodes"):
        if label == "nodes":
            node_steps(monkeypatch)
        system = make_system(20, n, radius=radius, T0=600.0, kind=kind, integrator=integrator)
        results = []
        for d in data:
            results.append(
                system.advance(
                    np.arange(n), 1e-3, d, outputs=["T_mean", "Q_surface", "T_surface", "T_centre"]
                )
            )
        assert (system.store.modal_owner is not None) == (label == "modal")
        assert all(r.report.methods == {"exact": n - r.failed_ids.size} for r in results)
        runs[label] = (results, system.outputs(np.arange(n), ["T_profile", "time", "energy"]))
    for a, b in zip(runs["modal"][0], runs["nodes"][0], strict=True):
        np.testing.assert_array_equal(a.failed_ids, b.failed_ids)
        assert a.report.messages == b.report.messages
        assert bool(a.report.messages) == bool(a.failed_ids.size)
        for name in a.outputs:
            np.testing.assert_allclose(
                a.outputs[name],
                b.outputs[name],
                rtol=1e-13,
                atol=1e-9 if name == "Q_surface" else 0.0,
            )
    if kind == "flux":
        np.testing.assert_array_equal(runs["modal"][0][3].failed_ids, [7])
    for name in ("T_profile", "time", "energy"):
        np.testing.assert_allclose(runs["modal"][1][name], runs["nodes"][1][name], rtol=1e-13)


def test_auto_without_an_exact_path_steps_as_ros2_does():
    """A whole store that auto gives to ros2 (h differs per particle and step) advances
    as ros2 alone advances it, bit for bit (the modal step declines, the node step runs
    without choosing again)."""
    n = 40
    rng = np.random.default_rng(5)
    data = [
        {"T_fluid": rng.uniform(300.0, 900.0, n), "h_fluid": rng.uniform(50.0, 150.0, n)}
        for _ in range(3)
    ]
    runs = []
    for integrator in ("auto", "ros2"):
        system = make_system(12, n, T0=600.0, integrator=integrator)
        results = [system.advance(np.arange(n), 1e-3, d) for d in data]
        assert all(r.report.methods == {"ros2": n} for r in results)
        runs.append((results, system.outputs(np.arange(n), ["T_profile"])["T_profile"]))
    for a, b in zip(runs[0][0], runs[1][0], strict=True):
        for name in a.outputs:
            np.testing.assert_array_equal(a.outputs[name], b.outputs[name])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])


@pytest.mark.parametrize("path", ["modal", "nodes"])
def test_an_exact_step_that_overflows_one_node_fails_and_keeps_its_state(path, monkeypatch):
    """A node that overflows to inf fails its particle, even where the mean stays finite;
    the others advance, and a message says which row."""
    if path == "nodes":
        node_steps(monkeypatch)
    radius, n = 1e-9, 3
    dt = 0.01 * radius**2 * 1000.0 * 300.0  # 1 % of a diffusion time
    system = make_system(20, n, radius=radius, T0=600.0, integrator="exact")
    overflowing = np.logspace(290, 308, 400)
    found = 0
    for q in overflowing:  # the largest flows overflow a node
        system.store.boundary("Q_imposed")[1] = q  # beyond the field's bounds (#26)
        res = system.advance(np.arange(n), dt, outputs=["T_profile", "T_mean", "time"])
        assert np.isfinite(res.outputs["T_profile"]).all()  # no inf leaves the server
        if res.failed_ids.size:
            np.testing.assert_array_equal(res.failed_ids, [1])
            assert res.report.messages and res.report.messages[0].startswith("row 1:")
            found += 1
    assert found > 0
    times = system.outputs(np.arange(n), ["time"])["time"]
    assert times[0] == times[2] > times[1] > 0.0


def test_huge_finite_boundary_values_are_refused_by_their_bounds_without_warnings():
    import warnings

    system = make_system(6, 3, integrator="exact")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        values = system._validated_boundary(np.arange(3), {"Q_imposed": [1e12, -1e12, 1.0]})
        np.testing.assert_array_equal(values["Q_imposed"], [1e12, -1e12, 1.0])
        for bad in ([1.7e308, -1.7e308, 1.0], [np.inf, -np.inf, 1.0]):
            with pytest.raises(ParscaleError) as info:
                system._validated_boundary(np.arange(3), {"Q_imposed": bad})
            assert info.value.field == "Q_imposed" and info.value.ids == [0, 1]


@pytest.mark.parametrize("t", [0.0, 1e-3, 0.7, 3.0e4])
def test_one_client_time_is_checked_as_particle_by_particle(t):
    """check_time's range shortcut for one time refuses exactly the ids the per-particle
    rule |time - t| > MATCH dt names (times spread around the tolerance; issue #26)."""
    from parscale.server.clock import MATCH

    rng = np.random.default_rng(11)
    system = make_system(4, 400)
    dt = 1e-3
    tol = MATCH * dt
    for spread in (0.0, 0.3 * tol, 0.999 * tol, 1.001 * tol, 5 * tol):
        times = t + rng.uniform(-spread, spread, 400)
        times[:2] = t - spread, t + spread
        system.store.time[:] = times
        own = system.store.time
        bad = np.abs(own - t) > tol
        rows, sel = system.store.lookup(np.arange(400))
        for ids_rows_sel in ((np.arange(400), rows, sel), (np.arange(400), rows, None)):
            if bad.any():
                with pytest.raises(ParscaleError) as info:
                    system.check_time(*ids_rows_sel[:2], t, ids_rows_sel[2], dt)
                assert info.value.code == ErrorCode.TIME_MISMATCH
                assert sorted(info.value.ids) == np.flatnonzero(bad).tolist()
            else:
                system.check_time(*ids_rows_sel[:2], t, ids_rows_sel[2], dt)
