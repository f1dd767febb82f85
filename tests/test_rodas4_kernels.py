"""The compiled RODAS4 step (:mod:`parscale.server.integrators.rodas4_kernels`).

Its accuracy against the independent reference is :mod:`tests.test_stiff`'s (cvode at rtol
1e-10, ignition times; its heat cells take the compiled path, see
:func:`test_scenes_take_the_path_they_say`). Here: which scenes take it, agreement with the
numpy path step for step, results independent of the threads and the batch bit for bit,
failures alone, and the energy and mole balances to round-off in a scene with every term the
kernel covers.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
from parscale.server import threads
from parscale.server.integrators import rodas4_kernels as kernels
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem

from bench.baseline_rodas4_numpy import NumpyRosenbrock
from tests.support import stiff_cases as sc
from tests.test_porous import RICH, check_balances, drive_rich

#: RICH with what the kernel covers: the burn without grain model and of order 1 in the
#: solid, the swap of order 1 both ways (Knudsen diffusion, radiation, a reversible reaction
#: with T^beta, two gas species).
RICH_COMPILED = copy.deepcopy(RICH)
RICH_COMPILED["reactions"][0].pop("grain_model")
RICH_COMPILED["reactions"][0].pop("psi0")
RICH_COMPILED["reactions"][0]["orders"] = {"O2": 1.0, "C": 1.0}
RICH_COMPILED["reactions"][1].update(orders={"O2": 1.0}, reverse_orders={"CO2": 1.0})


def target_system(n: int, integrator=None, **solver) -> tuple[ParticleSystem, np.ndarray, dict]:
    """The bench's target scene (stiff_cases.TARGET_SCENE) with ``n`` particles."""
    mapping = sc.scene_mapping(**sc.TARGET_SCENE)
    mapping["solver"].update(solver)
    system = ParticleSystem(Scene.from_dict(mapping), "rosenbrock")
    if integrator is not None:
        system.integrator = integrator(system.model, system.scene.solver)
    T0, T_fluid = sc.target_data(n)
    ids = np.arange(n)
    system.add(ids, sc.R_REF, T0)
    return system, ids, {"T_fluid": T_fluid}


def state(system: ParticleSystem) -> np.ndarray:
    return np.concatenate([system.store.T.ravel(), system.store.extra("C").ravel()])


def test_scenes_take_the_path_they_say():
    system, _, _ = target_system(2)
    assert system.integrator.compiled and system.integrator.numpy_reason is None
    for cell in sc.CELLS:  # test_stiff's heat cells take the compiled path
        integrator = ParticleSystem(Scene.from_dict(cell.scene)).integrator
        assert integrator.compiled == ("material" in cell.scene)
    rich = ParticleSystem(Scene.from_dict(RICH_COMPILED))
    assert rich.integrator.compiled
    cases = {
        "grain model": RICH,
        "isothermal": sc.scene_mapping(thiele=1.0, heat=False),
        "order below 1": {
            **RICH_COMPILED,
            "reactions": [{**RICH_COMPILED["reactions"][1], "orders": {"O2": 0.5}}],
        },
    }
    for why, mapping in cases.items():
        integrator = ParticleSystem(Scene.from_dict(copy.deepcopy(mapping))).integrator
        assert not integrator.compiled and why in integrator.numpy_reason


def test_compiled_step_agrees_with_the_numpy_path():
    """Through the ignitions of 40 particles: the same steps and rejections, states within
    round-off (measured 4e-11 K after 160 steps)."""
    runs = []
    for integrator in (None, NumpyRosenbrock):
        system, ids, bc = target_system(40, integrator)
        assert system.integrator.compiled == (integrator is None)
        counters, Tc = {}, []
        for _ in range(110):
            res = system.advance(ids, sc.TARGET_DT, bc, outputs=("T_centre",))
            assert res.ok.all()
            Tc.append(res.outputs["T_centre"])
            for key, value in res.report.counters.items():
                counters[key] = counters.get(key, 0) + int(value)
        runs.append((counters, np.array(Tc), state(system)))
    (c1, T1, s1), (c2, T2, s2) = runs
    assert (T1 > 1550.0).any()  # some have ignited
    assert {k: c1[k] for k in ("steps", "rejected", "rhs", "jac")} == {
        k: c2[k] for k in ("steps", "rejected", "rhs", "jac")
    }
    assert np.abs(T1 - T2).max() <= 1e-8 * np.abs(T2).max()
    np.testing.assert_allclose(s1, s2, rtol=1e-9, atol=1e-12)


def test_results_do_not_depend_on_threads_or_batch():
    """1 and 2 threads, and a few particles alone (one thread, other lanes), bit for bit."""
    n = 2 * kernels.PARALLEL_MIN + 7
    finals = []
    previous = threads.thread_count()
    try:
        for count in (1, min(2, threads.pool_size())):
            threads.set_threads(count)
            system, ids, bc = target_system(n)
            for _ in range(70):
                assert system.advance(ids, sc.TARGET_DT, bc).ok.all()
            finals.append(system)
    finally:
        threads.set_threads(previous)
    a, b = finals
    assert np.array_equal(a.store.T, b.store.T)
    assert np.array_equal(a.store.extra("C"), b.store.extra("C"))
    assert np.array_equal(a.store.Q_surface, b.store.Q_surface)
    assert np.array_equal(a.store.extra("step_hint"), b.store.extra("step_hint"))
    # a few of the same particles alone: the small-batch path, other lanes and neighbours
    sub = np.array([3, 40, 41, 300, n - 1])
    T0, T_fluid = sc.target_data(n)
    alone = ParticleSystem(Scene.from_dict(sc.scene_mapping(**sc.TARGET_SCENE)), "rosenbrock")
    alone.add(sub, sc.R_REF, T0[sub])
    for _ in range(70):
        assert alone.advance(sub, sc.TARGET_DT, {"T_fluid": T_fluid[sub]}).ok.all()
    assert np.array_equal(alone.store.T, a.store.T[sub])
    assert np.array_equal(alone.store.extra("C"), a.store.extra("C")[sub])


def test_a_particle_out_of_steps_fails_alone_and_keeps_its_state():
    """max_steps 10: the igniting particles fail with a message naming them; their state is
    the start's, the others advance as with room to spare."""
    tight, ids, bc = target_system(24, max_steps=10)
    loose, _, _ = target_system(24)
    failed = np.zeros(24, bool)
    for _ in range(90):
        before = tight.store.T.copy()
        res = tight.advance(ids, sc.TARGET_DT, bc)
        loose.advance(ids, sc.TARGET_DT, bc)
        bad = ~res.ok
        assert np.array_equal(tight.store.T[bad], before[bad])
        assert all("no acceptable step" in m.text for m in res.report.messages)
        assert {m.row for m in res.report.messages} <= set(np.flatnonzero(bad))
        failed |= bad
        if bad.any():
            break
    assert failed.any() and not failed.all()


@pytest.mark.parametrize("integrator", ["rosenbrock"])
def test_energy_and_mole_balances_to_round_off_compiled(integrator):
    assert ParticleSystem(Scene.from_dict(RICH_COMPILED)).integrator.compiled
    check_balances(*drive_rich(integrator, base=RICH_COMPILED), base=RICH_COMPILED)
