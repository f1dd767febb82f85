"""Skipping reactive particles in equilibrium (``auto`` with ``solver.accuracy_concentration``).

The scene is the stiff suite's decomposition S -> A (exothermic, T_act 15000 K, dT_ad
1000 K, Bi 1, M = 20: ``stiff_cases.TARGET_SCENE``); every claim is checked against the
same scene fully resolved by rosenbrock.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
from parscale.protocol.errors import ParscaleError
from parscale.server.checkpoint import restore_system, write_checkpoint
from parscale.server.integrators.equilibrium import (
    GROWTH_MAX,
    MAX_SKIP_GROWTH,
    one_way_boosts,
    weighted_growth,
)
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem

from tests.support import stiff_cases as sc

OUTPUTS = ("T_centre", "T_mean", "conversion", "Q_surface", "Q_reaction", "N_surface")


def mapping(accuracy=0.1, accuracy_concentration=1e-4, **solver):
    m = sc.scene_mapping(**sc.TARGET_SCENE, rtol=sc.RTOL_RUN, integrator="auto")
    if accuracy is not None:
        m["solver"]["accuracy"] = accuracy
    if accuracy_concentration is not None:
        m["solver"]["accuracy_concentration"] = accuracy_concentration
    m["solver"].update(solver)
    return m


def mixed_system(n, skip=True):
    """``n`` particles: the first half heat up and ignite (the target's spread), the second
    half burnt out at their gas temperature (equilibrium)."""
    T0, Tf = sc.target_data(n)
    half = n // 2
    T0[half:] = Tf[half:]
    s = ParticleSystem(Scene.from_dict(mapping() if skip else mapping(None, None)))
    s.add(np.arange(half), sc.R_REF, T0[:half])
    s.add(np.arange(half, n), sc.R_REF, T0[half:], c_initial=np.zeros((n - half, 2)))
    return s, Tf


def run(s, Tf, steps, dt=1e-3):
    ids = np.arange(Tf.size)
    out, skipped = [], 0
    for _ in range(steps):
        res = s.advance(ids, dt, {"T_fluid": Tf}, outputs=OUTPUTS)
        assert res.ok.all(), res.report.messages
        skipped += res.report.methods.get("skipped", 0)
        out.append(res.outputs)
    return out, skipped


@pytest.mark.parametrize(
    "edit, key",
    [
        (dict(accuracy_concentration=None), "solver.accuracy_concentration"),
        (dict(accuracy=None), "solver.accuracy"),
        (dict(integrator="rosenbrock"), "solver.integrator"),
    ],
)
def test_skipping_needs_both_targets_and_auto(edit, key):
    data = mapping(**{k: v for k, v in edit.items() if k != "integrator"})
    if "integrator" in edit:
        data["solver"]["integrator"] = edit["integrator"]
    with pytest.raises(ParscaleError) as err:
        Scene.from_dict(data)
    assert err.value.field == key


def test_concentration_target_is_refused_where_there_are_no_species():
    data = {
        "grid": {"nodes": 10},
        "material": {"density": 1000.0, "heat_capacity": 300.0, "conductivity": 1.0},
        "solver": {"accuracy": 0.1, "accuracy_concentration": 1e-4},
    }
    with pytest.raises(ParscaleError) as err:
        Scene.from_dict(data)
    assert err.value.field == "solver.accuracy_concentration"
    iso = mapping()
    del iso["material"], iso["boundary"]  # isothermal: no temperatures to skip
    with pytest.raises(ParscaleError) as err:
        Scene.from_dict(iso)
    assert err.value.field == "solver.accuracy"
    del iso["solver"]["accuracy"]
    assert Scene.from_dict(iso).solver.accuracy_concentration == 1e-4


def test_weighted_growth_bounds_every_eigenvalue(rng):
    """The weighted log norm is an upper bound on the real parts of the Jacobian's
    eigenvalues, for any positive weights (here random blocks, M = 6, V = 3)."""
    n, m, v = 20, 6, 3
    diag = rng.normal(size=(n, m, v, v))
    lower, upper = rng.normal(size=(n, m, v)), rng.normal(size=(n, m, v))
    w = rng.uniform(0.1, 10.0, (n, m, v))
    mu = weighted_growth(diag, lower, upper, w)
    for p in range(n):
        J = np.zeros((m * v, m * v))
        for i in range(m):
            J[i * v : (i + 1) * v, i * v : (i + 1) * v] = diag[p, i]
            for k in range(v):
                if i:
                    J[i * v + k, (i - 1) * v + k] = lower[p, i, k]
                if i < m - 1:
                    J[i * v + k, (i + 1) * v + k] = upper[p, i, k]
        assert np.linalg.eigvals(J).real.max() <= mu[p] + 1e-12
        W = np.diag(w[p].ravel())  # the same, spelled out
        A = W @ J @ np.linalg.inv(W)
        row = np.diag(A) + np.abs(A).sum(axis=1) - np.abs(np.diag(A))
        assert mu[p] == pytest.approx(row.max(), rel=1e-12)
    beta = one_way_boosts(diag, lower, upper, w, rng.uniform(0.0, 1.0, (n, v)))  # a bound
    assert (beta >= 1.0).all()
    boosted = weighted_growth(diag, lower, upper, w * beta[:, None, :])
    assert np.isfinite(boosted).all()


def test_one_way_coupling_gets_a_tight_bound():
    """A solid S decaying at k = 50/s into a gas A that diffuses away: every eigenvalue
    is negative, but with equal weights the bound sees +k (A is fed by S). Weighting S
    up removes that: the bound drops to the transport's (<= 0)."""
    k, g, m = 50.0, 400.0, 4  # 1/s: rate, diffusion coupling
    diag = np.zeros((1, m, 2, 2))
    diag[..., 0, 0] = -k  # S
    diag[..., 1, 0] = k  # A from S
    diag[..., 1, 1] = -2 * g  # A: diffusion
    diag[:, -1, 1, 1] = -3 * g  # ... and the surface film
    lower = np.zeros((1, m, 2))
    upper = np.zeros((1, m, 2))
    lower[..., 1], upper[..., 1] = g, g
    diag[:, 0, 1, 1] = -g  # the centre has one neighbour
    w = np.ones((1, m, 2))
    assert weighted_growth(diag, lower, upper, w)[0] == pytest.approx(k)
    beta = one_way_boosts(diag, lower, upper, w, np.array([[1e-9, 1e-3]]))  # S: tiny drift
    assert beta[0, 0] > 1e4 and beta[0, 1] == 1.0
    assert weighted_growth(diag, lower, upper, w * beta[:, None, :])[0] <= 1e-2


def test_burnt_out_particles_are_skipped_and_the_answer_stays_within_the_targets():
    """Half of 40 particles ignite over the 160 steps, half sit burnt out at their gas
    temperature. The burnt-out ones are skipped at every step (with the target weights
    alone their growth bound would be the solid's rate constant, 20-50 /s, and end each
    run of skipped steps after 2-5 ms: 73 % skipped; the boosted weights see that the
    solid only decays), the others are resolved exactly as without skipping."""
    n = 40
    skip, Tf = mixed_system(n)
    full, _ = mixed_system(n, skip=False)
    got, skipped = run(skip, Tf, 160)
    ref, none = run(full, Tf, 160)
    assert none == 0 and skipped >= 0.9 * 160 * n / 2  # measured: all of them
    half = n // 2
    for a, b in zip(got, ref, strict=True):
        for name in OUTPUTS:
            np.testing.assert_allclose(a[name][:half], b[name][:half], rtol=1e-9, atol=1e-12)
        assert np.abs(a["T_centre"][half:] - b["T_centre"][half:]).max() <= 0.1
        assert np.abs(a["conversion"][half:] - b["conversion"][half:]).max() <= 1e-4 / 10.0
    stats = skip.stats()["accuracy"]
    assert stats["target"] == 0.1 and stats["target_concentration"] == 1e-4
    assert 0.0 <= stats["used_max"] <= 1.0
    assert (skip.store.extra("accuracy_used") <= 1.0).all()


def test_new_boundary_data_resume_integration():
    """A burnt-out particle is skipped while its gas stays; a hotter gas ends that."""
    s = ParticleSystem(Scene.from_dict(mapping()))
    s.add([0], sc.R_REF, 1250.0, c_initial=np.zeros((1, 2)))
    first = s.advance([0], 1e-3, {"T_fluid": [1250.0]})
    assert first.report.methods == {"skipped": 1}
    hot = s.advance([0], 1e-3, {"T_fluid": [1300.0]}, outputs=["T_surface"])
    assert hot.report.methods == {"rosenbrock": 1} and hot.outputs["T_surface"][0] > 1250.5
    assert s.store.extra("skipped_time")[0] == 0.0


def test_a_particle_that_can_run_away_is_never_skipped():
    """Loose targets (2 K, 1 kmol/m^3) on a particle in gas at its own 1050 K whose reaction
    heats it slowly until it ignites (step ~110): its drift is small enough to make it a
    candidate at many steps before, but its growth bound exceeds MAX_SKIP_GROWTH, so it is never
    held: the run equals the resolved one. (A reviewer showed that without that cap a
    skipped run, within its ledger before ignition, deviated 7.6 K afterwards: ignition
    amplifies what skipping left.)"""
    out = {}
    for accuracy in (None, 2.0):
        data = mapping(accuracy, None if accuracy is None else 1.0)
        s = ParticleSystem(Scene.from_dict(data))
        s.add([0], sc.R_REF, 1050.0)
        out[accuracy] = np.array(
            [
                s.advance([0], 1e-3, {"T_fluid": [1050.0]}, outputs=["T_centre"]).outputs[
                    "T_centre"
                ][0]
                for _ in range(300)
            ]
        )
        if accuracy is not None:
            totals = s.integrator.totals
            assert totals["candidates"] > 50 and totals["skipped"] == 0  # measured: 96
            assert (s.store.extra("skip_growth") > MAX_SKIP_GROWTH).all()
    assert out[None].max() > 1050.0 + 250.0  # it does ignite
    np.testing.assert_array_equal(out[2.0], out[None])
    assert GROWTH_MAX == 0.1


def test_checkpoint_keeps_the_ledger_and_continues_bit_for_bit(tmp_path):
    a, Tf = mixed_system(20)
    run(a, Tf, 30)
    assert (a.store.extra("skipped_time") > 0).any()
    write_checkpoint(tmp_path / "a.npz", a)
    b = restore_system(tmp_path / "a.npz")
    assert b.integrator.name == "auto"
    for name in (
        "accuracy_used",
        "skipped_time",
        "skip_growth",
        "skip_signature",
        "skip_radius",
        "skip_boost",
    ):
        np.testing.assert_array_equal(b.store.extra(name), a.store.extra(name))
    for ra, rb in zip(run(a, Tf, 20)[0], run(b, Tf, 20)[0], strict=True):
        for name in OUTPUTS:
            np.testing.assert_array_equal(ra[name], rb[name])
    plain = restore_system(tmp_path / "a.npz", integrator="rosenbrock")  # no ledger there
    assert "accuracy_used" not in plain.store.extra_names


@pytest.mark.parametrize("scheme", ["fv", "spectral"])
def test_isothermal_scene_skips_within_the_concentration_target(scheme):
    """No heat equation: accuracy_concentration alone. A particle whose solid is used up
    is skipped, one still reacting is not; both agree with the resolved run. On the
    spectral grid too (its growth bound in the volume-weighted 2-norm)."""
    data = sc.scene_mapping(**sc.TARGET_SCENE, heat=False, rtol=sc.RTOL_RUN, integrator="auto")
    data["grid"] = {**data["grid"], "scheme": scheme, "nodes": 12}
    runs = {}
    for target in (None, 1e-4):
        d = copy.deepcopy(data)
        if target:
            d["solver"]["accuracy_concentration"] = target
        s = ParticleSystem(Scene.from_dict(d))
        s.add([0], sc.R_REF, 1250.0)  # reacting
        s.add([1], sc.R_REF, 1250.0, c_initial=np.zeros((1, 2)))  # used up
        got, skipped = [], {0: 0, 1: 0}
        for _ in range(40):
            before = s.store.extra("skipped_time").copy() if target else None
            res = s.advance([0, 1], 1e-3, outputs=["conversion", "c_mean"])
            got.append(res.outputs)
            if target:
                after = s.store.extra("skipped_time")
                for row, pid in enumerate(s.store.ids.tolist()):
                    skipped[pid] += int(after[row] > before[row])
        runs[target] = got, skipped
    (got, skipped), (ref, _) = runs[1e-4], runs[None]
    assert skipped[1] == 40 and skipped[0] == 0
    for a, b in zip(got, ref, strict=True):
        np.testing.assert_allclose(a["conversion"], b["conversion"], atol=1e-5)
        np.testing.assert_allclose(a["c_mean"], b["c_mean"], atol=1e-4)


def test_the_growth_bound_is_recomputed_when_the_state_or_held_temperature_changes():
    s = ParticleSystem(Scene.from_dict(mapping()))
    integ = s.integrator
    rng = np.random.default_rng(3)
    T = rng.uniform(300.0, 900.0, (4, s.model.n_nodes * s.model.n_vars))
    radius = np.full(4, 1e-3)
    rows = np.arange(4)
    w = np.broadcast_to(1.0 / integ.accuracy, (4, s.model.n_nodes, s.model.n_vars))
    base = integ._signature(T, w, radius, None, rows)
    T2 = T.copy()
    T2[2, 17] += 1e-3 * 1e-4  # a thousandth of the concentration target, one node
    assert (integ._signature(T2, w, radius, None, rows) != base).tolist() == [0, 0, 1, 0]
    held = rng.uniform(300.0, 900.0, (4, s.model.n_nodes))
    held2 = held.copy()
    held2[0, 3] += 1e-6
    assert (
        integ._signature(T, w, radius, held2, rows) != integ._signature(T, w, radius, held, rows)
    ).tolist() == [1, 0, 0, 0]


def test_the_growth_bound_is_kept_while_the_held_state_stays_and_renewed_when_it_changes():
    """A burnt-out particle: its growth bound is computed at the first step, reused at the
    next (the held state and radius are the same), and computed again after the DEM sends
    a new radius (the remapped profile is as flat, so only the radius tells)."""
    s = ParticleSystem(Scene.from_dict(mapping()))
    s.add([0], sc.R_REF, 1250.0, c_initial=np.zeros((1, 2)))
    counts = []
    for bc in ({}, {}, {"radius": [1.1 * sc.R_REF]}, {}):
        res = s.advance([0], 1e-3, {"T_fluid": [1250.0], **bc})
        assert res.report.methods == {"skipped": 1}
        counts.append(res.report.counters["growth_bounds"])
    assert counts == [1, 0, 1, 0]
    assert s.store.extra("skip_radius")[0] == pytest.approx(1.1 * sc.R_REF)
