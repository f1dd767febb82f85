"""The radial grid a scene gets when ``[grid]`` leaves it out: spectral for heat, finite
volumes for species and shrinking cores; accurate where the benchmark says, kept by
checkpoints, named by ``hello``."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest
from parscale.client import Client
from parscale.server.checkpoint import read_checkpoint, write_checkpoint
from parscale.server.references_heat import robin_sphere
from parscale.server.scene import DEFAULT_GRID, Scene
from parscale.server.system import ParticleSystem

from tests.support.server import ServerProcess
from tests.test_spectral import LAM, T0, TAU, R, case

MATERIAL = {"density": 1000.0, "heat_capacity": 300.0, "conductivity": 1.0}
EXAMPLES = Path(__file__).resolve().parent.parent / "server" / "examples"


def grid_of(data: dict) -> tuple[str, int]:
    grid = Scene.from_dict(data).grid
    return grid.scheme, grid.nodes


def test_defaults_follow_the_model_and_what_the_scene_names():
    heat = {"material": MATERIAL}
    assert grid_of(heat) == DEFAULT_GRID["linear heat"] == ("spectral", 12)
    assert grid_of({**heat, "grid": {"nodes": 9}}) == ("spectral", 9)
    assert grid_of({**heat, "grid": {"scheme": "fv"}}) == ("fv", 20)
    assert grid_of({**heat, "grid": {"scheme": "fv", "nodes": 33}}) == ("fv", 33)
    held = {"material": MATERIAL, "boundary": {"kind": "dirichlet", "T_wall": 300.0}}
    assert grid_of(held) == ("spectral", 12)
    # a law of temperature or radiation: nonlinear heat, FV (ros2 and CVODE)
    for material in (
        {**MATERIAL, "conductivity": {"polynomial": [1.0, 1e-3]}},
        {**MATERIAL, "heat_capacity": {"T": [300.0, 900.0], "value": [300.0, 400.0]}},
        {**MATERIAL, "emissivity": 0.8},
    ):
        assert grid_of({"material": material}) == DEFAULT_GRID["nonlinear heat"] == ("fv", 20)
    # radiation needs a flux surface: held, the scene is linear
    assert grid_of({**held, "material": {**MATERIAL, "emissivity": 0.8}}) == ("spectral", 12)


@pytest.mark.parametrize(
    ("example", "model"),
    [
        ("wen_reaction", "porous"),
        ("drying", "porous"),
        ("shrinking_core", "shrinking_core"),
    ],
)
def test_reactive_and_core_scenes_default_to_finite_volumes(example, model):
    """The examples' scenes without their ``[grid]``: a reaction or drying front and a
    shrinking core get FV at 20 nodes (a liquid could not take the spectral scheme)."""
    data = tomllib.loads((EXAMPLES / f"{example}.toml").read_text())["scene"]
    data.pop("grid")
    assert Scene.from_dict(data).model_name == model
    assert grid_of(data) == DEFAULT_GRID[model] == ("fv", 20)


def test_the_default_heat_grid_reaches_1e5_of_the_span_from_fo_002():
    """The default grid meets the benchmark's claim over Bi 0.01-100, a held surface, a
    constant flux and a volumetric source, every node and step from Fo 0.02 to 0.5."""
    for name in ("robin0.01", "robin0.5", "robin10", "robin100", "dirichlet", "flux", "source"):
        bc, reference = case(name)
        kind = bc.pop("kind")
        scene = Scene.from_dict(
            {
                "material": MATERIAL,
                "boundary": {"kind": kind, **bc},
                "solver": {"integrator": "exact"},
            }
        )
        system = ParticleSystem(scene)
        system.add(np.arange(1), R, T0)
        xi, dt = scene.grid.xi, 0.01 * TAU
        error, low, high = 0.0, T0, T0
        for k in range(1, 51):
            assert system.advance(np.arange(1), dt).ok.all()
            exact = reference(xi, k * dt)
            low, high = min(low, exact.min()), max(high, exact.max())
            if k >= 2:
                error = max(error, np.abs(system.store.T[0] - exact).max())
        assert error / (high - low) <= 1e-5, (name, error / (high - low))


def test_checkpoints_write_the_grid_out_and_read_older_files_as_fv(tmp_path):
    system = ParticleSystem(Scene.from_dict({"material": MATERIAL}))
    system.add(np.arange(3), R, T0)
    system.advance(np.arange(3), 0.1, {"T_fluid": 300.0, "h_fluid": 100.0})
    path = tmp_path / "new.npz"
    write_checkpoint(path, system)
    got = read_checkpoint(path)
    assert got.header["scene"]["grid"] == {"scheme": "spectral", "nodes": 12}
    assert (got.scene.grid.scheme, got.scene.grid.nodes) == ("spectral", 12)
    np.testing.assert_array_equal(got.state.T, system.store.T)

    # a file of a parscale before these defaults: the grid without a scheme meant FV
    old = ParticleSystem(
        Scene.from_dict({"grid": {"nodes": 12, "scheme": "fv"}, "material": MATERIAL})
    )
    old.add(np.arange(2), R, T0)
    path = tmp_path / "old.npz"
    write_checkpoint(path, old)
    with np.load(path, allow_pickle=False) as f:
        members = {k: f[k] for k in f.files}
    header = json.loads(members["header"].tobytes())
    header["scene"]["grid"] = {"nodes": 12}
    members["header"] = np.frombuffer(json.dumps(header).encode(), np.uint8)
    with open(path, "wb") as out:
        np.savez(out, **members)
    assert read_checkpoint(path).scene.grid.scheme == "fv"


def test_hello_names_the_scheme_and_where_the_nodes_are(tmp_path):
    toml = "[material]\ndensity = 1000.0\nheat_capacity = 300.0\nconductivity = 1.0\n"
    server = ServerProcess(tmp_path, scene_toml=toml)
    try:
        with Client(server.address) as client:
            scene = client.scene
            assert scene["scheme"] == "spectral" and scene["nodes"] == 12
            xi = np.array(scene["node_positions"])
            assert xi.shape == (12,) and xi[0] == 0.0 and xi[-1] == 1.0
            assert (np.diff(xi) > 0).all()
            assert not np.allclose(np.diff(xi), 1.0 / 11)  # not the equidistant FV nodes
            # the columns of a profile are those nodes: the series at them, to the grid's error
            ids = np.arange(2)
            client.add(ids, np.full(2, R), np.full(2, T0))
            client.step(0.0, 0.5 * TAU, ids, T_fluid=np.full(2, 300.0), h_fluid=np.full(2, 100.0))
            T = client.get(ids, ["T_profile"])["T_profile"]
            exact = robin_sphere(
                xi, 0.5 * TAU, radius=R, diffusivity=LAM / 3e5, biot=0.5, T0=T0, T_env=300.0
            )
            assert np.abs(T - exact).max() <= 1e-5 * (T0 - 300.0)
    finally:
        server.stop()
