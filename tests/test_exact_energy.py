"""The exact propagator conserves energy for stiff (well-conducting) particles.

An isolated particle (h = 0, no contact, no source) at a uniform temperature must keep
its energy: the propagator's capacity-weighted column sums are renormalised after the
eigendecomposition, whose round-off grows with the stiffness lambda dt / (rho c R^2).
Before that, lambda = 1e5 W/(m K) lost -9.5e-10 of the energy over 1000 steps and 1e6
-2.8e-9, against 1e-16 for cvode and ros2.
"""

import numpy as np
import pytest
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem


def isolated(lam: float, kind: str = "flux", scheme: str = "fv") -> ParticleSystem:
    """Three particles at 800 K, FV at 20 nodes or the spectral default (12)."""
    boundary = {"kind": kind}
    if kind == "flux":
        boundary.update(h_fluid=0.0, T_fluid=300.0)
    else:
        boundary.update(T_wall=800.0)
    scene = Scene.from_dict(
        {
            "grid": {"nodes": 20 if scheme == "fv" else 12, "scheme": scheme},
            "material": {"density": 1000.0, "heat_capacity": 300.0, "conductivity": lam},
            "boundary": boundary,
            "solver": {"integrator": "exact"},
        }
    )
    system = ParticleSystem(scene)
    system.add(np.arange(3), np.array([4e-3, 1e-3, 2.5e-4]), 800.0)
    return system


@pytest.mark.parametrize("scheme", ["fv", "spectral"])
@pytest.mark.parametrize("lam", [1.0, 1e2, 1e4, 1e5, 1e6])
def test_isolated_particle_keeps_its_energy(lam, scheme):
    system = isolated(lam, scheme=scheme)
    ids = np.arange(3)
    E0 = system.outputs(ids, ["energy"])["energy"]
    for _ in range(1000):
        assert system.advance(ids, 2.5e-4).ok.all()
    E1 = system.outputs(ids, ["energy"])["energy"]
    # 1000 steps of round-off (each ~1e-16 relative) and nothing systematic
    assert np.abs(E1 / E0 - 1.0).max() < 1e-13
    T = system.outputs(ids, ["T_profile"])["T_profile"]
    assert np.abs(T - 800.0).max() < 1e-9


@pytest.mark.parametrize("scheme", ["fv", "spectral"])
@pytest.mark.parametrize("kind", ["flux", "dirichlet"])
@pytest.mark.parametrize("lam", [1.0, 1e3, 1e6])
def test_stiff_energy_balance_with_inputs(lam, kind, scheme, rng):
    """With inputs jumping every step, energy equals the integrated flows to 1e-12."""
    system = isolated(lam, kind, scheme)
    ids = np.arange(3)
    E0 = system.outputs(ids, ["energy"])["energy"]
    integrated = np.zeros(3)
    V = 4 / 3 * np.pi * system.store.radius**3
    for _ in range(300):
        bc = (
            {
                "T_fluid": rng.uniform(300, 1000, 3),
                "h_fluid": rng.uniform(0, 500, 3),
                "Q_contact": rng.normal(0, 1e-2, 3),
                "q_source": rng.uniform(0, 1e6, 3),
            }
            if kind == "flux"
            else {"T_wall": rng.uniform(300, 1000, 3), "q_source": rng.uniform(0, 1e6, 3)}
        )
        res = system.advance(ids, 2.5e-4, bc, outputs=["Q_surface"])
        assert res.ok.all()
        integrated += (res.outputs["Q_surface"] + bc["q_source"] * V) * 2.5e-4
    dE = system.outputs(ids, ["energy"])["energy"] - E0
    assert np.abs(dE - integrated).max() <= 1e-12 * np.abs(E0).max()
