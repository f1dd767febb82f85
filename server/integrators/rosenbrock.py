"""``rosenbrock``: L-stable Rosenbrock method RODAS4 with per-particle step control.

RODAS4 (Hairer & Wanner, Solving ODEs II, 2nd ed., Sec. IV.7; coefficients of their
``rodas.f``): six stages, order 4 with an embedded order-3 estimate, L-stable and
stiffly accurate, one factorisation of ``I - gamma h J`` per step. For the
autonomous system ``y' = f(y)`` (boundary data are constant over a coupling step)::

    (I/(gamma h) - J) U_i = f(Y_i) + sum_{j<i} C_ij U_j / h,    Y_i = y_n + sum_{j<i} a_ij U_j
    Y_6 = Y_5 + U_5,   y_{n+1} = Y_6 + U_6,   error estimate U_6

Every particle has its own step size, error test and accept/reject decision: the
batch loop takes one step for all particles still short of the end of the
coupling step, so a particle that ignites takes many small steps while the others
finish in a few and drop out — one stiff particle never forces its step size on
the batch, as one CVODE over the batch does. A step is also rejected (and the
step size cut by 4) if it produces a non-finite value, T <= 0 or a concentration
below ``-c_floor``, so what leaves the integrator is physical. Each particle's last
step size is remembered for the next coupling step.

Two paths, one method: in the scenes :func:`~.rodas4_kernels.unsupported` accepts
(constant thermal properties, flux surface, gas and solid species, Arrhenius orders >= 1,
no grain model; :attr:`RosenbrockIntegrator.compiled`), the whole coupling step of every
particle is one compiled loop, :func:`~.rodas4_kernels.rodas4_step`; the other scenes take
the numpy path below, batched over the particles still stepping.

The quadratures (heat and moles that crossed the surface, reaction heat) are
integrated as extra components of the same method with their exact Jacobian
rows, so conservation holds to round-off. ``J`` is block tridiagonal; see
:mod:`~parscale.server.integrators.block_tridiagonal`.
"""

from __future__ import annotations

import numpy as np
from parscale.server.integrators import rodas4_kernels as kernels
from parscale.server.integrators.base import (
    BatchIntegrator,
    Diagnostic,
    StepContext,
    StepResult,
)
from parscale.server.integrators.block_tridiagonal import Workspace, factor

#: RODAS4's coefficients and step control, defined once in the compiled loop.
GAMMA, A_COEF, C_COEF = kernels.GAMMA, kernels.A_COEF, kernels.C_COEF
GROW, SHRINK, SAFETY, EXPONENT = kernels.GROW, kernels.SHRINK, kernels.SAFETY, kernels.EXPONENT
#: A particle fails when its step falls below this fraction of the coupling step.
MIN_STEP_FRACTION = kernels.MIN_STEP_FRACTION
#: Per stage i >= 2, the rows multiplying the stacked increments U_1..U_{i-1}: a_ij
#: (stages 2-5) and gamma C_ij.
STAGE = {
    i: np.array(([A_COEF[i]] if i <= 5 else []) + [[GAMMA * c for c in C_COEF[i]]])
    for i in range(2, 7)
}
#: z_{n+1} - z_n = sum(a_5j Uz_j) + Uz_5 + Uz_6, as weights of Uz_1..Uz_6.
A_COEF_5_Z = kernels.A_COEF_5_Z


def stuck(row, t: float, dt: float, h: float, steps) -> Diagnostic:
    """The diagnostic of a particle that found no acceptable step at ``t`` (s) of ``dt``."""
    return Diagnostic(
        int(row),
        f"no acceptable step at t = {t:.6g} s of {dt:.6g} s (step {h:.3g} s after "
        f"{int(steps)} steps)",
    )


#: Stage sums over at most this many increments are outer products, not a GEMM (numpy's
#: GEMM with an inner dimension of 1 or 2 is far slower than the outer products).
OUTER_MAX_TERMS = 2


def stage_sums(rows: np.ndarray, U: np.ndarray) -> np.ndarray:
    """``rows @ U`` for coefficient rows (r, k) and stacked increments U (k, size)."""
    k = rows.shape[1]
    if k > OUTER_MAX_TERMS:
        return rows @ U
    out = np.multiply.outer(rows[:, 0], U[0])
    for j in range(1, k):
        out += np.multiply.outer(rows[:, j], U[j])
    return out


class RosenbrockIntegrator(BatchIntegrator):
    """Batched RODAS4 with per-particle adaptive steps (reactive models)."""

    name = "rosenbrock"
    models = frozenset({"porous"})

    def __init__(self, model, solver) -> None:
        super().__init__(model, solver)
        self._layouts: dict = {}  # band index arrays per batch shape
        self._work = Workspace()  # stage increments and factorisation scratch
        #: why the scene takes the numpy path (None: the compiled one)
        self.numpy_reason = kernels.unsupported(model)
        self._model_operands = kernels.model_operands(model) if self.numpy_reason is None else None

    @property
    def compiled(self) -> bool:
        """Whether this scene's steps run in the compiled loop (:mod:`.rodas4_kernels`)."""
        return self._model_operands is not None

    def _step(
        self, Y: np.ndarray, radius: np.ndarray, bc, dt: float, ctx: StepContext
    ) -> StepResult:
        if self._model_operands is not None:
            return self._compiled_step(Y, radius, bc, dt, ctx)
        return self._numpy_step(Y, radius, bc, dt, ctx)

    def _compiled_step(
        self, Y: np.ndarray, radius: np.ndarray, bc, dt: float, ctx: StepContext
    ) -> StepResult:
        """The coupling step in :func:`~.rodas4_kernels.rodas4_step`."""
        model, step_hint = self.model, ctx.step_hint
        n, m, v, nq = Y.shape[0], model.n_nodes, model.n_vars, model.n_quad
        y = np.ascontiguousarray(Y, float).reshape(n, m, v)
        batch = model.prepare(radius, bc, model.start_temperature(Y, ctx.T_fixed))
        h = np.full(n, float(dt))
        if step_hint is not None:
            h = np.where(step_hint > 0, np.minimum(step_hint, dt), dt)
        out = np.empty_like(y)
        z = np.empty((n, nq))
        ok = np.empty(n, bool)
        stats = np.zeros((n, len(kernels.STATS)), np.int64)
        fail = np.zeros((n, len(kernels.FAIL)))
        control = (
            float(self.solver.rtol),
            np.ascontiguousarray(model.absolute_tolerance(self.solver).reshape(m, v)),
            float(model.c_floor),
            int(self.solver.max_steps),
            float(dt),
        )
        kernels.rodas4_step(
            y, out, z, h, kernels.particle_operands(batch, n), self._model_operands, control,
            ok, stats, fail,
        )  # fmt: skip
        steps, rejected = (int(x) for x in stats.sum(axis=0))
        counters = {
            "steps": steps,
            "rejected": rejected,
            "rhs": 6 * steps,
            "jac": steps,
            "iterations": int(stats[:, 0].max()),
        }
        messages = [
            stuck(r, fail[r, 0], dt, fail[r, 1], fail[r, 2]) for r in np.flatnonzero(~ok)[:10]
        ]
        if step_hint is not None:
            step_hint[ok] = h[ok]
        return StepResult(
            out.reshape(n, m * v), z[:, 0] / dt, ok, counters, messages, extra=z[:, 1:] / dt,
            checked=True,
        )  # fmt: skip

    def _numpy_step(
        self, Y: np.ndarray, radius: np.ndarray, bc, dt: float, ctx: StepContext
    ) -> StepResult:
        """The coupling step in numpy, batched over the particles (scenes the kernel lacks)."""
        model, T_fixed, step_hint = self.model, ctx.T_fixed, ctx.step_hint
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
            # -- one RODAS4 step for every active particle ------------------------------
            D, L, U_, Gq = model.jacobian(yb, sub)
            lu = factor(D, L, U_, GAMMA * hb, self._layouts, self._work)
            y_new, z_new, err = self._rodas4(yb, sub, hb, lu, Gq)
            with np.errstate(all="ignore"):
                scale = atol + rtol * np.maximum(np.abs(yb), np.abs(y_new))
                norm = np.sqrt(np.mean((err / scale) ** 2, axis=(1, 2)))
            valid = lu.ok & model.valid_rows(y_new) & np.isfinite(norm)  # after the solves
            accept = valid & (norm <= 1.0)
            # -- bookkeeping per particle ----------------------------------------------
            idx = np.arange(n)[rows]
            acc = idx[accept]
            y[acc] = y_new[accept]
            z[acc] += z_new[accept]
            t[acc] += hb[accept]
            with np.errstate(divide="ignore"):
                grow = np.where(
                    valid,
                    np.clip(SAFETY * np.maximum(norm, 1e-10) ** -EXPONENT, SHRINK, GROW),
                    0.25,
                )
            h_next = hb * grow
            h_next = np.where(accept & clipped, np.maximum(h_next, h[rows]), h_next)
            h[rows] = h_next
            steps[rows] += 1
            counters["steps"] += hb.size
            counters["rejected"] += int(hb.size - accept.sum())
            counters["rhs"] += 6 * hb.size
            counters["jac"] += hb.size
            counters["iterations"] += 1
            done = dt - t[rows] <= 1e-12 * dt
            t[idx[done]] = dt
            out_of_steps = ~done & (
                (h_next < MIN_STEP_FRACTION * dt) | (steps[rows] >= self.solver.max_steps)
            )
            for r in idx[out_of_steps][:10]:
                messages.append(stuck(r, t[r], dt, h[r], steps[r]))
            failed[idx[out_of_steps]] = True
            active = idx[~done & ~out_of_steps]
        if step_hint is not None:
            step_hint[~failed] = h[~failed]
        return StepResult(
            y.reshape(n, m * v), z[:, 0] / dt, ~failed, counters, messages, extra=z[:, 1:] / dt
        )

    def _rodas4(self, y, batch, h, lu, Gq):
        """One RODAS4 step of size ``h`` (n,) from ``y`` (n, M, V).

        Returns the new state, the quadrature increments (n, n_quad) and the error
        estimate (n, M, V). Stage values may be unphysical; only the result is checked.

        The stage sums are one small product each over the stacked increments
        (:func:`stage_sums` of ``STAGE``: ``a_ij`` and ``gamma C_ij``), and the solve takes
        ``gamma h f + gamma sum C_ij U_j``, i.e. ``gamma h`` times the stage equation's
        right-hand side (the solve is linear).
        """
        model = self.model
        n = y.shape[0]
        width = y[0].size
        gh = GAMMA * h
        U = self._work.get("U", (6, n, width))  # stage increments, flattened per particle
        Uz = self._work.get("Uz", (6, n, model.n_quad))
        flat = y.reshape(n, width)
        Y = y
        with np.errstate(all="ignore"):
            for i in range(1, 7):
                if i > 1:
                    # rows: a_ij (stages 2-5), gamma C_ij; one pass over the increments
                    sums = stage_sums(STAGE[i], U[: i - 1].reshape(i - 1, n * width))
                    if i <= 5:
                        Y = (sums[0].reshape(n, width) + flat).reshape(y.shape)
                    else:
                        Y = Y + U[4].reshape(y.shape)  # Y_6 = Y_5 + U_5
                f, g = model.rhs(Y, batch)
                f = f.reshape(n, width)
                f *= gh[:, None]
                g *= gh[:, None]
                if i > 1:
                    f += sums[-1].reshape(n, width)
                    g += stage_sums(STAGE[i][-1:], Uz[: i - 1].reshape(i - 1, -1)).reshape(g.shape)
                u_i = lu.solve(f.reshape(y.shape), out=U[i - 1].reshape(y.shape))
                Uz[i - 1] = g
                Uz[i - 1] += gh[:, None] * Gq.directional(u_i)
        # Y_6 = y + sum(a_5j U_j) + U_5 and y_{n+1} = Y_6 + U_6; the same for the quadratures
        z_new = np.tensordot(A_COEF_5_Z, Uz, axes=1)
        err = U[5].reshape(y.shape)
        return Y + err, z_new, err
