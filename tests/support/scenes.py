"""Heat scenes and particle systems for tests: the paper's cooled sphere and its variants."""

import numpy as np
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem

#: The paper's cooled sphere (Table 1).
COOLED = dict(radius=5e-3, rho=1000.0, c=300.0, lam=1.0, h=100.0, T0=800.0, T_env=300.0)


def make_scene(
    nodes=20,
    *,
    kind="flux",
    integrator="auto",
    rtol=1e-6,
    atol=1e-6,
    rho=1000.0,
    c=300.0,
    lam=1.0,
    emissivity=0.0,
    scheme="fv",
    **boundary,
) -> Scene:
    """A constant-property heat scene with the given boundary ``kind``, solver and scheme.

    Finite volumes unless ``scheme`` says otherwise: the tests' FV references and
    tolerances were written for them (heat scenes default to the spectral scheme).
    """
    return Scene.from_dict(
        {
            "grid": {"nodes": nodes, "scheme": scheme},
            "material": {
                "density": rho,
                "heat_capacity": c,
                "conductivity": lam,
                "emissivity": emissivity,
            },
            "boundary": {"kind": kind, **boundary},
            "solver": {"integrator": integrator, "rtol": rtol, "atol": atol},
        }
    )


def make_system(nodes=20, n=1, *, radius=5e-3, T0=800.0, **scene_kw) -> ParticleSystem:
    """A :class:`ParticleSystem` on :func:`make_scene` holding ``n`` particles (ids 0..n-1)."""
    system = ParticleSystem(make_scene(nodes, **scene_kw))
    system.add(np.arange(n), radius, T0)
    return system
