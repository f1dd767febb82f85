"""Temperature-dependent properties: the laws, the steady Kirchhoff solution for lambda(T),
the lumped cooling time for c_p(T), and energy balances to round-off."""

import numpy as np
import pytest
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem

R, Q, T_WALL = 5e-3, 1e8, 300.0
A, B = 1.0, 2e-3  # lambda(T) = A + B T, W/(m K)


def scene(nodes, conductivity, kind="dirichlet", integrator="cvode", rtol=1e-10):
    boundary = (
        {"kind": "dirichlet", "T_wall": T_WALL, "q_source": Q}
        if kind == "dirichlet"
        else {"T_fluid": 300.0, "h_fluid": 150.0}
    )
    return Scene.from_dict(
        {
            "grid": {"nodes": nodes, "scheme": "fv"},
            "material": {"density": 1000.0, "heat_capacity": 300.0, "conductivity": conductivity},
            "boundary": boundary,
            "solver": {"integrator": integrator, "rtol": rtol, "atol": 1e-10},
        }
    )


def kirchhoff_steady(xi, coefficients):
    """Steady T(r) for lambda(T) = sum c_k T^k, uniform source Q, surface at T_WALL.

    The Kirchhoff variable U(T) = int lambda dT turns div(lambda grad T) = -Q into a
    Poisson equation: U(r) = U(T_WALL) + Q (R^2 - r^2) / 6; T follows by Newton
    (U is increasing since lambda > 0).
    """
    c = np.asarray(coefficients)

    def U(T):
        return sum(ck * T ** (k + 1) / (k + 1) for k, ck in enumerate(c))

    target = U(T_WALL) + Q * R**2 * (1.0 - xi**2) / 6.0
    T = np.full_like(xi, T_WALL)
    for _ in range(50):
        T = T - (U(T) - target) / sum(ck * T**k for k, ck in enumerate(c))
    return T


def test_property_laws():
    poly = Scene.from_dict(
        {
            "grid": {"nodes": 5, "scheme": "fv"},
            "material": {
                "density": 1.0,
                "heat_capacity": 1.0,
                "conductivity": {"polynomial": [1.0, 2e-3]},
            },
        }
    )
    law = poly.material.conductivity_law
    assert law(np.array([0.0, 500.0])).tolist() == pytest.approx([1.0, 2.0])
    assert poly.material.conductivity == pytest.approx(1.6) and not poly.is_linear
    table = Scene.from_dict(
        {
            "grid": {"nodes": 5, "scheme": "fv"},
            "material": {
                "density": 1.0,
                "heat_capacity": 1.0,
                "conductivity": {"T": [300.0, 500.0], "value": [2.0, 1.0]},
            },
        }
    ).material.conductivity_law
    assert table(np.array([200.0, 400.0, 900.0])).tolist() == pytest.approx([2.0, 1.5, 1.0])


@pytest.mark.parametrize(
    "conductivity, key",
    [
        ({"polynomial": [1.0, -1e-3]}, "material.conductivity"),  # negative above 1000 K
        ({"T": [300.0, 300.0], "value": [1.0, 2.0]}, "material.conductivity.T"),
        ({"T": [300.0], "value": [1.0, 2.0]}, "material.conductivity"),
        ({"T": [300.0], "value": [-1.0]}, "material.conductivity.value[0]"),
        ({"polynomial": [1.0], "T": [1.0], "value": [1.0]}, "material.conductivity"),
    ],
)
def test_bad_laws_name_the_key(conductivity, key):
    with pytest.raises(ParscaleError) as err:
        scene(5, conductivity)
    assert err.value.code == ErrorCode.CONFIG and err.value.field == key


def test_exact_and_lumped_refuse_a_temperature_dependent_conductivity():
    for integ in ("exact", "lumped"):
        with pytest.raises(ParscaleError) as err:
            scene(5, {"polynomial": [A, B]}, kind="flux", integrator=integ)
        assert err.value.field == "solver.integrator"
    assert (
        ParticleSystem(scene(5, {"polynomial": [A, B]}, integrator="auto")).advance([], 1e-3).report
        is not None
    )


def steady_error(nodes, coefficients):
    s = ParticleSystem(scene(nodes, {"polynomial": list(coefficients)}))
    s.add([0], R, T_WALL)
    for _ in range(30):
        res = s.advance([0], 2.0, outputs=["T_profile"])
        assert res.ok.all()
    return np.abs(
        res.outputs["T_profile"][0] - kirchhoff_steady(s.scene.grid.xi, coefficients)
    ).max()


def test_linear_conductivity_steady_profile_is_exact():
    """lambda = A + B T with face lambda = mean of the nodes': the face flow is exactly the
    Kirchhoff difference lambda-bar (T_j - T_i) = U(T_j) - U(T_i), so the steady profile
    (centre 528 K, lambda 1.6 to 2.06 W/(m K)) is reproduced to round-off."""
    assert steady_error(10, [A, B]) < 1e-9


def test_steady_profile_against_the_kirchhoff_solution_second_order():
    """lambda = 1 + 2e-3 T + 3e-6 T^2 (1.87 W/(m K) at 300 K, centre at 485 K): measured
    max node errors 0.036, 0.0082, 0.0020 K at M = 10, 20, 40 (orders 2.14, 2.07)."""
    coefficients = [A, B, 3e-6]
    errors = [steady_error(m, coefficients) for m in (10, 20, 40)]
    assert errors[2] < 0.05  # K
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert (orders > 1.8).all(), (errors, orders)


def energy_balance(system, draw_boundary, steps, seed):
    """Stored-energy change and the integrated surface heat of 3 particles, J."""
    ids = np.arange(3)
    system.add(ids, [1e-3, 3e-3, 5e-3], [1000.0, 700.0, 400.0])
    E0 = system.outputs(ids, ["energy"])["energy"]
    rng = np.random.default_rng(seed)
    heat = np.zeros(3)
    for _ in range(steps):
        dt = rng.uniform(1e-3, 5e-2)
        res = system.advance(ids, dt, draw_boundary(rng), outputs=["Q_surface", "energy"])
        assert res.ok.all() and res.report.method == "cvode"
        heat += res.outputs["Q_surface"] * dt
    return res.outputs["energy"] - E0, heat


def test_energy_balance_to_round_off_with_a_varying_conductivity():
    law = {"T": [300.0, 600.0, 900.0], "value": [0.5, 3.0, 1.0]}
    dE, heat = energy_balance(
        ParticleSystem(scene(12, law, kind="flux", rtol=1e-6)),
        lambda rng: {
            "T_fluid": rng.uniform(300, 1000, 3),
            "h_fluid": rng.uniform(10, 500, 3),
            "Q_contact": rng.uniform(-0.2, 0.2, 3),
        },
        40,
        0,
    )
    assert np.abs(dE - heat).max() <= 1e-10 * np.abs(heat).max()


# -- temperature-dependent heat capacity: CVODE integrates the enthalpies -------------------
def lumped_scene(cp_law, nodes=8):
    return Scene.from_dict(
        {
            "grid": {"nodes": nodes, "scheme": "fv"},
            "material": {"density": 1000.0, "heat_capacity": cp_law, "conductivity": 5.0},
            "boundary": {"T_fluid": 300.0, "h_fluid": 10.0},
            "solver": {"integrator": "auto", "rtol": 1e-9, "atol": 1e-9},
        }
    )


def test_heat_capacity_law_in_the_lumped_limit_against_the_analytic_cooling_time():
    """Bi = 2e-4: rho V c_p(T) dT/dt = h A (T_f - T) with c_p = a + b T integrates to
    t(T) = rho R / (3 h) [(a + b T_f) ln((T0 - T_f)/(T - T_f)) + b (T0 - T)]."""
    a, b, R_small, T0, Tf = 400.0, 1.0, 1e-4, 900.0, 300.0
    s = ParticleSystem(lumped_scene({"polynomial": [a, b]}))
    assert s.integrator.name == "auto"
    s.add([0], R_small, T0)
    for _ in range(20):
        res = s.advance([0], 0.25, outputs=["T_mean", "time"])
        assert res.report.methods == {"cvode": 1}  # ros2 would take ~2000 steps
    T, t = res.outputs["T_mean"][0], res.outputs["time"][0]
    t_exact = (
        1000.0 * R_small / (3 * 10.0) * ((a + b * Tf) * np.log((T0 - Tf) / (T - Tf)) + b * (T0 - T))
    )
    assert t_exact == pytest.approx(t, rel=4e-4)  # measured 3.9e-5 (the Bi-size profile)
    # the constant-c_p solution would be 31 % off at this point: the law matters
    t_const = 1000.0 * R_small * (a + b * 300.0) / 30.0 * np.log((T0 - Tf) / (T - Tf))
    assert abs(t_const - t) > 0.05 * t


def test_energy_balance_to_round_off_with_both_laws():
    cp = {"T": [300.0, 700.0, 1100.0], "value": [600.0, 1400.0, 900.0]}
    lam = {"polynomial": [0.5, 2e-3]}
    for kind in ("flux", "dirichlet"):
        boundary = (
            {"T_fluid": 300.0, "h_fluid": 100.0}
            if kind == "flux"
            else {"kind": "dirichlet", "T_wall": 500.0}
        )
        system = ParticleSystem(
            Scene.from_dict(
                {
                    "grid": {"nodes": 12, "scheme": "fv"},
                    "material": {"density": 1500.0, "heat_capacity": cp, "conductivity": lam},
                    "boundary": boundary,
                    "solver": {"integrator": "cvode", "rtol": 1e-6},
                }
            )
        )
        dE, heat = energy_balance(
            system,
            (
                lambda rng: {
                    "T_fluid": rng.uniform(300, 1100, 3),
                    "Q_contact": rng.uniform(-0.2, 0.2, 3),
                }
            )
            if kind == "flux"
            else (lambda rng: {"T_wall": rng.uniform(300, 1100, 3)}),
            30,
            1,
        )
        assert np.abs(dE - heat).max() <= 1e-10 * np.abs(heat).max(), kind
