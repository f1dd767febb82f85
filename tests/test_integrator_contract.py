"""The contract every registered integrator keeps, for every model family it serves.

Parametrized over the registry (:data:`parscale.server.integrators.INTEGRATORS` and
``auto`` per family), so a new integrator is tested by being registered: an empty
batch, ``dt = 0`` (state unchanged), one poisoned row that fails alone and keeps its
start state while the others advance, the particles per method adding up to the
particles advanced, energy closing under boundary data that jump every step, and the
integrator's memory surviving an export/import round trip.
"""

import copy

import numpy as np
import pytest
from parscale.server.integrators import AUTO, INTEGRATORS, StepContext, refusal
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem

HEAT = {
    "grid": {"nodes": 10},
    "material": {"density": 1000.0, "heat_capacity": 300.0, "conductivity": 1.0},
    "boundary": {"T_fluid": 300.0, "h_fluid": 100.0},
}
POROUS = {
    "grid": {"nodes": 8},
    "material": {"density": 1200.0, "heat_capacity": 1000.0, "conductivity": 0.8},
    "boundary": {"T_fluid": 800.0, "h_fluid": 80.0},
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
        }
    ],
    "solver": {"rtol": 1e-6, "atol": 1e-5, "atol_concentration": 1e-9},
}
CORE = {
    "grid": {"nodes": 8},
    "shrinking_core": {
        "gas": "O2",
        "solid": "C",
        "b": 1.0,
        "rho_B": 20.0,
        "D_e": 3e-5,
        "k_s": 0.3,
        "enthalpy": -3.9e8,
        "products": {"CO2": 1.0},
        "c_fluid": 0.01,
        "k_mass": 0.5,
    },
}
#: the heat scene on the spectral grid, and with every nonlinearity (lambda(T), c_p(T),
#: radiation): the dense Jacobians and CVODE's full band
HEAT_SPECTRAL = {**HEAT, "grid": {"nodes": 10, "scheme": "spectral"}}
HEAT_SPECTRAL_NONLINEAR = {
    **HEAT_SPECTRAL,
    "material": {
        "density": 1000.0,
        "heat_capacity": {"polynomial": [250.0, 0.1]},
        "conductivity": {"polynomial": [0.5, 1e-3]},
        "emissivity": 0.8,
    },
}
#: model family (or family/variant) -> scene
SCENES = {
    "heat": HEAT,
    "heat/spectral": HEAT_SPECTRAL,
    "heat/spectral-nonlinear": HEAT_SPECTRAL_NONLINEAR,
    "porous": POROUS,
    "shrinking_core": CORE,
}
#: auto in scenes with species skips particles only with accuracy targets: both kinds
SKIPPING = {"accuracy": 0.1, "accuracy_concentration": 1e-4}


def scene_for(model: str, name: str, **solver) -> Scene:
    data = copy.deepcopy(SCENES[model])
    data.setdefault("solver", {}).update(integrator=name, **solver)
    return Scene.from_dict(data)


def pairs():
    """Every (integrator name, model family, solver extras) the registry serves."""
    out = []
    for model in SCENES:
        names = ["auto", *(n for n, cls in INTEGRATORS.items() if cls.selectable)]
        for name in names:
            if refusal(name, scene_for(model, "auto")) is None:
                out.append((name, model, {}))
        if model == "porous":
            out.append(("auto", model, SKIPPING))
        if model.startswith("heat"):
            out.append(("auto", model, {"accuracy": 0.1}))
    return out


PAIRS = pairs()
IDS = [f"{n}-{m}" + ("-accuracy" if s else "") for n, m, s in PAIRS]


def test_every_family_has_an_auto_and_every_pair_is_tested():
    assert set(AUTO) == {m.split("/")[0] for m in SCENES}
    served = {(n, m) for n, cls in INTEGRATORS.items() if cls.selectable for m in cls.models}
    assert served <= {(n, m.split("/")[0]) for n, m, _ in PAIRS}
    assert {n for n, m, _ in PAIRS if m == "heat/spectral"} >= {"exact", "ros2", "cvode"}


def system_for(name, model, solver, n=4) -> ParticleSystem:
    system = ParticleSystem(scene_for(model, name, **solver))
    rng = np.random.default_rng(7)
    system.add(np.arange(n), rng.uniform(5e-4, 2e-3, n), rng.uniform(600.0, 900.0, n))
    return system


def state_of(system) -> np.ndarray:
    """The integrator's state of every row, as the system hands it over."""
    if system.binding.name == "porous":
        s = system.store
        return system.model.pack(s.T, s.extra("C")).reshape(s.n, -1).copy()
    if system.binding.name == "shrinking_core" and system.model is None:
        return system.store.extra("core_fraction")[:, None].copy()
    return system.store.T.copy()


def inputs_of(system):
    s = system.store
    bc = {k: s.boundary(k).copy() for k in s.boundary_names}
    ctx = StepContext()
    if system.binding.name == "porous":
        ctx = StepContext(None if system.model.heat else s.T.copy(), s.extra("step_hint").copy())
    elif system.binding.name == "shrinking_core" and system.model is None:
        ctx = StepContext(T_particle=system.scene.grid.volume_average(s.T))
    return s.radius.copy(), bc, ctx


@pytest.mark.parametrize(("name", "model", "solver"), PAIRS, ids=IDS)
def test_empty_batch_and_zero_step(name, model, solver):
    system = system_for(name, model, solver)
    integ = system.integrator
    state = state_of(system)
    radius, bc, ctx = inputs_of(system)
    empty = integ.advance(
        state[:0], radius[:0], {k: v[:0] for k, v in bc.items()}, 1e-3, ctx.take(slice(0, 0))
    )
    assert empty.ok.shape == (0,) and empty.methods == {}
    before = state.copy()
    zero = integ.advance(state, radius, bc, 0.0, ctx)
    assert zero.ok.all()
    np.testing.assert_array_equal(state, before)
    assert np.isfinite(zero.Q_mean).all()


@pytest.mark.parametrize(("name", "model", "solver"), PAIRS, ids=IDS)
def test_a_poisoned_row_fails_alone_and_keeps_its_state(name, model, solver):
    system = system_for(name, model, solver)
    integ = system.integrator
    state = state_of(system)
    radius, bc, ctx = inputs_of(system)
    state[1] = np.nan
    start = state.copy()
    report = integ.advance(state, radius, bc, 1e-3, ctx)
    np.testing.assert_array_equal(report.ok, [True, False, True, True])
    np.testing.assert_array_equal(state[1], start[1])  # NaN stays as it was
    assert not np.array_equal(state[[0, 2, 3]], start[[0, 2, 3]])
    assert sum(report.methods.values()) == 3
    assert report.Q_mean[1] == 0.0 and np.isfinite(report.Q_mean).all()
    assert report.messages and all(m.row in (None, 1) for m in report.messages)


@pytest.mark.parametrize(("name", "model", "solver"), PAIRS, ids=IDS)
def test_methods_count_the_particles_advanced(name, model, solver):
    system = system_for(name, model, solver, n=6)
    res = system.advance(np.arange(6), 1e-3)
    assert res.ok.all()
    assert sum(res.report.methods.values()) == 6
    assert system.stats()["particle_steps"] == 6


def energy_drive(system, steps, rng):
    """Energy change and integrated flows under data that jump every step."""
    ids = np.arange(system.n)
    n = ids.size
    E0 = system.outputs(ids, ["energy"])["energy"]
    integrated = np.zeros(n)
    V = 4 / 3 * np.pi * system.store.radius**3
    reactive = "Q_reaction" in system.output_names
    for _ in range(steps):
        bc = {
            "T_fluid": rng.uniform(300, 1000, n),
            "h_fluid": rng.uniform(0, 300, n),
            "Q_contact": rng.normal(0, 1e-3, n),
        }
        if not reactive:
            bc["q_source"] = rng.uniform(0, 1e5, n)
        res = system.advance(
            ids, 1e-3, bc, outputs=["Q_surface", "Q_reaction"] if reactive else ["Q_surface"]
        )
        assert res.ok.all()
        integrated += res.outputs["Q_surface"] * 1e-3
        if reactive and system.binding.name == "porous":
            integrated += res.outputs["Q_reaction"] * 1e-3
        if not reactive:
            integrated += bc["q_source"] * V * 1e-3
    dE = system.outputs(ids, ["energy"])["energy"] - E0
    return dE, integrated, E0


@pytest.mark.parametrize(("name", "model", "solver"), PAIRS, ids=IDS)
def test_energy_closes_under_jumping_data(name, model, solver):
    system = system_for(name, model, solver)
    if "energy" not in system.output_names:
        pytest.skip("an isothermal scene stores no energy")
    if system.binding.name == "shrinking_core":
        pytest.skip("the core's reaction heat: tests/test_system_shrinking_core.py")
    dE, integrated, E0 = energy_drive(system, 30, np.random.default_rng(11))
    # cvode's Newton iteration on the porous model stops at its tolerance (and its
    # difference-quotient Jacobian misses the reaction heat's inner dependence):
    # tests/test_porous.py::test_balances_with_cvode_within_its_tolerance
    tol = 1e-3 if (name == "cvode" and model == "porous") else 1e-10
    error = np.abs(dE - integrated)
    if solver.get("accuracy_concentration"):
        # skipped particles report their held state's flows: the balance holds to within
        # what the ledger allows, the accuracy (K) times the particle's heat capacity
        m = system.scene.material
        V = 4 / 3 * np.pi * system.store.radius**3
        assert (error <= solver["accuracy"] * m.density * m.heat_capacity * V).all()
        return
    assert error.max() <= tol * max(np.abs(integrated).max(), 1e-12 * np.abs(E0).max())


@pytest.mark.parametrize(("name", "model", "solver"), PAIRS, ids=IDS)
def test_memory_round_trip(name, model, solver):
    """Exported memory imports to the same memory; the restored system steps like the
    original: bit for bit, except where CVODE ran (its history is not saved, so the
    restored step is a cold start: within its tolerance)."""
    a = system_for(name, model, solver)
    ids = np.arange(4)
    rng = np.random.default_rng(5)
    field = "T_fluid" if "T_fluid" in a.boundary_fields else "c_fluid"

    def data():
        return {
            field: rng.uniform(300, 1000, 4)
            if field == "T_fluid"
            else rng.uniform(1e-3, 2e-2, (4, len(a.scene.gas_names)))
        }

    for _ in range(3):
        a.advance(ids, 1e-3, data())
    memory = a.integrator.export_memory()
    restored = ParticleSystem.from_state(a.scene, a.export_state())
    again = restored.integrator.export_memory()
    assert set(again) == set(memory)
    for key in memory:
        np.testing.assert_array_equal(again[key], memory[key])
    bc = data()
    want = a.advance(ids, 1e-3, bc, outputs=["T_profile"])
    got = restored.advance(ids, 1e-3, bc, outputs=["T_profile"])
    if "cvode" in want.report.methods:
        np.testing.assert_allclose(got.outputs["T_profile"], want.outputs["T_profile"], rtol=1e-5)
    else:
        np.testing.assert_array_equal(got.outputs["T_profile"], want.outputs["T_profile"])
