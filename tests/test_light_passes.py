"""The light compiled passes around a step (checks, copies, sums) on the pool's threads.

Each is checked against numpy on arrays long enough to run in parallel chunks, with the
value that decides it at the first row, on both sides of a chunk boundary and at the last
row, on one thread and on two: the answer and the bits are the same.
"""

from __future__ import annotations

import numpy as np
import pytest
from parscale.server import passes
from parscale.server.integrators import modal_kernels
from parscale.server.models.heat import _flux_input
from parscale.server.store import _equal_ids, _mark_stepped
from parscale.server.threads import pool_size, set_threads
from parscale.server.validation import _all_within, reset, times_fit

N = passes.PARALLEL_MIN + 3 * passes.CHUNK + 5  # (parallel, a partial last chunk)
PLACES = (0, passes.CHUNK - 1, passes.CHUNK, N - 1)
THREADS = sorted({1, min(2, pool_size())})


@pytest.fixture(params=THREADS, ids=lambda t: f"{t} threads")
def threads(request):
    before = set_threads(request.param)
    yield request.param
    set_threads(before)


def test_bounds_check_finds_one_bad_value_anywhere(threads):
    rng = np.random.default_rng(1)
    values = rng.uniform(1.0, 2.0, N)
    assert _all_within(values, 1.0, 2.0, False)
    assert not _all_within(values, values.min(), 2.0, True)  # (lo excluded)
    for place in PLACES:
        for bad in (np.nan, np.inf, 0.5, 2.5):
            v = values.copy()
            v[place] = bad
            assert not _all_within(v, 1.0, 2.0, False), (place, bad)


def test_time_check_agrees_with_the_element_by_element_test(threads):
    own = np.full(N, 10.0)
    assert times_fit(own, 1e-3, 2.0**-40, 10.0, 1e-6)
    assert times_fit(own, 1e-3, 2.0**-40, np.nan, 1e-6)
    for place in PLACES:
        v = own.copy()
        v[place] = 10.0 + 2e-6
        assert not times_fit(v, 1e-3, 2.0**-40, 10.0, 1e-6), place
        v[place] = 1e40  # (dt below the time's resolution)
        assert not times_fit(v, 1e-3, 2.0**-40, np.nan, 1e-6), place


def test_id_comparison_sees_one_differing_id(threads):
    ids = np.arange(N)
    assert _equal_ids(ids, ids.copy())
    for place in PLACES:
        other = ids.copy()
        other[place] += 1
        assert not _equal_ids(ids, other), place


def test_reset_writes_the_initial_bits_everywhere(threads):
    values = np.full(N, 300.0)
    values[list(PLACES)] = (-0.0, np.nan, 1.0, 299.99999999999994)
    reset(values, 300.0)
    np.testing.assert_array_equal(values.view(np.int64), np.full(N, 300.0).view(np.int64))


def test_flux_input_is_numpys_bit_for_bit(threads):
    rng = np.random.default_rng(2)
    radius, h, T, f0, f1 = (rng.uniform(1e-3, 1e3, N) for _ in range(5))
    out = np.empty(N)
    _flux_input(radius, 4.0 * np.pi, h, T, f0, f1, out)
    np.testing.assert_array_equal(out, radius * (4.0 * np.pi) * radius * h * T + f0 + f1)


def test_class_summary_counts_each_kind_of_row(threads):
    radius, h = np.full(N, 1e-3), np.full(N, 10.0)
    inside = np.ones(N, bool)
    summary = modal_kernels.class_summary
    assert summary(radius, h, radius, h, inside) == (True, True, True)
    for place in PLACES:
        k, i, r = h.copy(), inside.copy(), radius.copy()
        k[place] = 20.0  # a row inside whose h changed since it was projected
        assert summary(radius, k, radius, h, inside) == (True, False, True)
        i[place] = False  # ... not inside: its key is not read
        assert summary(radius, k, radius, h, i) == (False, True, True)
        r[place] = 2e-3  # two classes
        assert summary(radius, h, r, h, inside) == (True, False, False)


def test_copy_add_and_mark_are_numpys(threads):
    rng = np.random.default_rng(3)
    src = rng.normal(size=N)
    dst = np.zeros(2 * N)[::2]  # (a strided destination)
    passes.copy(dst, src)
    np.testing.assert_array_equal(dst, src)
    narrow = np.zeros((N, 2))
    passes.copy(narrow, src[:, None])  # (not 1-D: numpy's broadcast)
    np.testing.assert_array_equal(narrow, np.repeat(src[:, None], 2, axis=1))
    times = rng.uniform(0.0, 10.0, N)
    expected = times + 1e-3
    passes.add(times, 1e-3)
    np.testing.assert_array_equal(times, expected)
    changed, edges = np.zeros(N, bool), np.zeros((N, 2), order="F")
    surface, centre = rng.normal(size=N), rng.normal(size=N)
    _mark_stepped(changed, edges[:, 0], edges[:, 1], surface, centre)
    assert changed.all()
    np.testing.assert_array_equal(edges, np.stack([surface, centre], axis=1))
