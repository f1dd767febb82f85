"""The compiled one-pass checks of a step (boundary fields, times, ids, the surface input).

Float64 arrays take the compiled paths, anything else (and any array that fails) the
numpy checks, which raise the errors: a fused check that let bad input through, refused
good input, named other ids or said something else than the numpy checks would fail
here, at small and large sizes. Nothing a refused step touches may change.
"""

from __future__ import annotations

import numpy as np
import pytest
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.server.models.heat import FUSED_MIN as INPUT_FUSED_MIN
from parscale.server.system import compile_step_kernels
from parscale.server.validation import FUSED_MIN

from tests.support.scenes import make_system

SIZES = (FUSED_MIN + 4, 64, 1543)


def boundary(n: int, rng) -> dict[str, np.ndarray]:
    return {
        "T_fluid": rng.uniform(280.0, 350.0, n),
        "h_fluid": rng.uniform(10.0, 200.0, n),
        "Q_contact": rng.normal(0.0, 1e-2, n),
    }


def snapshot(system) -> dict[str, np.ndarray]:
    s = system.store
    return {
        "T": s.T.copy(),
        "time": s.time.copy(),
        "Q_surface": s.Q_surface.copy(),
        **{name: s.boundary(name).copy() for name in s.boundary_names},
    }


def assert_unchanged(before: dict, system) -> None:
    after = snapshot(system)
    for name, value in before.items():
        np.testing.assert_array_equal(after[name], value, err_msg=name)


@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("T_fluid", np.nan, "expected finite values, got NaN or inf"),
        ("T_fluid", np.inf, "expected finite values, got NaN or inf"),
        ("T_fluid", 0.0, "expected finite values, 0 < T_fluid <= 10000 K, got [[0.0]"),
        ("T_fluid", 1e4 * (1 + 1e-15), "0 < T_fluid <= 10000 K"),
        ("h_fluid", -1e-300, "expected finite values, 0 <= h_fluid <= 1e+08 W/(m^2 K), got"),
        ("Q_contact", -np.inf, "expected finite values, got NaN or inf"),
        ("Q_contact", 2e12, "-1e+12 <= Q_contact <= 1e+12 W"),
    ],
)
def test_bad_boundary_value_is_refused_naming_its_ids(n, field, value, message):
    rng = np.random.default_rng(n)
    system = make_system(6, n, integrator="exact", h_fluid=100.0, T_fluid=300.0)
    ids = np.arange(n)
    system.advance(ids, 1e-3, boundary(n, rng))
    before = snapshot(system)
    data = boundary(n, rng)
    bad = np.unique([1, n // 2, n - 1])
    data[field][bad] = value
    with pytest.raises(ParscaleError) as err:
        system.advance(ids, 1e-3, data)
    assert err.value.code is ErrorCode.INVALID_VALUE
    assert err.value.field == field
    assert err.value.ids == bad.tolist()
    assert message in str(err.value)
    assert_unchanged(before, system)


@pytest.mark.parametrize("n", SIZES)
def test_values_on_the_bounds_are_accepted(n):
    """The inclusive ends pass (h = 0, T = T_max, Q = +-1e12); the exclusive one fails."""
    rng = np.random.default_rng(3)
    system = make_system(6, n, integrator="exact")
    data = boundary(n, rng)
    data["h_fluid"][0], data["T_fluid"][1], data["Q_contact"][2] = 0.0, 1e4, -1e12
    data["Q_contact"][3] = 1e12
    system.set_boundary(np.arange(n), **data)
    for name, value in data.items():
        np.testing.assert_array_equal(system.store.boundary(name), value)


@pytest.mark.parametrize("n", SIZES)
def test_wrong_dtype_and_shape_still_refused(n):
    system = make_system(6, n, integrator="exact")
    ids = np.arange(n)
    before = snapshot(system)
    with pytest.raises(ParscaleError, match="expected shape") as err:
        system.advance(ids, 1e-3, {"T_fluid": np.full(n + 1, 300.0)})
    assert err.value.code is ErrorCode.SHAPE_MISMATCH
    with pytest.raises(ParscaleError, match="expected real numbers"):
        system.advance(ids, 1e-3, {"T_fluid": np.full(n, "300")})
    assert_unchanged(before, system)
    # integers and float32 are accepted as before (converted)
    system.advance(ids, 1e-3, {"T_fluid": np.full(n, 300, np.int32)})
    system.advance(ids, 1e-3, {"h_fluid": np.full(n, 50.0, np.float32)})
    np.testing.assert_array_equal(system.store.boundary("h_fluid"), 50.0)


@pytest.mark.parametrize("n", SIZES)
def test_time_mismatch_and_resolution_refused(n):
    system = make_system(6, n, integrator="exact")
    ids = np.arange(n)
    dt = 1e-3
    system.advance(ids, dt, t=0.0)
    before = snapshot(system)
    with pytest.raises(ParscaleError) as err:
        system.advance(ids, dt, t=0.0)  # a repeated step
    assert err.value.code is ErrorCode.TIME_MISMATCH
    assert err.value.ids == ids.tolist()
    # one particle behind the others: only it is named
    system.store.time[n // 3] -= dt
    before = snapshot(system)
    with pytest.raises(ParscaleError) as err:
        system.advance(ids, dt, t=dt)
    assert err.value.ids == [n // 3]
    assert_unchanged(before, system)
    # within MATCH * dt of t is a match: the step goes
    system.store.time[n // 3] += dt * (1 - 0.5e-3)
    system.advance(ids, dt, t=dt)
    # dt below the resolution of one particle's time
    system.store.time[n - 2] = 1e30
    before = snapshot(system)
    with pytest.raises(ParscaleError, match="resolution of the particle time") as err:
        system.advance(ids, dt)
    assert err.value.field == "dt" and err.value.ids == [n - 2]
    assert_unchanged(before, system)


@pytest.mark.parametrize("n", SIZES)
def test_ids_in_store_order_or_not(n):
    """Ids that differ from the store's order in one place are looked up, not taken as a block."""
    system = make_system(6, n, integrator="exact")
    rng = np.random.default_rng(5)
    data = boundary(n, rng)
    ids = np.arange(n)
    swapped = ids.copy()
    swapped[[n - 2, n - 1]] = swapped[[n - 1, n - 2]]
    system.advance(swapped, 1e-3, data)
    held = system.store.boundary("T_fluid")
    np.testing.assert_array_equal(held[n - 1], data["T_fluid"][n - 2])
    np.testing.assert_array_equal(held[: n - 2], data["T_fluid"][: n - 2])
    unknown = ids.copy()
    unknown[n // 2] = 10 * n
    with pytest.raises(ParscaleError) as err:
        system.advance(unknown, 1e-3)
    assert err.value.code is ErrorCode.UNKNOWN_ID and err.value.ids == [10 * n]


@pytest.mark.parametrize("n", (INPUT_FUSED_MIN, 7, 4099))
def test_surface_input_bit_for_bit_the_numpy_form(n):
    system = make_system(6, 1, integrator="exact")
    model = system.model
    rng = np.random.default_rng(n)
    radius = rng.uniform(1e-5, 1e-1, n)
    bc = {
        "h_fluid": rng.uniform(0.0, 1e4, n),
        "T_fluid": rng.uniform(1.0, 1e4, n),
        "Q_contact": rng.normal(0.0, 1.0, n),
        "Q_imposed": rng.normal(0.0, 1e-3, n),
    }
    expected = model._numpy_surface_input(radius, bc, None)
    got = model.surface_input(radius, bc)
    assert np.array_equal(got.view(np.int64), expected.view(np.int64))
    out = np.empty(n)
    assert model.surface_input(radius, bc, out) is out
    assert np.array_equal(out.view(np.int64), expected.view(np.int64))
    # strided columns take numpy's path: the same bits
    strided = model.surface_input(radius[::2], {k: v[::2] for k, v in bc.items()})
    assert np.array_equal(strided.view(np.int64), expected[::2].view(np.int64))


def test_compile_step_kernels_runs_every_kernel():
    seconds = compile_step_kernels()
    assert 0.0 < seconds < 120.0
