"""The accuracy ledgers where they decide: every step against the fully resolved run.

``auto`` skips or lumps a particle only while its ledger has room. Particles that sit in
exact equilibrium never test that (holding them costs nothing), so these tests drive
particles to where the ledger decides and check, at every step, the deviation from the
same particles integrated without skipping against the target (and, for the heat
ledger, against the bound the ledger itself claims):

* reactive scene, burnt-out particles whose gas temperature keeps rising by a little:
  they are held while the ledger fills, then resolved (mutation: the ledger never
  charged -> held for ever, 1.5 K off at a 0.1 K target);
* heat scene, Bi = 0.5 particles lumped, resolved for one step by a contact pulse, and
  offered a new lumped episode: the ledger must remember what the first episode left
  (mutation: the charge on leaving an episode dropped -> the deviation exceeds the
  ledger's bound by 0.064 K);
* reactive scene, a self-heating particle held at its gas temperature before it ignites:
  never skipped, so within its 2 K target (mutation: the growth cap removed -> one skipped
  step, 7.6 K off after ignition).

Only the public API: scenes from mappings, ``ParticleSystem.advance`` and the store's
per-particle ledger arrays by id.
"""

from __future__ import annotations

import copy

import numpy as np
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem

from tests.support import stiff_cases as sc

T_OUT = ("T_surface", "T_centre", "T_mean")


def by_id(system: ParticleSystem, name: str, ids: np.ndarray) -> np.ndarray:
    """A per-particle store array (a ledger) in the order of ``ids``."""
    row = {int(i): r for r, i in enumerate(system.store.ids.tolist())}
    return system.store.extra(name)[[row[int(i)] for i in ids]]


# -- the reactive skip ledger --------------------------------------------------------------
def reactive(accuracy=None, accuracy_concentration=None):
    """The stiff target scene (S -> A, exothermic), ``auto``; without targets: resolved."""
    m = sc.scene_mapping(**sc.TARGET_SCENE, rtol=sc.RTOL_RUN, integrator="auto")
    if accuracy is not None:
        m["solver"]["accuracy"] = accuracy
    if accuracy_concentration is not None:
        m["solver"]["accuracy_concentration"] = accuracy_concentration
    return copy.deepcopy(m)


def test_burnt_out_particles_in_a_slowly_warming_gas_stay_within_the_target_at_every_step():
    """8 burnt-out particles at 1100-1300 K, their gas 0.01 K warmer every 1 ms step (a
    DEM's gas temperature drifting): each held step charges its drift to the ledger; once
    full, the particle is resolved. At every one of the 200 steps every temperature output
    is within the 0.1 K target of the resolved run (measured 5.7e-3 K; 64 of the 1600
    particle-steps skipped, the fullest ledger at 0.97)."""
    n, steps, target = 8, 200, 0.1
    T0 = np.linspace(1100.0, 1300.0, n)
    ids = np.arange(n)
    runs = {}
    for skip in (True, False):
        s = ParticleSystem(Scene.from_dict(reactive(*((target, 1e-4) if skip else ()))))
        s.add(ids, sc.R_REF, T0, c_initial=np.zeros((n, 2)))
        runs[skip] = s
    skipped = 0
    for k in range(steps):
        bc = {"T_fluid": T0 + 0.01 * k}
        a = runs[True].advance(ids, 1e-3, bc, outputs=T_OUT)
        b = runs[False].advance(ids, 1e-3, bc, outputs=T_OUT)
        assert a.ok.all() and b.ok.all()
        skipped += a.report.methods.get("skipped", 0)
        for name in T_OUT:
            worst = np.abs(a.outputs[name] - b.outputs[name]).max()
            assert worst <= target, f"step {k}: {name} {worst:.3g} K off the resolved run"
    used = by_id(runs[True], "accuracy_used", ids)
    assert 0 < skipped < 0.5 * n * steps  # the ledger decided: held, then resolved
    assert used.max() > 0.5 and (used <= 1.0).all()


def test_a_self_heating_particle_before_ignition_is_within_its_target_at_every_step():
    """Loose targets (2 K, 1 kmol/m^3) on a particle in gas at its own 1050 K whose reaction
    heats it until it ignites (step ~110): its drift is small enough for the ledger, but
    its dynamics amplify any perturbation (growth bound above 1/s), so it must not be held.
    Every step's temperatures within 2 K of the resolved run (measured: equal)."""
    out = {}
    for targets in ((), (2.0, 1.0)):
        s = ParticleSystem(Scene.from_dict(reactive(*targets)))
        s.add([0], sc.R_REF, 1050.0)
        rows = []
        for _ in range(300):
            res = s.advance([0], 1e-3, {"T_fluid": [1050.0]}, outputs=["T_centre", "T_mean"])
            rows.append([res.outputs["T_centre"][0], res.outputs["T_mean"][0]])
        out[bool(targets)] = np.array(rows)
    assert out[False][:, 0].max() > 1050.0 + 250.0  # it does ignite
    deviation = np.abs(out[True] - out[False]).max(axis=1)
    assert (deviation <= 2.0).all(), f"first off at step {np.argmax(deviation > 2.0)}"


# -- the heat ledger (lumped and skipped episodes) --------------------------------------------
def heat(integrator, n, accuracy=None):
    s = ParticleSystem(
        Scene.from_dict(
            {
                "grid": {"nodes": 20},
                "boundary": {"h_fluid": 100.0, "T_fluid": 600.0},
                "material": {"density": 1000.0, "heat_capacity": 300.0, "conductivity": 1.0},
                "solver": {
                    "integrator": integrator,
                    **({"accuracy": accuracy} if accuracy is not None else {}),
                },
            }
        )
    )
    s.add(np.arange(n), 5e-3, 600.0)  # Bi = h R / lambda = 0.5
    return s


def test_a_particle_near_its_biot_limit_stays_within_its_ledger_and_target_at_every_step():
    """20 particles at Bi = 0.5, h per particle new every step (no exact path: auto
    looks). Cycles of 4 steps of 10 ms: the gas set 0.5 K above the particle's mean (a
    drive whose lumped error, 0.35 Bi 0.5 K, just fits the 0.1 K target: lumped), then a
    contact pulse (0.05 W) that no cheap method may take (resolved), then the next
    cycle offers a new lumped episode. At every step, every node of every particle is
    within the target of the exact propagator and within the bound the ledger states
    (accuracy_spent + the open episode's error): what the first episode left stays in the
    profile after it ends (measured 0.064 K), so the ledger must keep it. (Without any
    ledger a Bi = 0.5 particle lumped, resolved and lumped again drifted 0.13 K.)"""
    n, target, dt = 20, 0.1, 1e-2
    rng = np.random.default_rng(0)
    cheap, exact = heat("auto", n, target), heat("exact", n)
    ids = np.arange(n)
    T_mean = np.full(n, 600.0)
    lumped = 0
    for k in range(60):
        cycle_step = k % 4
        if cycle_step == 0:
            level = T_mean + 0.5
        bc = {
            "T_fluid": level,
            "h_fluid": rng.uniform(99.9, 100.1, n),
            "Q_contact": np.full(n, 0.05 if cycle_step == 3 else 0.0),
        }
        a = cheap.advance(ids, dt, bc, outputs=["T_profile", "T_mean"])
        b = exact.advance(ids, dt, bc, outputs=["T_profile"])
        lumped += a.report.methods.get("lumped", 0)
        deviation = np.abs(a.outputs["T_profile"] - b.outputs["T_profile"]).max(axis=1)
        bound = by_id(cheap, "accuracy_spent", ids) + np.maximum(
            by_id(cheap, "episode_error", ids), 0.0
        )
        assert deviation.max() <= target, f"step {k}: {deviation.max():.3g} K"
        assert (deviation <= bound + 1e-12).all(), (
            f"step {k}: {(deviation - bound).max():.3g} K beyond the ledger's bound"
        )
        T_mean = a.outputs["T_mean"]
    assert lumped >= 3 * n  # the first cycle's lumped steps at least
    assert cheap.stats()["accuracy"]["bound_max"] <= target
