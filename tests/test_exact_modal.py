"""The exact step in modal coordinates: validity, reads, classes, and the system's defer.

The particle store holds the exact propagator's modal state; node temperatures are
computed when read. These tests check that the compiled step's validity decision is the
node propagator's (every node finite and > 0 K, never accepting a failing particle), that
reads change nothing (bit for bit) and see the reported nodes, that several classes in
any row order, class changes and Dirichlet surfaces agree with the node-temperature step,
and that the system's mechanism for steps finished after their reply still holds.
"""

import numpy as np
import pytest
from parscale.server.integrators.exact import ExactIntegrator
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem

from tests.support.scenes import make_system


def node_steps(monkeypatch) -> None:
    """Make the exact propagator step node temperatures (no modal state in the store)."""
    monkeypatch.setattr(ExactIntegrator, "modal_step", lambda self, *args: None)


def test_validity_is_the_node_propagators_and_never_accepts_a_failing_particle():
    """Random profiles and surface inputs around the failure edge: a particle is accepted
    iff every node of the node-space propagator's product is finite and > 0 K (up to
    round-off at 0 K), in classes of very different stiffness."""
    rng = np.random.default_rng(11)
    radii, hs = np.array([5e-3, 2e-4, 1e-6]), np.array([100.0, 1000.0, 10.0])
    n = 3000
    system = make_system(20, n, radius=np.repeat(radii, n // 3), T0=500.0, integrator="exact")
    integ = system.integrator
    P = integ.build(radii, hs, 1e-3)  # (3, M + 2, M + 2), right-multiplies [T, u_s, q]
    m = 20
    T_low = 10.0 ** rng.uniform(-3, 3, n)
    T = T_low[:, None] * rng.uniform(1.0, rng.uniform(1, 20, n)[:, None], (n, m))
    gain = P[:, m, :m].max(axis=1)[np.arange(n) // (n // 3)]  # K per W on the hottest node
    edge = rng.uniform(-3.0, 0.2, n)
    u_s = (edge + rng.uniform(0, 0.5, n)) * T.min(axis=1) / gain
    q = rng.normal(0.0, 1.0, n) * 10.0 ** rng.uniform(-3, 10, n)
    h = np.repeat(hs, n // 3)
    convected = h * 4 * np.pi * system.store.radius**2 * 300.0  # u_s = h A T_fluid + Q_contact
    bc = {"T_fluid": 300.0, "h_fluid": h, "Q_contact": u_s - convected, "q_source": q}
    x = np.concatenate([T, u_s[:, None], q[:, None]], axis=1)
    new = np.einsum("nj,nji->ni", x, P[np.arange(n) // (n // 3)])[:, :m]
    scale = np.abs(x[:, :, None] * P[np.arange(n) // (n // 3)]).sum(axis=1)[:, :m].max(axis=1)
    valid = (new > 0).all(axis=1) & np.isfinite(new).all(axis=1)
    clear = np.abs(new).min(axis=1) > 1e-9 * scale  # not within round-off of 0 K
    system.store.T_for_update()[:] = T
    res = system.advance(np.arange(n), 1e-3, bc, outputs=["T_profile"])
    np.testing.assert_array_equal(res.ok[clear], valid[clear])
    assert valid.sum() > 300 and (~valid).sum() > 300  # both sides of the edge were sampled
    assert (res.outputs["T_profile"][res.ok] > 0).all()
    np.testing.assert_array_equal(res.outputs["T_profile"][~res.ok], T[~res.ok])  # kept
    error = np.abs(res.outputs["T_profile"] - new).max(axis=1)[res.ok]
    # the two steps are round-offs of one eigendecomposition apart: 1e-15 of the terms (K)
    # for the cooled sphere, up to 1e-11 for 1 um particles 3e3 diffusion times per step
    assert (error <= 1e-10 * scale[res.ok]).all()


def run(data, kind="flux", reads=True, order=None):
    """Steps of two interleaved radius classes; profiles read every second step if
    ``reads``, ids in ``order(k)`` if given. Replies (by id) and the held state at the end."""
    n = data[0][next(iter(data[0]))].size
    radius = np.where(np.arange(n) % 3 == 0, 2e-3, 5e-3)
    system = make_system(20, n, radius=radius, T0=600.0, kind=kind, integrator="exact")
    replies, held = [], []
    for k, d in enumerate(data):
        ids = np.arange(n) if order is None else order(n, k)
        res = system.advance(
            ids,
            1e-3,
            {key: v[ids] for key, v in d.items()},
            outputs=["T_surface", "T_centre", "T_mean", "Q_surface"],
        )
        back = np.argsort(ids)
        replies.append({key: v[back] for key, v in res.outputs.items()})
        if reads and k % 2:
            held.append(system.outputs(np.arange(n), ["T_profile", "energy", "time"]))
    held.append(system.outputs(np.arange(n), ["T_profile", "energy", "time"]))
    return system, replies, held


def jumping(kind, n, steps=5, seed=4):
    rng = np.random.default_rng(seed)
    return [
        {
            "T_fluid": rng.uniform(300.0, 900.0, n),
            "h_fluid": np.where(np.arange(n) % 4 < 2, 50.0, 80.0),  # with the radii: 4 classes
            "Q_contact": rng.uniform(-0.1, 0.1, n),
        }
        if kind == "flux"
        else {"T_wall": rng.uniform(300.0, 900.0, n)}
        for _ in range(steps)
    ]


@pytest.mark.parametrize("kind", ["flux", "dirichlet"])
def test_reads_change_nothing_and_see_the_reported_nodes(kind):
    data = jumping(kind, 2100)
    read, unread = run(data, kind), run(data, kind, reads=False)
    for a, b in zip(read[1], unread[1], strict=True):
        for name in a:
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    for name in read[2][-1]:
        np.testing.assert_array_equal(read[2][-1][name], unread[2][-1][name])
    profile, last = read[2][-1]["T_profile"], read[1][-1]
    np.testing.assert_array_equal(profile[:, -1], last["T_surface"])
    np.testing.assert_array_equal(profile[:, 0], last["T_centre"])
    grid = read[0].scene.grid
    np.testing.assert_allclose(
        profile @ grid.volume / grid.total_volume, last["T_mean"], rtol=1e-13
    )


ORDERS = {
    "ids": lambda n, k: np.arange(n),
    "shuffled": lambda n, k: np.random.default_rng(k).permutation(n),
}


@pytest.mark.parametrize("kind", ["flux", "dirichlet"])
@pytest.mark.parametrize("order", ORDERS)
def test_classes_in_any_order_agree_with_the_node_step(kind, order, monkeypatch):
    """Four classes (radius x h), ids in store order or shuffled, h of some particles
    changing between steps (they move into their new class's basis): the modal step
    gives the node-temperature step's replies and states to round-off."""
    n = 1000
    data = jumping(kind, n)
    if kind == "flux":
        for k, d in enumerate(data):  # a tenth of the particles change class each step
            d["h_fluid"] = np.where(np.arange(n) % 10 == k, 120.0, d["h_fluid"])
    modal = run(data, kind, order=ORDERS[order])
    assert modal[0].store.modal_owner is not None
    node_steps(monkeypatch)
    nodes = run(data, kind, order=ORDERS[order])
    assert nodes[0].store.modal_owner is None
    for a, b in zip(modal[1], nodes[1], strict=True):
        for name in a:
            np.testing.assert_allclose(
                a[name], b[name], rtol=1e-12, atol=1e-9 if name == "Q_surface" else 0.0
            )
    for a, b in zip(modal[2], nodes[2], strict=True):
        for name in a:
            np.testing.assert_allclose(a[name], b[name], rtol=1e-12, err_msg=name)


def test_subnormal_temperatures_fail_and_keep_their_nodes():
    """Nodes of 5e-324 K round to 0 K over a long step: failed, as the node step fails."""
    system = make_system(20, 3, T0=5e-324, integrator="exact", h_fluid=0.0)
    res = system.advance(np.arange(3), 1.0)
    np.testing.assert_array_equal(res.failed_ids, [0, 1, 2])
    np.testing.assert_array_equal(system.outputs(np.arange(3), ["T_profile"])["T_profile"], 5e-324)


class Deferring(ExactIntegrator):
    """The exact step with a rest left to the caller: it counts the calls of ``finish``."""

    def modal_step(self, store, sel, dt, ctx=None):
        report = super().modal_step(store, sel, dt, ctx)
        report.finish = lambda: self.finished.append(store.n)
        return report

    finished: list


def deferring_system(n=5):
    system = make_system(12, n, T0=500.0, integrator="exact")
    integ = Deferring(system.model, system.scene.solver)
    integ.finished = []
    system.integrator = integ
    return system, integ


def test_every_method_of_the_system_finishes_a_deferred_step_first():
    """add, remove, set_boundary, outputs, stats, export_state and advance run the rest of
    a step an integrator left to the caller before they act."""
    calls = {
        "add": lambda s: s.add([99], 5e-3, 400.0, time=1e-3),
        "remove": lambda s: s.remove([3]),
        "set_boundary": lambda s: s.set_boundary([1], T_fluid=350.0),
        "outputs": lambda s: s.outputs([0], ["T_mean"]),
        "stats": lambda s: s.stats(),
        "export_state": lambda s: s.export_state(),
        "advance": lambda s: s.advance(np.arange(5), 1e-3, t=1e-3),
    }
    for name, call in calls.items():
        system, integ = deferring_system()
        res = system.advance(np.arange(5), 1e-3, defer=True)
        assert res.deferred and integ.finished == [], name
        call(system)
        assert integ.finished[0] == 5, name  # before the call changed anything
        assert name == "advance" or not system._pending, name  # (advance deferred again)
    system, integ = deferring_system()  # a profile cannot wait
    assert not system.advance(np.arange(5), 1e-3, outputs=["T_profile"], defer=True).deferred


def test_a_failure_while_finishing_after_the_reply_is_logged_and_serving_goes_on(caplog):
    from parscale.server.handler import RequestHandler

    system, _ = deferring_system()
    handler = RequestHandler(system)
    assert system.advance(np.arange(5), 1e-3, defer=True).deferred

    def broken():
        raise RuntimeError("simulated")

    system._pending[0] = broken
    handler.after_reply()  # does not raise
    assert handler.errors == {"INTERNAL": 1} and not system._pending
    assert "finishing a step after its reply" in caplog.text


@pytest.mark.parametrize("scheme", ["fv", "spectral"])
@pytest.mark.parametrize("kind", ["flux", "dirichlet"])
def test_a_class_built_alone_is_bit_equal_to_the_same_class_in_a_batch(kind, scheme):
    """A shard that receives a particle builds its class alone; the particle's home built
    it with others: the propagator rows and bases must be the same bits."""
    scene = Scene.from_dict(
        {
            "grid": {"nodes": 10, "scheme": scheme},
            "material": {"density": 2500.0, "heat_capacity": 800.0, "conductivity": 2.0},
            "boundary": {"kind": kind},
            "solver": {"integrator": "exact"},
        }
    )
    integ = ParticleSystem(scene).integrator
    rng = np.random.default_rng(3)
    radius = rng.uniform(1e-4, 5e-3, 23)
    h = np.zeros(23) if kind == "dirichlet" else rng.uniform(10.0, 1e3, 23)
    batch = integ.build_modal(radius, h, 1e-3)
    for i in range(23):
        alone = integ.build_modal(radius[i : i + 1], h[i : i + 1], 1e-3)
        for name in ("coef", "coef_u", "V", "V_inv"):
            np.testing.assert_array_equal(
                getattr(alone, name)[0], getattr(batch, name)[i], err_msg=name
            )


@pytest.mark.parametrize("kind", ["flux", "dirichlet"])
def test_a_particle_steps_the_same_whatever_happens_to_the_others(kind):
    """Particles added (a new class, projected alone), reset, resized and removed around
    them, and batches of other sizes: the untouched particles' replies and profiles are
    bit for bit those of a run without any of it (no row leaves the modal state but the
    ones changed)."""
    n, extra = 300, 60
    data = jumping(kind, n + extra, steps=6, seed=9)
    radius = np.where(np.arange(n) % 3 == 0, 2e-3, 5e-3)
    quiet = make_system(20, n, radius=radius, T0=600.0, kind=kind, integrator="exact")
    busy = make_system(20, n, radius=radius, T0=600.0, kind=kind, integrator="exact")
    touched = np.array([5, 6, 7, 8, 9])
    keep = np.setdiff1d(np.arange(n), touched)
    fields = ["T_surface", "T_centre", "T_mean", "Q_surface"]
    for k, d in enumerate(data):
        if k == 1:
            busy.add(np.arange(n, n + extra), 1e-3, 450.0)
        if k == 2:
            busy.set_boundary(touched[:2], T_reset=np.array([500.0, 510.0]))
        if k == 3:
            busy.remove(np.concatenate([touched[2:4], np.arange(n, n + 10)]))
        if k == 4:
            busy.set_boundary(touched[4:], radius=np.array([3e-3]))
        ids = np.arange(n)
        want = quiet.advance(ids, 1e-3, {key: v[ids] for key, v in d.items()}, outputs=fields)
        ids = busy.store.ids.copy()  # (not sorted after the removal)
        got = busy.advance(ids, 1e-3, {key: v[ids] for key, v in d.items()}, outputs=fields)
        sorter = np.argsort(ids)
        where = sorter[np.searchsorted(ids, keep, sorter=sorter)]
        for name in fields:
            np.testing.assert_array_equal(
                got.outputs[name][where], want.outputs[name][keep], err_msg=f"step {k} {name}"
            )
    a = busy.outputs(keep, ["T_profile", "energy", "time"])
    b = quiet.outputs(keep, ["T_profile", "energy", "time"])
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


@pytest.mark.parametrize("scheme", ["fv", "spectral"])
def test_the_step_reports_energy_without_computing_node_temperatures(scheme):
    """The exact step's ``energy`` output is the heat capacity times its mean (no node
    temperatures computed from the modal state): equal to the energy of the nodes read
    afterwards to round-off, and the energy balance of the run holds to 1e-12."""
    system = make_system(12, 200, T0=650.0, integrator="exact", scheme=scheme, h_fluid=80.0)
    ids = np.arange(200)
    rng = np.random.default_rng(9)
    first = system.outputs(ids, ["energy"])["energy"]
    inflow = np.zeros(200)
    for _ in range(30):
        q = rng.normal(0.0, 5e-3, 200)
        res = system.advance(ids, 2e-3, {"Q_contact": q}, outputs=["energy", "Q_surface"])
        assert "energy" in res.report.known
        inflow += res.outputs["Q_surface"] * 2e-3
    stepped = res.outputs["energy"]
    from_nodes = system.outputs(ids, ["energy"])["energy"]
    assert np.abs(stepped / from_nodes - 1.0).max() <= 4e-15
    assert np.abs(stepped - first - inflow).max() <= 1e-12 * np.abs(first).max()


@pytest.mark.parametrize(("has_held", "has_source"), [(False, False), (True, False), (False, True)])
def test_the_compiled_step_of_a_particle_does_not_depend_on_its_lane_or_tile(has_held, has_source):
    """The kernel steps particles side by side in lanes: every particle's new state,
    reply rows and validity are bit for bit the same whether it is stepped alone, in a
    full tile, at any lane of a partial one, or behind a particle of another class (a
    tile ends there), and whatever the column it occupies in the mode-major state."""
    from parscale.server.integrators import modal_kernels as kernels

    rng = np.random.default_rng(3)
    n, m, classes = 3 * kernels.LANES + 7, 20, 2
    coef = rng.uniform(-0.01, 0.01, (classes, len(kernels.ROWS), m))
    fast = rng.integers(0, 2, (classes, m)) == 1  # (modes stepped whole: c_k = 0)
    coef[:, kernels.KEEP] = np.where(fast, 0.0, 1.0)
    coef[:, kernels.DECAY] = np.where(fast, rng.uniform(0.5, 0.9, (classes, m)), 0.0)
    for row in (kernels.W_SURFACE, kernels.W_CENTRE):
        coef[:, row] = rng.uniform(0.0, 0.1, (classes, m))
    coef[:, kernels.W_MEAN] = rng.uniform(0.0, 0.1, (classes, m))
    coef[:, kernels.W_SPREAD] = rng.uniform(0.0, 1e-3, (classes, m))
    coef_u = rng.uniform(0.0, 1e-3, (classes, len(kernels.INPUTS)))
    bases = np.repeat(np.eye(m)[None], classes, axis=0)
    z = rng.uniform(1.0, 2.0, (n, m))
    labels = np.where(np.arange(n) % 11 == 5, 1, 0).astype(np.int64)  # short runs too
    u_s = rng.uniform(-1.0, 1.0, n)
    q_source = rng.uniform(0.0, 1e3, n) if has_source else np.zeros(n)
    held = rng.uniform(1.0, 2.0, n)
    radius = rng.uniform(1e-3, 5e-3, n)

    def step(rows: np.ndarray, offset: int):
        zT = np.zeros((m, offset + rows.size))
        zT[:, offset:] = z[rows].T
        out, ok = np.empty((5, rows.size)), np.empty(rows.size, bool)
        kernels.modal_step(
            zT, offset, labels[rows], u_s[rows], q_source[rows], held[rows], has_held,
            has_held, has_source, radius[rows], 3.0e5, coef, coef_u, bases, out, ok,
        )  # fmt: skip
        return zT[:, offset:].T, out, ok

    batch = step(np.arange(n), 0)
    for first, size, offset in [(0, 1, 0), (40, 1, 3), (3, 29, 5), (33, 64, 0), (70, n - 70, 17)]:
        rows = np.arange(first, first + size)
        alone = step(rows, offset)
        np.testing.assert_array_equal(alone[0], batch[0][rows])
        np.testing.assert_array_equal(alone[1], batch[1][:, rows])
        np.testing.assert_array_equal(alone[2], batch[2][rows])
    assert batch[2].all()  # (the bound proves these states valid: the hot path is tested)
