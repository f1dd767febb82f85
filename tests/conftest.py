import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))

from parscale.server.scene import Scene  # noqa: E402
from parscale.server.system import ParticleSystem  # noqa: E402

#: The paper's cooled sphere (Table 1).
COOLED = dict(radius=5e-3, rho=1000.0, c=300.0, lam=1.0, h=100.0, T0=800.0, T_env=300.0)


def make_scene(nodes=20, *, kind="flux", integrator="auto", rtol=1e-6, atol=1e-6,
               rho=1000.0, c=300.0, lam=1.0, emissivity=0.0, **boundary) -> Scene:
    return Scene.from_dict({
        "grid": {"nodes": nodes},
        "material": {"density": rho, "heat_capacity": c, "conductivity": lam,
                     "emissivity": emissivity},
        "boundary": {"kind": kind, **boundary},
        "solver": {"integrator": integrator, "rtol": rtol, "atol": atol},
    })


def make_system(nodes=20, n=1, *, radius=5e-3, T0=800.0, **scene_kw) -> ParticleSystem:
    system = ParticleSystem(make_scene(nodes, **scene_kw))
    system.add(np.arange(n), radius, T0)
    return system


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
