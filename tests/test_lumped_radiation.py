"""The lumped model with radiation: against an independent integration of its ODE, energy
to round-off, and ``auto`` with an accuracy target in a radiating scene."""

import numpy as np
import pytest
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from tests.support.constants import STEFAN_BOLTZMANN

RHO, CP, LAM, EPS, H = 2000.0, 800.0, 2.0, 0.8, 20.0


def scene(integrator="lumped", accuracy=None, **solver):
    return Scene.from_dict(
        {
            "grid": {"nodes": 12, "scheme": "fv"},
            "material": {
                "density": RHO,
                "heat_capacity": CP,
                "conductivity": LAM,
                "emissivity": EPS,
            },
            "boundary": {"h_fluid": H, "T_fluid": 300.0, "T_radiation": 300.0},
            "solver": {
                "integrator": integrator,
                **({"accuracy": accuracy} if accuracy else {}),
                **solver,
            },
        }
    )


def reference_mean(R, T0, T_fluid, T_rad, t_end):
    """C dT/dt = A F(T_s), T_s = T + F R / (5 lambda), by Radau at rtol 1e-12 (brentq for T_s)."""
    area, volume = 4 * np.pi * R**2, 4 / 3 * np.pi * R**3
    beta = R / (5 * LAM)

    def flux(Ts):
        return H * (T_fluid - Ts) + EPS * STEFAN_BOLTZMANN * (T_rad**4 - Ts**4)

    def rate(_, y):
        Ts = brentq(lambda s: s - y[0] - beta * flux(s), 1.0, 5000.0, xtol=1e-14, rtol=1e-15)
        return [area * flux(Ts) / (RHO * CP * volume)]

    sol = solve_ivp(rate, (0.0, t_end), [T0], method="Radau", rtol=1e-12, atol=1e-10)
    return sol.y[0, -1]


def lumped_mean(R, T0, T_fluid, T_rad, t_end, steps):
    s = ParticleSystem(scene())
    s.add([0], R, T0)
    for _ in range(steps):
        res = s.advance(
            [0], t_end / steps, {"T_fluid": T_fluid, "T_radiation": T_rad}, outputs=["T_mean"]
        )
    return res.outputs["T_mean"][0]


def test_radiating_lumped_step_is_second_order_against_an_independent_integration():
    """A 1 mm particle at 1500 K in 300 K gas and surroundings (Bi 0.01, radiation about
    10x the convection at the start): exponential Euler converges at order 2 in dt."""
    R, T0, t_end = 1e-3, 1500.0, 40.0
    ref = reference_mean(R, T0, 300.0, 300.0, t_end)
    errors = [abs(lumped_mean(R, T0, 300.0, 300.0, t_end, k) - ref) for k in (40, 80, 160, 320)]
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    print("errors", errors, "orders", orders)
    assert errors[-1] < 0.02
    assert (orders > 1.8).all() and (orders < 2.4).all()


def test_radiating_lumped_model_conserves_energy_with_data_changing_every_step():
    rng = np.random.default_rng(1)
    n = 5
    s = ParticleSystem(scene())
    s.add(np.arange(n), rng.uniform(2e-4, 1e-3, n), rng.uniform(400.0, 1500.0, n))
    E0 = s.outputs(np.arange(n), ["energy"])["energy"]
    total = np.zeros(n)
    for _ in range(50):
        dt = rng.uniform(0.01, 0.5)
        res = s.advance(
            np.arange(n),
            dt,
            {
                "T_fluid": rng.uniform(300.0, 1200.0, n),
                "T_radiation": rng.uniform(300.0, 1500.0, n),
                "h_fluid": rng.uniform(5.0, 50.0, n),
                "Q_contact": rng.normal(0.0, 1e-3, n),
            },
            outputs=["Q_surface"],
        )
        assert res.ok.all()
        total += res.outputs["Q_surface"] * dt
    dE = s.outputs(np.arange(n), ["energy"])["energy"] - E0
    np.testing.assert_allclose(dE, total, rtol=1e-10)


def test_auto_lumps_radiating_small_particles_within_its_accuracy_against_resolved_cvode():
    """Half the particles small (Bi ~ 2e-3 incl. radiation), half large (Bi ~ 1): auto with
    accuracy 0.1 K lumps the small ones (ros2 or CVODE resolve the rest); every output within
    0.1 K of CVODE at rtol 1e-9 over steps with changing gas and wall temperatures; energy
    closes to 1e-10."""
    rng = np.random.default_rng(2)
    n = 40
    radius = np.where(np.arange(n) % 2 == 0, 2e-5, 1e-2)
    T0 = rng.uniform(900.0, 1100.0, n)
    auto = ParticleSystem(scene("auto", 0.1))
    ref = ParticleSystem(scene("cvode", rtol=1e-9, atol=1e-9))
    for s in (auto, ref):
        s.add(np.arange(n), radius, T0)
    ids = np.arange(n)
    names = ["T_surface", "T_centre", "T_mean", "energy"]
    E0 = auto.outputs(ids, ["energy"])["energy"]
    heat = np.zeros(n)
    lumped = 0
    for k in range(60):
        bc = {
            "T_fluid": 1000.0 + 50.0 * np.sin(0.2 * k) + rng.normal(0.0, 2.0, n),
            "T_radiation": np.full(n, 900.0 + 100.0 * np.cos(0.1 * k)),
        }
        a = auto.advance(ids, 0.01, bc, outputs=names + ["Q_surface"])
        b = ref.advance(ids, 0.01, bc, outputs=names)
        heat += a.outputs["Q_surface"] * 0.01
        lumped += a.report.methods.get("lumped", 0)
        for m in ("T_surface", "T_centre", "T_mean"):
            assert np.abs(a.outputs[m] - b.outputs[m]).max() <= 0.1, (k, m)
    assert lumped >= 60 * n // 2 * 0.9
    assert a.report.methods.get("ros2", 0) + a.report.methods.get("cvode", 0) > 0
    np.testing.assert_allclose(auto.outputs(ids, ["energy"])["energy"] - E0, heat, rtol=1e-10)


def test_a_lumped_step_whose_time_error_is_too_large_is_handed_to_the_resolved_method():
    """One huge coupling step of a hot radiating particle: the exponential Euler estimate
    exceeds the accuracy, so auto resolves that particle instead (within the target)."""
    auto = ParticleSystem(scene("auto", 0.1))
    ref = ParticleSystem(scene("cvode", rtol=1e-9, atol=1e-9))
    for s in (auto, ref):
        s.add([0, 1], [1e-4, 1e-4], [2000.0, 300.0])
    bc = {"T_fluid": 300.0, "T_radiation": 300.0}
    a = auto.advance([0, 1], 2.0, bc, outputs=["T_mean"])
    b = ref.advance([0, 1], 2.0, bc, outputs=["T_mean"])
    assert a.report.methods.get("cvode", 0) == 1  # the hot one (2 s: too long for ros2)
    assert a.report.methods.get("skipped", 0) == 1  # the cold one is in equilibrium
    assert a.outputs["T_mean"] == pytest.approx(b.outputs["T_mean"], abs=0.1)
