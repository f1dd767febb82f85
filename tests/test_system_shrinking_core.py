"""Shrinking-core scenes through the particle system, a real server, checkpoints and runs.

The model itself is verified in tests/test_shrinking_core.py (Levenspiel regimes,
exact composition of steps, an independent ODE integration, the resolved model at
large Thiele modulus). Here: that a scene reaches it, that the system's balances
close with boundary data changing every step, and that bad input is refused whole.
"""

import numpy as np
import pytest
from parscale.client import Client
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.server.case import Case, run_case
from parscale.server.checkpoint import restore_system, write_checkpoint
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem

from tests.support.server import ServerProcess

CORE = {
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
}
HEAT = {
    "material": {"density": 1500.0, "heat_capacity": 1000.0, "conductivity": 0.5},
    "boundary": {"T_fluid": 900.0, "h_fluid": 100.0},
}
RHO_B, R = 20.0, 1e-3


def scene(heat: bool = False, scheme: str = "fv", **core) -> Scene:
    return Scene.from_dict(
        {
            "grid": {"nodes": 8, "scheme": scheme},
            "shrinking_core": {**CORE, **core},
            **(HEAT if heat else {}),
        }
    )


def levenspiel_time(X, c=0.01, k_m=0.5, D_e=3e-5, k_s=0.3, R=R):
    """Levenspiel's t(X) for film + ash + reaction in series (independent of the model)."""
    tau_f = RHO_B * R / (3 * k_m * c)
    tau_a = RHO_B * R**2 / (6 * D_e * c)
    tau_r = RHO_B * R / (k_s * c)
    return (
        tau_f * X
        + tau_a * (1 - 3 * (1 - X) ** (2 / 3) + 2 * (1 - X))
        + tau_r * (1 - (1 - X) ** (1 / 3))
    )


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
        bc = {
            "c_fluid": np.column_stack([rng.uniform(0.0, 0.02, 5), np.zeros(5)]),
            "k_mass": rng.uniform(0.05, 1.0, (5, 2)),
        }
        got = system.advance(ids, 0.1, bc, outputs=out).outputs
        inflow += got["N_surface"][:, 0] * 0.1
        heat += got["Q_reaction"] * 0.1
        np.testing.assert_array_equal(got["N_surface"][:, 1], -got["N_surface"][:, 0])
    np.testing.assert_allclose(start - moles_B(), inflow, rtol=1e-12)
    np.testing.assert_allclose(heat, 3.9e8 * inflow, rtol=1e-14)


@pytest.mark.parametrize("scheme", ["fv", "spectral"])
def test_reaction_heat_heats_the_particle_and_energy_closes(scheme):
    """On either radial scheme: the core is exact in time, the particle's heat the heat
    model's (the spectral one's exact path)."""
    system = ParticleSystem(scene(heat=True, scheme=scheme))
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
    assert (got["T_mean"] > 1000.0).all()  # the burning particles run hot
    np.testing.assert_allclose(got["energy"] - e0, budget, rtol=1e-10 * e0.max() / budget.max())
    # constant k_s: the conversion does not depend on the heating
    X = got["conversion"][:, 0]
    np.testing.assert_allclose(
        levenspiel_time(X, R=np.array([1e-3, 1.5e-3, 2e-3])), 10.0, rtol=1e-12
    )


def test_bad_input_is_refused_whole():
    system = ParticleSystem(scene())
    ids = np.arange(3)
    system.add(ids, R, 900.0)
    system.advance(ids, 0.1)
    before = system.export_state()
    cases = [
        ({"radius": [R, 2 * R, R]}, "radius", [1]),
        ({"c_fluid": [[0.01, 0.0], [-1.0, 0.0], [0.0, 0.0]]}, "c_fluid", [1]),
        ({"k_mass": [[0.1, 0.1], [np.nan, 0.1], [0.1, 0.1]]}, "k_mass", [1]),
        ({"N_imposed": 1.0}, "N_imposed", []),
    ]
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
    system.advance(ids, 0.1, {"radius": R})  # the same radius is accepted


@pytest.mark.parametrize(
    ("data", "key"),
    [
        ({"species": {"A": {"phase": "solid"}}}, "shrinking_core"),
        ({"solver": {"integrator": "cvode"}}, "solver.integrator"),
        ({"boundary": {"T_fluid": 300.0}}, "boundary"),
    ],
)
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
        return [
            system.advance(ids, 0.1, {"k_mass": 0.1 + 0.05 * k}, outputs=out).outputs
            for k in range(k0, k1)
        ]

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
    assert X[-1].min() == 1.0  # burnt out at 19.1 s
    assert "shrinking core: O2 + 1 C" in (tmp_path / "summary.txt").read_text()


@pytest.mark.integration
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


# -- shrinking particles (size = "shrinking": no ash layer, the radius follows the core) --
SHRINK = {k: v for k, v in CORE.items() if k != "D_e"} | {"size": "shrinking"}


def shrinking_scene(heat=False, scheme="fv", **core) -> Scene:
    return Scene.from_dict(
        {
            "grid": {"nodes": 8, "scheme": scheme},
            "shrinking_core": {**SHRINK, **core},
            **(HEAT if heat else {}),
        }
    )


def test_shrinking_particle_reaction_control_is_levenspiel_to_round_off():
    """Film and reaction in series, held data: R falls linearly; with k_m large,
    Levenspiel's reaction control t = rho_B R0 / (b k_s c) (1 - (1 - X)^(1/3))."""
    system = ParticleSystem(shrinking_scene(k_mass=1e12))
    ids = np.arange(2)
    system.add(ids, [1e-3, 2e-3], 900.0)
    for k in range(1, 41):
        got = system.advance(ids, 0.1, outputs=["conversion", "radius", "N_surface"]).outputs
        t = 0.1 * k
        tau = RHO_B * np.array([1e-3, 2e-3]) / (0.3 * 0.01)
        X = got["conversion"][:, 0]
        np.testing.assert_allclose(tau * (1 - (1 - X) ** (1 / 3)), t, rtol=1e-11)
        np.testing.assert_allclose(got["radius"], [1e-3, 2e-3] * (1 - X) ** (1 / 3), rtol=1e-13)
    with pytest.raises(ParscaleError) as err:  # D_e makes no sense here
        shrinking_scene(D_e=1e-5)
    assert err.value.field == "shrinking_core.D_e"


def test_shrinking_particle_with_a_size_dependent_film_converges_to_levenspiel():
    """The DEM sends k_m = D/R (Sh = 2) every step: film control gives Levenspiel's
    small-particle law t = rho_B R0^2 / (2 b c D) (1 - (1 - X)^(2/3)); k_m held over a
    step is first order in dt."""
    D, R0, c = 2e-5, 1e-3, 0.01
    tau = RHO_B * R0**2 / (2 * c * D)  # 50 s
    errors = []
    for dt in (0.5, 0.25, 0.125):
        system = ParticleSystem(shrinking_scene(k_s=1e12))
        system.add([0], R0, 900.0)
        radius = np.array([R0])
        for _ in range(int(round(25.0 / dt))):
            got = system.advance(
                [0],
                dt,
                {"k_mass": np.array([[D, D]]) / radius[:, None]},
                outputs=["conversion", "radius"],
            ).outputs
            radius = got["radius"]
        X = got["conversion"][0, 0]
        errors.append(abs(tau * (1 - (1 - X) ** (2 / 3)) - 25.0) / 25.0)
    order = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert errors[-1] < 2e-3 and (order > 0.9).all(), (errors, order)


@pytest.mark.parametrize("scheme", ["fv", "spectral"])
def test_shrinking_particle_balances_and_burns_out(scheme):
    """Also on the spectral grid, whose remap takes the burnt shell's heat (E_resize)."""
    system = ParticleSystem(shrinking_scene(heat=True, scheme=scheme))
    ids = np.arange(3)
    R0 = np.array([1e-3, 1.5e-3, 2e-3])
    system.add(ids, R0, 900.0)
    out = ["energy", "Q_surface", "Q_reaction", "E_resize", "N_surface", "conversion", "radius"]
    e0 = system.outputs(ids, ["energy"])["energy"]
    budget = np.zeros(3)
    consumed = np.zeros(3)
    for k in range(600):
        got = system.advance(ids, 0.1, {"T_fluid": 900.0 + 30.0 * (k % 2)}, outputs=out)
        assert got.ok.all()
        got = got.outputs
        budget += (got["Q_surface"] + got["Q_reaction"]) * 0.1 + got["E_resize"]
        consumed += got["N_surface"][:, 0] * 0.1
        assert (got["E_resize"] <= 0).all()  # the burnt shell takes heat away
    scale = np.abs(e0).max()
    np.testing.assert_allclose(got["energy"] - e0, budget, rtol=0, atol=1e-10 * scale)
    moles = RHO_B * 4 / 3 * np.pi * R0**3 * got["conversion"][:, 0]
    np.testing.assert_allclose(consumed, moles, rtol=1e-12)
    # burnt out: the smallest particle stopped at 1e-3 of its radius, and no more flows
    assert got["radius"][0] == pytest.approx(1e-6, rel=1e-12)
    assert got["N_surface"][0, 0] == 0.0 and got["Q_reaction"][0] == 0.0


def test_shrinking_particle_outputs_and_restore_at_the_floor(tmp_path):
    """Review findings: the step's T_mean is the resized state's; a particle burnt down to
    the 1 nm floor keeps a radius the server itself accepts; u = 0 is refused on restore."""
    system = ParticleSystem(
        Scene.from_dict(
            {
                "grid": {"nodes": 8},
                "shrinking_core": {**SHRINK},
                **HEAT,
                "solver": {"integrator": "exact"},
            }
        )
    )
    ids = np.arange(2)
    system.add(ids, [3.3e-7, 1e-3], 900.0)
    for _ in range(30):
        got = system.advance(ids, 0.2, outputs=["T_mean", "T_profile", "radius"]).outputs
        np.testing.assert_allclose(
            got["T_mean"], system.scene.grid.volume_average(got["T_profile"]), rtol=1e-14
        )
    assert got["radius"][0] >= 1e-9 and got["radius"][0] == pytest.approx(1e-9, rel=1e-12)
    write_checkpoint(tmp_path / "c.npz", system)
    restored = restore_system(tmp_path / "c.npz")
    np.testing.assert_array_equal(restored.store.radius, system.store.radius)
    state = system.export_state()
    state.extras["core_fraction"][0] = 0.0
    with pytest.raises(ParscaleError) as err:
        ParticleSystem.from_state(system.scene, state)
    assert err.value.field == "core_fraction"


def test_accuracy_target_holds_with_the_reaction_heat_as_a_source():
    """auto with solver.accuracy in a shrinking-core scene with heat: the reaction heat is
    a volumetric source of the heat step, which the lumped bound includes; small burning
    particles are lumped, every temperature stays within the target of the resolved run,
    and energy closes."""
    # radiating: auto looks for cheap particles every step (a linear scene takes the
    # exact path, cheaper than the look)
    data = {
        "grid": {"nodes": 8},
        "shrinking_core": {**CORE, "c_fluid": 1e-4},
        "material": {**HEAT["material"], "emissivity": 0.5},
        "boundary": {**HEAT["boundary"], "T_radiation": 900.0},
    }
    resolved = ParticleSystem(Scene.from_dict(data))
    target = ParticleSystem(Scene.from_dict({**data, "solver": {"accuracy": 0.5}}))
    n = 8
    ids = np.arange(n)
    radius = np.geomspace(1e-5, 4e-5, n)  # reaction heat spread q R^2/(6 lambda) < 0.1 K
    for s in (resolved, target):
        s.add(ids, radius, 900.0)
    names = ["T_surface", "T_centre", "T_mean", "Q_surface", "Q_reaction", "energy"]
    e0 = target.outputs(ids, ["energy"])["energy"]
    budget = np.zeros(n)
    lumped = 0
    for k in range(100):
        bc = {"T_fluid": 900.0 + 20.0 * np.sin(0.3 * k)}
        a = target.advance(ids, 1e-3, bc, outputs=names)
        b = resolved.advance(ids, 1e-3, bc, outputs=names)
        lumped += a.report.methods.get("lumped", 0)
        budget += (a.outputs["Q_surface"] + a.outputs["Q_reaction"]) * 1e-3
        for m in ("T_surface", "T_centre", "T_mean"):
            assert np.abs(a.outputs[m] - b.outputs[m]).max() <= 0.5, (k, m)
    assert lumped > 0.9 * 100 * n
    assert target.stats()["accuracy"]["bound_max"] <= 0.5
    np.testing.assert_allclose(
        a.outputs["energy"] - e0, budget, rtol=1e-10 * e0.max() / np.abs(budget).max()
    )
