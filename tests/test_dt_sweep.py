"""Issue #25: the adaptive integrators honour their tolerance at any coupling step.

The paper's cooled sphere (R = 5 mm, rho c = 3e5 J/(m^3 K), lambda = 1 W/(m K), T0 = 800 K
in a 300 K fluid, M = 20) at Bi = 0.01 and 0.5, stepped with steady data to a fixed end
time by coupling steps dt from 1e-5 to 1 s. The reference is the exact propagator on the
same grid (exact in time), so the difference is the time error alone. Its size is stated
in units of ``rtol max|T|`` (rtol = atol = 1e-6, max|T| = 800 K):

- ``cvode`` continues warm across the coupling steps and, with steady data, steps past
  them (also from the first, fresh start): its internal steps are those of one
  integration, so the error is the same for every dt of a window (measured 0.01 to 2.6
  rtol max|T|, identical to 1e-9 across dt). Bound: ``CVODE_BOUND``.
- ``ros2`` starts every coupling step with one step of dt; its error test is on the
  embedded first-order solution (O(h^2)) while it advances with the second-order one
  (local error O(h^3)), so its error falls as dt shrinks (measured at most 2.6 rtol
  max|T|). Bound: ``ROS2_BOUND``.

Each window has one end time (few enough steps for its smallest dt); the error may grow as
dt shrinks by at most ``SLACK`` times the error at the window's largest dt, plus
``FLOOR`` rtol max|T| (interpolation and round-off).
"""

import numpy as np
import pytest

from tests.support.scenes import make_system

RTOL = 1e-6
SCALE = RTOL * 800.0  # rtol max|T|, K
M = 20
#: error <= BOUND rtol max|T| (measured maxima 2.6 and 2.6, see the module docstring)
CVODE_BOUND, ROS2_BOUND = 5.0, 3.0
SLACK, FLOOR = 1.5, 0.05
#: (end time s, coupling steps s): a window at one end time
WINDOWS = [
    (0.02, (1e-5, 1e-4, 1e-3, 1e-2)),
    (2.0, (1e-3, 1e-2, 1e-1, 1.0)),
]
SLOW_WINDOWS = [
    (0.2, (1e-5, 1e-4, 1e-3, 1e-2, 1e-1)),
    (20.0, (1e-3, 1e-2, 1e-1, 1.0)),
    (173.6, (1e-2, 1e-1, 1.0)),
]


def final_state(integrator: str, dt: float, end: float, h: float) -> np.ndarray:
    system = make_system(M, 1, integrator=integrator, rtol=RTOL, atol=RTOL)
    bc = {"T_fluid": np.full(1, 300.0), "h_fluid": np.full(1, h)}
    for _ in range(int(round(end / dt))):
        system.advance([0], dt, bc, outputs=())
    return system.store.T.copy()


def sweep(integrator: str, bi: float, end: float, dts) -> list[float]:
    """Error / (rtol max|T|) against the exact path at ``end``, per dt (largest dt first)."""
    h = bi * 1.0 / 5e-3  # Bi = h R / lambda
    errors = []
    for dt in sorted(dts, reverse=True):
        exact = final_state("exact", dt, end, h)
        errors.append(float(np.abs(final_state(integrator, dt, end, h) - exact).max()) / SCALE)
    return errors


def check(integrator: str, bound: float, windows) -> None:
    for bi in (0.01, 0.5):
        for end, dts in windows:
            errors = sweep(integrator, bi, end, dts)
            where = f"{integrator} Bi = {bi} to {end} s, dt {sorted(dts, reverse=True)}: {errors}"
            assert max(errors) <= bound, where
            assert all(e <= SLACK * errors[0] + FLOOR for e in errors), where


@pytest.mark.parametrize(("integrator", "bound"), [("cvode", CVODE_BOUND), ("ros2", ROS2_BOUND)])
def test_error_within_a_multiple_of_rtol_and_not_growing_as_dt_shrinks(integrator, bound):
    check(integrator, bound, WINDOWS)


@pytest.mark.slow
@pytest.mark.parametrize(("integrator", "bound"), [("cvode", CVODE_BOUND), ("ros2", ROS2_BOUND)])
def test_error_within_a_multiple_of_rtol_over_long_runs(integrator, bound):
    check(integrator, bound, SLOW_WINDOWS)
