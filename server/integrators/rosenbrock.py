"""``rosenbrock``: L-stable two-stage Rosenbrock method with per-particle step control.

ROS2 (Verwer, Spee, Blom, Hundsdorfer 1999, SIAM J. Sci. Comput. 20), with
``gamma = 1 + 1/sqrt(2)``::

    (I - gamma h J) k1 = f(y_n)
    (I - gamma h J) k2 = f(y_n + h k1) - 2 k1
    y_{n+1} = y_n + h (3/2 k1 + 1/2 k2)          error estimate  h/2 (k1 + k2)

(the estimate filtered through ``(I - gamma h J)^-1``, so that stiff modes in
equilibrium do not hold the step size down),

second order (also for an approximate J) and L-stable, one factorisation per
step. Every particle has its own step size, error test and accept/reject
decision: the batch loop takes one step for all particles still short of the
end of the coupling step, so a particle that ignites takes many small steps
while the others finish in one or two and drop out — one stiff particle never
forces its step size on the batch, as one CVODE over the batch does. A step is
also rejected (and the step size cut by 4) if it produces a non-finite value,
T <= 0 or a concentration below ``-c_floor``, so what leaves the integrator is
physical. Each particle's last step size is remembered for the next coupling step.

The quadratures (heat and moles that crossed the surface, reaction heat) are
integrated as extra components of the same method with their exact Jacobian
rows, so conservation holds to round-off. ``J`` is block tridiagonal; see
:mod:`~parscale.server.integrators.block_tridiagonal`.
"""

from __future__ import annotations

import numpy as np
from parscale.server.integrators.base import BatchIntegrator, StepResult
from parscale.server.integrators.block_tridiagonal import factor

GAMMA = 1.0 + 1.0 / np.sqrt(2.0)
#: Step-size change limits per step, and the safety factor.
GROW, SHRINK, SAFETY = 5.0, 0.2, 0.9
#: A particle fails when its step falls below this fraction of the coupling step.
MIN_STEP_FRACTION = 1e-12


class RosenbrockIntegrator(BatchIntegrator):
    """Batched ROS2 with per-particle adaptive steps (reactive models)."""

    name = "rosenbrock"

    def __init__(self, model, solver) -> None:
        super().__init__(model, solver)
        self._layouts: dict = {}     # band index arrays per batch shape

    def _step(self, Y: np.ndarray, radius: np.ndarray, bc, dt: float, *, T_fixed=None,
              step_hint=None) -> StepResult:
        model = self.model
        n, m, v, nq = Y.shape[0], model.n_nodes, model.n_vars, model.n_quad
        y = Y.reshape(n, m, v).copy()
        batch = model.prepare(radius, bc, model.start_temperature(Y, T_fixed))
        atol = model.absolute_tolerance(self.solver).reshape(m, v)
        rtol = self.solver.rtol
        z = np.zeros((n, nq))
        t = np.zeros(n)
        h = np.full(n, dt)
        if step_hint is not None:
            h = np.where(step_hint > 0, np.minimum(step_hint, dt), dt)
        steps = np.zeros(n, np.int64)
        failed = np.zeros(n, bool)
        counters = {"steps": 0, "rejected": 0, "rhs": 0, "jac": 0, "iterations": 0}
        messages: list[str] = []
        active = np.arange(n)
        while active.size:
            full = active.size == n
            rows = slice(None) if full else active
            yb = y if full else y[active]
            sub = batch if full else batch.take(active)
            remaining = dt - t[rows]
            hb = np.minimum(h[rows], remaining)
            clipped = hb < h[rows]
            # -- one ROS2 step for every active particle ------------------------------
            f0, g0 = model.rhs(yb, sub)
            D, L, U, Gq = model.jacobian(yb, sub)
            lu = factor(D, L, U, GAMMA * hb, self._layouts)
            gh = (GAMMA * hb)[:, None]
            k1 = lu.solve(f0)
            k1z = g0 + gh * _directional(Gq, k1)
            with np.errstate(all="ignore"):
                f1, g1 = model.rhs(yb + hb[:, None, None] * k1, sub)
            k2 = lu.solve(f1 - 2.0 * k1)
            k2z = g1 - 2.0 * k1z + gh * _directional(Gq, k2)
            with np.errstate(all="ignore"):
                y_new = yb + hb[:, None, None] * (1.5 * k1 + 0.5 * k2)
                # the embedded estimate h/2 (k1 + k2) does not vanish for stiff modes
                # (it tends to 0.41 of their amplitude); filtering it through
                # (I - gamma h J)^-1 damps those by 1/(gamma h |lambda|) and leaves the
                # smooth components as they are (Shampine's filter, as in Radau codes)
                err = lu.solve((0.5 * hb)[:, None, None] * (k1 + k2))
                scale = atol + rtol * np.maximum(np.abs(yb), np.abs(y_new))
                norm = np.sqrt(np.mean((err / scale) ** 2, axis=(1, 2)))
            valid = lu.ok & model.valid_rows(y_new) & np.isfinite(norm)   # after the solves
            accept = valid & (norm <= 1.0)
            # -- bookkeeping per particle ----------------------------------------------
            idx = np.arange(n)[rows]
            acc = idx[accept]
            y[acc] = y_new[accept]
            z[acc] += (hb[:, None] * (1.5 * k1z + 0.5 * k2z))[accept]
            t[acc] += hb[accept]
            with np.errstate(divide="ignore"):
                grow = np.where(valid, np.clip(SAFETY / np.sqrt(np.maximum(norm, 1e-10)),
                                                 SHRINK, GROW), 0.25)
            h_next = hb * grow
            h_next = np.where(accept & clipped, np.maximum(h_next, h[rows]), h_next)
            h[rows] = h_next
            steps[rows] += 1
            counters["steps"] += hb.size
            counters["rejected"] += int(hb.size - accept.sum())
            counters["rhs"] += 2 * hb.size
            counters["jac"] += hb.size
            counters["iterations"] += 1
            done = dt - t[rows] <= 1e-12 * dt
            t[idx[done]] = dt
            stuck = ~done & ((h_next < MIN_STEP_FRACTION * dt)
                             | (steps[rows] >= self.solver.max_steps))
            for r in idx[stuck][:10]:
                messages.append(f"row {int(r)}: no acceptable step at t = {t[r]:.6g} s "
                                f"of {dt:.6g} s (step {h[r]:.3g} s after {int(steps[r])} steps)")
            failed[idx[stuck]] = True
            active = idx[~done & ~stuck]
        if step_hint is not None:
            step_hint[~failed] = h[~failed]
        return StepResult(y.reshape(n, m * v), z[:, 0] / dt, ~failed, counters, messages,
                          extra=z[:, 1:] / dt)


def _directional(G: np.ndarray, k: np.ndarray) -> np.ndarray:
    """``sum_{m, v} G[n, m, v, q] k[n, m, v]``: the quadratures' change along ``k``, (n, q)."""
    n = k.shape[0]
    return np.einsum("ni,niq->nq", k.reshape(n, -1), G.reshape(n, k[0].size, -1))
