"""Drying: a pore liquid evaporating into the pore gas (Antoine law, latent heat, eps_g)."""

import copy

import numpy as np
import pytest
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.server.models.evaporation import saturation_concentration
from parscale.server.models.porous import PorousParticle
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem

from tests.support.constants import GAS_CONSTANT
from tests.support.jacobian_check import assert_jacobian_matches
from tests.support.reference_drying import (
    quasi_steady_profile,
    quasi_steady_time,
    sharp_front_drying,
)

#: The original's drying case: ethanol, 350 K, wet core r_c/R = 0.5 with full pores.
#: The liquid density times the tortuosity that reproduce its estimate of 3.773 s is
#: 774.4 kg/m^3 (3.7729 s; the range 774.3-774.5 rounds to 3.773).
R, R_CORE, T_DRY = 1e-3, 5e-4, 350.0
ANTOINE = (8.20417, 1642.89, -42.85)
M_ETOH, RHO_L, EPS, D_GAS = 46.07, 774.4, 0.9, 1.1307e-5
C_LIQUID = EPS * RHO_L / M_ETOH  # kmol/m^3 of particle in the core
C_SAT = 133.32 * 10 ** (ANTOINE[0] - ANTOINE[1] / (ANTOINE[2] + T_DRY)) / (GAS_CONSTANT * T_DRY)
D_EFF = EPS * D_GAS  # tau = 1
T_ESTIMATE = quasi_steady_time(R, R_CORE, C_LIQUID, C_SAT, D_EFF)

DRYING = {
    "grid": {"nodes": 21},
    "pores": {"porosity": EPS, "tortuosity": 1.0},
    "species": {
        "EtOH": {
            "phase": "gas",
            "diffusivity": D_GAS,
            "molar_mass": M_ETOH,
            "surface": "dirichlet",
            "c_wall": 0.0,
        },
        "EtOH_l": {
            "phase": "liquid",
            "molar_mass": M_ETOH,
            "density": RHO_L,
            "initial": C_LIQUID,
            "core_radius": R_CORE / R,
        },
    },
    "evaporation": [
        {
            "liquid": "EtOH_l",
            "vapour": "EtOH",
            "antoine": list(ANTOINE),
            "k": 1e6,
            "latent_heat": 3.9e7,
        }
    ],
    "solver": {"integrator": "rosenbrock", "rtol": 1e-6, "atol_concentration": 1e-7},
}


def drying_scene(nodes=21, k=1e6, **edits):
    data = copy.deepcopy(DRYING)
    data["grid"]["nodes"] = nodes
    data["evaporation"][0]["k"] = k
    for key, value in edits.items():
        data[key] = value
    return Scene.from_dict(data)


def run_drying(nodes, k, dt, *, until=1e-3, snapshot=None):
    """Dry the original's particle; return the time the liquid falls to ``until`` of its
    start (interpolated), the relative mole-balance residual, and the state at ``snapshot``."""
    s = ParticleSystem(drying_scene(nodes, k))
    s.add([0], R, T_DRY)
    model = s.model
    n0 = model.amounts(s.store.extra("C"), s.store.radius)[0]
    left = 0.0
    t, liquid, state = 0.0, n0[1], None
    while True:
        res = s.advance([0], dt, outputs=["N_surface"])
        assert res.ok.all(), res.report.messages
        left -= res.outputs["N_surface"][0, 0] * dt
        t += dt
        n = model.amounts(s.store.extra("C"), s.store.radius)[0]
        if snapshot is not None and state is None and t >= snapshot - 1e-12:
            state = s.store.extra("C")[0].copy()
        if n[1] <= until * n0[1]:
            t_cross = t - dt + (liquid - until * n0[1]) / (liquid - n[1]) * dt
            break
        liquid = n[1]
    balance = (n.sum() + left - n0.sum()) / n0.sum()
    return t_cross, balance, state, model


def test_estimate_of_the_original_is_reproduced_by_rho_tau_774():
    """t is proportional to rho_L tau: 3.773 s needs rho_L tau = 774.42 kg/m^3 (774.33-774.53
    round to it); ethanol's 789 kg/m^3 at 20 C would give 3.844 s."""
    assert round(T_ESTIMATE, 3) == 3.773
    assert 3.773 / T_ESTIMATE * RHO_L == pytest.approx(774.42, abs=0.01)
    assert round(quasi_steady_time(R, R_CORE, EPS * 789.0 / M_ETOH, C_SAT, D_EFF), 3) == 3.844


def test_vapour_storage_shifts_the_sharp_front_time_by_1e_4_only():
    """The estimate neglects vapour storage (delta = eps c* / c_Lp = 1.95e-3); the sharp-front
    solution with storage dries at 3.772527 s, -9.8e-5 relative: the first-order effects of
    the vapour left in the opened pores (faster) and the vapour stored in the shell (less
    flux) cancel; measured -9.8e-5, -3.0e-3, -1.5e-2 at delta x 1, 10, 30 (~delta^1.5)."""
    delta = EPS * C_SAT / C_LIQUID
    assert delta == pytest.approx(1.953e-3, rel=1e-3)
    t = sharp_front_drying(R, R_CORE, C_LIQUID, C_SAT, D_EFF, EPS)
    assert t / T_ESTIMATE - 1 == pytest.approx(-9.8e-5, abs=1e-5)
    t10 = sharp_front_drying(R, R_CORE, C_LIQUID / 10, C_SAT, D_EFF, EPS) * 10
    assert t10 / T_ESTIMATE - 1 == pytest.approx(-3.0e-3, abs=2e-4)


#: The sharp-front time for the liquid to fall to 1e-3 of its start (r_f = 0.1 r_c),
#: reference_drying (100 and 200 cells agree to 5e-7 s); the quasi-steady estimate of
#: the same is 3.718192 s.
T_SHARP_1E3 = 3.716797


def test_reference_time_to_a_thousandth():
    t = sharp_front_drying(R, R_CORE, C_LIQUID, C_SAT, D_EFF, EPS, end_fraction=0.1, complete=False)
    assert t == pytest.approx(T_SHARP_1E3, abs=2e-6)


def test_drying_time_and_mole_balance():
    """M = 21, k = 1e6 1/s, coupling step 0.01 s: the time to 99.9 % dry within 6e-4 of
    the sharp-front reference (measured +5.5e-4), and liquid + vapour + what left through
    the surface balance to round-off (measured 1e-15)."""
    t, balance, _, _ = run_drying(21, 1e6, 0.01)
    assert abs(t / T_SHARP_1E3 - 1) < 6e-4  # measured +5.5e-4
    assert abs(balance) < 1e-12


@pytest.mark.slow
def test_drying_time_converges_as_the_rate_constant_grows():
    """Finite k spreads the evaporation over sqrt(D_eff / k): measured relative errors
    +5.3e-2, +6.0e-3, +5.5e-4, +4e-6 at k = 1e4 ... 1e7 1/s (M = 21): first order in 1/k
    until the front is sharper than a node."""
    errors = [run_drying(21, k, 0.01)[0] / T_SHARP_1E3 - 1 for k in (1e4, 1e5, 1e6)]
    assert errors[0] > 0.03 and errors[1] < errors[0] / 5 and errors[2] < errors[1] / 5
    assert errors[2] < 1e-3


@pytest.mark.slow
def test_drying_time_with_nodes_and_the_porosity_lag():
    """At k = 1e8 the front is sharp; the error left is the one-step lag of eps_g (face
    diffusivities and c = a / eps_g frozen per coupling step), which grows with M at a
    fixed step (a node dries in fewer steps): measured +1.2e-4 (M = 41), +2.3e-4 (M = 81)
    at dt = 0.01 s; +1.4e-4 at M = 41, dt = 0.0025 s and k = 1e7."""
    for nodes in (41, 81):
        t, balance, _, _ = run_drying(nodes, 1e8, 0.01)
        assert abs(t / T_SHARP_1E3 - 1) < 5e-4, nodes
        assert abs(balance) < 1e-12


def test_vapour_profile_is_the_quasi_steady_one():
    """When the front (from the liquid left) stands at a node, r_f = 0.4 R: the pore-gas
    vapour in the dry shell against c* (1/r - 1/R) / (1/r_f - 1/R), measured 9e-4, 7e-4,
    5e-4 c* at M = 21, 41, 81 (the storage term of order delta = 2e-3 c* is what is left)."""
    s = ParticleSystem(drying_scene(41, 1e7))
    s.add([0], R, T_DRY)
    model = s.model
    n0 = model.amounts(s.store.extra("C"), s.store.radius)[0, 1]
    while model.amounts(s.store.extra("C"), s.store.radius)[0, 1] > 0.8**3 * n0:
        assert s.advance([0], 0.005).ok.all()
    C = s.store.extra("C")
    r_f = R_CORE * (model.amounts(C, s.store.radius)[0, 1] / n0) ** (1 / 3)
    assert r_f == pytest.approx(0.4 * R, rel=1e-3)
    r = model.grid.xi * R
    shell = r > r_f + 0.5 * R / 40  # beyond the front node
    c = model.pore_gas_concentration(C)[0, shell, 0]
    error = np.abs(c - quasi_steady_profile(r[shell], r_f, R, C_SAT)).max()
    assert error < 1.5e-3 * C_SAT
    # the wet core is saturated and its pores are full (down to the floor)
    core = r < 0.35 * R
    assert np.allclose(model.pore_gas_concentration(C)[0, core, 0], C_SAT, rtol=1e-6)
    assert np.allclose(model.gas_porosity(C)[0, core], 1e-3 * EPS)


# -- the pieces ----------------------------------------------------------------------------
def test_saturation_concentration_and_its_slope():
    T = np.array([300.0, 350.0, 420.0])
    c, dc = saturation_concentration(T, *ANTOINE)
    p = 133.32 * 10 ** (ANTOINE[0] - ANTOINE[1] / (ANTOINE[2] + T))
    np.testing.assert_allclose(c, p / (GAS_CONSTANT * T), rtol=1e-14)
    assert c[1] == pytest.approx(0.0328355, rel=1e-5)
    h = 1e-4
    fd = (
        saturation_concentration(T + h, *ANTOINE)[0] - saturation_concentration(T - h, *ANTOINE)[0]
    ) / (2 * h)
    np.testing.assert_allclose(dc, fd, rtol=1e-8)
    # the original's slope lacked B ln10 / (C + T)^2: 12x too small at 350 K
    assert dc[1] / (c[1] * -1.0 / 350.0) < -10


#: A non-isothermal wet particle with everything at once: vapour + air (Knudsen),
#: a liquid, a solid, a reaction that consumes the liquid, radiation.
WET_RICH = {
    "grid": {"nodes": 9},
    "material": {
        "density": 1200.0,
        "heat_capacity": 1000.0,
        "conductivity": 0.8,
        "emissivity": 0.5,
    },
    "boundary": {"T_fluid": 380.0, "h_fluid": 60.0, "T_radiation": 400.0},
    "pores": {"porosity": 0.6, "tortuosity": 1.5, "pore_radius": 1e-7},
    "species": {
        "W": {
            "phase": "gas",
            "diffusivity": 2.5e-5,
            "molar_mass": 18.0,
            "c_fluid": 0.002,
            "k_mass": 0.1,
        },
        "N2": {
            "phase": "gas",
            "diffusivity": 2e-5,
            "molar_mass": 28.0,
            "c_fluid": 0.03,
            "k_mass": 0.1,
            "initial": 0.03,
        },
        "S": {"phase": "solid", "initial": 5.0},
        "W_l": {
            "phase": "liquid",
            "molar_mass": 18.0,
            "density": 1000.0,
            "initial": 20.0,
            "core_radius": 0.7,
        },
    },
    "reactions": [
        {
            "stoichiometry": {"W_l": -1.0, "S": -1.0},
            "orders": {"W_l": 1.0},
            "A": 0.05,
            "E": 2e7,
            "enthalpy": -1e7,
        }
    ],
    "evaporation": [
        {
            "liquid": "W_l",
            "vapour": "W",
            "antoine": [8.07131, 1730.63, -39.724],
            "k": 200.0,
            "latent_heat": 4.07e7,
            "c_minimum": 1e-2,
        }
    ],
    "solver": {"integrator": "rosenbrock", "rtol": 1e-4, "atol": 1e-3, "atol_concentration": 1e-7},
}


@pytest.mark.parametrize("dirichlet", [False, True])
def test_jacobian_matches_finite_differences(dirichlet, rng):
    data = copy.deepcopy(WET_RICH)
    if dirichlet:
        data["species"]["W"].update(surface="dirichlet", c_wall=0.001)
    sc = Scene.from_dict(data)
    model = PorousParticle(sc.grid, sc.chemistry, sc.material)
    assert sc.chemistry.names == ("W", "N2", "S", "W_l") and model.wet
    n, m, v = 3, sc.grid.nodes, model.n_vars
    Y = np.empty((n, m, v))
    Y[..., 0] = rng.uniform(320, 400, (n, m))
    Y[..., 1:3] = rng.uniform(1e-3, 3e-2, (n, m, 2))
    Y[..., 3] = rng.uniform(1.0, 5.0, (n, m))
    Y[..., 4] = rng.uniform(0.5, 30.0, (n, m))  # eps_g from 0.06 to 0.59
    Y[0, 2, 4] = 4e-3  # inside the ramp, below c_minimum
    radius = np.array([1e-3, 2e-3, 5e-4])
    bc = {
        k: np.full((n, *np.shape(val)), val)
        for k, val in {
            **sc.boundary.defaults,
            "c_fluid": [0.002, 0.03],
            "k_mass": [0.1, 0.1],
            "N_imposed": [1e-12, 0.0],
            "c_wall": [0.001, 0.0],
        }.items()
    }
    batch = model.prepare(radius, bc, model.start_temperature(Y.reshape(n, -1), None))
    assert_jacobian_matches(model, Y, batch, 1e-6, capped={(2, 4): 1e-9})  # the ramp


def drive_wet(steps=12, adiabatic=False):
    data = copy.deepcopy(WET_RICH)
    if adiabatic:
        data["boundary"] = {"h_fluid": 0.0}
        data["material"]["emissivity"] = 0.0
        data["reactions"] = []
    s = ParticleSystem(Scene.from_dict(data))
    ids = np.arange(3)
    radius = np.array([1e-3, 2e-3, 5e-4])
    s.add(ids, radius, np.array([330.0, 350.0, 370.0]))
    model = s.model
    n0 = model.amounts(s.store.extra("C"), radius)
    E0 = s.outputs(ids, ["energy"])["energy"]
    heat, moles, rxn_heat = np.zeros(3), np.zeros((3, 2)), np.zeros(3)
    rng = np.random.default_rng(5)
    for _ in range(steps):
        dt = rng.uniform(0.02, 0.08)
        c_fluid = rng.uniform(0.0, [0.01, 0.03], (3, 2))  # W: c*(330 K) = 0.0063
        res = s.advance(
            ids,
            dt,
            {"c_fluid": c_fluid},
            outputs=["Q_surface", "Q_reaction", "N_surface", "energy", "T_mean"],
        )
        assert res.ok.all(), res.report.messages
        heat += (res.outputs["Q_surface"] + res.outputs["Q_reaction"]) * dt
        rxn_heat += res.outputs["Q_reaction"] * dt
        moles += res.outputs["N_surface"] * dt
    n1 = model.amounts(s.store.extra("C"), radius)
    return res.outputs, res.outputs["energy"] - E0, heat, rxn_heat, n1 - n0, moles


def test_energy_and_mole_balances_of_a_wet_particle():
    """Latent heat, reaction heat, convection and radiation: the energy changes by what the
    quadratures report, to round-off; water (vapour + liquid + what the reaction took)
    and nitrogen change only by their surface flows."""
    out, dE, heat, _, dn, moles = drive_wet()
    assert np.abs(dE - heat).max() <= 1e-10 * np.abs(heat).max()
    water = dn[:, 0] + dn[:, 3] - dn[:, 2]  # the reaction takes one S per W_l
    assert np.abs(water - moles[:, 0]).max() <= 1e-10 * np.abs(moles[:, 0]).max()
    assert np.abs(dn[:, 1] - moles[:, 1]).max() <= 1e-10 * np.abs(moles[:, 1]).max()


def test_latent_heat_cools_an_adiabatic_particle_by_exactly_what_evaporated():
    """No convection, no reaction: E + dH_v n_liquid is an invariant of the scheme."""
    out, dE, heat, rxn_heat, dn, moles = drive_wet(adiabatic=True)
    evaporated = -dn[:, 3]
    assert (evaporated > 0).all() and (dE < 0).all()
    assert np.abs(dE + 4.07e7 * evaporated).max() <= 1e-10 * np.abs(dE).max()
    assert np.abs(rxn_heat - dE).max() <= 1e-10 * np.abs(dE).max()


def test_closed_particle_liquid_lost_equals_vapour_gained_and_saturates():
    """No film (k_mass = 0): mole for mole, and the pore gas reaches c*(T) at the gas
    porosity the remaining liquid leaves (the original lost liquid at 1/eps_g the rate)."""
    data = copy.deepcopy(DRYING)
    data["species"]["EtOH"].update(surface="flux", k_mass=0.0)
    data["species"]["EtOH"].pop("c_wall")
    data["species"]["EtOH_l"].update(initial=0.3 * C_LIQUID, core_radius=1.0)
    data["evaporation"][0]["k"] = 50.0
    s = ParticleSystem(Scene.from_dict(data))
    s.add([0], R, T_DRY)
    model = s.model
    n0 = model.amounts(s.store.extra("C"), s.store.radius)[0]
    for _ in range(20):
        assert s.advance([0], 0.05).ok.all()
    C = s.store.extra("C")
    n = model.amounts(C, s.store.radius)[0]
    assert n[0] > 0 and abs(n.sum() - n0.sum()) <= 1e-14 * n0.sum()
    eps_g = EPS - C[0, :, 1] * M_ETOH / RHO_L
    np.testing.assert_allclose(model.gas_porosity(C)[0], eps_g, rtol=1e-14)
    np.testing.assert_allclose(model.pore_gas_concentration(C)[0, :, 0], C_SAT, rtol=1e-6)
    np.testing.assert_allclose(n[0], C_SAT * eps_g[0] * 4 / 3 * np.pi * R**3, rtol=1e-6)


def test_no_liquid_no_condensation():
    """Supersaturated pore gas where there is no liquid stays gas (no nucleation)."""
    data = copy.deepcopy(DRYING)
    data["species"]["EtOH"].update(surface="dirichlet", c_wall=2 * C_SAT)
    data["species"]["EtOH_l"]["initial"] = 0.0
    s = ParticleSystem(Scene.from_dict(data))
    s.add([0], R, T_DRY)
    for _ in range(5):
        assert s.advance([0], 0.1).ok.all()
    C = s.store.extra("C")
    assert (np.abs(C[0, :, 1]) < 1e-12).all()
    np.testing.assert_allclose(s.model.pore_gas_concentration(C)[0, :, 0], 2 * C_SAT, rtol=1e-4)


def test_wet_core_starts_with_the_exact_amount():
    sc = drying_scene(21)
    model = PorousParticle(sc.grid, sc.chemistry, None)
    liquid = model.c0[:, 1] @ sc.grid.volume
    assert liquid == pytest.approx(4 / 3 * np.pi * 0.5**3 * C_LIQUID, rel=1e-14)
    assert model.c0[9, 1] == C_LIQUID and model.c0[11, 1] == 0.0
    assert 0 < model.c0[10, 1] < C_LIQUID  # the node on the core's edge


# -- scene validation ----------------------------------------------------------------------
@pytest.mark.parametrize(
    "edit, key",
    [
        (lambda d: d["species"]["EtOH_l"].pop("density"), "species.EtOH_l.density"),
        (lambda d: d["species"]["EtOH_l"].update(diffusivity=1e-5), "species.EtOH_l.diffusivity"),
        (lambda d: d["species"]["EtOH_l"].update(initial=20.0), "species.EtOH_l"),
        (lambda d: d["evaporation"][0].update(liquid="EtOH"), "evaporation[0].liquid"),
        (lambda d: d["evaporation"][0].update(vapour="EtOH_l"), "evaporation[0].vapour"),
        (lambda d: d["evaporation"][0].update(vapour="H2O"), "evaporation[0].vapour"),
        (lambda d: d["evaporation"][0].update(antoine=[1.0, 2.0]), "evaporation[0].antoine"),
        (
            lambda d: d["evaporation"][0].update(antoine=[1.0, 2.0, "x"]),
            "evaporation[0].antoine[2]",
        ),
        (lambda d: d["evaporation"][0].update(rate=1.0), "evaporation[0].rate"),
        (
            lambda d: d["evaporation"].append(copy.deepcopy(d["evaporation"][0])),
            "evaporation[1].liquid",
        ),
        (lambda d: d["species"]["EtOH_l"].update(core_radius=1.5), "species.EtOH_l.core_radius"),
    ],
)
def test_bad_drying_scenes_name_the_key(edit, key):
    data = copy.deepcopy(DRYING)
    edit(data)
    with pytest.raises(ParscaleError) as err:
        Scene.from_dict(data)
    assert err.value.code == ErrorCode.CONFIG and err.value.field == key


def test_evaporation_needs_species():
    with pytest.raises(ParscaleError) as err:
        Scene.from_dict(
            {
                "grid": {"nodes": 5},
                "material": {"density": 1.0, "heat_capacity": 1.0, "conductivity": 1.0},
                "evaporation": [],
            }
        )
    assert err.value.field == "evaporation"


@pytest.mark.integration
def test_example_case_runs(tmp_path):
    import subprocess
    import sys

    from parscale.server.case import Case, example_path

    out = tmp_path / "dry"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "parscale.server.cli",
            "run",
            "--example",
            "drying",
            "--out",
            str(out),
            "--quiet",
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    res = np.load(out / "results.npz")
    liquid = res["c"][:, 0, :, 1] @ Case.from_file(example_path("drying")).scene.grid.volume
    assert liquid[-1] < 1e-3 * liquid[0]


def test_cvode_agrees_with_rosenbrock_on_the_drying_particle():
    """The same model through CVODE (band Jacobian by difference quotients), 0.5 s."""
    out = {}
    for integ in ("rosenbrock", "cvode"):
        data = copy.deepcopy(DRYING)
        data["evaporation"][0]["k"] = 1e4
        data["solver"].update(integrator=integ, rtol=1e-7, atol_concentration=1e-10)
        s = ParticleSystem(Scene.from_dict(data))
        s.add([0], R, T_DRY)
        for _ in range(10):
            res = s.advance([0], 0.05, outputs=["c_profile", "N_surface"])
            assert res.ok.all(), res.report.messages
        out[integ] = res.outputs
    np.testing.assert_allclose(
        out["cvode"]["c_profile"][..., 1],
        out["rosenbrock"]["c_profile"][..., 1],
        atol=1e-5 * C_LIQUID,
    )
    np.testing.assert_allclose(out["cvode"]["N_surface"], out["rosenbrock"]["N_surface"], rtol=1e-4)


def test_gas_crosses_the_system_boundary_per_pore_volume_in_wet_scenes():
    """The state holds gas amounts (eps_g c); c_initial and the c outputs are per m^3 of
    pore gas as in dry scenes, and the moles the outputs imply are the state's."""
    data = copy.deepcopy(DRYING)
    data["species"]["EtOH_l"].update(initial=0.5 * C_LIQUID, core_radius=1.0)
    s = ParticleSystem(Scene.from_dict(data))
    c_pore = np.array([[0.5 * C_SAT, 0.5 * C_LIQUID]])
    s.add([4], R, T_DRY, c_initial=c_pore)
    got = s.outputs([4], ["c_profile", "c_mean", "c_surface"])
    np.testing.assert_allclose(got["c_profile"][0], np.broadcast_to(c_pore, (21, 2)), rtol=1e-15)
    eps_g = EPS - 0.5 * C_LIQUID * M_ETOH / RHO_L
    np.testing.assert_allclose(s.store.extra("C")[0, :, 0], eps_g * 0.5 * C_SAT, rtol=1e-15)
    for _ in range(3):
        got = s.advance([4], 0.01, outputs=["c_profile", "c_mean", "c_surface"]).outputs
    C = s.store.extra("C")[0]
    np.testing.assert_allclose(
        got["c_profile"][0, :, 0] * s.model.gas_porosity(C[None])[0], C[:, 0], rtol=1e-14
    )
    np.testing.assert_allclose(got["c_surface"], got["c_profile"][:, -1], rtol=0)
    assert got["c_profile"][0, 0, 0] == pytest.approx(C_SAT, rel=1e-3)  # wet: saturated
    with pytest.raises(ParscaleError) as err:  # more liquid than pore volume
        s.add([5], R, T_DRY, c_initial=[[0.0, 1.1 * C_LIQUID]])
    assert err.value.field == "c_initial" and list(err.value.ids) == [5]


def test_wet_checkpoint_restores_the_gas_state_bit_for_bit(tmp_path):
    """Review finding: the restore used to treat the stored gas amounts as pore-gas
    concentrations and multiply them by eps_g again."""
    from parscale.server.checkpoint import restore_system, write_checkpoint

    a = ParticleSystem(drying_scene(11))
    a.add([0, 1], R, T_DRY)
    for _ in range(20):
        a.advance([0, 1], 0.01)
    write_checkpoint(tmp_path / "wet.npz", a)
    b = restore_system(tmp_path / "wet.npz")
    np.testing.assert_array_equal(b.store.extra("C"), a.store.extra("C"))
    for _ in range(5):
        out_a = a.advance([0, 1], 0.01, outputs=["c_profile", "N_surface"]).outputs
        out_b = b.advance([0, 1], 0.01, outputs=["c_profile", "N_surface"]).outputs
        for name in out_a:
            np.testing.assert_array_equal(out_a[name], out_b[name], err_msg=name)


def test_cvode_hands_the_rows_it_cannot_keep_physical_to_rosenbrock():
    """A fast evaporation (k = 1e4) at rtol 1e-6: when a node's liquid runs out, CVODE's
    BDF overshoots below -c_floor (by up to its tolerance), and without the fallback the
    particle is refused at that step. The retried rows step by rosenbrock: every step ok,
    the moles balance, and the profile is rosenbrock's own."""
    radius, ids = np.array([R, 0.9 * R, 1.1 * R]), [0, 1, 2]

    def run(integrator, rtol, fallback=True):
        data = copy.deepcopy(DRYING)
        data["evaporation"][0]["k"] = 1e4
        data["solver"].update(integrator=integrator, rtol=rtol, atol_concentration=1e-10)
        s = ParticleSystem(Scene.from_dict(data))
        if not fallback:
            s.integrator.fallback = None
        s.add(ids, radius, T_DRY)
        n0 = s.model.amounts(s.store.extra("C"), s.store.radius).sum()
        failed, retried, by, moles = 0, 0, {}, 0.0
        for _ in range(50):
            hint = s.store.extra("step_hint").copy()
            res = s.advance(ids, 0.01, outputs=["c_profile", "N_surface"])
            failed += res.failed_ids.size
            if res.report.counters.get("fallback", 0) and res.ok.all():
                retried += res.report.counters["fallback"]
                assert res.report.messages == []  # CVODE's complaint was cured
                # rosenbrock's step sizes are kept for the retried rows, CVODE's rows keep theirs
                assert (s.store.extra("step_hint") != hint).sum() == res.report.counters["fallback"]
            for name, count in res.report.methods.items():
                by[name] = by.get(name, 0) + count
            moles += res.outputs["N_surface"].sum() * 0.01
            assert (s.store.extra("C") >= -s.model.c_floor).all()
        balance = (s.model.amounts(s.store.extra("C"), s.store.radius).sum() - n0 - moles) / n0
        return res.outputs, failed, retried, by, balance

    assert run("cvode", 1e-6, fallback=False)[1] > 0  # the defect the fallback cures
    out, failed, retried, by, balance = run("cvode", 1e-6)
    assert failed == 0 and retried > 0 and by["rosenbrock"] == retried
    assert by["cvode"] + by["rosenbrock"] == 150
    assert abs(balance) < 1e-6  # CVODE's quadratures are outside its error test: 1.2e-7
    ref, _, _, _, balance = run("rosenbrock", 1e-10)
    assert abs(balance) < 1e-12
    np.testing.assert_allclose(
        out["c_profile"][..., 1], ref["c_profile"][..., 1], atol=1e-8 * C_LIQUID
    )
    np.testing.assert_allclose(out["N_surface"], ref["N_surface"], rtol=1e-4)
