"""Energy balance with boundary data that change every coupling step.

The change of stored energy must equal the time integral of the reported surface
heat flows (plus the volumetric source) to 1e-10 relative. Q_surface comes from the
boundary law, not from the energy difference, so this checks that interior face
flows cancel and that each integrator is consistent with its own boundary flow.
"""

import numpy as np
import pytest

from tests.support.scenes import make_system


def drive(system, n, steps, dt, rng, kind="flux"):
    ids = np.arange(n)
    E0 = system.outputs(ids, ["energy"])["energy"]
    integrated = np.zeros(n)
    for _ in range(steps):
        if kind == "flux":
            bc = {
                "T_fluid": rng.uniform(250, 1200, n),
                "h_fluid": rng.uniform(0, 500, n),
                "Q_contact": rng.normal(0, 0.05, n),
                "Q_imposed": rng.normal(0, 0.02, n),
                "q_source": rng.uniform(0, 1e5, n),
            }
        else:
            bc = {"T_wall": rng.uniform(250, 1200, n), "q_source": rng.uniform(0, 1e5, n)}
        res = system.advance(ids, dt, bc, outputs=["Q_surface"])
        assert res.ok.all()
        V = 4 / 3 * np.pi * system.store.radius**3
        integrated += (res.outputs["Q_surface"] + bc["q_source"] * V) * dt
    E1 = system.outputs(ids, ["energy"])["energy"]
    return E1 - E0, integrated


@pytest.mark.parametrize("integrator", ["exact", "cvode"])
@pytest.mark.parametrize("kind", ["flux", "dirichlet"])
def test_energy_balance_changing_data(integrator, kind, rng):
    n = 8
    radius = rng.uniform(5e-4, 5e-3, n)
    system = make_system(
        16, n=n, radius=radius, T0=rng.uniform(300, 900, n), integrator=integrator, kind=kind
    )
    dE, integrated = drive(system, n, 200, 1e-3, rng, kind)
    scale = np.abs(integrated).max()
    assert np.abs(dE - integrated).max() <= 1e-10 * scale, np.abs(dE - integrated).max() / scale


@pytest.mark.parametrize("integrator", ["ros2", "cvode", "auto"])
def test_energy_balance_with_radiation(rng, integrator):
    n = 4
    system = make_system(12, n=n, radius=1e-3, T0=900.0, emissivity=0.9, integrator=integrator)
    ids = np.arange(n)
    E0 = system.outputs(ids, ["energy"])["energy"]
    total = np.zeros(n)
    for _ in range(100):
        res = system.advance(
            ids,
            1e-2,
            {"T_radiation": rng.uniform(300, 1500, n), "h_fluid": 20.0},
            outputs=["Q_surface"],
        )
        total += res.outputs["Q_surface"] * 1e-2
    assert res.report.method == integrator or integrator == "auto"
    dE = system.outputs(ids, ["energy"])["energy"] - E0
    assert np.abs(dE - total).max() <= 1e-10 * np.abs(total).max()
