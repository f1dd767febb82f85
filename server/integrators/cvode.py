"""CVODE (SUNDIALS BDF, via scikit-sundae) on the whole batch, band linear solver.

The state of particle ``p`` is its model state followed by the model's
quadratures: for heat, ``[T_0 .. T_{M-1}, E_in]`` where ``E_in`` is the heat that
entered through the surface during the step (a quadrature, so that the reported
mean flow ``E_in / dt`` comes from the boundary law and the energy balance is a
real check of the scheme); for a reactive particle, its node-interleaved state
and ``[E_in, E_reaction, N_in per gas species]``. Particles are stacked one after
another, so the Jacobian is banded (heat: lower bandwidth 2, upper 1; reactive:
about the number of variables per node); CVODE builds it by difference quotients.
The quadratures are left out of the error test.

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

    def __init__(self, model, solver) -> None:
        super().__init__(model, solver)
        self._contexts: dict[int, _SolverContext] = {}

    def _step(self, T: np.ndarray, radius: np.ndarray, bc: Boundary, dt: float,
              **context) -> StepResult:
        counters = {"rhs": 0, "jac": 0, "solves": 0, "bisections": 0}
        T_new = T.copy()
        quad = np.zeros((T.shape[0], self.model.n_quad))
        ok = np.zeros(T.shape[0], bool)
        messages: list[str] = []
        self._solve(np.arange(T.shape[0]), T, radius, bc, dt, context, T_new, quad, ok,
                    counters, messages)
        return StepResult(T_new, quad[:, 0], ok, counters, messages,
                          extra=quad[:, 1:] if quad.shape[1] > 1 else None)

    def _solve(self, rows, T, radius, bc, dt, context, T_new, quad, ok, counters,
               messages) -> None:
        # failure isolation: bisect a failing batch (a per-particle loop only on failure)
        sub = {k: v[rows] for k, v in context.items() if v is not None}
        success, y, msg = self._solve_batch(T[rows], radius[rows],
                                            {k: v[rows] for k, v in bc.items()}, dt, sub,
                                            counters)
        if success:
            w = self.model.width
            T_new[rows] = self.model.from_cvode(y[:, :w], T[rows])
            quad[rows] = y[:, w:] / dt
            ok[rows] = True
        elif rows.size == 1:
            messages.append(f"row {int(rows[0])}: CVODE failed: {msg}")
        else:
            counters["bisections"] += 1
            half = rows.size // 2
            for part in (rows[:half], rows[half:]):
                self._solve(part, T, radius, bc, dt, context, T_new, quad, ok, counters,
                            messages)

    def _solve_batch(self, T, radius, bc, dt, extra, counters) -> tuple[bool, np.ndarray, str]:
        n, m = T.shape
        width = m + self.model.n_quad
        context = self._context(n, width)
        context.batch = self.model.cvode_prepare(T, radius, bc, **extra)
        y0 = np.zeros((n, width))
        y0[:, :m] = self.model.to_cvode(T)
        try:
            context.solver.init_step(0.0, y0.ravel())
            res = context.solver.step(dt, tstop=dt)
        except Exception as exc:  # sundials errors surface as RuntimeError/ValueError
            return False, y0, f"{type(exc).__name__}: {exc}"
        finally:
            context.batch = None
        counters["rhs"] += int(getattr(res, "nfev", 0) or 0)
        counters["jac"] += int(getattr(res, "njev", 0) or 0)
        counters["solves"] += 1
        if not res.success:
            return False, y0, str(res.message)
        return True, np.asarray(res.y).reshape(n, width), ""

    def _context(self, n: int, width: int) -> _SolverContext:
        """A CVODE instance for batches of ``n`` particles, reused across steps.

        Creating one costs O(n) Python work in scikit-sundae (the tolerance vector is
        checked element by element), so instances are kept per batch size.
        """
        context = self._contexts.pop(n, None)
        if context is None:
            context = _SolverContext(self.model, n, width)
            tol = self.solver
            atol = np.full((n, width), tol.atol)
            atol[:, : self.model.width] = self.model.absolute_tolerance(tol)
            atol[:, self.model.width:] = 1e30  # the quadratures do not steer the step size
            lband, uband = self.model.cvode_band
            context.solver = CVODE(context.rhs, method="BDF", linsolver="band", lband=lband,
                                   uband=uband, rtol=tol.rtol, atol=atol.ravel(),
                                   max_num_steps=tol.max_steps)
        self._contexts[n] = context
        while len(self._contexts) > 4:
            self._contexts.pop(next(iter(self._contexts)))
        return context


class _SolverContext:
    """One CVODE instance and the batch its right-hand side currently reads."""

    def __init__(self, model, n: int, width: int) -> None:
        self.model = model
        self.n, self.width = n, width
        self.batch = None
        self.solver: CVODE | None = None

    def rhs(self, t: float, y: np.ndarray, yp: np.ndarray) -> None:
        m = self.model.width
        Y = y.reshape(self.n, self.width)
        out = yp.reshape(self.n, self.width)
        self.model.cvode_rhs(Y[:, :m], self.batch, out[:, :m], out[:, m:])
