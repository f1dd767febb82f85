"""Output at any time: the case runner shortens the step before an output time or ``end``.

Issue #25, item 1. The runner steps on the grid ``k dt`` and splits the step that holds
an output time (or ends the run with a shorter step at an ``end`` off the grid), as a
DEM client does; times within ``TIME_MERGE max(t, dt)`` of a grid point or an earlier
output are merged into it.
"""

import numpy as np
import pytest
from parscale.protocol.errors import ParscaleError
from parscale.server.case import TIME_MERGE, Case, example_path, run_case
from parscale.server.clock import RESOLUTION
from parscale.server.references_heat import robin_sphere
from parscale.server.verify_cases import COOLED

#: node temperatures of the cooled sphere at M = 20 against Crank's series, K (verify's check)
COOLED_TOL = 0.06


def cooled_case(time: dict) -> Case:
    data = {
        "scene": {
            "grid": {"nodes": 20},
            "material": {"density": 1000.0, "heat_capacity": 300.0, "conductivity": 1.0},
            "boundary": {"kind": "flux"},
            "solver": {"integrator": "exact"},
        },
        "particles": {"count": 1, "radius": 5e-3, "T_initial": 800.0},
        "time": time,
        "boundary": {"T_fluid": 300.0, "h_fluid": 100.0},
    }
    return Case.from_dict(data)


def crank(xi: np.ndarray, t: float) -> np.ndarray:
    c = COOLED
    return robin_sphere(
        xi,
        t,
        radius=c["radius"],
        diffusivity=c["lam"] / (c["rho"] * c["c"]),
        biot=c["h"] * c["radius"] / c["lam"],
        T0=c["T0"],
        T_env=c["T_env"],
    )


def test_output_times_and_end_off_the_grid_match_crank(tmp_path):
    """The issue's 3.80467 s at dt = 10 ms, and an end off the grid: Crank within 0.06 K."""
    times = [2.0, 3.80467, 5.0, 8.0, 9.995]
    case = cooled_case({"end": 10.003, "dt": 1e-2, "output": times})
    res = run_case(case, tmp_path, fmt="npz")
    assert res["times"].tolist() == [0.0, 2.0, 3.80467, 5.0, 8.0, 9.995, 10.003]
    errors = [
        np.abs(res["T"][j, 0] - crank(res["xi"], t)).max() for j, t in enumerate(res["times"])
    ]
    print(f"\nmax node error against Crank: {max(errors[1:]):.4f} K")
    assert max(errors[1:]) < COOLED_TOL
    # one step off (written at the grid point before) would be far outside it
    assert np.abs(res["T"][2, 0] - crank(res["xi"], 3.8)).max() > 3 * COOLED_TOL
    summary = (tmp_path / "summary.txt").read_text()
    assert "1003 steps of 0.01 s (5 of them shorter" in summary


def test_off_grid_outputs_equal_a_run_whose_dt_divides_them(tmp_path):
    """The exact propagator: a split step agrees with a finer grid to round-off."""
    times = [0.0375, 0.1234, 0.3]
    coarse = run_case(cooled_case({"end": 0.3, "dt": 1e-2, "output": times}), tmp_path / "a")
    fine = run_case(cooled_case({"end": 0.3, "dt": 1e-4, "output": times}), tmp_path / "b")
    np.testing.assert_allclose(coarse["times"], fine["times"], rtol=1e-15, atol=0)
    diff = np.abs(coarse["T"] - fine["T"]).max()
    print(f"\nsplit steps against dt = 1e-4 s: {diff:.2e} K")
    assert diff < 1e-9 * 800.0


def test_runs_on_the_grid_take_the_steps_they_took_before():
    """On the grid, every step is (k dt, dt): bit for bit the runs of before."""
    case = Case.from_file(example_path("cooled_sphere"))
    steps = case.schedule()
    assert len(steps) == case.n_steps == 10000
    assert all(start == k * case.dt and dt == case.dt for k, (start, dt, _) in enumerate(steps))
    assert [k + 1 for k, (_, _, due) in enumerate(steps) if due] == case.output_steps[1:].tolist()
    np.testing.assert_array_equal(case.times, case.output_steps * case.dt)


def test_a_split_step_reads_tables_at_its_own_middle():
    case = cooled_case({"end": 1.0, "dt": 0.1, "output": [0.25]})
    steps = case.schedule()
    assert steps[2] == (0.2, pytest.approx(0.05), True)
    assert steps[3][0] == 0.25 and steps[3][1] == pytest.approx(0.05) and not steps[3][2]
    assert sum(dt for _, dt, _ in steps) == pytest.approx(1.0, rel=1e-15)


def test_times_too_close_to_form_a_step_are_merged():
    """Within TIME_MERGE max(t, dt) of a grid point, an earlier output or end: that time."""
    assert TIME_MERGE > 1000 * RESOLUTION  # every step stays far above the clock's floor
    case = cooled_case(
        {
            "end": 1.0,
            "dt": 0.1,
            "output": [0.25, 0.25 + 1e-14, 0.3 + 1e-12, 1.0 - 1e-12, 0.0, 0.25],
        }
    )
    assert case.times.tolist() == [0.0, 0.25, 3 * 0.1, 10 * 0.1]
    assert case.output_steps.tolist() == [0, 2, 3, 10]
    shortest = min(dt for _, dt, _ in case.schedule())
    assert shortest == pytest.approx(0.05)
    case = cooled_case({"end": 1.0 + 1e-12, "dt": 0.1})  # end on the grid, within 1e-9
    assert case.n_steps == 10 and len(case.schedule()) == 10
    with pytest.raises(ParscaleError) as info:
        cooled_case({"end": 1e-12, "dt": 0.1})
    assert info.value.field == "time.end" and "1e-10 s" in info.value.message
