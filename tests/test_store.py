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
    """A toy modal basis: node temperatures are the modal state times the key's radius.

    It refuses to read the key of a row it is not asked for (a store may hold anything
    there: rows not in the modal state).
    """

    def __init__(self):
        self.calls = 0

    def __call__(self, z, key, T, rows):
        self.calls += 1
        assert (key[rows, 0] > 0).all()
        T[rows] = (z * key[:, :1])[rows]


def project(store, rows=None):
    """Bring ``rows`` (None: all) into the toy basis's modal state: z = T / radius."""
    z, key, inside = store.modal_state()
    rows = np.flatnonzero(~inside) if rows is None else rows
    z[rows] = store.nodes_of(rows) / store.radius[rows, None]
    key[rows, 0], key[rows, 1] = store.radius[rows], 0.0
    inside[rows] = True
    return z


def modal(store, to_nodes):
    """Enter a modal state z = T / radius (the toy basis) and return it."""
    store.enter_modal(to_nodes, to_nodes)
    return project(store)


def changed(store, z, rows, offset=0.0):
    """``modal_changed`` of ``rows``, the surface and centre reported as the toy basis's."""
    nodes = (z * store.radius[:, None])[rows]
    store.modal_changed(rows, nodes[:, -1] + offset, nodes[:, 0] + offset)


def test_a_modal_state_gives_read_only_nodes_computed_once_per_change():
    s = filled()
    to_nodes = Doubling()
    z = modal(s, to_nodes)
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


def test_rows_written_leave_the_modal_state_alone():
    s = filled()
    to_nodes = Doubling()
    z = modal(s, to_nodes)
    z += 1.0
    changed(s, z, slice(0, s.n))
    kept = z[[0, 1, 3, 5]].copy()
    T = s.T_for_update(np.array([2, 4]))  # only these rows' nodes become the state
    T[[2, 4]] = 777.0
    z, key, inside = s.modal_state()
    assert s.modal_owner is to_nodes and inside.tolist() == [1, 1, 0, 1, 0, 1]
    np.testing.assert_array_equal(z[[0, 1, 3, 5]], kept)  # untouched, bit for bit
    project(s)  # the owner projects only the rows that left
    assert (z[[2, 4]] == 777.0 / s.radius[[2, 4], None]).all()
    np.testing.assert_array_equal(z[[0, 1, 3, 5]], kept)


def test_modal_rows_keep_their_particles_through_add_remove_permute_and_growth():
    s = filled()
    to_nodes = Doubling()
    z = modal(s, to_nodes)
    z += 1.0  # each particle's nodes + its radius
    changed(s, z, slice(0, s.n))
    expected = {int(i): s.T[k].copy() for k, i in enumerate(s.ids)}
    z, _, _ = s.modal_state()
    z += 1.0
    changed(s, z, np.arange(s.n))
    states = {int(i): z[k].copy() for k, i in enumerate(s.ids)}
    s.remove(np.array([11, 14]))
    s.permute(0, np.array([3, 2, 1, 0]))
    for i, row, r in zip(s.ids, s.T, s.radius, strict=True):
        np.testing.assert_allclose(row, expected[int(i)] + r)
    s.add(np.arange(100, 200), np.ones(100), np.full((100, 4), 900.0), np.zeros(100))
    z, key, inside = s.modal_state()  # grown; the new rows hold their nodes only
    assert s.modal_owner is to_nodes and inside.tolist() == [True] * 4 + [False] * 100
    for k, i in enumerate(s.ids[:4]):  # the old rows' modal states, bit for bit
        np.testing.assert_array_equal(z[k], states[int(i)])
    for i, row, r in zip(s.ids[:4], s.T[:4], s.radius[:4], strict=True):
        np.testing.assert_allclose(row, expected[int(i)] + r)
    np.testing.assert_array_equal(s.T[4:], 900.0)
    z = project(s)  # the new rows projected alone
    z *= 2.0
    changed(s, z, slice(0, s.n))
    np.testing.assert_array_equal(s.T[4:], 1800.0)


def test_a_modal_state_moves_to_another_store_as_it_is():
    source, target = filled(), filled(2)
    to_nodes = Doubling()
    z = modal(source, to_nodes)
    z += 0.25
    changed(source, z, slice(0, source.n), offset=0.125)  # the reported edges are the nodes
    rows = np.array([4, 1])
    nodes, state = source.T[rows].copy(), z[rows].copy()
    moved = source.take_modal(rows)
    assert set(moved) == {"z", "key", "inside"}
    source.remove(source.ids[rows])
    new = target.add(np.array([90, 91]), np.array([1.8, 1.2]), nodes, np.zeros(2))
    target.put_modal(new, **moved)
    assert not target.T.flags.writeable  # rows in a modal state, no owner yet
    np.testing.assert_array_equal(target.T[new], nodes)  # nothing computed again
    target.enter_modal(to_nodes, to_nodes)
    z_t, key_t, inside_t = target.modal_state()
    assert inside_t.tolist() == [False, False, True, True]
    np.testing.assert_array_equal(z_t[new], state)
    np.testing.assert_array_equal(key_t[new, 0], [1.8, 1.2])
    assert filled().take_modal(rows) == {}  # no modal state: nothing to carry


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
