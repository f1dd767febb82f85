"""A client's own particle order: the store adopts it, and nothing else changes.

A DEM client sends its particles in its atom order, which differs from the order they
were added in once it sorts its atoms. After a step in such an order the store holds the
rows in that order (the next steps in it take the views path, without a sorted look-up
or gathers), unless the integrator groups rows by class; every reply, profile and energy
is bit for bit what the same steps in the store's own order give.
"""

import numpy as np
import pytest

from tests.support.scenes import make_system

FIELDS = ["T_surface", "T_centre", "T_mean", "Q_surface", "energy"]


def steps(system, order, count=6, defer=False):
    """``count`` steps of the particles in ``order`` with contact heat jumping per step."""
    rng = np.random.default_rng(4)
    n = order.size
    replies = []
    for _ in range(count):
        q = rng.uniform(-0.05, 0.05, n)  # (per particle id)
        result = system.advance(
            order, 1e-3, {"Q_contact": q[order], "T_fluid": 300.0}, outputs=FIELDS, defer=defer
        )
        system.finish_step()
        sorter = np.argsort(order)
        replies.append({k: v[sorter] for k, v in result.outputs.items()})  # (by id)
    return replies


@pytest.mark.parametrize("integrator", ["exact", "auto", "cvode"])
@pytest.mark.parametrize("defer", [False, True])
def test_a_step_in_the_clients_order_is_the_step_in_the_stores_order(integrator, defer):
    n = 300
    order = np.random.default_rng(1).permutation(n)
    kw = {"radius": 2e-3, "T0": 700.0, "integrator": integrator, "h_fluid": 50.0}
    own = make_system(12, n, **kw)
    theirs = make_system(12, n, **kw)
    want = steps(own, np.arange(n), defer=defer)
    got = steps(theirs, order, defer=defer)
    for k, (a, b) in enumerate(zip(got, want, strict=True)):
        for name in FIELDS:
            np.testing.assert_array_equal(a[name], b[name], err_msg=f"step {k} {name}")
    ids = np.arange(n)
    a = theirs.outputs(ids, ["T_profile", "energy", "time"])
    b = own.outputs(ids, ["T_profile", "energy", "time"])
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    if integrator in ("exact", "auto"):  # adopted (auto: its exact path): the views path next
        np.testing.assert_array_equal(theirs.store.ids, order)
    else:  # one CVODE over the batch: its order is kept, so that no bit changes
        np.testing.assert_array_equal(theirs.store.ids, np.arange(n))


def test_rows_grouped_by_class_keep_their_groups():
    """Two propagator classes: the integrator's grouping wins over the client's order."""
    n = 400
    radius = np.where(np.arange(n) % 2 == 0, 2e-3, 4e-3)
    order = np.random.default_rng(2).permutation(n)
    s = make_system(12, n, radius=radius, integrator="exact", h_fluid=50.0)
    steps(s, order, count=3)
    held = s.store.radius
    assert np.count_nonzero(held[1:] != held[:-1]) == 1  # one block per class
