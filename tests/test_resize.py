"""Particles whose radius changes: conservative remap, energy and moles accounted for."""

import copy

import numpy as np
import pytest
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.server.grid import SphericalGrid
from parscale.server.remap import remap
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem

from tests.test_porous import RICH, scene


def heat_scene(scheme="fv", **material):
    return Scene.from_dict(
        {
            "grid": {"nodes": 12, "scheme": scheme},
            "material": {
                "density": 1200.0,
                "heat_capacity": 800.0,
                "conductivity": 1.5,
                **material,
            },
            "boundary": {"T_fluid": 400.0, "h_fluid": 80.0},
            "solver": {"integrator": "cvode", "rtol": 1e-7},
        }
    )


def test_remap_conserves_keeps_uniform_and_leaves_an_unchanged_radius_alone(rng):
    grid = SphericalGrid(15)
    values = rng.uniform(1.0, 2.0, (5, 15, 3))
    R_old = np.array([1e-3, 2e-3, 1e-3, 1e-3, 4e-3])
    R_new = np.array([0.7e-3, 2.6e-3, 1e-3, 1.001e-3, 1e-3])
    new, change = remap(values, R_old, R_new, grid)
    volume = lambda R: np.multiply.outer(R**3, grid.volume)  # noqa: E731
    before = np.einsum("nj,njk->nk", volume(R_old), values)
    after = np.einsum("nj,njk->nk", volume(R_new), new)
    assert np.abs(after - before - change).max() <= 1e-14 * np.abs(before).max()
    assert (change[0] < 0).all() and (change[1] > 0).all() and (change[2] == 0).all()
    np.testing.assert_array_equal(new[2], values[2])
    uniform, _ = remap(np.full((5, 15, 1), 7.0), R_old, R_new, grid)
    assert np.abs(uniform - 7.0).max() < 1e-13


@pytest.mark.parametrize("scheme", ["fv", "spectral"])
@pytest.mark.parametrize("cp", [800.0, {"T": [300.0, 900.0], "value": [600.0, 1500.0]}])
def test_repeated_resizes_account_for_every_joule(cp, scheme):
    s = ParticleSystem(heat_scene(scheme, heat_capacity=cp))
    ids = np.arange(3)
    s.add(ids, [1e-3, 2e-3, 3e-3], [900.0, 700.0, 500.0])
    rng = np.random.default_rng(5)
    E0 = s.outputs(ids, ["energy"])["energy"]
    flow, resize = np.zeros(3), np.zeros(3)
    for _ in range(25):
        dt = rng.uniform(1e-3, 2e-2)
        R = s.outputs(ids, ["radius"])["radius"] * rng.uniform(0.9, 1.1, 3)
        res = s.advance(
            ids,
            dt,
            {"radius": R, "T_fluid": rng.uniform(300, 900, 3)},
            outputs=["Q_surface", "E_resize", "energy", "radius"],
        )
        assert res.ok.all() and np.array_equal(res.outputs["radius"], R)
        flow += res.outputs["Q_surface"] * dt
        resize += res.outputs["E_resize"]
    dE = res.outputs["energy"] - E0
    assert np.abs(dE - flow - resize).max() <= 1e-10 * np.abs(E0).max()
    assert np.abs(resize).max() > 1e-3 * np.abs(E0).max()  # the remap did something


def test_resize_of_a_reactive_particle_accounts_for_every_mole():
    s = ParticleSystem(
        scene(RICH, integrator="rosenbrock", rtol=1e-4, atol=1e-3, atol_concentration=1e-7)
    )
    ids = np.array([3, 8])
    s.add(ids, [1e-3, 2e-3], [800.0, 900.0])
    model = s.model
    n0 = model.amounts(s.store.extra("C"), s.store.radius)
    exchanged, resized = np.zeros((2, 2)), np.zeros((2, 3))
    for k in range(10):
        R = s.outputs(ids, ["radius"])["radius"] * (0.97 if k % 2 else 1.02)
        res = s.advance(ids, 1e-2, {"radius": R}, outputs=["N_surface", "N_resize"])
        assert res.ok.all()
        exchanged += res.outputs["N_surface"] * 1e-2
        resized += res.outputs["N_resize"]
    n1 = model.amounts(s.store.extra("C"), s.store.radius)
    w = np.array([1.0, 1.0, 0.0])  # oxygen atoms / 2: invariant of the network
    change, accounted = (n1 - n0) @ w, exchanged @ w[:2] + resized @ w
    assert np.abs(change - accounted).max() <= 1e-10 * np.abs(n0 @ w).max()
    assert np.abs(resized).max() > 0


def test_bad_radius_is_refused_and_changes_nothing():
    s = ParticleSystem(heat_scene())
    s.add([1, 2], 1e-3, 600.0)
    before = copy.deepcopy(s.outputs([1, 2], ["T_profile", "radius", "time"]))
    with pytest.raises(ParscaleError) as err:
        s.advance([1, 2], 1e-3, {"radius": [1e-3, -1e-3]})
    assert err.value.code == ErrorCode.INVALID_VALUE and err.value.field == "radius"
    assert list(err.value.ids) == [2]
    after = s.outputs([1, 2], ["T_profile", "radius", "time"])
    for name in before:
        np.testing.assert_array_equal(before[name], after[name])


@pytest.mark.parametrize("radius", [5e-324, 1e-110, 0.5e-9, 2e3, 1e300, np.inf, np.nan])
def test_radius_outside_its_range_is_refused_and_changes_nothing(radius):
    """Found by the fuzz test: a resize to 1e-110 m or 1e120 m made NaN profiles (the
    shell volumes under- or overflow); radii are held to 1 nm .. 1 km."""
    from tests.support.scenes import make_scene

    system = ParticleSystem(make_scene(8, h_fluid=50.0))
    system.add([1, 2], [1e-3, 2e-3], 500.0)
    system.advance([1, 2], 1e-3, {"T_fluid": 800.0})
    T, R = system.store.T.copy(), system.store.radius.copy()
    for attempt in (
        lambda: system.set_boundary([2, 1], radius=[1e-3, radius]),
        lambda: system.advance([2, 1], 1e-3, {"radius": [1e-3, radius]}),
        lambda: system.add([3], radius, 500.0),
    ):
        with pytest.raises(ParscaleError) as err:
            attempt()
        assert err.value.code == ErrorCode.INVALID_VALUE and err.value.field == "radius"
        assert list(err.value.ids) in ([1], [3])
    np.testing.assert_array_equal(system.store.T, T)
    np.testing.assert_array_equal(system.store.radius, R)
    system.set_boundary([1], radius=[1e-9])  # the ends of the range work
    system.set_boundary([1], radius=[1e3])
    assert np.isfinite(system.store.T).all() and (system.store.T > 0).all()
