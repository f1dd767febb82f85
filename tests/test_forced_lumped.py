"""A forced ``lumped`` reports its predicted error and warns once above the accuracy.

Issue #25, item 3. The bound is ``drive_error``, the one ``auto`` lumps within
(0.35 Bi |T_fluid - T_mean| for convection); measured here against the resolved
(exact) run of the same particle, node by node, at every step.
"""

import logging

import numpy as np
import pytest
from parscale.server.case import Case, example_path, run_case
from parscale.server.integrators.lumped import DEFAULT_ACCURACY, PREDICTED_ERROR
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem

R, LAM, T0, T_FLUID = 5e-3, 1.0, 800.0, 300.0
LOGGER = "parscale.server.integrators.lumped"


def scene(integrator: str, **solver) -> Scene:
    return Scene.from_dict(
        {
            "grid": {"nodes": 20},
            "material": {"density": 1000.0, "heat_capacity": 300.0, "conductivity": LAM},
            "boundary": {"kind": "flux"},
            "solver": {"integrator": integrator, **solver},
        }
    )


def lumped_against_exact(biot: float, dt: float, steps: int, delta_T: float = T0 - T_FLUID):
    """Largest node error of forced lumped against exact, K, its system, the step reports."""
    bc = {"T_fluid": T_FLUID, "h_fluid": biot * LAM / R}
    runs = {name: ParticleSystem(scene(name)) for name in ("lumped", "exact")}
    for system in runs.values():
        system.add([0], R, T_FLUID + delta_T)
    error, reports = 0.0, []
    for _ in range(steps):
        got = {k: s.advance([0], dt, bc, outputs=["T_profile"]) for k, s in runs.items()}
        reports.append(got["lumped"].report.counters[PREDICTED_ERROR])
        diff = got["lumped"].outputs["T_profile"] - got["exact"].outputs["T_profile"]
        error = max(error, float(np.abs(diff).max()))
    return error, runs["lumped"], reports


def test_bi_100_warns_once_and_bounds_the_error(caplog):
    """The issue's case: Bi = 100 forced lumped, 800 K into 300 K."""
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        error, system, reports = lumped_against_exact(100.0, 0.05, 200)
    bound = system.stats()["counters"][PREDICTED_ERROR] / 1e3
    print(f"\nBi = 100: measured {error:.4g} K, predicted {bound:.4g} K")
    assert bound >= error > 100.0
    assert bound == max(reports) / 1e3 == pytest.approx(0.35 * 100 * (T0 - T_FLUID), rel=1e-6)
    warned = [r for r in caplog.records if r.name == LOGGER]
    assert len(warned) == 1 and "outside its regime" in warned[0].getMessage()
    assert "Bi up to 100" in warned[0].getMessage()


def test_bi_001_stays_quiet_and_the_bound_holds(caplog):
    """Bi = 0.01, a 100 K drop: the bound (0.35 K) holds, below the 1 K default."""
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        error, system, reports = lumped_against_exact(0.01, 0.05, 400, delta_T=100.0)
    bound = system.stats()["counters"][PREDICTED_ERROR] / 1e3
    print(f"\nBi = 0.01: measured {error:.4g} K, predicted {bound:.4g} K")
    assert error <= bound < DEFAULT_ACCURACY
    assert reports[-1] < reports[0]  # the drive decays as the particle cools
    assert not [r for r in caplog.records if r.name == LOGGER]


def test_the_scene_accuracy_is_the_limit(caplog):
    """With auto's solver.accuracy, a run forced to lumped warns above that, not 1 K."""
    system = ParticleSystem(scene("auto", accuracy=0.1), integrator="lumped")
    system.add([0], R, T_FLUID + 100.0)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        for _ in range(3):
            system.advance([0], 0.05, {"T_fluid": T_FLUID, "h_fluid": 0.01 * LAM / R})
    assert system.integrator.error_limit == 0.1
    (record,) = [r for r in caplog.records if r.name == LOGGER]
    assert "exceeds 0.1 K (solver.accuracy" in record.getMessage()


def test_run_summary_reports_the_bound(tmp_path):
    """``parscale run --integrator lumped`` on the cooled sphere (Bi = 0.5)."""
    run_case(Case.from_file(example_path("cooled_sphere")), tmp_path, integrator="lumped")
    summary = (tmp_path / "summary.txt").read_text()
    assert "predicted error (lumped): up to 87.5 K, above the 1 K limit" in summary
    run_case(Case.from_file(example_path("cooled_sphere")), tmp_path / "auto")
    assert "predicted error" not in (tmp_path / "auto" / "summary.txt").read_text()
