"""The spectral radial scheme (``grid.scheme = "spectral"``) against series and manufactured
solutions.

The nodal Galerkin scheme of :class:`~parscale.server.grid.SpectralGrid` converges
exponentially in the node count for the smooth (even in r) solutions of the sphere, so
its tests state errors in units of the temperature span against fixed node counts and
check that the error falls geometrically along a node ladder; the exact propagator is
exact in time, so the ladder sees space only. References: the series of Crank and
Carslaw-Jaeger (:mod:`parscale.server.references_heat`), superposed for a volumetric
source, and the manufactured lambda(T), c_p(T) solution of ``tests/test_manufactured.py``.
"""

import numpy as np
import pytest
from parscale.protocol.errors import ParscaleError
from parscale.server.grid import SpectralGrid
from parscale.server.models.heat_spectral import SpectralHeatConduction
from parscale.server.references_heat import dirichlet_sphere, flux_sphere, robin_sphere
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem
from scipy.integrate import solve_ivp

from tests import test_manufactured as mms

R, RHO, C, LAM = 5e-3, 1000.0, 300.0, 1.0  # the paper's cooled sphere
A = LAM / (RHO * C)  # m^2/s
TAU = R * R / A  # diffusion time, 75 s
T0, T_ENV = 800.0, 300.0
SPAN_TOL = 1e-5  # of the temperature span: the paper's claim


def scene(nodes, kind="flux", integrator="exact", material=None, rtol=1e-6, **boundary):
    return Scene.from_dict(
        {
            "grid": {"nodes": nodes, "scheme": "spectral"},
            "material": material or {"density": RHO, "heat_capacity": C, "conductivity": LAM},
            "boundary": {"kind": kind, **boundary},
            "solver": {"integrator": integrator, "rtol": rtol, "atol": rtol},
        }
    )


def case(name):
    """Boundary data and the reference T(xi, t) of a named case (every case starts at T0)."""
    if name.startswith("robin"):
        bi = float(name[len("robin") :])
        bc = {"kind": "flux", "T_fluid": T_ENV, "h_fluid": bi * LAM / R}
        return bc, lambda xi, t: robin_sphere(
            xi, t, radius=R, diffusivity=A, biot=bi, T0=T0, T_env=T_ENV
        )
    if name == "dirichlet":
        bc = {"kind": "dirichlet", "T_wall": T_ENV}
        return bc, lambda xi, t: dirichlet_sphere(
            xi, t, radius=R, diffusivity=A, T0=T0, T_surface=T_ENV
        )
    if name == "flux":
        bc = {"kind": "flux", "h_fluid": 0.0, "Q_imposed": -2.0}
        return bc, lambda xi, t: flux_sphere(
            xi, t, radius=R, conductivity=LAM, diffusivity=A, Q=-2.0, T0=T0
        )
    # a uniform source q, all of its heat taken out through the surface: the flux series
    # for Q = -q V plus the uniform heating q t / (rho c) (superposition)
    q = 1e6
    Q = -q * 4.0 / 3.0 * np.pi * R**3
    bc = {"kind": "flux", "h_fluid": 0.0, "Q_imposed": Q, "q_source": q}
    return (
        bc,
        lambda xi, t: (
            flux_sphere(xi, t, radius=R, conductivity=LAM, diffusivity=A, Q=Q, T0=T0)
            + q * t / (RHO * C)
        ),
    )


def run(name, nodes, t_from, t_end, dt, integrator="exact", rtol=1e-6):
    """Max nodal error from ``t_from`` to ``t_end`` (s) in units of the reference's span."""
    bc, reference = case(name)
    kind = bc.pop("kind")
    system = ParticleSystem(scene(nodes, kind, integrator, rtol=rtol, **bc))
    system.add(np.arange(1), R, T0)
    xi = system.scene.grid.xi
    error, low, high = 0.0, T0, T0
    for k in range(1, int(round(t_end / dt)) + 1):
        assert system.advance(np.arange(1), dt).ok.all()
        exact = reference(xi, k * dt)
        low, high = min(low, exact.min()), max(high, exact.max())
        if k * dt >= t_from - 1e-9 * dt:
            error = max(error, np.abs(system.store.T[0] - exact).max())
    return error / (high - low)


def test_grid_quadrature_and_conservation():
    """Node volumes integrate s^k s^(1/2) exactly to degree 2 M - 3; D differentiates
    polynomials of degree M - 1; the stiffness is symmetric with zero row sums (the
    energy invariant) and equals the exact Galerkin form on polynomials."""
    for m in (3, 8, 16, 40):
        g = SpectralGrid(m)
        assert g.xi[0] == 0.0 and g.xi[-1] == 1.0
        assert g.volume.sum() == pytest.approx(4 * np.pi / 3, rel=1e-15)
        w = g.volume / (2 * np.pi)
        for k in range(2 * m - 2):
            assert w @ g.s**k == pytest.approx(1.0 / (k + 1.5), rel=1e-13)
        for k in range(1, m):
            np.testing.assert_allclose(g.derivative @ g.s**k, k * g.s ** (k - 1), atol=1e-9)
        K = g.stiffness
        np.testing.assert_array_equal(K, K.T)
        assert np.abs(K.sum(axis=1)).max() <= 1e-13 * np.abs(K).max()
    # int 4 pi r^2 (d r^2/dr)^2 dr = 4 pi int 4 r^4 dr = 16 pi / 5
    g = SpectralGrid(6)
    assert g.s @ g.stiffness @ g.s == pytest.approx(16 * np.pi / 5, rel=1e-13)


def test_paper_cooled_sphere_within_1e5_of_the_span_from_half_a_second():
    """Bi = 0.5, every node, every step from t = 0.5 s to 10 s (dt = 0.01 s), exact path:
    the claim of the paper (5 mK of the 500 K span) holds from 8 nodes on (measured
    8.2e-8 of the span at M = 8, 4.6e-13 at M = 12)."""
    for nodes in (8, 12, 16):
        assert run("robin0.5", nodes, 0.5, 10.0, 0.01) <= SPAN_TOL


@pytest.mark.parametrize(
    ("name", "nodes"),
    [
        ("robin0.01", 10),
        ("robin0.5", 10),
        ("robin10", 12),
        ("robin100", 12),
        ("dirichlet", 12),
        ("flux", 10),
        ("source", 10),
    ],
)
def test_within_1e5_of_the_span_from_fo_002(name, nodes):
    """From Fo = 0.02 to Fo = 0.5, every node and step (dt = Fo 0.01), exact path: measured
    at M = 10 / 12 / 16 (span units) 2.5e-7 / 1.9e-8 / 5.1e-11 (Bi 0.01), 4.8e-6 / 2.4e-7
    / 2.0e-10 (Bi 10), 1.3e-5 / 3.4e-7 / 5.4e-10 (Bi 100), 1.4e-5 / 2.8e-7 / 5.5e-10
    (held surface); at 16 nodes all are below 1e-9."""
    assert run(name, nodes, 0.02 * TAU, 0.5 * TAU, 0.01 * TAU) <= SPAN_TOL
    assert run(name, 16, 0.02 * TAU, 0.5 * TAU, 0.01 * TAU) <= 1e-8


@pytest.mark.parametrize("name", ["robin0.5", "dirichlet"])
def test_spectral_convergence(name):
    """The error falls geometrically with the node count: by at least 5x per two nodes
    and 1e4 from 6 to 14 (measured 9x to 52x per two nodes, 1e5 in all; a second-order
    scheme gains 5.4x from 6 to 14 nodes), down to 1e-7 of the span."""
    nodes = (6, 8, 10, 12, 14)
    errors = np.array([run(name, m, 0.02 * TAU, 0.3 * TAU, 0.01 * TAU) for m in nodes])
    assert (errors[1:] <= 0.2 * errors[:-1]).all(), errors
    assert errors[-1] <= 1e-4 * errors[0], errors
    assert errors[-1] <= 1e-7, errors


def test_second_row_of_integrators_agrees_with_the_exact_path():
    """ros2 and cvode on the spectral grid (dense W, CVODE's band the whole particle) at
    rtol 1e-8 follow the series within 100 rtol of the span (measured 4.7e-8 and 6.2e-8;
    the exact path 7.9e-10)."""
    for integrator in ("ros2", "cvode"):
        error = run("robin0.5", 10, 0.5, 5.0, 0.05, integrator, rtol=1e-8)
        assert error <= 1e-6, (integrator, error)


# -- lambda(T), c_p(T): the manufactured solution on the spectral grid -----------------------
def solve_manufactured(nodes: int, kind: str) -> dict:
    """:func:`tests.test_manufactured.solve` for the spectral model, its nodal source
    ``v_i R^3 S(xi_i)`` (the scheme's own quadrature) and a dense Jacobian."""
    data = {
        "grid": {"nodes": nodes, "scheme": "spectral"},
        "material": {
            "density": mms.RHO,
            "heat_capacity": {"polynomial": list(mms.CP)},
            "conductivity": {"polynomial": list(mms.LAMBDA)},
        },
        "boundary": {"kind": "dirichlet", "T_wall": mms.T0}
        if kind == "dirichlet"
        else {"kind": "flux", "T_fluid": mms.T0, "h_fluid": mms.H_FLUID},
        "solver": {"integrator": "cvode"},
    }
    sc = Scene.from_dict(data)
    model = SpectralHeatConduction(sc.grid, sc.material, sc.boundary.kind)
    m = nodes - 1 if model.dirichlet else nodes
    radius = np.array([mms.R])
    fields = ("T_fluid", "h_fluid", "Q_contact", "Q_imposed", "T_radiation", "q_source")
    bc = {f: np.zeros(1) for f in fields}
    bc.update(T_wall=np.array([mms.T0]), T_fluid=np.array([mms.T0]))
    bc["h_fluid"][0] = mms.H_FLUID
    T_start = np.full((1, nodes), mms.T0)
    batch = model.cvode_prepare(T_start, radius, bc)
    weight = mms.R**3 * sc.grid.volume
    Y, out, out_quad = model.to_cvode(T_start), np.empty((1, nodes)), np.empty((1, 1))

    def f(t, y):
        Y[0, :m] = y[:m]
        if model.dirichlet:
            bc["T_wall"][0] = mms.exact(1.0, t)
            Y[0, -1] = model.to_cvode(bc["T_wall"])[0]
        else:
            bc["T_fluid"][0] = mms.fluid_temperature(t)
            batch.surface = model.surface_terms(radius, bc)
        model.cvode_rhs(Y, batch, out, out_quad)
        heat = weight * mms.source(sc.grid.xi, t)
        heat[m:] = 0.0
        return np.concatenate(
            (out[0, :m] + heat[:m] * batch.inv_capacity[0, :m], [out_quad[0, 0], heat.sum()])
        )

    times = mms.T_END * np.array([0.25, 0.5, 0.75, 1.0])
    y0 = np.concatenate((Y[0, :m], [0.0, 0.0]))
    sol = solve_ivp(
        f,
        (0.0, mms.T_END),
        y0,
        method="BDF",
        t_eval=times,
        rtol=1e-11,
        atol=np.concatenate((np.full(m, 1e-13 * y0[0]), [1e-12, 1e-12])),
    )
    assert sol.success, sol.message
    error = 0.0
    for j, t in enumerate(times):
        Y[0, :m] = sol.y[:m, j]
        Y[0, m:] = model.to_cvode(mms.exact(1.0, t))
        T = model.from_cvode(Y, np.full((1, nodes), mms.T0))
        error = max(error, np.abs(T[0] - mms.exact(sc.grid.xi, t)).max())
    jump = (
        model.surface_energy_jump(radius, np.array([mms.T0]), T[:, -1])[0]
        if model.dirichlet
        else 0.0
    )
    dE = (model.energy(T, radius) - model.energy(T_start, radius))[0]
    return {
        "error": error,
        "dE": dE,
        "E_in": sol.y[m, -1],
        "E_source": sol.y[m + 1, -1],
        "jump": jump,
    }


@pytest.mark.parametrize("kind", ["flux", "dirichlet"])
def test_temperature_dependent_properties_converge_spectrally(kind):
    """lambda(T) and c_p(T) (quadratic laws), manufactured solution: the max node error
    over t_end / 4 .. t_end falls by >= 10x per two nodes from 6 to 12 nodes (measured
    0.94 K, 5.6e-3, 1.3e-5, 8.9e-9 K: 170x, 440x, 1400x; at 14 nodes solve_ivp's own
    error, ~1e-8 K, is reached) and is below 1e-6 of the 540 K range at 14 (FV: 2.4e-5 at
    M = 80). The energy balance closes to 1e-10 of the heat moved."""
    ladder = (6, 8, 10, 12, 14)
    runs = [solve_manufactured(m, kind) for m in ladder]
    errors = np.array([r["error"] for r in runs])
    assert (errors[1:-1] <= 0.1 * errors[:-2]).all(), errors
    assert errors[-1] <= 1e-6 * mms.RANGE, errors
    for s in runs:
        supplied = s["E_in"] + s["E_source"] + s["jump"]
        scale = max(abs(s["E_in"]), abs(s["E_source"]), abs(s["dE"]))
        assert abs(s["dE"] - supplied) <= 1e-10 * scale, s


def test_porous_and_core_scenes_refuse_the_spectral_scheme():
    """A scene with species names grid.scheme in its error; too many nodes name grid.nodes."""
    from tests.test_integrator_contract import CORE, POROUS

    for data in (POROUS, CORE):
        bad = {**data, "grid": {"nodes": 8, "scheme": "spectral"}}
        with pytest.raises(ParscaleError) as info:
            Scene.from_dict(bad)
        assert info.value.field == "grid.scheme"
        assert "fv" in str(info.value)
    with pytest.raises(ParscaleError) as info:
        scene(65)
    assert info.value.field == "grid.nodes"
    with pytest.raises(ParscaleError) as info:
        Scene.from_dict({**POROUS, "grid": {"nodes": 8, "scheme": "chebyshev"}})
    assert info.value.field == "grid.scheme"


@pytest.mark.parametrize("integrator", ["exact", "ros2", "cvode"])
def test_held_surface_energy_closes_under_jumping_data(integrator):
    """A held surface (T_wall and q_source jumping every step): the stored energy changes by
    the reported surface heat plus the source to 1e-10 (the held node's whole conduction
    row carries the surface flow)."""
    system = ParticleSystem(scene(10, "dirichlet", integrator, T_wall=T_ENV))
    rng = np.random.default_rng(3)
    n = 4
    ids = np.arange(n)
    system.add(ids, rng.uniform(5e-4, 2e-3, n), rng.uniform(600.0, 900.0, n))
    E0 = system.outputs(ids, ["energy"])["energy"]
    V = 4 / 3 * np.pi * system.store.radius**3
    supplied = np.zeros(n)
    for _ in range(30):
        bc = {"T_wall": rng.uniform(300, 1000, n), "q_source": rng.uniform(0, 1e5, n)}
        res = system.advance(ids, 1e-3, bc, outputs=["Q_surface"])
        assert res.ok.all()
        supplied += (res.outputs["Q_surface"] + bc["q_source"] * V) * 1e-3
    dE = system.outputs(ids, ["energy"])["energy"] - E0
    assert np.abs(dE - supplied).max() <= 1e-10 * np.abs(supplied).max()
