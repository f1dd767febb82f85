"""Porous particles with properties that follow temperature and composition.

* lambda(T) and c_p(T) laws (the heat variable is then the node energy density);
* species heat capacities and conductivities (``[species.<name>] heat_capacity``,
  ``conductivity``; reaction heats follow Kirchhoff's law from
  ``material.reference_temperature``);
* D(T) = D (T / T_ref)^n for gas species.

Verified here: second order of a manufactured solution with lambda(T), c_p(T) and
composition offsets; energy balances to round-off with both integrators; the
Jacobian against central differences; the adiabatic Kirchhoff case against an
independent integration (the start-of-step lag converges with the coupling step);
the limits (constant laws, zero coefficients, uniform compositions) against the
constant-property model; configuration errors naming their key.
"""

import copy
from functools import cache

import numpy as np
import pytest
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.server.grid import SpectralGrid
from parscale.server.models.porous import PorousParticle
from parscale.server.models.porous_spectral import porous_particle
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem
from scipy.integrate import solve_ivp

from tests.support.constants import GAS_CONSTANT
from tests.support.jacobian_check import assert_jacobian_matches
from tests.test_drying import DRYING
from tests.test_manufactured import (
    CP,
    DT,
    H_FLUID,
    LAMBDA,
    RHO,
    T0,
    T_END,
    K,
    R,
    exact,
    fluid_temperature,
    gradient,
    shell_quadrature,
    source,
)
from tests.test_porous import RICH

#: RICH with every new option: c_p(T) and lambda(T) laws, a solid carrying heat
#: capacity and conductivity, D(T) for one gas.
LAWS = copy.deepcopy(RICH)
LAWS["material"].update(
    heat_capacity={"polynomial": [600.0, 0.6]},
    conductivity={"T": [600.0, 800.0, 1200.0], "value": [0.5, 0.9, 1.1]},
    reference_temperature=500.0,
)
LAWS["species"]["C"].update(heat_capacity=1.5e4, conductivity=0.2)
LAWS["species"]["O2"].update(diffusivity_exponent=1.75, diffusivity_T_ref=300.0)


def with_solver(data, **solver):
    data = copy.deepcopy(data)
    data["solver"].update(solver)
    return data


# -- manufactured solution ------------------------------------------------------------
#: A passive solid adds a constant heat capacity and conductivity to the laws of
#: tests/test_manufactured.py: rho c_p = rho c(T) + BETA, lambda = lambda(T) + KAPPA.
C_SOLID, CP_SOLID, KAPPA = 5.0, 4e4, 0.4  # kmol/m^3, J/(kmol K), W/(m K)
BETA = C_SOLID * CP_SOLID  # 2e5 J/(m^3 K), a third of rho c


def manufactured_scene(nodes):
    return Scene.from_dict(
        {
            "grid": {"nodes": nodes},
            "material": {
                "density": RHO,
                "heat_capacity": {"polynomial": list(CP)},
                "conductivity": {"polynomial": list(LAMBDA)},
            },
            "boundary": {"T_fluid": T0, "h_fluid": H_FLUID},
            "species": {
                "S": {
                    "phase": "solid",
                    "initial": C_SOLID,
                    "heat_capacity": CP_SOLID,
                    "conductivity": KAPPA,
                }
            },
            "solver": {"integrator": "rosenbrock"},
        }
    )


def porous_source(xi, t):
    """The source of test_manufactured plus the offsets' share, W/m^3."""
    laplacian = (
        -DT
        * np.sin(0.5 * np.pi * t / T_END)
        * K**2
        * (np.cos(K * xi) + 2.0 * np.sinc(K * xi / np.pi))
        / R**2
    )
    T_t = DT * 0.5 * np.pi / T_END * np.cos(0.5 * np.pi * t / T_END) * np.cos(K * xi)
    return source(xi, t) + BETA * T_t - KAPPA * laplacian


def porous_fluid_temperature(t):
    """T_fluid with h (T_fluid - T_s) = (lambda(T_s) + KAPPA) T_r(R), K."""
    return fluid_temperature(t) + KAPPA * gradient(1.0, t) / H_FLUID


@cache
def manufactured(nodes):
    """Integrate the model's semi-discrete heat equation (the solid is passive) plus the
    node-averaged source; return the max node error (K) at t_end/4 .. t_end and the
    energy balance terms (J)."""
    sc = manufactured_scene(nodes)
    model = PorousParticle(sc.grid, sc.chemistry, sc.material)
    assert model.stores_energy and model.n_vars == 2
    radius = np.array([R])
    bc = {k: np.array([v]) for k, v in sc.boundary.defaults.items()}
    T_start = np.full((1, nodes), T0)
    Y = model.pack(T_start, np.full((1, nodes, 1), C_SOLID))
    batch = model.prepare(radius, bc, model.start_temperature(Y, None))
    area_h = 4.0 * np.pi * R**2 * H_FLUID
    r_q, w_q = shell_quadrature(sc.grid)
    heat_per_volume = 1.0 / batch.volume[0]

    def f(t, y):
        Y[0, :, 0] = y[:nodes]
        batch.surface_in[0, 0] = area_h * porous_fluid_temperature(t)
        dY, quad = model.rhs(Y, batch)
        heat = (w_q * porous_source(r_q / R, t)).sum(axis=1)  # W per control volume
        return np.concatenate((dY[0, :, 0] + heat * heat_per_volume, [quad[0, 0], heat.sum()]))

    i = np.arange(nodes)
    sparsity = np.zeros((nodes + 2, nodes + 2))
    sparsity[i, i] = sparsity[i[1:], i[:-1]] = sparsity[i[:-1], i[1:]] = 1.0
    sparsity[nodes, nodes - 1] = 1.0
    times = T_END * np.array([0.25, 0.5, 0.75, 1.0])
    y0 = np.concatenate((Y[0, :, 0], [0.0, 0.0]))
    sol = solve_ivp(
        f,
        (0.0, T_END),
        y0,
        method="BDF",
        t_eval=times,
        rtol=1e-10,
        atol=np.concatenate((np.full(nodes, 1e-12 * y0[0]), [1e-12, 1e-12])),
        jac_sparsity=sparsity,
    )
    assert sol.success, sol.message
    error = 0.0
    for j, t in enumerate(times):
        Y[0, :, 0] = sol.y[:nodes, j]
        T = model.end_temperature(Y, model.start_temperature(Y, None))
        error = max(error, np.abs(T[0] - exact(sc.grid.xi, t)).max())
    C = Y[..., 1:]
    dE = (model.energy(T, radius, C) - model.energy(T_start, radius, C))[0]
    return {
        "error": error,
        "dE": dE,
        "supplied": sol.y[nodes, -1] + sol.y[nodes + 1, -1],
        "scale": abs(sol.y[nodes + 1, -1]),
    }


def test_manufactured_source_includes_the_offsets():
    """The added terms are what the offsets contribute: beta T_t - kappa laplacian(T)."""
    xi, t = np.linspace(0.2, 1.0, 9), 0.4 * T_END
    e = 1e-4
    T_t = (exact(xi, t + e * T_END) - exact(xi, t - e * T_END)) / (2 * e * T_END)
    r = R * xi
    lap = (
        ((r + e * R) ** 2 * gradient(xi + e, t) - (r - e * R) ** 2 * gradient(xi - e, t))
        / (2 * e * R)
        / r**2
    )
    added = porous_source(xi, t) - source(xi, t)
    expected = BETA * T_t - KAPPA * lap
    assert np.abs(added - expected).max() <= 1e-6 * np.abs(expected).max()  # O(e^2)


def test_manufactured_solution_is_second_order_and_closes_energy():
    """Max node error on M = 10, 20, 40, 80 (measured): 1.024, 0.229, 0.0543, 0.0132 K
    (2.5e-5 of the 540 K range at M = 80); orders 2.16, 2.08, 2.04, as the heat model's.
    Energy closes to 1e-10 of the source heat on every grid (measured <= 4e-16)."""
    runs = [manufactured(m) for m in (10, 20, 40, 80)]
    errors = np.array([r["error"] for r in runs])
    orders = np.log2(errors[:-1] / errors[1:])
    assert (orders >= 1.8).all(), (errors, orders)
    assert errors[-1] < 0.02, errors
    for r in runs:
        assert abs(r["dE"] - r["supplied"]) <= 1e-10 * r["scale"], r


# -- energy balances ----------------------------------------------------------------
def drive(
    data,
    integrator,
    *,
    steps=12,
    dirichlet=False,
    resize=False,
    T_start=None,
    radius=(1e-3, 2e-3, 5e-4, 1.5e-3),
):
    """Step four particles through random boundary data; return the change of stored
    energy and what crossed the surface, came from reactions or with a resize (J)."""
    data = with_solver(data, integrator=integrator, rtol=1e-4, atol=1e-3, atol_concentration=1e-7)
    gas = [n for n, sp in data["species"].items() if sp["phase"] == "gas"]
    if dirichlet:
        data["boundary"] = {"kind": "dirichlet", "T_wall": 850.0}
        data["material"]["emissivity"] = 0.0
    s = ParticleSystem(Scene.from_dict(data))
    ids = np.arange(4)
    s.add(ids, np.array(radius), np.array(T_start or [700.0, 750.0, 800.0, 900.0]))
    rng = np.random.default_rng(3)
    E0 = s.outputs(ids, ["energy"])["energy"]
    supplied = np.zeros(4)
    for k in range(steps):
        dt = rng.uniform(5e-3, 2e-2)
        bc = {
            "c_fluid": rng.uniform(1e-3, 0.02, (4, len(gas))),
            "k_mass": rng.uniform(0.05, 0.3, (4, len(gas))),
        }
        bc.update(
            {"T_wall": rng.uniform(700, 1000, 4)}
            if dirichlet
            else {"T_fluid": rng.uniform(600, 1000, 4), "Q_contact": rng.uniform(-0.05, 0.05, 4)}
        )
        if resize and k == steps // 2:
            bc["radius"] = s.store.radius * rng.uniform(0.8, 1.2, 4)
        res = s.advance(ids, dt, bc, outputs=["Q_surface", "Q_reaction", "energy", "E_resize"])
        assert res.ok.all(), res.report.messages
        out = res.outputs
        supplied += (out["Q_surface"] + out["Q_reaction"]) * dt + out["E_resize"]
    return out["energy"] - E0, supplied


@pytest.mark.parametrize("dirichlet, resize", [(False, False), (False, True), (True, False)])
def test_energy_closes_to_round_off_with_laws_and_composition_rosenbrock(dirichlet, resize):
    """Laws, a solid whose heat capacity and conductivity leave as it burns, D(T),
    radiation, random boundary data (and a resize): measured <= 1e-13."""
    dE, supplied = drive(LAWS, "rosenbrock", dirichlet=dirichlet, resize=resize)
    assert np.abs(dE - supplied).max() <= 1e-10 * np.abs(supplied).max()


def test_energy_closes_to_round_off_with_laws_and_composition_cvode():
    """CVODE's difference-quotient band Jacobian misses the reaction-heat quadrature's
    dependence on inner nodes (tests/test_porous.py), so the reactions here carry no
    heat of their own at T_ref; they still heat the particle by Kirchhoff's law (the
    solid's heat capacity leaves with it). Measured 2e-11 (rtol 1e-4)."""
    data = copy.deepcopy(LAWS)
    for reaction in data["reactions"]:
        reaction["enthalpy"] = 0.0
    dE, supplied = drive(data, "cvode")
    assert np.abs(supplied).max() > 0.0
    assert np.abs(dE - supplied).max() <= 1e-10 * np.abs(supplied).max()


WET = copy.deepcopy(DRYING)
WET.update(
    material={
        "density": 300.0,
        "heat_capacity": {"polynomial": [800.0, 0.5]},
        "conductivity": {"polynomial": [0.05, 1e-4]},
        "reference_temperature": 350.0,
    },
    boundary={"T_fluid": 420.0, "h_fluid": 200.0},
)
WET["species"]["EtOH_l"].update(heat_capacity=1.12e5, conductivity=0.17)
WET["species"]["EtOH"].update(
    diffusivity_exponent=1.75, diffusivity_T_ref=350.0, surface="flux", k_mass=0.05, c_fluid=0.0
)
WET["species"]["EtOH"].pop("c_wall")


def test_energy_closes_to_round_off_while_a_liquid_with_heat_capacity_dries():
    """The liquid's heat capacity and conductivity leave as it evaporates (latent heat at
    T_ref by Kirchhoff's law); measured 3e-14."""
    data = with_solver(WET, rtol=1e-5, atol=1e-3)
    s = ParticleSystem(Scene.from_dict(data))
    s.add([0, 1], np.array([1e-3, 6e-4]), np.array([350.0, 360.0]))
    E0 = s.outputs([0, 1], ["energy"])["energy"]
    supplied = np.zeros(2)
    for _ in range(40):
        res = s.advance([0, 1], 0.05, outputs=["Q_surface", "Q_reaction", "energy"])
        assert res.ok.all(), res.report.messages
        supplied += (res.outputs["Q_surface"] + res.outputs["Q_reaction"]) * 0.05
    liquid = s.store.extra("C")[..., 1]
    assert liquid.min() < 0.5 * liquid.max()  # a front has moved in
    dE = res.outputs["energy"] - E0
    assert np.abs(dE - supplied).max() <= 1e-10 * np.abs(supplied).max()


def test_rosenbrock_and_cvode_agree_with_laws():
    """Both integrators on the energy state, tight tolerances: measured 7e-10 K, 2e-11 kmol/m^3."""
    results = []
    for integ in ("rosenbrock", "cvode"):
        s = ParticleSystem(
            Scene.from_dict(
                with_solver(LAWS, integrator=integ, rtol=1e-9, atol=1e-7, atol_concentration=1e-12)
            )
        )
        s.add([0, 1], np.array([1e-3, 2e-3]), np.array([750.0, 900.0]))
        for _ in range(5):
            assert s.advance([0, 1], 0.02).ok.all()
        results.append((s.store.T.copy(), s.store.extra("C").copy()))
    (T_a, C_a), (T_b, C_b) = results
    assert np.abs(T_a - T_b).max() < 1e-5
    assert np.abs(C_a - C_b).max() < 1e-9


# -- the Jacobian --------------------------------------------------------------------------
def check_jacobian(model, Y, radius, bc):
    """Central differences of rhs and quadratures against the analytic Jacobian."""
    batch = model.prepare(radius, bc, model.start_temperature(Y, None))
    assert_jacobian_matches(model, Y, batch)


def boundary(sc, n, **species):
    values = {**sc.boundary.defaults, **{k: v for k, v in species.items()}}
    return {k: np.full((n, *np.shape(val)), val, float) for k, val in values.items()}


@pytest.mark.parametrize("scheme", ["fv", "spectral"])
@pytest.mark.parametrize("surface", ["flux", "dirichlet"])
def test_jacobian_with_laws_composition_and_diffusivity_law(surface, scheme, rng):
    data = copy.deepcopy(LAWS)
    data["grid"]["scheme"] = scheme
    if surface == "dirichlet":
        data["boundary"] = {"kind": "dirichlet", "T_wall": 850.0}
        data["material"]["emissivity"] = 0.0
        data["species"]["CO2"].update(surface="dirichlet", c_wall=0.003)
    sc = Scene.from_dict(data)
    model = porous_particle(sc.grid, sc.chemistry, sc.material, surface)
    assert model.stores_energy and model.conductivity_law is not None
    n, m = 3, sc.grid.nodes
    T = rng.uniform(700, 1100, (n, m))
    C = np.concatenate(
        (rng.uniform(1e-4, 1e-2, (n, m, 2)), rng.uniform(2.0, 18.0, (n, m, 1))), axis=2
    )
    Y = model.pack(T, C)
    bc = boundary(
        sc,
        n,
        c_fluid=[0.01, 0.002],
        k_mass=[0.2, 0.15],
        N_imposed=[1e-12, 0.0],
        c_wall=[0.0, 0.003],
    )
    if surface == "dirichlet":
        model.impose_held(Y, np.array([1e-3, 2e-3, 5e-4]), bc)
    check_jacobian(model, Y, np.array([1e-3, 2e-3, 5e-4]), bc)


@pytest.mark.parametrize("scheme", ["fv", "spectral"])
def test_jacobian_of_a_drying_particle_with_laws(scheme, rng):
    """Energy state and amount state (1/eps_g) at once; the spectral model's too, built on
    its grid directly (scenes with a liquid refuse that scheme)."""
    sc = Scene.from_dict(WET)
    grid = sc.grid if scheme == "fv" else SpectralGrid(sc.grid.nodes)
    model = porous_particle(grid, sc.chemistry, sc.material)
    n, m = 2, sc.grid.nodes
    T = rng.uniform(330, 380, (n, m))
    liquid = rng.uniform(0.0, 0.9, (n, m)) * 0.9 * 774.4 / 46.07
    eps_g = sc.chemistry.gas_porosity(np.stack((np.zeros((n, m)), liquid), axis=-1))
    C = np.stack((rng.uniform(1e-3, 5e-3, (n, m)) * eps_g, liquid), axis=-1)
    check_jacobian(
        model,
        model.pack(T, C),
        np.array([1e-3, 6e-4]),
        boundary(sc, n, c_fluid=[0.0], k_mass=[0.05], N_imposed=[0.0], c_wall=[0.0]),
    )


# -- composition-dependent heat capacity: the adiabatic Kirchhoff case -------------------------
#: S -> P (solids) in an adiabatic particle, uniform: T follows from the stored energy
#: rho c T + (c_S cp_S + c_P cp_P)(T - T_ref) = e_0 - dH (c_S0 - c_S) alone.
KIRCHHOFF = dict(
    rho_c=1.5e6, cp_S=3e4, cp_P=1e4, c_S0=20.0, dH=-1.5e6, T_ref=300.0, A=12.0, E=2e7, T0=500.0
)


def kirchhoff_scene():
    k = KIRCHHOFF
    return Scene.from_dict(
        {
            "grid": {"nodes": 4},
            "material": {
                "density": 1000.0,
                "heat_capacity": k["rho_c"] / 1000.0,
                "conductivity": 1.0,
                "reference_temperature": k["T_ref"],
            },
            "boundary": {"h_fluid": 0.0},
            "species": {
                "S": {"phase": "solid", "initial": k["c_S0"], "heat_capacity": k["cp_S"]},
                "P": {"phase": "solid", "heat_capacity": k["cp_P"]},
            },
            "reactions": [
                {
                    "stoichiometry": {"S": -1.0, "P": 1.0},
                    "orders": {"S": 1.0},
                    "A": k["A"],
                    "E": k["E"],
                    "enthalpy": k["dH"],
                }
            ],
            "solver": {
                "integrator": "rosenbrock",
                "rtol": 1e-10,
                "atol": 1e-8,
                "atol_concentration": 1e-12,
            },
        }
    )


def kirchhoff_temperature(c_S):
    k = KIRCHHOFF
    beta = c_S * k["cp_S"] + (k["c_S0"] - c_S) * k["cp_P"]
    e0 = k["rho_c"] * k["T0"] + k["c_S0"] * k["cp_S"] * (k["T0"] - k["T_ref"])
    e = e0 - k["dH"] * (k["c_S0"] - c_S)
    return (e + beta * k["T_ref"]) / (k["rho_c"] + beta)


def kirchhoff_reference(times):
    k = KIRCHHOFF

    def rate(t, c):
        return -k["A"] * np.exp(-k["E"] / (GAS_CONSTANT * kirchhoff_temperature(c))) * c

    sol = solve_ivp(
        rate, (0.0, times[-1]), [k["c_S0"]], method="LSODA", t_eval=times, rtol=1e-12, atol=1e-14
    )
    return sol.y[0]


def test_kirchhoff_adiabatic_case_converges_with_the_coupling_step():
    """Heat capacity 2.0e6 -> 1.7e6 J/(m^3 K) as S turns into P; the reaction heats the
    particle by -dH(T) = 1.5e6 + 2e4 (T - 300) J/kmol. The coupling step's lag (c_p of the
    step's start composition within it, T from the stored energy at its end) errs by
    O(dc dT) per step: measured conversion errors 1.27e-5, 3.18e-6, 7.95e-7 for dt = 0.4,
    0.2, 0.1 s up to t = 4 s (X = 0.35, T = 520 K): second order in the step. The
    temperature is the exact function of the conversion at every step end (measured
    4e-10 K, the round-off of energies of 1e9 J/m^3)."""
    times = np.arange(1, 11) * 0.4
    c_ref = kirchhoff_reference(times)
    errors = []
    for dt in (0.4, 0.2, 0.1):
        s = ParticleSystem(kirchhoff_scene())
        s.add([0], 1e-3, KIRCHHOFF["T0"])
        per = round(0.4 / dt)
        worst = 0.0
        for k in range(1, 10 * per + 1):
            res = s.advance([0], dt, outputs=["T_profile", "c_profile"])
            assert res.ok.all()
            c_S = res.outputs["c_profile"][0, :, 0]
            T = res.outputs["T_profile"][0]
            assert np.abs(T - kirchhoff_temperature(c_S)).max() < 1e-8
            if k % per == 0:
                worst = max(worst, abs(c_S[0] - c_ref[k // per - 1]) / KIRCHHOFF["c_S0"])
        errors.append(worst)
    errors = np.array(errors)
    assert 0.3 < 1.0 - c_ref[-1] / KIRCHHOFF["c_S0"] < 0.4
    assert errors[0] < 5e-5
    assert (errors[1:] < 0.3 * errors[:-1]).all(), errors  # order >= 1.7


# -- limits -----------------------------------------------------------------------------
def run(data, steps=6, T_start=(750.0, 900.0)):
    s = ParticleSystem(Scene.from_dict(data))
    s.add([0, 1], np.array([1e-3, 2e-3]), np.array(T_start))
    names = [
        n
        for n in ("T_profile", "c_profile", "Q_surface", "Q_reaction", "energy")
        if n in s.output_names
    ]
    out = None
    for _ in range(steps):
        res = s.advance([0, 1], 0.02, outputs=names)
        assert res.ok.all()
        out = res.outputs
    return out


def test_constant_laws_reproduce_the_constant_properties_to_round_off():
    """c_p as a constant polynomial, lambda as a one-point table: measured 2e-14 relative."""
    data = copy.deepcopy(RICH)
    data["material"].update(
        heat_capacity={"polynomial": [1000.0]}, conductivity={"T": [300.0], "value": [0.8]}
    )
    a, b = run(RICH), run(data)
    for name in a:
        assert np.abs(a[name] - b[name]).max() <= 1e-11 * np.abs(a[name]).max(), name


def test_zero_coefficients_change_nothing_bit_for_bit():
    data = copy.deepcopy(RICH)
    data["species"]["C"].update(heat_capacity=0.0, conductivity=0.0)
    data["species"]["O2"].update(diffusivity_exponent=0.0, diffusivity_T_ref=300.0)
    a, b = run(RICH), run(data)
    assert all(np.array_equal(a[name], b[name]) for name in a)


def test_uniform_composition_equals_the_mixed_material():
    """A solid that never reacts adds c cp to rho c_p and its conductivity to lambda; a
    liquid its volume fraction times its conductivity: the same particle as a material
    with those constants (to round-off; measured 7e-16)."""
    base = {
        "grid": {"nodes": 8},
        "material": {"density": 1000.0, "heat_capacity": 800.0, "conductivity": 0.5},
        "boundary": {"T_fluid": 1000.0, "h_fluid": 300.0},
        "pores": {"porosity": 0.5},
        "species": {
            "A": {"phase": "gas", "diffusivity": 1e-5, "k_mass": 0.1},
            "S": {"phase": "solid", "initial": 4.0},
            "L": {"phase": "liquid", "initial": 5.0, "molar_mass": 18.0, "density": 1000.0},
        },
        "solver": {
            "integrator": "rosenbrock",
            "rtol": 1e-6,
            "atol": 1e-4,
            "atol_concentration": 1e-10,
        },
    }
    mixed = copy.deepcopy(base)
    mixed["species"]["S"].update(heat_capacity=5e4, conductivity=0.3)
    mixed["species"]["L"].update(conductivity=0.6)
    mixed["material"].update(heat_capacity={"polynomial": [800.0]})  # an energy state
    flat = copy.deepcopy(base)
    flat["material"].update(
        heat_capacity=800.0 + 4.0 * 5e4 / 1000.0, conductivity=0.5 + 0.3 + 5.0 * 18.0 / 1000.0 * 0.6
    )
    a, b = run(mixed, T_start=(400.0, 600.0)), run(flat, T_start=(400.0, 600.0))
    for name in ("T_profile", "c_profile", "Q_surface"):
        assert np.abs(a[name] - b[name]).max() <= 1e-11 * np.abs(a[name]).max(), name
    # the stored energy differs by the solid's c cp T_ref (its sensible heat is counted
    # from the reference temperature)
    volume = 4.0 / 3.0 * np.pi * np.array([1e-3, 2e-3]) ** 3
    assert a["energy"] - b["energy"] == pytest.approx(-4.0 * 5e4 * 298.15 * volume, rel=1e-9)


def test_diffusivity_law_at_twice_its_reference_temperature_doubles_it():
    from tests.test_porous import WEN

    law = copy.deepcopy(WEN)
    law["species"]["A"].update(diffusivity_exponent=1.0, diffusivity_T_ref=150.0)
    doubled = copy.deepcopy(WEN)
    doubled["species"]["A"]["diffusivity"] = 4e-4
    a, b = run(law, T_start=(300.0, 300.0)), run(doubled, T_start=(300.0, 300.0))
    assert np.abs(a["c_profile"] - b["c_profile"]).max() <= 1e-14 * a["c_profile"].max()


# -- configuration errors -----------------------------------------------------------------------
@pytest.mark.parametrize(
    "edit, key",
    [
        (lambda d: d["species"]["O2"].update(heat_capacity=3e4), "species.O2.heat_capacity"),
        (lambda d: d["species"]["O2"].update(conductivity=0.03), "species.O2.conductivity"),
        (
            lambda d: d["species"]["C"].update(initial=0.0, conductivity=0.1),
            "species.C.conductivity",
        ),
        (lambda d: d["species"]["C"].update(heat_capacity=-1.0), "species.C.heat_capacity"),
        (
            lambda d: d["species"]["C"].update(diffusivity_exponent=1.0),
            "species.C.diffusivity_exponent",
        ),
        (
            lambda d: d["species"]["O2"].update(diffusivity_exponent=1.75),
            "species.O2.diffusivity_T_ref",
        ),
        (
            lambda d: d["species"]["O2"].update(diffusivity_T_ref=300.0),
            "species.O2.diffusivity_T_ref",
        ),
        (
            lambda d: d["species"]["O2"].update(diffusivity_exponent=9.0, diffusivity_T_ref=300.0),
            "species.O2.diffusivity_exponent",
        ),
        (
            lambda d: d["material"].update(reference_temperature=298.0),
            "material.reference_temperature",
        ),
        (
            lambda d: d["material"].update(heat_capacity={"polynomial": [100.0, -1.0]}),
            "material.heat_capacity",
        ),
        (
            lambda d: (
                d.pop("material"),
                d.pop("boundary"),
                d["species"]["C"].update(heat_capacity=1e4),
            ),
            "species.C.heat_capacity",
        ),
    ],
)
def test_bad_property_options_name_the_key(edit, key):
    data = copy.deepcopy(RICH)
    edit(data)
    with pytest.raises(ParscaleError) as err:
        Scene.from_dict(data)
    assert err.value.code == ErrorCode.CONFIG and err.value.field == key


def test_a_heat_scene_refuses_the_enthalpy_reference():
    with pytest.raises(ParscaleError) as err:
        Scene.from_dict(
            {
                "grid": {"nodes": 5},
                "material": {
                    "density": 1.0,
                    "heat_capacity": 1.0,
                    "conductivity": 1.0,
                    "reference_temperature": 300.0,
                },
            }
        )
    assert err.value.field == "material.reference_temperature"
