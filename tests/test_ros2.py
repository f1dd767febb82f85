"""The ``ros2`` integrator (ROS2 Rosenbrock) on nonlinear heat scenes.

Checks: its right-hand side is the model's; its Jacobian against central
differences; observed order 2 in time; agreement with CVODE (rtol 1e-10) within a
bound tied to rtol; the exact propagator on a linear scene; energy closure to 1e-10
with data changing every step; the manufactured solution's second order in space
through its right-hand side; hostile particles failing alone; per-particle substeps.
"""

import numpy as np
import pytest
from parscale.server.integrators.cvode import CvodeIntegrator
from parscale.server.integrators.ros2 import Ros2Integrator
from parscale.server.models.heat import HeatConduction
from parscale.server.scene import Scene, SolverSpec
from parscale.server.system import ParticleSystem
from scipy.integrate import solve_ivp

from tests import test_manufactured as mms
from tests.support.jacobian_check import assert_jacobian_matches

CP_POLY = {"polynomial": [600.0, 0.5, 2e-4]}  # J/(kg K): 1128 at 800 K
CP_TABLE = {"T": [300.0, 700.0, 1100.0], "value": [600.0, 1400.0, 900.0]}
LAMBDA_POLY = {"polynomial": [0.7, 1e-3]}  # 1 + 1e-3 (T - 300) W/(m K)


def heat_scene(
    kind="flux",
    cp=CP_POLY,
    lam=LAMBDA_POLY,
    emissivity=0.0,
    nodes=20,
    rtol=1e-6,
    atol=1e-6,
    **boundary,
):
    bnd = (
        {"kind": "flux", "T_fluid": 300.0, "h_fluid": 100.0}
        if kind == "flux"
        else {"kind": "dirichlet", "T_wall": 500.0}
    )
    bnd.update(boundary)
    return Scene.from_dict(
        {
            "grid": {"nodes": nodes, "scheme": "fv"},
            "material": {
                "density": 1000.0,
                "heat_capacity": cp,
                "conductivity": lam,
                "emissivity": emissivity,
            },
            "boundary": bnd,
            "solver": {"integrator": "cvode", "rtol": rtol, "atol": atol},
        }
    )


def model_of(scene):
    return HeatConduction(scene.grid, scene.material, scene.boundary.kind)


def boundary(scene, n, **values):
    bc = {k: np.full(n, float(v)) for k, v in scene.boundary.defaults.items()}
    bc.update({k: np.asarray(v, float) for k, v in values.items()})
    return bc


def profile(scene, n, rng, lo=500.0, hi=900.0):
    """Smooth random temperature profiles (n, M), K."""
    xi = scene.grid.xi
    base = rng.uniform(lo, hi, n)[:, None]
    return base + rng.uniform(-80.0, 80.0, n)[:, None] * np.cos(2.0 * xi)[None, :]


CASES = {
    "flux, both laws, radiation": dict(kind="flux", emissivity=0.8),
    "flux, cp table": dict(kind="flux", cp=CP_TABLE, emissivity=0.3),
    "flux, constant properties": dict(kind="flux", cp=1000.0, lam=1.5, emissivity=0.5),
    "dirichlet, both laws, source": dict(kind="dirichlet", q_source=1e6),
    "dirichlet, constant cp": dict(kind="dirichlet", cp=900.0),
}


def bc_for(scene, n, rng):
    if scene.boundary.kind == "flux":
        return boundary(
            scene,
            n,
            T_fluid=rng.uniform(300, 1000, n),
            h_fluid=rng.uniform(10, 500, n),
            Q_contact=rng.uniform(-0.2, 0.2, n),
            T_radiation=rng.uniform(300, 1200, n),
        )
    return boundary(scene, n, T_wall=rng.uniform(400, 900, n), q_source=rng.uniform(0.0, 1e7, n))


def random_batch(case, n, rng, held=True):
    """Scene, model, random profiles (n, M), radii and boundary data of ``CASES[case]``;
    with ``held``, a Dirichlet scene's surface node is at its wall temperature."""
    scene = heat_scene(**CASES[case])
    model = model_of(scene)
    T = profile(scene, n, rng)
    radius = rng.uniform(1e-3, 6e-3, n)
    bc = bc_for(scene, n, rng)
    if held and model.dirichlet:
        T[:, -1] = bc["T_wall"]
    return scene, model, T, radius, bc


@pytest.mark.parametrize("case", CASES)
def test_rhs_is_the_models(case, rng):
    """ros2's reformulated right-hand side equals HeatConduction.cvode_rhs to round-off."""
    n = 6
    scene, model, T, radius, bc = random_batch(case, n, rng)
    ig = Ros2Integrator(model, scene.solver)
    f, q = ig.rhs(T.T.copy(), ig.prepare(radius, bc))
    ref, ref_q = np.empty_like(T), np.empty((n, 1))
    model.cvode_rhs(model.to_cvode(T), model.cvode_prepare(T, radius, bc), ref, ref_q)
    assert np.abs(f.T - ref).max() <= 1e-12 * np.abs(ref).max()
    assert np.abs(q - ref_q[:, 0]).max() <= 1e-12 * np.abs(ref_q).max()


class _Adapter:
    """ros2's rhs and Jacobian in the (n, M, V = 1) layout of tests/jacobian_check.py."""

    def __init__(self, ig, model):
        self.ig, self.model = ig, model

    def temperatures(self, Y):
        y = Y[:, :, 0]
        if self.model.capacity_law is None:
            return y.T.copy()
        rho = self.model.material.density
        return self.model.capacity_law.inverse_integral(y / rho, np.full_like(y, 600.0)).T

    def rhs(self, Y, batch):
        f, q = self.ig.rhs(self.temperatures(Y), batch)
        return f.T[:, :, None], q[:, None]

    def jacobian(self, Y, batch):
        D, L, U, G = self.ig.jacobian(self.temperatures(Y), batch)
        n, m = Y.shape[:2]
        lower, upper = np.zeros((n, m, 1)), np.zeros((n, m, 1))
        lower[:, 1:, 0], upper[:, :-1, 0] = L.T, U.T
        return D.T[:, :, None, None], lower, upper, G.T[:, :, None, None]


@pytest.mark.parametrize("case", CASES)
def test_jacobian_against_central_differences(case, rng):
    """Exact analytic Jacobian (lambda(T) with its slope terms, c_p(T) through dT/dy,
    Robin h, radiation 4 eps sigma A T^3, the held Dirichlet node) and dQ/dy."""
    n = 4
    scene, model, T, radius, bc = random_batch(case, n, rng, held=False)
    ig = Ros2Integrator(model, scene.solver)
    Y = model.to_cvode(T)[:, :, None]
    assert_jacobian_matches(_Adapter(ig, model), Y, ig.prepare(radius, bc))


# -- order in time --------------------------------------------------------------------------
def smooth_start(scene, n, t=1.0):
    """Cooled-sphere profiles after ``t`` s of CVODE (smooth in time), and their data."""
    model = model_of(scene)
    radius = np.linspace(4e-3, 6e-3, n)
    bc = boundary(
        scene,
        n,
        T_fluid=np.linspace(300, 400, n),
        T_radiation=np.linspace(500, 300, n),
        Q_contact=np.linspace(0.02, -0.02, n),
    )
    T = np.full((n, scene.grid.nodes), 800.0)
    CvodeIntegrator(model, SolverSpec(rtol=1e-10, atol=1e-10)).advance(T, radius, bc, t)
    return model, T, radius, bc


def fixed_steps(model, T0, radius, bc, dt, k):
    """``k`` equal ros2 steps over ``dt`` (tolerances so loose that none is rejected)."""
    ig = Ros2Integrator(model, SolverSpec(rtol=1e6, atol=1e6))
    T, heat = T0.copy(), np.zeros(T0.shape[0])
    for _ in range(k):
        report = ig.advance(T, radius, bc, dt / k)
        assert report.ok.all() and ig.totals["rejected"] == 0
        heat += report.Q_mean * dt / k
    assert ig.totals["steps"] == k * T0.shape[0]
    return T, heat


def test_second_order_in_time_with_both_laws_and_radiation():
    """Smooth state (1 s into the cooling), both laws, radiation, dt = 0.2 s in k equal
    steps against CVODE rtol 1e-12: measured max node errors 3.0e-2, 8.0e-3, 2.0e-3,
    5.2e-4 K for k = 4, 8, 16, 32 (orders 1.90, 1.97, 1.99); the heat that entered
    converges alike."""
    scene = heat_scene(emissivity=0.8, h_fluid=300.0)
    model, T0, radius, bc = smooth_start(scene, 3)
    dt = 0.2
    T_ref = T0.copy()
    ref = CvodeIntegrator(model, SolverSpec(rtol=1e-12, atol=1e-10)).advance(T_ref, radius, bc, dt)
    errors, heat_errors = [], []
    for k in (4, 8, 16, 32):
        T, heat = fixed_steps(model, T0, radius, bc, dt, k)
        errors.append(np.abs(T - T_ref).max())
        heat_errors.append(np.abs(heat - ref.Q_mean * dt).max())
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    heat_orders = np.log2(np.array(heat_errors[:-1]) / np.array(heat_errors[1:]))
    print("errors", errors, "orders", orders, "heat orders", heat_orders)
    assert (orders[1:] > 1.9).all() and orders[0] > 1.8, (errors, orders)
    assert (heat_orders[1:] > 1.8).all(), (heat_errors, heat_orders)


# -- against references ---------------------------------------------------------------------
def run_system(scene, integrator, steps, n, seed, T0=800.0, outputs=("T_profile",)):
    system = ParticleSystem(scene, integrator=integrator)
    ids = np.arange(n)
    system.add(ids, np.linspace(2e-3, 5e-3, n), T0)
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * np.pi, n)
    for k in range(steps):
        res = system.advance(
            ids, 1e-3, {"T_fluid": 300.0 + 50.0 * np.sin(phase + 0.05 * k)}, outputs=list(outputs)
        )
        assert res.ok.all(), res.report.messages
    return res.outputs["T_profile"], system


@pytest.mark.parametrize("rtol", [1e-6, 1e-8])
def test_cooled_sphere_against_tight_cvode(rtol):
    """Nonlinear cooled sphere (lambda = 1 + 1e-3 (T - 300), c_p quadratic, T0 = 800 K,
    T_fluid varying per step and particle, R = 2 - 5 mm), 300 steps of 1 ms from the
    uniform start: max |T_ros2 - T_cvode(rtol 1e-10)| is within 10 rtol T0 (measured
    1.85e-3 K = 2.3 rtol T0 at rtol 1e-6 and 2.9e-5 K = 3.7 rtol T0 at 1e-8, at the
    2 mm particle's surface: the per-step error test accumulates over the 300 steps;
    rtol 1e-5 gives the same 1.84e-3 K as 1e-6, one step per coupling step passing both)."""
    ref, _ = run_system(heat_scene(rtol=1e-10, atol=1e-10), "cvode", 300, 4, 0)
    T, system = run_system(heat_scene(rtol=rtol, atol=rtol), "ros2", 300, 4, 0)
    error = np.abs(T - ref).max()
    print(rtol, error, error / (rtol * 800.0), system.integrator.totals)
    assert error <= 10.0 * rtol * 800.0


def test_linear_scene_matches_the_exact_propagator():
    """Constant properties, no radiation, 200 steps of 1 ms from the uniform start: ros2
    at rtol 1e-8 within 10 rtol T0 of the exact propagator (measured 2.6e-5 K, 3.3 rtol T0,
    the same ratio as the nonlinear scene against CVODE)."""
    scene = heat_scene(cp=300.0, lam=1.0, rtol=1e-8, atol=1e-8)
    T, _ = run_system(scene, "ros2", 200, 4, 1)
    T_exact, _ = run_system(scene, "exact", 200, 4, 1)
    error = np.abs(T - T_exact).max()
    print("linear", error)
    assert error <= 10.0 * 1e-8 * 800.0


# -- energy ----------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["flux", "dirichlet"])
@pytest.mark.parametrize("cp", [CP_POLY, CP_TABLE, 1000.0], ids=["cp poly", "cp table", "cp const"])
def test_energy_balance_with_data_changing_every_step(kind, cp):
    """Stored-energy change = integrated surface heat + source to 1e-10 of the heat moved
    (measured ~1e-13), with T_fluid, h, Q_contact, T_radiation (or T_wall, q_source)
    drawn anew every step, dt from 1 ms to 20 ms, laws and radiation; rtol 1e-4."""
    scene = heat_scene(
        kind=kind, cp=cp, emissivity=0.6 if kind == "flux" else 0.0, rtol=1e-4, atol=1e-4
    )
    system = ParticleSystem(scene, integrator="ros2")
    ids = np.arange(3)
    radius = np.array([1e-3, 3e-3, 5e-3])
    system.add(ids, radius, [1000.0, 700.0, 400.0])
    E0 = system.outputs(ids, ["energy"])["energy"]
    rng = np.random.default_rng(7)
    heat, source = np.zeros(3), np.zeros(3)
    for _ in range(30):
        dt = rng.uniform(1e-3, 2e-2)
        if kind == "flux":
            data = {
                "T_fluid": rng.uniform(300, 1100, 3),
                "h_fluid": rng.uniform(10, 500, 3),
                "Q_contact": rng.uniform(-0.2, 0.2, 3),
                "T_radiation": rng.uniform(300, 1200, 3),
            }
        else:
            q = rng.uniform(0.0, 1e7, 3)
            data = {"T_wall": rng.uniform(400, 1000, 3), "q_source": q}
            source += q * 4.0 / 3.0 * np.pi * radius**3 * dt
        res = system.advance(ids, dt, data, outputs=["Q_surface", "energy"])
        assert res.ok.all() and res.report.method == "ros2", res.report.messages
        heat += res.outputs["Q_surface"] * dt
    dE = res.outputs["energy"] - E0
    closure = np.abs(dE - heat - source).max() / np.abs(heat).max()
    print(kind, "closure", closure)
    assert closure <= 1e-10


# -- space order: the manufactured solution through ros2's right-hand side ------------------------
@pytest.mark.slow
@pytest.mark.parametrize("kind", ["flux", "dirichlet"])
def test_manufactured_solution_second_order_in_space(kind):
    """tests/test_manufactured.py's solution (both laws), its source added to ros2's own
    right-hand side (enthalpy state), solve_ivp at rtol 1e-10: max node errors
    converge at order >= 1.8 on M = 10, 20, 40, 80 (the model's: 0.99, 0.22, 0.052,
    0.013 K)."""
    errors = []
    for nodes in mms.LADDER:
        scene = mms.build_scene(nodes, kind)
        model = model_of(scene)
        ig = Ros2Integrator(model, scene.solver)
        m = nodes - 1 if model.dirichlet else nodes
        radius = np.array([mms.R])
        bc = boundary(
            scene,
            1,
            **(
                {"T_wall": [mms.T0]}
                if model.dirichlet
                else {"T_fluid": [mms.T0], "h_fluid": [mms.H_FLUID]}
            ),
        )
        r_q, w_q = mms.shell_quadrature(scene.grid)
        rho = model.material.density
        T_guess = np.full((nodes, 1), mms.T0)

        def f(
            t,
            y,
            bc=bc,
            ig=ig,
            m=m,
            model=model,
            r_q=r_q,
            w_q=w_q,
            radius=radius,
            T_guess=T_guess,
            nodes=nodes,
            rho=rho,
            volume=scene.grid.volume,
        ):
            Y = np.empty((nodes, 1))
            Y[:m, 0] = y
            if model.dirichlet:
                bc["T_wall"][0] = mms.exact(1.0, t)
                Y[m:, 0] = model.to_cvode(bc["T_wall"])[0]
            else:
                bc["T_fluid"][0] = mms.fluid_temperature(t)
            T = model.capacity_law.inverse_integral(Y / rho, T_guess)
            T_guess[...] = T
            dy, _ = ig.rhs(T, ig.prepare(radius, bc))
            heat = (w_q * mms.source(r_q / mms.R, t)).sum(axis=1)
            return dy[:m, 0] + heat[:m] / (radius[0] ** 3 * volume[:m])

        y0 = model.to_cvode(np.full((1, nodes), mms.T0))[0, :m]
        times = mms.T_END * np.array([0.25, 0.5, 0.75, 1.0])
        sol = solve_ivp(
            f, (0.0, mms.T_END), y0, method="BDF", t_eval=times, rtol=1e-10, atol=1e-12 * y0[0]
        )
        assert sol.success
        err = 0.0
        for j, t in enumerate(times):
            Y = np.empty((1, nodes))
            Y[0, :m] = sol.y[:, j]
            Y[0, m:] = model.to_cvode(mms.exact(1.0, t))
            T = model.from_cvode(Y, np.full((1, nodes), mms.T0))
            err = max(err, np.abs(T[0] - mms.exact(scene.grid.xi, t)).max())
        errors.append(err)
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    print(kind, errors, orders)
    assert (orders >= 1.8).all(), (errors, orders)
    assert errors[-1] < 0.02


# -- failure isolation and per-particle steps ------------------------------------------------------
def test_hostile_particles_fail_alone():
    """A particle whose state produces NaN fails alone (kept at its start state, message
    names its row); a huge h (1e9 W/(m^2 K)) is stiff but L-stable: that particle's
    surface goes to T_fluid; the others get what a clean batch gets (to round-off)."""
    scene = heat_scene(emissivity=0.5)
    model = model_of(scene)
    n = 5
    radius = np.full(n, 5e-3)
    T0 = np.full((n, 20), 800.0)
    clean = T0.copy()
    Ros2Integrator(model, scene.solver).advance(clean, radius, boundary(scene, n), 1e-3)
    T = T0.copy()
    T[1, 4] = np.nan
    h = np.full(n, 100.0)
    h[3] = 1e9
    ig = Ros2Integrator(model, scene.solver)
    report = ig.advance(T, radius, boundary(scene, n, h_fluid=h), 1e-3)
    assert report.ok.tolist() == [True, False, True, True, True]
    assert any("row 1" in m for m in report.messages)
    np.testing.assert_allclose(T[[0, 2, 4]], clean[[0, 2, 4]], rtol=1e-14)
    assert np.isnan(T[1, 4]) and (np.delete(T[1], 4) == 800.0).all()  # start state kept
    assert abs(T[3, -1] - 300.0) < 1.0 and np.isfinite(T[3]).all()
    assert report.Q_mean[1] == 0.0


def test_one_hard_particle_takes_substeps_alone():
    """A 0.5 mm particle whose h jumps from 1e6 to 1e7 W/(m^2 K) takes substeps; the 20
    others one step each: the batch does exactly the steps of the two groups run apart
    (every particle has its own step size and error test)."""
    scene = heat_scene(cp=1000.0, rtol=1e-4, atol=1e-4)
    model = model_of(scene)
    n = 21
    radius = np.full(n, 5e-3)
    radius[7] = 5e-4
    h = np.full(n, 100.0)
    h[7] = 1e6
    T0 = np.full((n, 20), 700.0)
    warm = Ros2Integrator(model, scene.solver)
    warm.advance(T0, radius, boundary(scene, n, h_fluid=h), 0.05)  # past the start
    h[7] = 1e7
    steps = {}
    for name, rows in (
        ("batch", np.arange(n)),
        ("hard", np.array([7])),
        ("easy", np.delete(np.arange(n), 7)),
    ):
        ig = Ros2Integrator(model, scene.solver)
        T = T0[rows].copy()
        assert ig.advance(
            T, radius[rows], boundary(scene, rows.size, h_fluid=h[rows]), 1e-3
        ).ok.all()
        steps[name] = ig.totals["steps"]
    print(steps)
    assert steps["easy"] == n - 1 and steps["hard"] >= 3  # 3: its first step predicted
    assert steps["batch"] == steps["easy"] + steps["hard"]


# -- the predicted first step and the small-batch LAPACK path ----------------------------------
def test_prediction_is_the_error_estimate_for_an_affine_scene(rng):
    """Constant properties, no radiation (f affine): the predicted error norm of a step
    (one more solve after the first stage) equals the embedded estimate's to round-off."""
    from parscale.server.integrators import ros2_kernels as kernels

    scene = heat_scene(cp=1000.0, lam=1.5, rtol=1e-8, atol=1e-8)
    model = model_of(scene)
    n = 7
    T = np.ascontiguousarray(profile(scene, n, rng))
    radius = rng.uniform(1e-3, 6e-3, n)
    ig = Ros2Integrator(model, scene.solver)
    part = ig.particle_operands(radius, bc_for(scene, n, rng))
    control = (1e-8, 1e-8, 100, 5e-3, np.inf)  # a first step of 5 ms, never shortened
    # the compiled first step of every particle, called from Python
    h, valid, actual, shortened, predicted = kernels.first_attempts(
        T, part, ig._model_operands, control, 5e-3
    ).T
    assert valid.all() and not shortened.any() and (h == 5e-3).all()
    print(predicted, actual)
    assert predicted.min() > 1.0  # the test is not vacuous
    np.testing.assert_allclose(predicted, actual, rtol=1e-9)


def test_predicted_first_steps_replace_rejected_ones(monkeypatch):
    """Nonlinear cooled sphere from the uniform start, T_fluid changing every step, rtol
    1e-6, 60 steps of 6 particles: with the prediction 1.2 % of the steps are rejected
    (the start transient; without it 26 %, every coupling step starting with a full-dt
    attempt) and the particles take 25 % fewer steps; the result stays within 10 rtol T0
    of CVODE at rtol 1e-10 (measured 1.9e-3 K, without prediction 2.4e-3 K)."""
    from parscale.server.integrators import ros2

    ref, _ = run_system(heat_scene(rtol=1e-10, atol=1e-10), "cvode", 60, 6, 3)
    totals, errors = {}, {}
    for name, limit in (("predicted", ros2.PREDICT_LIMIT), ("plain", np.inf)):
        monkeypatch.setattr(ros2, "PREDICT_LIMIT", limit)
        T, system = run_system(heat_scene(rtol=1e-6, atol=1e-6), "ros2", 60, 6, 3)
        totals[name] = dict(system.integrator.totals)
        errors[name] = np.abs(T - ref).max()
    print(totals, errors)
    assert totals["predicted"]["rejected"] <= 0.02 * totals["predicted"]["steps"]
    assert totals["plain"]["predicted"] == 0
    assert totals["plain"]["rejected"] > 0.2 * totals["plain"]["steps"]
    assert totals["predicted"]["steps"] < 0.8 * totals["plain"]["steps"]
    assert max(errors.values()) <= 10.0 * 1e-6 * 800.0


@pytest.mark.parametrize("case", CASES)
def test_one_and_two_threads_agree_bit_for_bit(case, rng):
    """Every particle is computed alone: 1 and 2 threads (a batch large enough for the
    parallel loop, some particles taking substeps) give the same bits and steps."""
    from parscale.server.integrators import ros2_kernels
    from parscale.server.threads import pool_size, set_threads, thread_count

    if pool_size() < 2:
        pytest.skip("numba's pool has one thread")
    n = 2 * ros2_kernels.PARALLEL_MIN + 3
    scene, model, T0, radius, bc = random_batch(case, n, rng)
    before = thread_count()
    out = {}
    try:
        for threads in (1, 2):
            set_threads(threads)
            ig = Ros2Integrator(model, scene.solver)
            T = T0.copy()
            report = ig.advance(T, radius, bc, 2e-2)
            assert report.ok.all()
            out[threads] = (T, report.Q_mean, dict(ig.totals))
    finally:
        set_threads(before)
    assert out[1][2] == out[2][2] and out[1][2]["steps"] > n  # some took substeps
    assert np.array_equal(out[1][0], out[2][0])
    assert np.array_equal(out[1][1], out[2][1])


@pytest.mark.parametrize("case", CASES)
def test_a_particle_does_not_depend_on_its_lane_or_neighbours(case, rng):
    """The particles go through the kernel in lanes side by side, a lane taking the next
    particle when its own is done: a particle alone, reversed and in the full batch (other
    lanes, other neighbours, other chunks) gives the same bits."""
    n = 301  # several chunks, a partial last group of lanes
    scene, model, T0, radius, bc = random_batch(case, n, rng)

    def advance(rows):
        ig = Ros2Integrator(model, scene.solver)
        T = T0[rows].copy()
        report = ig.advance(T, radius[rows], {k: v[rows] for k, v in bc.items()}, 2e-2)
        assert report.ok.all()
        return T, report.Q_mean, ig.totals["steps"]

    everything = np.arange(n)
    T_all, Q_all, steps = advance(everything)
    assert steps > n  # some took substeps
    for rows in (everything[::-1], everything[5::7], np.array([n // 2])):
        T, Q, _ = advance(rows)
        assert np.array_equal(T, T_all[rows])
        assert np.array_equal(Q, Q_all[rows])
