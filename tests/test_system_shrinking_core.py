"""Shrinking-core scenes through the particle system, a real server, checkpoints and runs.

The model itself is verified in tests/test_shrinking_core.py (Levenspiel regimes,
exact composition of steps, an independent ODE integration, the resolved model at
large Thiele modulus). Here: that a scene reaches it, that the system's balances
close with boundary data changing every step, and that bad input is refused whole.
"""

import numpy as np
import pytest
from conftest import ServerProcess
from parscale.client import Client
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.server.case import Case, run_case
from parscale.server.checkpoint import restore_system, write_checkpoint
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem

CORE = {"gas": "O2", "solid": "C", "b": 1.0, "rho_B": 20.0, "D_e": 3e-5, "k_s": 0.3,
        "enthalpy": -3.9e8, "products": {"CO2": 1.0}, "c_fluid": 0.01, "k_mass": 0.5}
HEAT = {"material": {"density": 1500.0, "heat_capacity": 1000.0, "conductivity": 0.5},
        "boundary": {"T_fluid": 900.0, "h_fluid": 100.0}}
RHO_B, R = 20.0, 1e-3


def scene(heat: bool = False, **core) -> Scene:
    return Scene.from_dict({"grid": {"nodes": 8}, "shrinking_core": {**CORE, **core},
                            **(HEAT if heat else {})})


def levenspiel_time(X, c=0.01, k_m=0.5, D_e=3e-5, k_s=0.3, R=R):
    """Levenspiel's t(X) for film + ash + reaction in series (independent of the model)."""
    tau_f = RHO_B * R / (3 * k_m * c)
    tau_a = RHO_B * R**2 / (6 * D_e * c)
    tau_r = RHO_B * R / (k_s * c)
    return tau_f * X + tau_a * (1 - 3 * (1 - X) ** (2 / 3) + 2 * (1 - X)) + \
        tau_r * (1 - (1 - X) ** (1 / 3))


def test_isothermal_scene_follows_levenspiel_and_balances_moles(rng):
    system = ParticleSystem(scene())
    assert system.integrator.name == "shrinking_core" and system.n_gas == 2
    assert "c_profile" not in system.output_names and "energy" not in system.output_names
    ids = np.arange(5)
    system.add(ids, R, 900.0)
    out = ["conversion", "N_surface", "Q_reaction"]
    # constant data: X(t) lands on Levenspiel's relation to round-off, step after step
    for _ in range(40):
        got = system.advance(ids, 0.1, outputs=out).outputs
    X = got["conversion"][:, 0]
    np.testing.assert_allclose(levenspiel_time(X), 4.0, rtol=1e-12)
    # changing data every step: B consumed = b * integral of N_A, products mirror it
    def moles_B():
        X = system.outputs(ids, ["conversion"])["conversion"][:, 0]
        return RHO_B * 4 / 3 * np.pi * R**3 * (1 - X)

    start, inflow, heat = moles_B(), np.zeros(5), np.zeros(5)
    for _ in range(50):
        bc = {"c_fluid": np.column_stack([rng.uniform(0.0, 0.02, 5), np.zeros(5)]),
              "k_mass": rng.uniform(0.05, 1.0, (5, 2))}
        got = system.advance(ids, 0.1, bc, outputs=out).outputs
        inflow += got["N_surface"][:, 0] * 0.1
        heat += got["Q_reaction"] * 0.1
        np.testing.assert_array_equal(got["N_surface"][:, 1], -got["N_surface"][:, 0])
    np.testing.assert_allclose(start - moles_B(), inflow, rtol=1e-12)
    np.testing.assert_allclose(heat, 3.9e8 * inflow, rtol=1e-14)


def test_reaction_heat_heats_the_particle_and_energy_closes():
    system = ParticleSystem(scene(heat=True))
    assert system.integrator.name == "auto" and system.scene.is_linear
    ids = np.arange(3)
    system.add(ids, [1e-3, 1.5e-3, 2e-3], 900.0)
    out = ["energy", "Q_surface", "Q_reaction", "conversion", "T_mean"]
    e0 = system.outputs(ids, ["energy"])["energy"]
    budget = np.zeros(3)
    for k in range(200):
        got = system.advance(ids, 0.05, {"T_fluid": 900.0 + 50.0 * (k % 3)}, outputs=out)
        assert got.report.methods == {"exact": 3, "shrinking_core": 3}
        budget += (got.outputs["Q_surface"] + got.outputs["Q_reaction"]) * 0.05
    got = got.outputs
    assert (got["T_mean"] > 1000.0).all()            # the burning particles run hot
    np.testing.assert_allclose(got["energy"] - e0, budget, rtol=1e-10 * e0.max() / budget.max())
    # constant k_s: the conversion does not depend on the heating
    X = got["conversion"][:, 0]
    np.testing.assert_allclose(levenspiel_time(X, R=np.array([1e-3, 1.5e-3, 2e-3])), 10.0,
                               rtol=1e-12)


def test_bad_input_is_refused_whole():
    system = ParticleSystem(scene())
    ids = np.arange(3)
    system.add(ids, R, 900.0)
    system.advance(ids, 0.1)
    before = system.export_state()
    cases = [({"radius": [R, 2 * R, R]}, "radius", [1]),
             ({"c_fluid": [[0.01, 0.0], [-1.0, 0.0], [0.0, 0.0]]}, "c_fluid", [1]),
             ({"k_mass": [[0.1, 0.1], [np.nan, 0.1], [0.1, 0.1]]}, "k_mass", [1]),
             ({"N_imposed": 1.0}, "N_imposed", [])]
    for bc, field, bad in cases:
        with pytest.raises(ParscaleError) as err:
            system.advance(ids, 0.1, bc)
        assert err.value.field == field and list(err.value.ids) == bad, (bc, err.value)
    with pytest.raises(ParscaleError) as err:
        system.outputs(ids, ["c_mean"])
    assert err.value.code == ErrorCode.UNKNOWN_FIELD
    with pytest.raises(ParscaleError) as err:
        system.add([9], R, 900.0, c_initial=[[1.0]])
    assert err.value.field == "c_initial"
    after = system.export_state()
    for name, value in before.extras.items():
        np.testing.assert_array_equal(after.extras[name], value, err_msg=name)
    np.testing.assert_array_equal(after.time, before.time)
    system.advance(ids, 0.1, {"radius": R})      # the same radius is accepted


@pytest.mark.parametrize(("data", "key"), [
    ({"species": {"A": {"phase": "solid"}}}, "shrinking_core"),
    ({"solver": {"integrator": "cvode"}}, "solver.integrator"),
    ({"boundary": {"T_fluid": 300.0}}, "boundary"),
])
def test_scene_errors_name_the_key(data, key):
    with pytest.raises(ParscaleError) as err:
        Scene.from_dict({"grid": {"nodes": 8}, "shrinking_core": CORE, **data})
    assert err.value.field == key


@pytest.mark.parametrize("heat", [False, True])
def test_checkpoint_restarts_bit_for_bit(tmp_path, heat):
    a = ParticleSystem(scene(heat))
    ids = np.arange(4)
    a.add(ids, R, 900.0)
    out = ["conversion", "N_surface", "Q_reaction", "T_profile"]

    def drive(system, k0, k1):
        return [system.advance(ids, 0.1, {"k_mass": 0.1 + 0.05 * k}, outputs=out).outputs
                for k in range(k0, k1)]

    drive(a, 0, 5)
    write_checkpoint(tmp_path / "a.npz", a)
    run_a = drive(a, 5, 10)
    b = restore_system(tmp_path / "a.npz")
    run_b = drive(b, 5, 10)
    for x, y in zip(run_a, run_b, strict=True):
        for name in out:
            np.testing.assert_array_equal(x[name], y[name], err_msg=name)


def test_standalone_run_of_the_example(tmp_path):
    from parscale.server.case import example_path
    case = Case.from_file(example_path("shrinking_core"))
    results = run_case(case, tmp_path)
    X = results["conversion"][:, :, 0]
    assert list(results["species"]) == ["O2", "CO2", "C"]
    np.testing.assert_allclose(levenspiel_time(X[1:-2, 0]), results["times"][1:-2], rtol=1e-9)
    assert X[-1].min() == 1.0                       # burnt out at 19.1 s
    assert "shrinking core: O2 + 1 C" in (tmp_path / "summary.txt").read_text()


def test_through_a_real_server(tmp_path):
    toml = """
[grid]
nodes = 6
[shrinking_core]
gas = "O2"
solid = "C"
rho_B = 20.0
D_e = 3e-5
k_s = 0.3
products = { CO2 = 1.0 }
c_fluid = 0.01
k_mass = 0.5
"""
    proc = ServerProcess(tmp_path, scene_toml=toml)
    try:
        ids = np.array([7, 3])
        core = ParticleSystem(Scene.from_file(proc.scene_path))
        core.add(ids, R, 900.0)
        out = ["conversion", "N_surface", "Q_reaction", "T_mean"]
        with Client(proc.address, timeout=30) as c:
            assert c.scene["model"] == "shrinking_core"
            assert c.scene["gas_species"] == ["O2", "CO2"] and c.scene["solid_species"] == ["C"]
            assert set(c.scene["boundary_fields"]) >= {"c_fluid", "k_mass"}
            c.add(ids, R, 900.0)
            t = 0.0
            for k in range(3):
                bc = {"c_fluid": np.array([[0.01, 0.0], [0.02, 0.0]]) * (k + 1)}
                got = c.step(t, 0.5, ids, outputs=out, **bc)
                want = core.advance(ids, 0.5, bc, outputs=out).outputs
                t += 0.5
                for name in out:
                    np.testing.assert_array_equal(got[name], want[name], err_msg=name)
            with pytest.raises(ParscaleError) as err:
                c.step(t, 0.5, ids, radius=np.array([R, 2 * R]))
            assert err.value.field == "radius" and list(err.value.ids) == [3]
            assert np.allclose(c.get(ids, ["time"])["time"], t)
    finally:
        proc.stop()
