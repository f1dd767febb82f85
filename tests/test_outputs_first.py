"""The exact step's outputs first: its bound proves validity, deferred steps change nothing.

With ``advance(..., defer=True)`` a whole-store exact step whose input ranges prove every
particle valid computes the reply's rows first and leaves the new state to
``finish_step``, which a server runs once the reply is out. These tests check the bound
is sound (never accepts a step that a particle fails) and not idle (accepts physical
data), that deferred steps give the same results bit for bit whatever is read in
between, and the undeferred (checked) step's to round-off.
"""

import numpy as np
import pytest
from parscale.server.integrators import exact
from parscale.server.integrators.exact import CHUNK, Propagator

from tests.support.scenes import make_system

N_CHECK = 400


def propagators(radius, h, dt, kind="flux", nodes=20):
    system = make_system(nodes, 1, kind=kind, integrator="exact")
    built = system.integrator.build(np.asarray(radius, float), np.asarray(h, float), dt)
    return [Propagator.from_matrix(P.T) for P in built]


def test_the_bound_never_accepts_a_step_that_fails_and_accepts_physical_data():
    """Random start profiles and inputs around the failure edge: whenever the bound
    says valid, every sampled particle's full product is finite and > 0 K; on the
    cooled sphere's own data (and heating, and moderate contact flows) it says valid."""
    rng = np.random.default_rng(11)
    props = propagators([5e-3, 2e-4, 1e-6], [100.0, 1000.0, 10.0], 1e-3)
    accepted = refused = refused_valid = 0
    for prop in props:
        m = prop.state.shape[0]
        g_surface = float(prop.gain_max[0])  # K per W of u_s on the surface node
        for _ in range(150):
            T_low = 10.0 ** rng.uniform(-3, 3)
            T = rng.uniform(T_low, T_low * rng.uniform(1, 20), (m, N_CHECK))
            # surface inputs that can take the surface node to about 0 K and beyond
            edge = rng.uniform(-1.5, 0.2)
            u_s = rng.uniform(edge, edge + 0.5, N_CHECK) * T.min() / g_surface
            q = rng.normal(0.0, 1.0, N_CHECK) * 10.0 ** rng.uniform(-3, 10)
            x = np.vstack([T, u_s, q])
            new = prop.full @ x
            valid = bool((new[:m] > 0).all() and np.isfinite(new).all())
            claim = prop.proves_valid(
                float(T.min()), float(T.max()), x[m:].min(axis=1), x[m:].max(axis=1)
            )
            if claim:
                assert valid, "the bound accepted a step in which a particle fails"
                accepted += 1
            else:
                refused += 1
                refused_valid += valid
    assert accepted > 50 and refused > 50  # both sides of the edge were sampled
    assert refused_valid < refused  # and some refused ones do fail
    for prop in props:  # physical data: cooling and heating
        u = lambda T_f, Q: np.array([100.0 * T_f + Q, 0.0])  # noqa: E731 (any h A > 0)
        assert prop.proves_valid(300.0, 800.0, u(300.0, -1.0), u(900.0, 1.0))
        assert prop.proves_valid(300.0, 300.0, u(300.0, 0.0), u(300.0, 0.0))


@pytest.mark.parametrize("T_high, u", [(1e306, 0.0), (500.0, 1e307), (500.0, -1e307)])
def test_the_bound_refuses_sizes_that_may_overflow(T_high, u):
    prop = propagators([5e-3], [100.0], 1e-3)[0]
    assert not prop.proves_valid(
        300.0, T_high, np.array([min(u, 0.0), 0.0]), np.array([max(u, 0.0), 0.0])
    )


def run(
    defer, data, kind="flux", outputs=("T_surface", "T_centre", "T_mean", "Q_surface"), reads=True
):
    """Steps of two interleaved radius classes over two chunks; profiles read in between
    (every second step, if ``reads``) and at the end."""
    n = CHUNK + 9
    radius = np.where(np.arange(n) % 3 == 0, 2e-3, 5e-3)
    system = make_system(20, n, radius=radius, T0=600.0, kind=kind, integrator="exact")
    ids = np.arange(n)
    replies, held = [], []
    for k, d in enumerate(data):
        res = system.advance(ids, 1e-3, d, outputs=list(outputs), defer=defer)
        replies.append(res)
        if reads and k % 2:  # a read right after a (deferred) step
            held.append(system.outputs(ids, ["T_profile", "energy", "time"]))
    held.append(system.outputs(ids, ["T_profile", "energy", "time"]))
    return system, replies, held


@pytest.mark.parametrize("kind", ["flux", "dirichlet"])
def test_deferred_steps_do_not_depend_on_reads_and_agree_with_undeferred_ones(kind):
    rng = np.random.default_rng(4)
    n = CHUNK + 9
    data = [
        {
            "T_fluid": rng.uniform(300.0, 900.0, n),
            "h_fluid": np.full(n, 80.0),
            "Q_contact": rng.uniform(-0.1, 0.1, n),
        }
        if kind == "flux"
        else {"T_wall": rng.uniform(300.0, 900.0, n)}
        for _ in range(5)
    ]
    now, deferred = run(False, data, kind), run(True, data, kind)
    unread = run(True, data, kind, reads=False)
    assert not any(r.deferred or r.report.counters.get("outputs_first") for r in now[1])
    # the first step gathers the interleaved classes (checked, not deferred), then the
    # store keeps each class in a block
    for r in (deferred, unread):
        assert not r[1][0].deferred and all(s.deferred for s in r[1][1:])
    for a, b, c in zip(now[1], deferred[1], unread[1], strict=True):
        assert a.ok.all() and b.ok.all()
        for name in a.outputs:
            np.testing.assert_array_equal(b.outputs[name], c.outputs[name], err_msg=name)
            np.testing.assert_allclose(
                b.outputs[name],
                a.outputs[name],
                rtol=1e-13,
                atol=1e-9 if name == "Q_surface" else 0.0,
                err_msg=name,
            )
    for name in deferred[2][-1]:
        np.testing.assert_array_equal(deferred[2][-1][name], unread[2][-1][name])
    for a, b in zip(now[2], deferred[2], strict=True):
        for name in a:
            np.testing.assert_allclose(b[name], a[name], rtol=1e-13, err_msg=name)
    profile = deferred[2][-1]["T_profile"]  # the state holds the reported nodes
    np.testing.assert_array_equal(profile[:, -1], deferred[1][-1].outputs["T_surface"])
    np.testing.assert_array_equal(profile[:, 0], deferred[1][-1].outputs["T_centre"])
    np.testing.assert_allclose(
        profile @ deferred[0].scene.grid.volume / deferred[0].scene.grid.total_volume,
        deferred[1][-1].outputs["T_mean"],
        rtol=1e-13,
    )


def test_what_cannot_wait_is_not_deferred():
    """A profile asked for, a step the bound cannot prove, another integrator: the new
    state is there when advance returns."""
    system = make_system(12, 50, T0=500.0, integrator="exact")
    ids = np.arange(50)
    res = system.advance(ids, 1e-3, outputs=["T_mean", "T_profile"], defer=True)
    assert not res.deferred and not res.report.counters.get("outputs_first")
    np.testing.assert_array_equal(res.outputs["T_profile"], system.store.T[system.store.rows(ids)])
    q = np.where(ids == 7, -1e9, 0.0)  # drives particle 7 below 0 K
    res = system.advance(ids, 1e-3, {"Q_contact": q}, t=1e-3, defer=True)
    assert not res.deferred and not res.report.counters.get("outputs_first")
    np.testing.assert_array_equal(res.failed_ids, [7])
    cvode = make_system(12, 50, T0=500.0, integrator="cvode")
    assert not cvode.advance(ids, 1e-3, defer=True).deferred


def test_every_method_of_the_system_finishes_a_deferred_step_first():
    """add, remove, set_boundary, outputs, stats and export_state see the new state."""
    calls = {
        "add": lambda s: s.add([99], 5e-3, 400.0, time=1e-3),
        "remove": lambda s: s.remove([3]),
        "set_boundary": lambda s: s.set_boundary([1], T_fluid=350.0),
        "outputs": lambda s: s.outputs([0], ["T_mean"]),
        "stats": lambda s: s.stats(),
        "export_state": lambda s: s.export_state(),
        "advance": lambda s: s.advance(np.arange(5), 1e-3, t=1e-3),
    }
    reference = make_system(12, 5, T0=500.0, integrator="exact")
    reference.advance(np.arange(5), 1e-3, defer=True)
    want = reference.outputs(np.arange(5), ["T_profile"])["T_profile"]
    for name, call in calls.items():
        system = make_system(12, 5, T0=500.0, integrator="exact")
        assert system.advance(np.arange(5), 1e-3, defer=True).deferred
        call(system)
        assert not system._pending, name
        rows = system.store.rows(np.array([0, 1, 2, 4]))
        if name != "advance":
            np.testing.assert_array_equal(system.store.T[rows], want[[0, 1, 2, 4]], err_msg=name)


def stepped(mode, kind, n, radii, order, steps=4, q_scale=0.0):
    """``steps`` steps of ``n`` particles of cycling ``radii``, ids sent in ``order(k)``;
    mode: "defer", "now" (not deferred: checked) or "checked" (deferred, but outputs
    first switched off). Outputs by id."""
    rng = np.random.default_rng(2)
    radius = np.asarray(radii)[np.arange(n) % len(radii)]
    system = make_system(12, n, radius=radius, T0=600.0, kind=kind, integrator="exact")
    small = radius == min(radii)
    limit = exact.OUTPUTS_FIRST_CLASSES
    results = []
    for k in range(steps):
        ids = order(n, k)
        d = (
            {"T_wall": rng.uniform(300, 900, n)}
            if kind == "dirichlet"
            else {
                "T_fluid": rng.uniform(300, 900, n),
                "h_fluid": np.where(np.arange(n) % 4 < 2, 50.0, 80.0),  # 6 classes
                "Q_contact": np.where(small, q_scale, 0.0),
            }
        )
        if mode == "checked":
            exact.OUTPUTS_FIRST_CLASSES = 0
        try:
            res = system.advance(
                ids, 1e-3, {key: v[ids] for key, v in d.items()}, defer=mode != "now"
            )
        finally:
            exact.OUTPUTS_FIRST_CLASSES = limit
        back = np.argsort(ids)
        results.append(
            (
                res.report.counters.get("outputs_first"),
                np.sort(res.failed_ids),
                {key: v[back] for key, v in res.outputs.items()},
            )
        )
        if mode == "defer" and k == steps - 1:
            system.finish_step()
    return results, system.outputs(np.arange(n), ["T_profile", "time"])


ORDERS = {
    "ids": lambda n, k: np.arange(n),
    "shuffled": lambda n, k: np.random.default_rng(k).permutation(n),
}


@pytest.mark.parametrize("kind", ["flux", "dirichlet"])
@pytest.mark.parametrize("order", ORDERS)
def test_several_classes_in_any_order_agree_with_the_checked_product(kind, order):
    """Three classes (gathered on the first step, blocks after the store sorted them), ids
    in store order or shuffled: deferred and checked agree to round-off; the checked
    step is the undeferred one."""
    n, radii = CHUNK + 50, [1e-3, 2e-3, 5e-3]
    runs = {
        mode: stepped(mode, kind, n, radii, ORDERS[order]) for mode in ("defer", "now", "checked")
    }
    firsts = [first for first, *_ in runs["defer"][0]]
    assert not firsts[0] and all(firsts[1:])  # gathered first, then blocks
    assert not any(first for mode in ("now", "checked") for first, *_ in runs[mode][0])
    for step in range(4):
        for name, value in runs["now"][0][step][2].items():
            np.testing.assert_array_equal(runs["checked"][0][step][2][name], value)
            np.testing.assert_allclose(
                runs["defer"][0][step][2][name],
                value,
                rtol=1e-12,
                atol=1e-9 if name == "Q_surface" else 0.0,
            )
    np.testing.assert_array_equal(runs["checked"][1]["T_profile"], runs["now"][1]["T_profile"])
    np.testing.assert_allclose(
        runs["defer"][1]["T_profile"], runs["now"][1]["T_profile"], rtol=1e-12
    )


def test_a_class_driven_below_zero_is_caught_whatever_the_other_classes():
    """The small particles' contact flow takes them below 0 K, the large ones' not: the bound
    of the small class refuses, the step is checked, they fail alone, as in the checked path."""
    prop = propagators([1e-3], [80.0], 1e-3)[0]
    q = -2.0 * 900.0 / prop.gain_max[0]  # twice what empties its surface
    runs = {
        mode: stepped(mode, "flux", 300, [1e-3, 5e-3], ORDERS["ids"], q_scale=q)
        for mode in ("defer", "checked")
    }
    for (first, failed, out), (_, want_failed, want) in zip(
        *(runs[m][0] for m in runs), strict=True
    ):
        assert not first
        np.testing.assert_array_equal(failed, want_failed)
        assert failed.size == 150  # the small ones, every step
        for name, value in want.items():
            np.testing.assert_allclose(out[name], value, rtol=1e-12, atol=1e-9)
    assert (runs["defer"][1]["T_profile"] > 0.0).all()


def test_subnormal_temperatures_are_not_proven_valid():
    """Nodes of 5e-324 K round to 0 K in a long step: checked, failed, as without the bound."""
    prop = propagators([5e-3], [0.0], 1.0)[0]
    assert not prop.proves_valid(5e-324, 5e-324, [0.0, 0.0], [0.0, 0.0])
    system = make_system(20, 3, T0=5e-324, integrator="exact", h_fluid=0.0)
    res = system.advance(np.arange(3), 1.0, defer=True)
    assert not res.report.counters.get("outputs_first") and not res.deferred
    np.testing.assert_array_equal(res.failed_ids, [0, 1, 2])
    np.testing.assert_array_equal(system.outputs(np.arange(3), ["T_profile"])["T_profile"], 5e-324)


def test_a_failure_while_finishing_after_the_reply_is_logged_and_serving_goes_on(caplog):
    from parscale.server.handler import RequestHandler

    system = make_system(12, 5, T0=500.0, integrator="exact")
    handler = RequestHandler(system)
    assert system.advance(np.arange(5), 1e-3, defer=True).deferred

    def broken():
        raise RuntimeError("simulated")

    system._pending[0] = broken
    handler.after_reply()  # does not raise
    assert handler.errors == {"INTERNAL": 1} and not system._pending
    assert "finishing a step after its reply" in caplog.text


def test_stores_too_large_to_swap_still_defer(monkeypatch):
    """Beyond the swap size the undeferred step works in place; a deferred one uses the
    two buffers anyway (the new state after the reply), and they agree to round-off."""
    monkeypatch.setattr(exact, "SWAP_MAX_BYTES", 0)
    rng = np.random.default_rng(6)
    n = CHUNK + 3
    data = [{"T_fluid": rng.uniform(300.0, 900.0, n)} for _ in range(3)]
    runs = {}
    for defer in (False, True):
        system = make_system(12, n, T0=700.0, integrator="exact")
        buffers, replies = set(), []
        for d in data:
            replies.append(system.advance(np.arange(n), 1e-3, d, defer=defer))
            system.finish_step()
            buffers.add(system.store.T.__array_interface__["data"][0])
        assert [r.deferred for r in replies] == [defer] * 3
        assert len(buffers) == (2 if defer else 1)
        runs[defer] = replies, system.outputs(np.arange(n), ["T_profile"])["T_profile"]
    for a, b in zip(runs[False][0], runs[True][0], strict=True):
        for name in a.outputs:
            np.testing.assert_allclose(
                b.outputs[name],
                a.outputs[name],
                rtol=1e-13,
                atol=1e-9 if name == "Q_surface" else 0.0,
            )
    np.testing.assert_allclose(runs[True][1], runs[False][1], rtol=1e-13)
