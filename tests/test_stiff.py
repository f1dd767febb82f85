"""Stiff-stability stress suite: every cell of ``stiff_cases`` with both reactive integrators.

The matrix, the ignition-time definition, the reference and the tolerances are documented in
``tests/stiff_cases.py``. Per cell and method: no exception, every output finite, T > 0 and
c >= 0 in what leaves the server, every particle ok, and the ignition time (or, for particles
that do not ignite, the state) against the tight-tolerance reference. Then: a deliberately
impossible particle fails alone; one igniting particle does not set the step size of a quiet
batch (rosenbrock), while one CVODE over the batch moves at its pace.

``pytest -m "not slow"`` runs the default subset (< 1 min); the slow cells run in CI.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem

from tests.support import stiff_cases as sc


def _param(c: sc.Cell):
    return pytest.param(c.name, id=c.name, marks=[pytest.mark.slow] if c.slow else [])


CELLS = [_param(c) for c in sc.CELLS]


@functools.cache
def run_of(name: str, method: str) -> sc.Run:
    """One run per cell and method for the whole session (both checks read it)."""
    return sc.simulate(sc.cell(name), method)


def _failures(run: sc.Run) -> str:
    return "; ".join(f"step {k}: ids {ids}: {msgs[:2]}" for k, ids, msgs in run.failed[:5])


# -- the matrix ------------------------------------------------------------------------------


@pytest.mark.parametrize("name", CELLS)
def test_reference_is_sound_and_the_cell_tests_what_it_says(name):
    c, ref = sc.cell(name), sc.reference(name)
    assert ref.error is None, ref.error
    assert ref.ok.all(), _failures(ref)
    ignition = ref.ignition()
    assert tuple(~np.isnan(ignition)) == c.ignites, (
        f"reference ignition times {ignition} s, the cell expects {c.ignites}"
    )
    lit = np.sort(ignition[~np.isnan(ignition)])
    if lit.size > 1:  # particles ignite at different times, well resolved apart
        assert np.diff(lit).min() > 3 * sc.ignition_tolerance(lit).max(), lit
    if c.heat:  # the +1000 K jump of the gas (or -1000 K) is in the schedule
        T_fluid = [b["T_fluid"] for _, b in sorted(c.schedule.items()) if "T_fluid" in b]
        assert np.abs(np.diff(T_fluid)).max() == sc.JUMP, T_fluid


@pytest.mark.parametrize("method", sc.METHODS)
@pytest.mark.parametrize("name", CELLS)
def test_cell_runs_clean(name, method):
    """No crash, no NaN, T > 0, c >= 0 in every output; every particle advanced."""
    run = run_of(name, method)
    assert run.error is None, run.error
    bad = np.argwhere(~run.finite)[:5]
    assert run.finite.all(), f"non-finite outputs at (step, particle) {bad.tolist()}"
    assert (run.min_T > 0).all(), run.min_T
    assert (run.min_c >= 0).all(), run.min_c
    # outputs are clipped at 0; the held state may dip to -c_floor, c_floor = 100 atol_c
    c_floor = 100.0 * sc.solver_table(run.rtol)["atol_concentration"]
    assert (run.min_c_state >= -c_floor).all(), (run.min_c_state, c_floor)
    assert run.ok.all(), _failures(run)
    assert np.allclose(run.time[-1], run.cell.t_end, rtol=1e-12, atol=0)


@pytest.mark.parametrize("method", sc.METHODS)
@pytest.mark.parametrize("name", CELLS)
def test_ignition_time_matches_reference(name, method):
    """|t_ign - t_ign_ref| <= min(1 ms, 1 % t_ign_ref); without ignition, states agree."""
    c, run, ref = sc.cell(name), run_of(name, method), sc.reference(name)
    assert run.error is None and ref.error is None
    d = sc.compare(run, ref)
    ignites = ~np.isnan(d["t_ign_ref"])
    assert np.array_equal(~np.isnan(d["t_ign"]), ignites), (
        f"ignition times {d['t_ign']} s, reference {d['t_ign_ref']} s"
    )
    assert (d["d_ign"][ignites] <= d["tol_ign"][ignites]).all(), (
        f"|t_ign - t_ref| = {d['d_ign']} s > {d['tol_ign']} s (t_ref {d['t_ign_ref']} s)"
    )
    quiet = ~ignites
    if c.heat:
        assert (d["dT"][quiet] <= sc.STATE_TOL_T).all(), f"max |dT_centre| {d['dT']} K"
    assert (d["dX"][quiet] <= sc.STATE_TOL_X).all(), f"max |d conversion| {d['dX']}"


def test_ignition_time_is_interpolated_between_coupling_outputs():
    t = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]])
    T = np.array([[300.0, 2000.0], [1000.0, 2000.0], [2000.0, 2000.0]])
    assert np.allclose(sc.ignition_times(t, T, 1500.0), [1.5, 0.0])
    assert np.isnan(sc.ignition_times(t, T[:, :1] * 0 + 300.0, 1500.0)).all()
    assert np.allclose(sc.ignition_tolerance([0.01, 10.0]), [1e-4, 1e-3])


@pytest.mark.parametrize("name", ["ignite_dt1e-3", "thiele_1e3", "biot_1e-3"])
def test_scene_numbers_are_what_the_knobs_say(name):
    c = sc.cell(name)
    got = sc.numbers(c.scene)
    assert got["biot"] == pytest.approx(1.0 if "biot" not in name else 1e-3)
    assert got["dT_ad"] == pytest.approx(1000.0)
    if "thiele" in name:
        assert got["thiele"] == pytest.approx(1e3)
    k1 = got["k"] * (c.scene["species"]["A"]["c_fluid"] if "thiele" in got else 1.0)
    assert k1 * 0.05 == pytest.approx(1.0)  # Da = k1(T_HOT) t_heat


@pytest.mark.slow
def test_reference_agrees_with_the_other_integrator():
    """The reference of the cvode runs is cvode itself, so check it independently once:
    rosenbrock converges to it (error ~ rtol: 2nd order, ~10x per decade) and at rtol 1e-6
    is within 1e-3 of the ignition tolerance. One particle of ignite_dt1e-5 (950 K)."""
    base = sc.cell("ignite_dt1e-5")
    one = dataclasses.replace(
        base, name="one_particle", radius=base.radius[2:], T0=base.T0[2:], ignites=(True,), steps=40
    )
    ref = sc.simulate(one, "cvode", sc.RTOL_REFERENCE)
    assert ref.ok.all() and tuple(~np.isnan(ref.ignition())) == (True,)
    errors = []
    for rtol in (1e-4, 1e-6):
        run = sc.simulate(one, "rosenbrock", rtol)
        assert run.ok.all(), _failures(run)
        errors.append(sc.compare(run, ref)["d_ign"][0])
    tol = sc.ignition_tolerance(ref.ignition())[0]
    assert errors[1] <= 1e-3 * tol, (errors, tol)
    assert errors[1] <= 0.1 * errors[0], errors


# -- failures are per particle -----------------------------------------------------------------


@pytest.mark.parametrize("method", sc.METHODS)
def test_impossible_particle_fails_alone(method):
    """max_steps = 10 (the smallest a scene allows): the particle that ignites during the step
    cannot make it; it is reported in ok / failed_ids, keeps its start state and time, and the
    quiet particles advance exactly as if it were not there."""
    mapping = sc.scene_mapping(**sc.BATCH_SCENE, integrator=method, max_steps=10)

    def system(rows):
        s = ParticleSystem(Scene.from_dict(mapping), method)
        s.add(ids[rows], radius[rows], T0[rows])
        s.set_boundary(ids[rows], T_fluid=T_fluid[rows])
        return s

    ids = np.array([40, 17, 3, 25])  # not in row order: failures map back by id
    radius = sc.R_REF * np.array([1.0, 0.8, 1.0, 1.25])
    T0 = np.array([300.0, 300.0, sc.T_HOT - 50.0, 300.0])
    T_fluid = np.array([sc.T_COLD, sc.T_COLD, sc.T_HOT, sc.T_COLD])
    s = system(slice(None))
    names = ("T_profile", "c_profile", "time", "T_centre", "Q_surface", "N_surface")
    before = s.outputs(ids, names)
    res = s.advance(ids, sc.BATCH_DT, outputs=names)
    assert res.ok.tolist() == [True, True, False, True]
    assert res.failed_ids.tolist() == [3]
    assert any("row" in m for m in res.report.messages), res.report.messages
    for name in names:
        assert np.isfinite(res.outputs[name]).all(), name
    assert res.outputs["time"].tolist() == [sc.BATCH_DT, sc.BATCH_DT, 0.0, sc.BATCH_DT]
    assert np.array_equal(res.outputs["T_profile"][2], before["T_profile"][2])
    assert np.array_equal(res.outputs["c_profile"][2], before["c_profile"][2])
    # the others advanced as they do without the impossible particle
    keep = [0, 1, 3]
    alone = system(keep)
    ref = alone.advance(ids[keep], sc.BATCH_DT, outputs=names)
    assert ref.ok.all()
    tol = 0.0 if method == "rosenbrock" else 1e-6  # cvode's bisected batch is another batch
    assert np.allclose(res.outputs["T_profile"][keep], ref.outputs["T_profile"], rtol=tol, atol=tol)
    # and the next step goes on the same way: still one failure, the others at 2 dt
    res2 = s.advance(ids, sc.BATCH_DT, outputs=("time",))
    assert res2.failed_ids.tolist() == [3]
    assert res2.outputs["time"].tolist() == [2 * sc.BATCH_DT, 2 * sc.BATCH_DT, 0.0, 2 * sc.BATCH_DT]


# -- per-particle step control -----------------------------------------------------------------

N_BATCH = 32


@functools.cache
def _batch(method: str, igniting: bool = True, quiet: bool = True):
    """Advance one batch of the measurement by BATCH_DT: (result, held state, ids)."""
    s, ids = sc.quiet_batch(N_BATCH, method, igniting=igniting, quiet=quiet)
    steps = sc.cvode_batch_steps(s, ids, sc.BATCH_DT) if method == "cvode" else None
    res = s.advance(ids, sc.BATCH_DT, outputs=("T_centre",))
    return res, sc.held_state(s, ids), steps


def test_rosenbrock_one_igniting_particle_does_not_set_the_batch_step():
    res, state, _ = _batch("rosenbrock")
    assert res.ok.all(), res.report.messages
    T = res.outputs["T_centre"]
    assert T[0] > sc.T_HOT + 250.0 and (T[1:] < 400.0).all(), T  # one ignited, others quiet
    total = res.report.counters["steps"]  # particle-steps
    iterations = res.report.counters["iterations"]  # = steps of the slowest
    alone, state_alone, _ = _batch("rosenbrock", quiet=False)
    rest, state_rest, _ = _batch("rosenbrock", igniting=False)
    ignite_steps = alone.report.counters["steps"]
    quiet_steps = total - ignite_steps
    assert ignite_steps >= 50  # the stiff one works hard
    assert iterations == ignite_steps
    # the quiet particles take what they take alone, not the igniting particle's count
    # (equal today, bit for bit; 2 % leaves room for a rounding-level change in a solver)
    assert quiet_steps == pytest.approx(rest.report.counters["steps"], rel=0.02)
    assert quiet_steps / (N_BATCH - 1) <= 0.1 * ignite_steps, (quiet_steps, ignite_steps)
    assert total <= 0.1 * N_BATCH * iterations
    # and each particle's result is the one it gets alone: forced onto the igniting
    # particle's steps, the quiet ones would differ by their local error (~1e-4 relative)
    assert np.allclose(state[:1], state_alone, rtol=1e-6, atol=1e-9)
    assert np.allclose(state[1:], state_rest, rtol=1e-6, atol=1e-9)


def test_cvode_batch_moves_at_the_pace_of_its_stiffest_particle():
    """One CVODE over the batch: every particle pays the igniting particle's steps; the
    work in particle-steps is far above rosenbrock's for the same batch."""
    res, state, batch_steps = _batch("cvode")
    assert res.ok.all(), res.report.messages
    probe_steps, probe_state = batch_steps
    assert np.allclose(probe_state, state, rtol=1e-12, atol=1e-12)  # the probe is the run
    _, _, (alone_steps, _) = _batch("cvode", quiet=False)
    _, _, (quiet_steps, _) = _batch("cvode", igniting=False)
    assert probe_steps >= 0.5 * alone_steps
    assert probe_steps >= 3 * quiet_steps  # the quiet ones pay
    ros = _batch("rosenbrock")[0].report.counters["steps"]
    cvode_particle_steps = probe_steps * N_BATCH
    assert ros < cvode_particle_steps, (ros, cvode_particle_steps)


@pytest.mark.parametrize("k", [1, 2, 3, 5])
def test_rodas4_stage_sums_are_the_coefficient_products(k, rng):
    """The stage sums by outer products (few increments) or GEMM equal ``rows @ U``."""
    from parscale.server.integrators.rosenbrock import STAGE, stage_sums

    rows = STAGE[k + 1]
    U = rng.normal(size=(k, 300))
    by_term = sum(np.multiply.outer(rows[:, j], U[j]) for j in range(k))
    np.testing.assert_allclose(stage_sums(rows, U), by_term, rtol=1e-13, atol=1e-13)
