"""``ros2``: the L-stable two-stage Rosenbrock method ROS2 for (nonlinear) heat scenes.

ROS2 (J. G. Verwer, E. J. Spee, J. G. Blom, W. Hundsdorfer, "A second-order
Rosenbrock method applied to photochemical dispersion problems", SIAM J. Sci.
Comput. 20(4), 1456-1480, 1999, Eq. 2.3), for the autonomous ``y' = f(y)``
(boundary data are constant over a coupling step), ``W = I - gamma h J``::

    W U_1 = h f(y_n),   W U_2 = h f(y_n + U_1) - 2 U_1,   gamma = 1 + 1/sqrt(2)
    y_{n+1} = y_n + 3/2 U_1 + 1/2 U_2,   embedded y_n + U_1: estimate (U_1 + U_2) / 2

(their ``k_i = U_i / h``). Checked here: for ``y' = lambda y`` it gives
``R(z) = (1 + (1 - 2 gamma) z + (gamma^2 - 2 gamma + 1/2) z^2) / (1 - gamma z)^2``, whose
``z^2`` coefficient vanishes for this gamma (L-stable, ``R(inf) = 0``); the Taylor
expansion of a step is ``y + h f + h^2 f' f / 2 + O(h^3)`` for *any* matrix in place
of ``J`` (order 2 as a W-method). One factorisation of the tridiagonal ``W`` per step
serves both stages (a Thomas sweep, without pivoting: ``W`` tends to I as h shrinks, so a
vanishing pivot gives a non-finite step, which is rejected).

The model is :mod:`~parscale.server.models.heat_nodemajor`, the heat model in the nodes
x particles layout, built by the scene's
:class:`~parscale.server.models.heat.HeatConduction` (its property laws and surface
terms). State: the node temperatures, or with a heat-capacity law the node enthalpy
densities ``rho H(T_i)`` (J/m^3) as CVODE uses. The heat that entered through the
surface is a quadrature component of the same method with its exact Jacobian row (the
column sums of ``J`` weighted by the node capacities), so the stored energy changes by
exactly the reported heat plus the source, to round-off. The stage temperature
``T(y_n + U_1)`` is its second-order Taylor expansion about ``T_n`` (error O(h^3) in the
stage, O(h^4) in the step; the energy identity holds for any stage temperature); the new
temperatures are solved from ``rho H(T) = y_{n+1}`` by Newton to ~1e-14 relative. The
Jacobian is the model's exact analytic one.

The whole coupling step of each particle (Jacobian, factorisation, stages, error test,
step control) is one compiled loop over the particles,
:func:`~parscale.server.integrators.ros2_kernels.ros2_step`: the particles side by side
in SIMD lanes, each lane taking its own steps, parallel over chunks on numba's threads;
each particle is computed by the same elementwise operations whatever its lane or
neighbours, so results do not depend on the order, the batch or the thread count.

Step control per particle, as in :mod:`~parscale.server.integrators.rosenbrock`:
every particle starts the coupling step with one step of ``dt``, whose error is
first predicted from its first stage (exact for affine ``f``, one more solve): a
particle whose prediction exceeds 1 takes ``dt / k`` instead, from the same first
stage, without a rejected attempt. No memory between calls (rows move), so a
restored run continues bit for bit. One whose RMS error (against ``rtol |T_n| +
atol``) exceeds 1 takes substeps of its own while the others are done; a step
with a non-finite value or T <= 0 is rejected and retried 4x smaller; a particle
whose step falls below ``MIN_STEP_FRACTION dt`` (or that needs more than
``max_steps``) fails alone.
"""

from __future__ import annotations

import math

import numpy as np
from parscale.server.integrators import ros2_kernels as kernels
from parscale.server.integrators.base import BatchIntegrator, Diagnostic, StepContext, StepResult
from parscale.server.integrators.ros2_dense import DenseRos2
from parscale.server.models.heat import Boundary, HeatConduction
from parscale.server.models.heat_nodemajor import NodeMajorBatch
from parscale.server.models.material import PropertyLaw, table_points

GAMMA = kernels.GAMMA
#: The predicted error norm above which a particle does not attempt the full coupling
#: step (see :func:`~parscale.server.integrators.ros2_kernels.ros2_step`).
PREDICT_LIMIT = 1.0
#: A particle fails when its step falls below this fraction of the coupling step.
MIN_STEP_FRACTION = kernels.MIN_STEP_FRACTION


def law_operands(law: PropertyLaw | None, scale: float = 1.0) -> tuple:
    """A law as the kernel takes it: ``(kind, coefficients, T points, values)``, scaled."""
    empty = np.zeros(1)
    if law is None:
        return kernels.NO_LAW, empty, empty, empty
    if law.kind == "polynomial":
        return kernels.POLYNOMIAL, scale * np.asarray(law.coefficients, float), empty, empty
    return kernels.TABLE, empty, np.asarray(law.T, float), scale * np.asarray(law.values, float)


class Ros2Integrator(BatchIntegrator):
    """ROS2 with per-particle adaptive steps for heat scenes, compiled per particle."""

    name = "ros2"
    models = frozenset({"heat"})

    def __init__(self, model: HeatConduction, solver) -> None:
        if not isinstance(model, HeatConduction):
            raise TypeError("ros2 integrates the heat-conduction model only")
        super().__init__(model, solver)
        self.m = model.n_nodes
        #: the heat model in the nodes x particles layout (its constants, and the
        #: reference form of the right-hand side and Jacobian)
        self.heat = model.node_major()
        dense = getattr(self.heat, "dense", False)
        self._model_operands = None if dense else self._operands()
        #: the spectral grid's dense W: the numpy path (no compiled kernel yet)
        self._dense = DenseRos2(model, solver) if dense else None
        self._work: dict[str, np.ndarray] = {}

    def _operands(self) -> tuple:
        """The model's constants as :func:`~.ros2_kernels.ros2_step` takes them."""
        heat, model = self.heat, self.model
        lam = law_operands(model.conductivity_law)
        cp = law_operands(model.capacity_law, model.material.density)
        cp_points, cp_bound, cp_taylor = np.zeros(1), 0.0, np.zeros((1, 1))
        if cp[0] == kernels.POLYNOMIAL:  # row k: (rho c_p)^(k) / (k + 1)!
            c = cp[1]
            cp_taylor = np.zeros((c.size, c.size))
            d = c
            for k in range(c.size):
                cp_taylor[k, : d.size] = d / math.factorial(k + 1)
                d = np.polynomial.polynomial.polyder(d) if d.size > 1 else np.zeros(1)
        if cp[0] == kernels.TABLE:
            Tp, v = cp[2], cp[3]
            cp_points = table_points(Tp, v)
            slopes = np.abs(np.diff(v) / np.diff(Tp)) if Tp.size > 1 else np.zeros(1)
            cp_bound = float(slopes.max() / (2.0 * v.min()))
        return (
            np.ascontiguousarray(heat.alpha[:, 0]),
            np.ascontiguousarray(heat.beta[:, 0]),
            float(heat.lam2),
            bool(model.dirichlet),
            *lam,
            *cp,
            cp_points,
            cp_bound,
            cp_taylor,
        )

    # -- the heat model's evaluations (the reference form, for checks) ------------------------
    def prepare(self, radius: np.ndarray, bc: Boundary) -> NodeMajorBatch:
        """Per-particle constants of one coupling step (for :meth:`rhs`, :meth:`jacobian`)."""
        return self.heat.prepare(radius, bc)

    def _buffers(self, n: int) -> dict[str, np.ndarray]:
        """Work arrays (M or M - 1, n) of the node-major model (:meth:`rhs`, :meth:`jacobian`)."""
        m = self.m
        names = ("lam", "c", "d1", "ne", "q2", "tmp", "tmp2", "Tn", "yn", "sd1", "Wd")
        work = {name: np.empty((m, n)) for name in names}
        work.update({name: np.empty((m - 1, n)) for name in ("dT", "S", "F", "Wl", "Wu", "ftmp")})
        return work

    def rhs(self, T: np.ndarray, batch: NodeMajorBatch) -> tuple[np.ndarray, np.ndarray]:
        """``dy/dt`` (M, n) and the surface flow (W, (n,)) at temperatures ``T`` (M, n)."""
        return self.heat.rhs(T, batch, self._buffers(T.shape[1]))

    def jacobian(
        self, T: np.ndarray, batch: NodeMajorBatch
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The heat model's tridiagonal ``J = df/dy`` and ``dQ/dy`` (``NodeMajorHeat.jacobian``)."""
        return self.heat.jacobian(T, batch, self._buffers(T.shape[1]))

    # -- the coupling step -----------------------------------------------------------------------
    def particle_operands(self, radius: np.ndarray, bc: Boundary) -> tuple:
        """The per-particle operands of :func:`~.ros2_kernels.ros2_step` (arrays (n,))."""
        batch = self.heat.prepare(radius, bc)
        n = radius.size
        zeros = np.zeros(n)
        surface = batch.surface

        def array(x) -> np.ndarray:
            return zeros if x is None else np.ascontiguousarray(np.broadcast_to(x, (n,)), float)

        return (
            array(batch.inv_r2),
            array(batch.source),
            array(getattr(batch, "cs", None)),
            array(surface.q_const),
            array(surface.hA),
            array(surface.rad),
            array(getattr(batch, "q_scale", None)),
        )

    def _step(
        self, T: np.ndarray, radius: np.ndarray, bc: Boundary, dt: float, ctx: StepContext
    ) -> StepResult:
        if self._dense is not None:
            return self._dense._step(T, radius, bc, dt, ctx)
        n = T.shape[0]
        T = np.ascontiguousarray(T, float)
        out = np.empty_like(T)
        Q = np.empty(n)
        ok = np.empty(n, bool)
        stats = np.zeros((n, len(kernels.STATS)), np.int64)
        fail = np.zeros((n, len(kernels.FAIL)))
        control = (
            float(self.solver.rtol),
            float(self.solver.atol),
            int(self.solver.max_steps),
            float(dt),
            float(PREDICT_LIMIT),
        )
        kernels.ros2_step(
            T, out, self.particle_operands(radius, bc), self._model_operands, control, Q, ok,
            stats, fail,
        )  # fmt: skip
        totals = stats.sum(axis=0)
        counters = {name: int(v) for name, v in zip(kernels.STATS, totals, strict=True)}
        counters["iterations"] = int(stats[:, 0].max()) if n else 0  # steps of the slowest
        messages = []
        if not ok.all():
            for r in np.flatnonzero(~ok)[:10]:
                t, h, steps = fail[r]
                messages.append(
                    Diagnostic(
                        int(r),
                        f"ros2 found no acceptable step at t = {t:.6g} s of {dt:.6g} s "
                        f"(step {h:.3g} s after {int(steps)} steps)",
                    )
                )
        return StepResult(out, Q, ok, counters, messages, checked=True)
