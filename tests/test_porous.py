"""Porous reactive particles: kinetics, Jacobian, solvers, verification cases, balances."""

import copy

import numpy as np
import pytest
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.server.integrators.block_tridiagonal import BandedLU, BlockThomas
from parscale.server.models.porous_spectral import SpectralPorousParticle, porous_particle
from parscale.server.references_porous import WEN_TABLE
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem
from parscale.server.verify_cases import WEN
from scipy.linalg import null_space

from tests.support.constants import GAS_CONSTANT
from tests.support.jacobian_check import assert_jacobian_matches

#: The original's heterogeneous-reaction case (Wen 1968), isothermal, and Wen's
#: pseudo-steady conversion at t = 0.5, 1, ..., 4.5 s (one copy each, shipped for
#: `parscale verify`)
WEN_TIMES, WEN_X = WEN_TABLE

#: Non-isothermal scene with two gas species, a solid and two reactions (one reversible,
#: one with a grain model): exercises every term of the model at once.
RICH = {
    "grid": {"nodes": 10},
    "material": {
        "density": 1200.0,
        "heat_capacity": 1000.0,
        "conductivity": 0.8,
        "emissivity": 0.6,
    },
    "boundary": {"T_fluid": 800.0, "h_fluid": 80.0, "T_radiation": 900.0},
    "pores": {"porosity": 0.4, "tortuosity": 2.0, "pore_radius": 5e-8},
    "species": {
        "O2": {
            "phase": "gas",
            "diffusivity": 2e-5,
            "molar_mass": 32.0,
            "c_fluid": 0.01,
            "k_mass": 0.2,
            "initial": 0.01,
        },
        "CO2": {
            "phase": "gas",
            "diffusivity": 1.6e-5,
            "molar_mass": 44.0,
            "c_fluid": 0.002,
            "k_mass": 0.15,
            "initial": 0.002,
        },
        "C": {"phase": "solid", "initial": 20.0},
    },
    "reactions": [
        {
            "name": "burn",
            "stoichiometry": {"O2": -1.0, "C": -1.0, "CO2": 1.0},
            "orders": {"O2": 1.0},
            "A": 3e4,
            "E": 8e7,
            "enthalpy": -3.9e8,
            "grain_model": "randomPore",
            "psi0": 2.0,
        },
        {
            "name": "swap",
            "stoichiometry": {"O2": -0.5, "CO2": 0.5},
            "A": 50.0,
            "beta": 0.5,
            "reversible": True,
            "reverse_A": 20.0,
            "enthalpy": 1e7,
        },
    ],
    "solver": {"integrator": "rosenbrock", "rtol": 1e-6, "atol": 1e-5, "atol_concentration": 1e-9},
}


def scene(base, **solver):
    data = copy.deepcopy(base)
    data["solver"].update(solver)
    return Scene.from_dict(data)


def run_wen(nodes, integrator, scheme="fv"):
    s = ParticleSystem(
        scene({**WEN, "grid": {"nodes": nodes, "scheme": scheme}}, integrator=integrator)
    )
    s.add([7], 5e-4, 300.0)
    X = []
    for k in range(1, 451):
        res = s.advance([7], 1e-2, outputs=["conversion"])
        assert res.ok.all()
        if k % 50 == 0:
            X.append(res.outputs["conversion"][0, 0])
    return np.array(X)


# -- scene validation ----------------------------------------------------------------
@pytest.mark.parametrize(
    "edit, key",
    [
        (lambda d: d["species"]["A"].update(diffusivty=1.0), "species.A.diffusivty"),
        (
            lambda d: d["reactions"][0]["stoichiometry"].update(B=1.0),
            "reactions[0].stoichiometry.B",
        ),
        (
            lambda d: d["reactions"][0].update(grain_model="volumetric", grain_solid="A"),
            "reactions[0].grain_solid",
        ),
        (lambda d: d["species"]["S"].update(k_mass=1.0), "species.S.k_mass"),
        (lambda d: d["solver"].update(integrator="exact"), "solver.integrator"),
        (lambda d: d.update(boundary={"T_fluid": 300.0}), "boundary"),
        (lambda d: d["pores"].update(porosity=1.5), "pores.porosity"),
        (lambda d: d["pores"].update(pore_radius=1e-8), "species.A.molar_mass"),
    ],
)
def test_bad_reactive_scenes_name_the_key(edit, key):
    data = copy.deepcopy(WEN)
    edit(data)
    with pytest.raises(ParscaleError) as err:
        Scene.from_dict(data)
    assert err.value.code == ErrorCode.CONFIG and err.value.field == key


def test_scene_without_material_is_isothermal_and_orders_species_gas_first():
    sc = Scene.from_dict({**WEN, "species": {"S": WEN["species"]["S"], "A": WEN["species"]["A"]}})
    assert sc.isothermal and sc.reactive and not sc.is_linear
    assert sc.chemistry.names == ("A", "S")
    s = ParticleSystem(sc)
    assert "energy" not in s.output_names and "conversion" in s.output_names
    assert s.integrator.name == "rosenbrock"  # what auto means with species


# -- kinetics and the Jacobian the Rosenbrock method relies on ----------------------------
@pytest.mark.parametrize("scheme", ["fv", "spectral"])
@pytest.mark.parametrize(
    "grain", ["none", "volumetric", "grainClassical", "randomPore", "powerLaw"]
)
def test_jacobian_matches_finite_differences(grain, scheme, rng):
    data = copy.deepcopy(RICH)
    data["grid"]["scheme"] = scheme
    data["reactions"][0]["grain_model"] = grain
    data["reactions"][0].pop("psi0")
    data["reactions"][0].update(
        {"randomPore": {"psi0": 2.0}, "powerLaw": {"alpha": 0.7}}.get(grain, {})
    )
    data["reactions"][1]["orders"] = {"O2": 0.5}  # order < 1: the cMinimum ramp
    sc = Scene.from_dict(data)
    model = porous_particle(sc.grid, sc.chemistry, sc.material)
    assert isinstance(model, SpectralPorousParticle) == (scheme == "spectral")
    n, m, v = 3, sc.grid.nodes, model.n_vars
    Y = np.empty((n, m, v))
    Y[..., 0] = rng.uniform(700, 1100, (n, m))
    Y[..., 1:3] = rng.uniform(1e-4, 1e-2, (n, m, 2))
    Y[..., 3] = rng.uniform(2.0, 18.0, (n, m))
    Y[0, 2, 1] = 2e-7  # inside the ramp, below c_minimum
    radius = np.array([1e-3, 2e-3, 5e-4])
    bc = {
        k: np.full((n, *np.shape(val)), val)
        for k, val in {
            **sc.boundary.defaults,
            "c_fluid": [0.01, 0.002],
            "k_mass": [0.2, 0.15],
            "N_imposed": [1e-12, 0.0],
            "c_wall": [0.0, 0.0],
        }.items()
    }
    batch = model.prepare(radius, bc, Y[..., 0])
    assert_jacobian_matches(model, Y, batch, 1e-5, capped={(2, 1): 1e-9})  # the ramp


def test_rate_laws():
    sc = Scene.from_dict(RICH)
    net = sc.chemistry.network
    T = np.array([[800.0]])
    C = np.array([[[0.01, 0.002, 20.0]]])
    q = net.rates(T, C)[0, 0]
    k_burn = 3e4 * np.exp(-8e7 / (GAS_CONSTANT * 800.0))
    assert q[0] == pytest.approx(k_burn * 0.01 * 1.0, rel=1e-12)  # X = 0: f = 1
    assert q[1] == pytest.approx(50.0 * 800**0.5 * 0.01**0.5 - 20.0 * 0.002**0.5, rel=1e-12)
    half = np.array([[[0.01, 0.002, 10.0]]])  # X = 0.5
    f = 0.5 * np.sqrt(1.0 - 2.0 * np.log(0.5))
    assert net.rates(T, half)[0, 0, 0] == pytest.approx(k_burn * 0.01 * f, rel=1e-12)


@pytest.mark.parametrize("cls", [BandedLU, BlockThomas])
@pytest.mark.parametrize("n, v", [(1, 1), (5, 2), (7, 3), (40, 4), (300, 2), (300, 3)])
def test_block_tridiagonal_solvers(cls, n, v, rng):
    m = 9
    D = rng.normal(size=(n, m, v, v))
    L, U = rng.normal(size=(n, m, v)), rng.normal(size=(n, m, v))
    s = rng.uniform(0.01, 0.2, n)
    s[::7] *= 1e6  # blocks far from the identity
    r = rng.normal(size=(n, m, v))
    lu = cls(D, L, U, s)
    x = lu.solve(r)
    assert lu.ok.all()
    Ax = x - s[:, None, None] * np.einsum("nmvw,nmw->nmv", D, x)
    Ax[:, 1:] -= s[:, None, None] * L[:, 1:] * x[:, :-1]
    Ax[:, :-1] -= s[:, None, None] * U[:, :-1] * x[:, 1:]
    # normwise backward error per particle (no pivoting: ~1e-12 for the far-off blocks)
    size = (1 + s * np.abs(D).max(axis=(1, 2, 3))) * np.abs(x).max(axis=(1, 2)) + np.abs(r).max(
        axis=(1, 2)
    )
    assert (np.abs(Ax - r).max(axis=(1, 2)) < 1e-10 * size).all()


def test_quadrature_gradient_by_its_structure_is_the_dense_gradient(rng):
    """The Jacobian's structured quadrature gradient: its directional derivative equals the
    dense gradient's contraction, and the dense array has the documented zeros."""
    from parscale.server.models.porous_batch import QuadratureGradient

    n, m, v, q = 5, 7, 3, 4
    surface = rng.normal(size=(n, 2, v, q))
    surface[..., 1] = 0.0
    G = QuadratureGradient(rng.normal(size=(n, m, v)), surface)
    dense = G.dense()
    assert (dense[:, :-2][..., [0, 2, 3]] == 0.0).all()
    k = rng.normal(size=(n, m, v))
    np.testing.assert_allclose(
        G.directional(k), np.einsum("nmv,nmvq->nq", k, dense), rtol=1e-13, atol=1e-13
    )


@pytest.mark.parametrize("v", [1, 2, 3, 4])
def test_block_thomas_reports_singular_particles_alone(v, rng):
    """A particle whose first block is singular is not ok; the others are solved."""
    n, m = 300, 6
    D = rng.normal(size=(n, m, v, v)) * 0.1
    L, U = rng.normal(size=(n, m, v)) * 0.1, rng.normal(size=(n, m, v)) * 0.1
    s = np.ones(n)
    D[5, 0] = np.eye(v)  # I - s D = 0: singular
    D[9, 0, :, :] = np.nan
    lu = BlockThomas(D, L, U, s)
    assert np.flatnonzero(~lu.ok).tolist() == [5, 9]
    r = rng.normal(size=(n, m, v))
    x = lu.solve(r)
    good = lu.ok
    Ax = x - np.einsum("nmvw,nmw->nmv", D, x)
    Ax[:, 1:] -= L[:, 1:] * x[:, :-1]
    Ax[:, :-1] -= U[:, :-1] * x[:, 1:]
    assert np.abs(Ax - r)[good].max() < 1e-12 * (1 + np.abs(x[good]).max())


# -- verification: Wen's heterogeneous reaction ---------------------------------------------
def test_wen_conversion_at_18_nodes_rosenbrock():
    err = np.abs(run_wen(18, "rosenbrock") - WEN_X)
    assert err.max() < 2e-3
    assert err.max() < 6e-4  # measured 4.4e-4 (the original: 4.2e-4)


def test_wen_conversion_converges_with_nodes_cvode():
    e18 = np.abs(run_wen(18, "cvode") - WEN_X).max()
    e36 = np.abs(run_wen(36, "cvode") - WEN_X).max()
    assert e18 < 2e-3 and e36 < 0.5 * e18  # measured 4.4e-4 -> 9.3e-5


# -- balances ---------------------------------------------------------------------------------
def drive_rich(integrator, steps=15, dirichlet=False, scheme="fv", base=RICH):
    data = copy.deepcopy(base)
    data["grid"] = {**data["grid"], "scheme": scheme}
    if dirichlet:
        data["species"]["CO2"].update(surface="dirichlet", c_wall=0.003)
        data["boundary"] = {"kind": "dirichlet", "T_wall": 850.0}
        data["material"]["emissivity"] = 0.0
    # conservation holds to round-off whatever the tolerance: a loose one keeps it quick
    s = ParticleSystem(
        scene(data, integrator=integrator, rtol=1e-4, atol=1e-3, atol_concentration=1e-7)
    )
    ids = np.arange(4)
    radius = np.array([1e-3, 2e-3, 5e-4, 1.5e-3])
    s.add(ids, radius, np.array([700.0, 750.0, 800.0, 900.0]))
    model = s.model
    rng = np.random.default_rng(3)
    C0 = s.store.extra("C").copy()
    E0 = s.outputs(ids, ["energy"])["energy"]
    heat = np.zeros(4)
    moles = np.zeros((4, 2))
    for _ in range(steps):
        dt = rng.uniform(5e-3, 2e-2)
        bc = {"c_fluid": rng.uniform(1e-3, 0.02, (4, 2)), "k_mass": rng.uniform(0.05, 0.3, (4, 2))}
        if not dirichlet:
            bc.update(T_fluid=rng.uniform(600, 1000, 4), Q_contact=rng.uniform(-0.05, 0.05, 4))
        res = s.advance(ids, dt, bc, outputs=["Q_surface", "Q_reaction", "N_surface", "energy"])
        assert res.ok.all(), res.report.messages
        heat += (res.outputs["Q_surface"] + res.outputs["Q_reaction"]) * dt
        moles += res.outputs["N_surface"] * dt
    dE = res.outputs["energy"] - E0
    dn = model.amounts(s.store.extra("C"), radius) - model.amounts(C0, radius)
    return dE, heat, dn, moles


@pytest.mark.parametrize("dirichlet", [False, True])
def test_energy_and_element_balances_to_round_off_rosenbrock(dirichlet):
    dE, heat, dn, moles = drive_rich("rosenbrock", dirichlet=dirichlet)
    check_balances(dE, heat, dn, moles)


def check_balances(dE, heat, dn, moles, base=RICH):
    """Energy and every conserved species combination of :func:`drive_rich` to round-off."""
    assert np.abs(dE - heat).max() <= 1e-10 * np.abs(heat).max()
    # every species combination w with w . nu_r = 0 for all reactions (here: oxygen atoms,
    # w ~ (2, 2, 0)) changes only by what crosses the surface
    nu = Scene.from_dict(base).chemistry.network.nu
    null = null_space(nu.T)
    assert null.shape[1] == 1 and np.allclose(null[:, 0] / null[0, 0], [1.0, 1.0, 0.0])
    for w in null.T:
        change, exchanged = dn @ w, moles @ w[:2]
        assert np.abs(change - exchanged).max() <= 1e-10 * np.abs(exchanged).max()


def test_balances_with_cvode_within_its_tolerance():
    """CVODE's Newton iteration stops at its tolerance (rtol = 1e-4 here), and its
    difference-quotient band Jacobian misses the reaction-heat quadrature's dependence
    on the inner nodes: balances hold to ~rtol, not to round-off."""
    dE, heat, dn, moles = drive_rich("cvode", steps=15)
    assert np.abs(dE - heat).max() <= 1e-3 * np.abs(heat).max()
    w = np.array([2.0, 2.0, 0.0])
    assert np.abs(dn @ w - moles @ w[:2]).max() <= 1e-3 * np.abs(moles @ w[:2]).max()


def run_rich(integ, rtol, steps=4, scheme="fv"):
    data = {**RICH, "grid": {**RICH["grid"], "scheme": scheme}}
    s = ParticleSystem(
        scene(data, integrator=integ, rtol=rtol, atol=rtol, atol_concentration=rtol * 1e-5)
    )
    s.add([1, 2], [1e-3, 2e-3], [700.0, 900.0])
    for _ in range(steps):
        res = s.advance([1, 2], 2e-2, outputs=["T_profile", "c_profile"])
    assert res.ok.all()
    return res.outputs


def test_rosenbrock_and_cvode_agree_with_a_tight_reference():
    ref = run_rich("cvode", 1e-10)
    for integ in ("rosenbrock", "cvode"):
        out = run_rich(integ, 1e-5)
        # global error within a few local tolerances (measured: 7.5e-4 K, 3e-4 K)
        assert np.abs(out["T_profile"] - ref["T_profile"]).max() < 10 * 1e-5 * 900, integ
        dc = np.abs(out["c_profile"] - ref["c_profile"]).max()
        assert dc < 10 * 1e-5 * np.abs(ref["c_profile"]).max(), integ


def test_rosenbrock_error_shrinks_with_tolerance():
    """Tolerance proportionality of the adaptive RODAS4 (error per step, order 3 estimate):
    measured 2.0e-5, 2.9e-6, 3.1e-7 K at rtol 1e-5, 1e-6, 1e-7 (CVODE at the same rtol:
    5.3e-4, 5.0e-5, 9.2e-6 K). Looser tolerances are capped by the coupling step."""
    ref = run_rich("cvode", 1e-11)["T_profile"]
    errors = [np.abs(run_rich("rosenbrock", r)["T_profile"] - ref).max() for r in (1e-5, 1e-7)]
    assert errors[0] < 1e-5 * 900 / 10
    assert errors[1] < errors[0] / 20, errors  # 100x tighter: ~64x measured


# -- positivity and failure isolation ---------------------------------------------------------
def test_fast_reaction_keeps_concentrations_non_negative():
    """A sharp front (Thiele ~ 160) at a loose tolerance: rosenbrock rejects any step that
    goes negative and succeeds; loose CVODE does produce negative concentrations, which
    the server never returns: the row is stepped again by rosenbrock, and without that
    fallback it is reported failed."""
    data = copy.deepcopy(WEN)
    data["reactions"][0]["A"] = 2e7
    failures, retried = {}, {}
    for integ in ("rosenbrock", "cvode", "cvode alone"):
        s = ParticleSystem(
            scene(data, integrator=integ.split()[0], rtol=1e-3, atol_concentration=1e-6)
        )
        if integ == "cvode alone":
            s.integrator.fallback = None
        s.add([1, 2], [5e-4, 1e-3], 300.0)
        failures[integ] = retried[integ] = 0
        for _ in range(30):
            if integ != "rosenbrock":  # restart every step (as when the data jump): CVODE
                s.integrator.export_memory()  # warm across steady data does not go negative
            res = s.advance(
                [1, 2], 5e-2, outputs=["c_profile", "c_mean", "c_surface", "conversion"]
            )
            failures[integ] += res.failed_ids.size
            retried[integ] += res.report.counters.get("fallback", 0)
            for name, arr in res.outputs.items():
                assert np.isfinite(arr).all() and (arr >= 0).all(), name
            assert (s.store.extra("C") >= -s.model.c_floor).all()
    assert failures["rosenbrock"] == failures["cvode"] == 0
    assert retried["cvode"] > 0  # if CVODE stops overshooting, this test no longer
    assert failures["cvode alone"] > 0  # shows the contrast


def test_failing_particle_is_reported_and_the_others_advance():
    """Particle 2 reacts (a stiff front that needs many steps), particle 1 gets no gas."""
    s = ParticleSystem(scene(WEN, max_steps=10))
    s.add([1, 2], 5e-4, 300.0)
    res = s.advance([1, 2], 3.5, {"k_mass": [[0.0], [10.0]]}, outputs=["time", "conversion"])
    assert res.ok.tolist() == [True, False] and res.failed_ids.tolist() == [2]
    assert "no acceptable step" in " ".join(res.report.messages)
    assert res.outputs["time"].tolist() == [3.5, 0.0]  # 2 kept its start state
    assert res.outputs["conversion"][1, 0] == 0.0
    again = s.advance([1], 1.0, outputs=["time"])  # and 1 keeps going
    assert again.ok.all() and again.outputs["time"][0] == 4.5


def test_cvode_reports_a_particle_its_rosenbrock_retry_fails_too():
    """The same with CVODE: the failing row is retried by rosenbrock, which fails too; the
    messages name the row of the batch for both (the retry ran on a sub-batch)."""
    s = ParticleSystem(scene(WEN, integrator="cvode", max_steps=10))
    s.add([1, 2], 5e-4, 300.0)
    res = s.advance([1, 2], 3.5, {"k_mass": [[0.0], [10.0]]}, outputs=["time"])
    assert res.ok.tolist() == [True, False] and res.failed_ids.tolist() == [2]
    assert res.report.counters["fallback"] == 1 and res.report.methods == {"cvode": 1}
    assert any(m.startswith("row 1: CVODE failed") for m in res.report.messages)
    assert any(
        m.startswith("row 1: rosenbrock retry: no acceptable step") for m in res.report.messages
    ), res.report.messages
    assert res.outputs["time"].tolist() == [3.5, 0.0]
    again = s.advance([1], 1.0, outputs=["time"])  # and 1 keeps going
    assert again.ok.all() and again.outputs["time"][0] == 4.5


def test_effectiveness_factor_matches_the_sinh_solution():
    from tests.support.reference_porous import effectiveness_factor

    for thiele in (0.1, 1.0, 3.0, 10.0):
        errs = []
        for nodes in (20, 40):
            eta, eta_exact = steady_effectiveness(thiele, nodes)
            errs.append(abs(eta - eta_exact))
        # measured relative error at 40 nodes: 3.7e-7, 4.0e-5, 4.7e-4, 5.1e-3; order 2.04-2.07
        assert errs[1] < 6e-3 * eta_exact
        order = np.log2(errs[0] / errs[1])
        assert order > 1.9, (thiele, errs, order)
    assert effectiveness_factor(1.0, np.inf) < 1.0


def steady_effectiveness(thiele, nodes, sherwood=20.0, scheme="fv", integrator="cvode"):
    """eta from the steady exchange of a first-order sink A -> (nothing)."""
    from tests.support.reference_porous import effectiveness_factor

    R, De, eps, cf = 1e-3, 1e-6, 0.5, 1.0
    k = thiele**2 * De / R**2
    data = {
        "grid": {"nodes": nodes, "scheme": scheme},
        "pores": {"porosity": eps, "tortuosity": 1.0},
        "species": {
            "A": {
                "phase": "gas",
                "diffusivity": De / eps,
                "c_fluid": cf,
                "k_mass": sherwood * De / R,
                "initial": cf,
            }
        },
        "reactions": [{"stoichiometry": {"A": -1.0}, "A": k}],
        "solver": {"integrator": integrator, "rtol": 1e-10, "atol_concentration": 1e-14},
    }
    s = ParticleSystem(Scene.from_dict(data))
    s.add([0], R, 300.0)
    tau = eps * R**2 / De / (1 + thiele**2)
    for _ in range(40):
        res = s.advance([0], tau, outputs=["N_surface"])
        assert res.ok.all(), res.report.messages
    eta = res.outputs["N_surface"][0, 0] / (k * cf * 4 / 3 * np.pi * R**3)
    return eta, effectiveness_factor(thiele, sherwood)


# -- checkpoints ------------------------------------------------------------------------------
@pytest.mark.parametrize("scheme", ["fv", "spectral"])
@pytest.mark.parametrize("integ", ["rosenbrock", "cvode"])
def test_checkpoint_of_a_reactive_scene_continues_bit_for_bit(tmp_path, integ, scheme):
    from parscale.server.checkpoint import restore_system, write_checkpoint

    ids = np.array([4, 1, 8])
    bc = {"c_fluid": [[0.01, 0.001], [0.02, 0.0], [0.005, 0.003]], "T_fluid": 850.0}
    outs = ["T_profile", "c_profile", "N_surface", "Q_reaction", "conversion", "Q_surface"]

    data = {**RICH, "grid": {**RICH["grid"], "scheme": scheme}}

    def build():
        s = ParticleSystem(
            scene(data, integrator=integ, rtol=1e-4, atol=1e-3, atol_concentration=1e-7)
        )
        s.add(ids, [1e-3, 2e-3, 5e-4], [700.0, 800.0, 900.0])
        for _ in range(3):
            s.advance(ids, 1e-2, bc)
        return s

    original = build()
    write_checkpoint(tmp_path / "r.npz", original)
    restored = restore_system(tmp_path / "r.npz")
    assert restored.integrator.name == integ and restored.n_gas == 2
    assert restored.scene.grid.scheme == scheme
    np.testing.assert_array_equal(
        restored.store.extra("step_hint"), original.store.extra("step_hint")
    )
    for _ in range(2):
        a = original.advance(ids, 1e-2, bc, outputs=outs).outputs
        b = restored.advance(ids, 1e-2, bc, outputs=outs).outputs
    for name in outs:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


# -- the coupled non-isothermal model against an independent solver ---------------------------
def ignition_scene(nodes, integrator, rtol):
    from tests.support.reference_porous import IGNITION_CASE as P

    return Scene.from_dict(
        {
            "grid": {"nodes": nodes},
            "material": {
                "density": P["rho_cp"] / 1000.0,
                "heat_capacity": 1000.0,
                "conductivity": P["lam"],
            },
            "boundary": {"T_fluid": P["T_fluid"], "h_fluid": P["h"]},
            "pores": {"porosity": P["eps"], "tortuosity": P["tau"]},
            "species": {
                "A": {
                    "phase": "gas",
                    "diffusivity": P["D"],
                    "c_fluid": P["c_fluid"],
                    "k_mass": P["k_m"],
                    "initial": P["c0"],
                },
                "S": {"phase": "solid", "initial": P["cS0"]},
            },
            "reactions": [
                {
                    "stoichiometry": {"A": P["nu_A"], "S": P["nu_S"]},
                    "orders": {"A": P["nA"], "S": 1.0},
                    "A": P["A"],
                    "E": P["E"],
                    "enthalpy": P["dH"],
                }
            ],
            "solver": {
                "integrator": integrator,
                "rtol": rtol,
                "atol": 1e-6,
                "atol_concentration": 1e-12,
            },
        }
    )


def ignition_time(nodes, integrator, rtol, dt=1e-3):
    """First crossing of the reference's threshold by T_centre, interpolated in time."""
    from tests.support.reference_porous import IGNITION_CASE as P
    from tests.support.reference_porous import IGNITION_THRESHOLD

    s = ParticleSystem(ignition_scene(nodes, integrator, rtol))
    s.add([0], P["R"], P["T0"])
    t_prev, T_prev = 0.0, P["T0"]
    for k in range(1, 2001):
        res = s.advance([0], dt, outputs=["T_centre"])
        assert res.ok.all(), res.report.messages
        T = res.outputs["T_centre"][0]
        if T >= IGNITION_THRESHOLD:
            return t_prev + (IGNITION_THRESHOLD - T_prev) / (T - T_prev) * dt
        t_prev, T_prev = k * dt, T
    raise AssertionError("no ignition within 2 s")


def test_ignition_time_converges_to_the_independent_reference():
    """Exothermic gas-solid ignition (activation temperature 15,000 K, adiabatic rise
    1,000 K) against tests/reference_porous.py: cell-centred FV on 400-1600 cells with
    scipy BDF, ignition at 1.3795252 s. Measured errors: 6.85 ms (M = 20), 1.79 ms (40)."""
    from tests.support.reference_porous import IGNITION_TIME

    times = {m: ignition_time(m, "cvode", 1e-8) for m in (20, 40)}
    errors = [abs(times[m] - IGNITION_TIME) for m in (20, 40)]
    assert errors[1] < 2.5e-3
    assert np.log2(errors[0] / errors[1]) > 1.8
    # the per-particle-step integrator lands on the same discrete solution
    assert abs(ignition_time(20, "rosenbrock", 1e-6) - times[20]) < 1e-4
