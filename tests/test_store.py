import numpy as np
import pytest
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.server.store import ParticleStore, check_unique


def filled(n=6, m=4):
    s = ParticleStore(m, {"T_fluid": 300.0}, capacity=2)
    ids = np.arange(10, 10 + n)
    s.add(ids, np.linspace(1, 2, n), np.arange(n)[:, None] * np.ones(m) + 300, np.zeros(n))
    return s


def test_add_grows_and_maps_ids():
    s = filled()
    assert s.n == 6 and s.T.shape == (6, 4)
    np.testing.assert_array_equal(s.rows(np.array([15, 10, 12])), [5, 0, 2])
    assert (s.boundary("T_fluid") == 300.0).all()


def test_remove_moves_last_rows_into_holes_and_keeps_data_with_ids():
    s = filled()
    before = {int(i): s.T[k].copy() for k, i in enumerate(s.ids)}
    s.remove(np.array([11, 15, 13]))
    assert s.n == 3
    assert sorted(s.ids.tolist()) == [10, 12, 14]
    for k, i in enumerate(s.ids):
        np.testing.assert_array_equal(s.T[k], before[int(i)])
    s.add(np.array([99]), np.array([3.0]), np.full((1, 4), 500.0), np.zeros(1))
    assert s.rows(np.array([99]))[0] == 3


def test_unknown_and_duplicate_ids_are_named():
    s = filled()
    with pytest.raises(ParscaleError) as info:
        s.rows(np.array([10, 77, 78]))
    assert info.value.code == ErrorCode.UNKNOWN_ID and info.value.ids == [77, 78]
    with pytest.raises(ParscaleError) as info:
        check_unique(np.array([1, 2, 2, 3, 3]))
    assert info.value.code == ErrorCode.DUPLICATE_ID and info.value.ids == [2, 3]
    with pytest.raises(ParscaleError) as info:
        s.add(np.array([12, 50]), np.ones(2), np.full((2, 4), 300.0), np.zeros(2))
    assert info.value.code == ErrorCode.DUPLICATE_ID and info.value.ids == [12]
    assert s.n == 6


def test_remove_everything_then_add():
    s = filled()
    s.remove(s.ids.copy())
    assert s.n == 0
    with pytest.raises(ParscaleError):
        s.rows(np.array([10]))
    s.add(np.array([1]), np.ones(1), np.full((1, 4), 300.0), np.zeros(1))
    assert s.rows(np.array([1]))[0] == 0


class Doubling:
    """A toy modal basis: node temperatures are the modal state times the key's radius."""

    def __init__(self):
        self.calls = 0

    def __call__(self, z, key, T, rows):
        self.calls += 1
        T[rows] = (z * key[:, :1])[rows]


def modal(store, to_nodes):
    """Enter a modal state z = T / radius (the toy basis) and return it."""
    z, key = store.enter_modal(to_nodes, to_nodes)
    key[:, 0], key[:, 1] = store.radius, 0.0
    z[...] = store.T / store.radius[:, None]
    return z, key


def changed(store, z, rows, offset=0.0):
    """``modal_changed`` of ``rows``, the surface and centre reported as the toy basis's."""
    nodes = (z * store.radius[:, None])[rows]
    store.modal_changed(rows, nodes[:, -1] + offset, nodes[:, 0] + offset)


def test_a_modal_state_gives_read_only_nodes_computed_once_per_change():
    s = filled()
    to_nodes = Doubling()
    z, _ = modal(s, to_nodes)
    before = s.T.copy()
    assert s.modal_owner is to_nodes and not s.T.flags.writeable
    with pytest.raises(ValueError, match="read-only"):
        s.T[0, 0] = 1.0
    assert to_nodes.calls == 0  # nothing changed yet: the nodes are current
    z[1:] += 1.0
    changed(s, z, slice(1, s.n), offset=0.5)  # reported surface and centre: +0.5 K
    expected = before[1:] + s.radius[1:, None]
    expected[:, [0, -1]] += 0.5
    np.testing.assert_allclose(s.T[1:], expected)  # the reported ones, the others computed
    np.testing.assert_array_equal(s.T[0], before[0])  # not stepped: not computed
    s.T  # noqa: B018 - a second read computes nothing
    assert to_nodes.calls == 1
    T = s.T_for_update()  # leaves the modal state, writable
    assert s.modal_owner is None and T.flags.writeable
    T[0, 0] = 1.0
    assert s.T[0, 0] == 1.0
    with pytest.raises(ValueError, match="node temperatures"):
        s.modal_state()


def test_modal_rows_keep_their_particles_through_remove_permute_and_growth():
    s = filled()
    to_nodes = Doubling()
    z, _ = modal(s, to_nodes)
    z += 1.0  # each particle's nodes + its radius
    changed(s, z, slice(0, s.n))
    expected = {int(i): s.T[k].copy() for k, i in enumerate(s.ids)}
    z, _ = s.modal_state()
    z += 1.0
    changed(s, z, np.arange(s.n))
    s.remove(np.array([11, 14]))
    s.permute(0, np.array([3, 2, 1, 0]))
    for i, row, r in zip(s.ids, s.T, s.radius, strict=True):
        np.testing.assert_allclose(row, expected[int(i)] + r)
    s.add(np.arange(100, 200), np.ones(100), np.full((100, 4), 900.0), np.zeros(100))
    assert s.modal_owner is None  # the new rows have nodes only: the modal state is left
    for i, row, r in zip(s.ids[:4], s.T[:4], s.radius[:4], strict=True):
        np.testing.assert_allclose(row, expected[int(i)] + r)
    np.testing.assert_array_equal(s.T[4:], 900.0)
    z, _ = modal(s, to_nodes)  # and entered again after growing
    z *= 2.0
    changed(s, z, slice(0, s.n))
    np.testing.assert_array_equal(s.T[4:], 1800.0)


def test_capacities_never_make_the_state_columns_a_multiple_of_4_kib_apart():
    from parscale.server.store import ALIASING_ROWS

    s = ParticleStore(3, {"T_fluid": 300.0}, capacity=ALIASING_ROWS)
    strides = set()
    for k in range(40):  # small adds: the capacity doubles
        s.add(
            np.arange(100 * k, 100 * k + 100), np.ones(100), np.full((100, 3), 300.0), np.zeros(100)
        )
        strides.add(s.T.strides[1])
    assert len(strides) > 3 and all(stride % 4096 != 0 for stride in strides)
    np.testing.assert_array_equal(s.ids, np.arange(4000))
