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


def test_state_buffers_swap_into_the_state_and_keep_the_spare_columns_out_of_it():
    s = ParticleStore(4, {"T_fluid": 300.0}, capacity=2, spare_nodes=2)
    ids = np.arange(5)
    s.add(ids, np.ones(5), np.arange(20.0).reshape(5, 4) + 300, np.zeros(5))
    assert s.T.shape == (5, 4) and s.T.strides[0] == s.T.itemsize  # node-major, no spares
    state, nxt = s.state_buffers()
    assert state.shape == nxt.shape == (5, 6) and nxt.strides[0] == nxt.itemsize
    np.testing.assert_array_equal(state[:, :4], s.T)
    state[:, 4:] = -1.0  # scratch: never part of T
    nxt[:, :4] = s.T + 1.0
    before = s.T.copy()
    s.swap_state()
    np.testing.assert_array_equal(s.T, before + 1.0)
    # rows keep their particles through remove, permute and growth, spares or not
    s.remove(np.array([1]))
    s.permute(0, np.array([3, 2, 1, 0]))
    s.add(np.arange(10, 20), np.ones(10), np.full((10, 4), 900.0), np.zeros(10))
    for i, row in zip(s.ids, s.T, strict=True):
        expected = 900.0 if i >= 10 else before[i] + 1.0
        np.testing.assert_array_equal(row, expected)
    state, nxt = s.state_buffers()  # the second buffer grew with the store
    assert state.shape == nxt.shape == (14, 6)


def test_a_store_without_spare_nodes_has_no_second_buffer():
    s = filled()
    with pytest.raises(ValueError, match="spare"):
        s.state_buffers()
    with pytest.raises(ValueError, match="swap_state"):
        s.swap_state()


def test_capacities_never_make_the_state_columns_a_multiple_of_4_kib_apart():
    from parscale.server.store import ALIASING_ROWS

    s = ParticleStore(3, {"T_fluid": 300.0}, capacity=ALIASING_ROWS, spare_nodes=2)
    strides = set()
    for k in range(40):  # small adds: the capacity doubles
        s.add(
            np.arange(100 * k, 100 * k + 100), np.ones(100), np.full((100, 3), 300.0), np.zeros(100)
        )
        for buffer in s.state_buffers():
            strides.add(buffer.strides[1])
    assert len(strides) > 3 and all(stride % 4096 != 0 for stride in strides)
    np.testing.assert_array_equal(s.ids, np.arange(4000))


def test_swap_state_only_right_after_state_buffers():
    s = ParticleStore(4, {"T_fluid": 300.0}, capacity=2, spare_nodes=2)
    s.add(np.arange(3), np.ones(3), np.full((3, 4), 300.0), np.zeros(3))
    with pytest.raises(ValueError, match="swap_state"):
        s.swap_state()  # never handed out
    s.state_buffers()
    s.add(np.array([7]), np.ones(1), np.full((1, 4), 400.0), np.zeros(1))
    with pytest.raises(ValueError, match="swap_state"):
        s.swap_state()  # the rows changed since
    s.state_buffers()[1][:, :4] = 500.0
    s.swap_state()
    np.testing.assert_array_equal(s.T, 500.0)
    with pytest.raises(ValueError, match="swap_state"):
        s.swap_state()  # once per hand-out
