"""CVODE (SUNDIALS BDF, via scikit-sundae) on the whole batch, band linear solver.

The state of particle ``p`` is ``[T_0 .. T_{M-1}, E_in]`` where ``E_in`` is the
heat that entered through the surface during the step (a quadrature, so that the
reported mean flow ``E_in / dt`` comes from the boundary law and the energy
balance is a real check of the scheme). Particles are stacked one after
another, so the Jacobian is banded with lower bandwidth 2 and upper bandwidth 1;
CVODE builds it by difference quotients (4 batched rhs calls).

Boundary data jump at every coupling step, so the integrator is re-initialised
each step (a BDF method carried across the jump would degrade to first order).
If the batch fails, it is bisected so that only the particles that really fail
are reported and the others still advance.
"""

from __future__ import annotations

import numpy as np
from parscale.server.integrators.base import BatchIntegrator, StepResult
from parscale.server.models.heat import Boundary
from sksundae.cvode import CVODE


class CvodeIntegrator(BatchIntegrator):
    """Batch CVODE-BDF with the band solver, re-initialised every coupling step."""

    name = "cvode"

    def _step(self, T: np.ndarray, radius: np.ndarray, bc: Boundary, dt: float) -> StepResult:
        counters = {"rhs": 0, "jac": 0, "solves": 0, "bisections": 0}
        T_new = T.copy()
        q = np.zeros(T.shape[0])
        ok = np.zeros(T.shape[0], bool)
        messages: list[str] = []
        self._solve(np.arange(T.shape[0]), T, radius, bc, dt, T_new, q, ok, counters, messages)
        return StepResult(T_new, q, ok, counters, messages)

    def _solve(self, rows, T, radius, bc, dt, T_new, q, ok, counters, messages) -> None:
        # failure isolation: bisect a failing batch (a per-particle loop only on failure)
        success, y, msg = self._solve_batch(T[rows], radius[rows],
                                            {k: v[rows] for k, v in bc.items()}, dt, counters)
        if success:
            m = self.model.n_nodes
            T_new[rows] = y[:, :m]
            q[rows] = y[:, m] / dt
            ok[rows] = True
        elif rows.size == 1:
            messages.append(f"row {int(rows[0])}: CVODE failed: {msg}")
        else:
            counters["bisections"] += 1
            half = rows.size // 2
            for part in (rows[:half], rows[half:]):
                self._solve(part, T, radius, bc, dt, T_new, q, ok, counters, messages)

    def _solve_batch(self, T, radius, bc, dt, counters) -> tuple[bool, np.ndarray, str]:
        n, m = T.shape
        width = m + 1
        model = self.model
        scratch = np.empty((n, m))

        def rhs(t: float, y: np.ndarray, yp: np.ndarray) -> None:
            Y = y.reshape(n, width)
            dT, q_in = model.rhs(Y[:, :m], radius, bc, out=scratch)
            out = yp.reshape(n, width)
            out[:, :m] = dT
            out[:, m] = q_in

        tol = self.solver
        atol = np.full((n, width), tol.atol)
        atol[:, m] = 1e30  # the quadrature does not steer the step size
        solver = CVODE(rhs, method="BDF", linsolver="band", lband=2, uband=1,
                       rtol=tol.rtol, atol=atol.ravel(), max_num_steps=tol.max_steps)
        y0 = np.zeros((n, width))
        y0[:, :m] = T
        try:
            solver.init_step(0.0, y0.ravel())
            res = solver.step(dt, tstop=dt)
        except Exception as exc:  # sundials errors surface as RuntimeError/ValueError
            return False, y0, f"{type(exc).__name__}: {exc}"
        counters["rhs"] += int(getattr(res, "nfev", 0) or 0)
        counters["jac"] += int(getattr(res, "njev", 0) or 0)
        counters["solves"] += 1
        if not res.success:
            return False, y0, str(res.message)
        return True, np.asarray(res.y).reshape(n, width), ""
