"""A scene with species through a real server: the per-species fields on the wire."""

import numpy as np
import pytest
from parscale.client import Client
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem

from tests.support.server import ServerProcess

pytestmark = pytest.mark.integration

SCENE = """
[grid]
nodes = 8

[material]
density = 1200.0
heat_capacity = 1000.0
conductivity = 0.8

[boundary]
T_fluid = 900.0
h_fluid = 60.0

[pores]
porosity = 0.4
tortuosity = 2.0

[species.O2]
phase = "gas"
diffusivity = 2e-5
c_fluid = 0.01
k_mass = 0.1

[species.CO2]
phase = "gas"
diffusivity = 1.6e-5

[species.C]
phase = "solid"
initial = 20.0

[[reactions]]
name = "burn"
stoichiometry = { O2 = -1.0, C = -1.0, CO2 = 1.0 }
orders = { O2 = 1.0 }
A = 3e4
E = 8e7
enthalpy = -3.9e8
grain_model = "volumetric"

[solver]
integrator = "rosenbrock"
rtol = 1e-5
atol = 1e-4
atol_concentration = 1e-9
"""

OUT = ["T_surface", "Q_surface", "N_surface", "Q_reaction", "conversion", "c_mean", "c_profile"]


@pytest.fixture(params=["fv", "spectral"])
def species_server(tmp_path, request):
    """The scene on either radial scheme (the spectral one's dense blocks, bit for bit)."""
    toml = SCENE.replace("nodes = 8", f'nodes = 8\nscheme = "{request.param}"')
    proc = ServerProcess(tmp_path, scene_toml=toml)
    yield proc
    proc.stop()


def test_species_fields_round_trip_and_match_the_core(species_server, tmp_path):
    ids = np.array([5, 9, 2])
    radius = np.array([1e-3, 2e-3, 1.5e-3])
    c0 = np.array([[0.0, 0.0, 20.0], [0.005, 0.001, 15.0], [0.01, 0.0, 20.0]])
    c_fluid = np.array([[0.01, 0.0], [0.02, 0.002], [0.005, 0.001]])
    core = ParticleSystem(Scene.from_file(species_server.scene_path))
    core.add(ids, radius, [700.0, 800.0, 900.0], c_initial=c0)
    with Client(species_server.address, timeout=30) as c:
        scene = c.scene
        assert scene["species"] == ["O2", "CO2", "C"] and scene["gas_species"] == ["O2", "CO2"]
        assert "N_surface" in scene["outputs"] and "c_fluid" in scene["boundary_fields"]
        assert scene["boundary_defaults"]["c_fluid"] == [0.01, 0.0]
        c.add(ids, radius, [700.0, 800.0, 900.0], c_initial=c0)
        t = 0.0
        for step in range(3):
            bc = {"c_fluid": c_fluid * (1 + step), "k_mass": 0.2, "T_fluid": 950.0}
            got = c.step(t, 0.05, ids, outputs=OUT, **bc)
            want = core.advance(ids, 0.05, bc, outputs=OUT).outputs
            t += 0.05
            for name in OUT:
                np.testing.assert_array_equal(got[name], want[name], err_msg=name)
        assert got["N_surface"].shape == (3, 2) and got["conversion"].shape == (3, 1)
        assert got["c_profile"].shape == (3, 8, 3) and (got["c_profile"] >= 0).all()
        assert (got["conversion"] > 0).all() and (got["Q_reaction"] > 0).all()
        assert (got["N_surface"][:, 0] > 0).all()  # oxygen flows in
        # bad species input: wrong number of columns, negative k_mass -> named errors
        with pytest.raises(ParscaleError) as err:
            c.step(t, 0.05, ids, c_fluid=np.zeros((3, 3)))
        assert err.value.code == ErrorCode.SHAPE_MISMATCH and err.value.field == "c_fluid"
        with pytest.raises(ParscaleError) as err:
            c.step(t, 0.05, ids, k_mass=np.array([[0.1, 0.1], [-1.0, 0.1], [0.1, 0.1]]))
        assert err.value.field == "k_mass" and list(err.value.ids) == [9]
        with pytest.raises(ParscaleError) as err:
            c.add([77], 1e-3, 800.0, c_initial=[[0.01, -1.0, 20.0]])
        assert err.value.field == "c_initial" and list(err.value.ids) == [77]
        with pytest.raises(ParscaleError) as err:
            c.get(ids, ["energy", "c_sufrace"])
        assert err.value.code == ErrorCode.UNKNOWN_FIELD
        # nothing changed: the particles are where the last good step left them
        after = c.get(ids, ["time", "c_profile"])
        assert np.allclose(after["time"], t)
        np.testing.assert_array_equal(after["c_profile"], got["c_profile"])
