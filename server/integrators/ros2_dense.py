"""``ros2`` on the spectral grid: the batched numpy ROS2 with a dense ``W`` per particle.

The finite-volume grid's ``ros2`` is the compiled per-particle loop
(:mod:`~parscale.server.integrators.ros2_kernels`); the spectral grid's dense ``W``
(:class:`~parscale.server.models.heat_spectral.SpectralNodeMajorHeat`) has no compiled
kernel yet and is stepped here, by the numpy implementation ``ros2`` had before
(nodes x particles, vectorised over the particles). Its scheme (the same method and step
control as the compiled one) follows.

``ros2``: the L-stable two-stage Rosenbrock method ROS2 for (nonlinear) heat scenes.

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
serves both stages (:mod:`~parscale.server.integrators.tridiagonal`: a Thomas sweep over
the M nodes vectorised over the particles, or LAPACK for a few particles).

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

import numpy as np
from parscale.server.integrators import tridiagonal
from parscale.server.integrators.base import BatchIntegrator, Diagnostic, StepContext, StepResult
from parscale.server.integrators.dense import DenseInverse

# the method and its step control (one definition: the compiled loop's)
from parscale.server.integrators.ros2_kernels import (
    EXPONENT,
    GAMMA,
    GROW,
    MAX_SPLIT,
    MIN_STEP_FRACTION,
    PREDICT_FACTOR,
    PROXY_LIMIT,
    SAFETY,
    SHRINK,
)
from parscale.server.models.heat import Boundary, HeatConduction
from parscale.server.models.heat_nodemajor import NodeMajorBatch

#: The predicted error norm above which a particle does not attempt the full coupling step.
PREDICT_LIMIT = 1.0
#: Particles per block: the batch is stepped in blocks of this size (one block up to
#: 1.5 CHUNK) whose working set stays in the cache; ``bench/bench_nonlinear.py`` at
#: N = 1e4 measures the choice (flat from 2048 to 8192).
CHUNK = 2048


class DenseRos2(BatchIntegrator):
    """Batched ROS2 with per-particle adaptive steps, for the spectral grid's dense W."""

    name = "ros2"
    models = frozenset({"heat"})

    def __init__(self, model: HeatConduction, solver) -> None:
        if not isinstance(model, HeatConduction):
            raise TypeError("ros2 integrates the heat-conduction model only")
        super().__init__(model, solver)
        self.m = model.n_nodes
        #: the heat model in the nodes x particles layout
        self.heat = model.node_major()
        self._work: dict[str, tuple] = {}

    # -- buffers -------------------------------------------------------------------------
    def _buffers(self, n: int, pool: str = "full") -> dict[str, np.ndarray]:
        """Work arrays (M or M - 1, n), contiguous, over the start of a pool's buffers.

        The pools (``"full"``: a chunk, ``"sub"``: subsets of it) never alias and are kept
        between calls, so that steps do not touch freshly mapped memory.
        """
        cap, flat, work = self._work.get(pool, (0, None, None))
        if cap < n:
            m = self.m
            names = (
                "lam",
                "c",
                "d1",
                "ne",
                "q2",
                "U1",
                "U2",
                "T2",
                "Wd",
                "inv",
                "tmp",
                "tmp2",
                "Tn",
                "yn",
                "y",
                "Tt",
                "sd1",
                "hf",
                "Tb",
                "iw",
            )
            face = ("dT", "S", "F", "Wl", "Wu", "mult", "ftmp")
            flat = {name: (m, np.empty(m * n)) for name in names}
            flat.update({name: (m - 1, np.empty((m - 1) * n)) for name in face})
            cap, work = n, None
        if work is None or work["Tt"].shape[1] != n:
            work = {name: buf[: rows * n].reshape(rows, n) for name, (rows, buf) in flat.items()}
        self._work[pool] = (cap, flat, work)
        return work

    # -- the heat model's evaluations, in this integrator's buffers ----------------------------
    def prepare(self, radius: np.ndarray, bc: Boundary) -> NodeMajorBatch:
        """Per-particle constants of one coupling step (for :meth:`rhs`, :meth:`jacobian`)."""
        return self.heat.prepare(radius, bc)

    def rhs(self, T: np.ndarray, batch: NodeMajorBatch) -> tuple[np.ndarray, np.ndarray]:
        """``dy/dt`` (M, n) and the surface flow (W, (n,)) at temperatures ``T`` (M, n)."""
        return self.heat.rhs(T, batch, self._buffers(T.shape[1]))

    def jacobian(
        self, T: np.ndarray, batch: NodeMajorBatch
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The heat model's tridiagonal ``J = df/dy`` and ``dQ/dy`` (``NodeMajorHeat.jacobian``)."""
        return self.heat.jacobian(T, batch, self._buffers(T.shape[1]))

    # -- linear algebra ------------------------------------------------------------------------
    def _factor(self, Wd: np.ndarray, Wl: np.ndarray | None, Wu: np.ndarray, w: dict) -> None:
        """Factorise W into ``w["lu"]``: tridiagonal (M, n), or dense (n, M, M).

        Tridiagonal: :func:`tridiagonal.factor`; dense when ``Wl`` is None (the spectral
        grid): :class:`~parscale.server.integrators.dense.DenseInverse`.
        """
        if Wl is None:
            w["lu"] = DenseInverse(Wd)
            return
        w["lu"] = tridiagonal.factor(Wd, Wl, Wu, (w["inv"], w["mult"], w["tmp2"][0]))

    @staticmethod
    def _gain(grad: np.ndarray, U: np.ndarray, node: int | slice) -> np.ndarray:
        """``dQ/dy . U`` (n,): the surface flow's change for the state change ``U`` (M, n).

        ``grad`` is the gradient at ``node``: one node (n,), or every node (M, n).
        """
        if isinstance(node, slice):
            return np.einsum("ij,ij->j", grad, U[node])
        return grad * U[node]

    @staticmethod
    def _solve(r: np.ndarray, w: dict, out: np.ndarray | None = None) -> np.ndarray:
        """Solve ``W x = r`` (r: (M, n)) into ``out`` (default: in place) with :meth:`_factor`."""
        return w["lu"].solve(r, out)

    # -- one ROS2 step -----------------------------------------------------------------------------
    def _stage1(self, T: np.ndarray, batch: NodeMajorBatch, h: np.ndarray, w: dict, counters: dict):
        """First stage of a step of size ``h`` (n,) from temperatures ``T`` (M, n).

        Factorises ``W`` (kept in ``w["Wd"]``, ``w["Wl"]``, ``w["Wu"]``), solves ``U_1``
        (in ``w["U1"]``) from ``h f(y_n)`` (kept in ``w["hf"]``; for :meth:`_predict`,
        :meth:`_shorten`). Also evaluates the heat-capacity law at
        ``T`` (``w["d1"]``, ``w["ne"]``, the Taylor coefficients). Returns the surface
        heat of the stage ``z_1`` (J, (n,)), ``dQ/dy`` at the surface node (W per unit
        of y, (n,)), that node's index and the surface flow at ``T`` (W, (n,)).
        """
        hs = h * batch.inv_r2
        heat = self.heat
        F = heat.flows(T, w)
        col = heat.column_scale(T, -GAMMA * hs, w)
        U1 = w["U1"]
        hf, q1 = heat.h_rhs(T, F, batch, h, hs, w, w["hf"])
        Wd, Wl, Wu, grad, node = heat.assemble(T, batch, w, col, identity=True)
        if heat.cp_law is not None:
            grad = grad * w["d1"][node]  # dQ/dy
        self._factor(Wd, Wl, Wu, w)
        self._solve(hf, w, out=U1)
        z1 = h * q1 + GAMMA * h * self._gain(grad, U1, node)
        counters["rhs"] += h.size
        counters["jac"] += h.size
        if np.ndim(grad) == 0:
            grad = np.full(h.shape, grad)
        return z1, grad, node, q1

    def _predict(self, T: np.ndarray, w: dict) -> np.ndarray:
        """Predicted error norm (n,) of the step whose first stage :meth:`_stage1` left in ``w``.

        For an affine ``f`` the estimate is exactly ``(1 - 2 gamma) / (2 gamma)
        W^-1 (U_1 - h f(y_n))`` (``h J = (I - W) / gamma``), one more solve instead of
        the second stage; for the nonlinear scenes it differs by the stage's curvature
        terms. Uses ``w["U2"]``.
        """
        P = np.subtract(w["U1"], w["hf"], out=w["U2"])
        iw = self._weights(T, w)
        # without W^-1 (which damps, so this is larger as a rule): if even that is small,
        # no particle is late and the solve is skipped
        proxy = self._norm(np.multiply(P, iw, out=w["tmp"]), 1.0)
        proxy *= abs(PREDICT_FACTOR)
        if np.fmax.reduce(proxy) <= PROXY_LIMIT:
            w["predicted"] = proxy
            return proxy
        self._solve(P, w)
        predicted = self._norm(P, iw)
        predicted *= abs(PREDICT_FACTOR)
        w["predicted"] = predicted
        return predicted

    def _weights(self, T: np.ndarray, w: dict) -> np.ndarray:
        """``dT/dy / (rtol T + atol)`` (M, n, 1/state units) into ``w["iw"]``.

        It turns a state error into its weighted size; needs :meth:`_stage1` at ``T``
        first (which leaves ``dT/dy``).
        """
        iw = np.multiply(T, self.solver.rtol, out=w["iw"])  # T > 0: |T| = T
        iw += self.solver.atol
        return np.divide(w["d1"] if self.heat.cp_law is not None else 1.0, iw, out=iw)

    def _norm(self, err: np.ndarray, iw: np.ndarray | float) -> np.ndarray:
        """RMS over the nodes of ``err iw`` (n,), ``err`` a state error (M, n), overwritten."""
        if not isinstance(iw, float):
            err *= iw
        return np.sqrt(np.einsum("ij,ij->j", err, err) / err.shape[0])

    def _shorten(
        self,
        late: np.ndarray,
        dt: float,
        q1: np.ndarray,
        grad: np.ndarray,
        node: int,
        run: _Run,
        w: dict,
        counters: dict,
    ) -> np.ndarray:
        """Redo :meth:`_stage1` with ``h = dt / k`` for the ``late`` columns (n,) bool.

        ``k`` is the fewest equal substeps with a predicted error norm within
        ``SAFETY^2 PREDICT_LIMIT`` (the norm goes as ``h^2``; at most :data:`MAX_SPLIT`),
        ``w["predicted"]`` the prediction. Everything but the factorisation carries over
        (kept by :meth:`_stage1`): ``W(h) = I + h / dt (W(dt) - I)``, ``h f`` is
        proportional to ``h``. The other columns get back exactly the same factorisation
        and ``U_1``.
        Sets ``run.h``; returns the stage's surface heat ``z_1`` (J, (n,)).
        """
        predicted = w["predicted"]
        k = np.ceil(np.sqrt(predicted[late] / PREDICT_LIMIT) / SAFETY)
        ratio = np.ones_like(predicted)
        ratio[late] = 1.0 / np.minimum(k, MAX_SPLIT)
        counters["predicted"] += int(late.sum())
        counters["jac"] += int(late.sum())
        U1 = w["U1"]
        if getattr(self.heat, "dense", False):
            Wd, Wl, Wu = w["W"], None, None
            eye = self.heat.identity
            Wd[late] = eye + ratio[late, None, None] * (Wd[late] - eye)
        else:
            Wd, Wl, Wu = w["Wd"], w["Wl"], w["Wu"]
            new = np.subtract(Wd, 1.0, out=w["tmp"])
            new *= ratio
            new += 1.0
            np.copyto(Wd, new, where=late)
            Wl *= ratio
            Wu *= ratio
        np.multiply(w["hf"], ratio, out=U1)
        self._factor(Wd, Wl, Wu, w)
        self._solve(U1, w)
        h = run.h
        h *= ratio
        return h * q1 + GAMMA * h * self._gain(grad, U1, node)

    def _stage2(
        self,
        T: np.ndarray,
        y: np.ndarray | None,
        batch: NodeMajorBatch,
        h: np.ndarray,
        z1: np.ndarray,
        grad: np.ndarray,
        node: int,
        w: dict,
        counters: dict,
    ):
        """Second stage and the step's result, after :meth:`_stage1` (state in ``w``).

        ``y`` is the state ``rho H(T)`` for a table heat-capacity law (else unused).
        Returns the new temperatures (a buffer of ``w``), the state change (M, n), the
        surface heat of the step (J, (n,)) and the error estimate (M, n, state units).
        """
        hs = h * batch.inv_r2
        gh = GAMMA * h
        heat = self.heat
        U1 = w["U1"]
        T2 = heat.stage_temperature(T, U1, w, w["T2"])
        F2 = heat.flows(T2, w)
        U2 = w["U2"]
        hf2, q2_ = heat.h_rhs(T2, F2, batch, h, hs, w, U2)
        hf2 -= U1
        hf2 -= U1
        self._solve(hf2, w)
        z2 = h * q2_ - 2.0 * z1 + gh * self._gain(grad, U2, node)
        dz = 1.5 * z1 + 0.5 * z2
        # error (U1 + U2) / 2 (in U2) and the change 3/2 U1 + 1/2 U2 = U1 + error (in U1)
        err = U2
        err += U1
        err *= 0.5
        dy = U1
        dy += err
        counters["rhs"] += h.size
        return heat.new_temperature(T, y, dy, w), dy, dz, err

    def _ros2(
        self,
        T: np.ndarray,
        y: np.ndarray | None,
        batch: NodeMajorBatch,
        h: np.ndarray,
        w: dict,
        counters: dict,
    ):
        """One step of size ``h`` (n,) from ``T`` (M, n): :meth:`_stage1`, :meth:`_stage2`."""
        z1, grad, node, _ = self._stage1(T, batch, h, w, counters)
        return self._stage2(T, y, batch, h, z1, grad, node, w, counters)

    # -- the coupling step -----------------------------------------------------------------------
    def _step(
        self, T: np.ndarray, radius: np.ndarray, bc: Boundary, dt: float, ctx: StepContext
    ) -> StepResult:
        n = T.shape[0]
        Q = np.empty(n)
        ok = np.empty(n, bool)
        counters = {"steps": 0, "rejected": 0, "predicted": 0, "rhs": 0, "jac": 0, "iterations": 0}
        messages: list[str] = []
        out = np.empty_like(T)
        batch = self.heat.prepare(radius, bc)
        # chunks that keep the working set in the cache (a loop over a few blocks)
        size = n if n <= CHUNK + CHUNK // 2 else CHUNK
        for start in range(0, n, size):
            rows = slice(start, min(start + size, n))
            sub = batch if size == n else batch.take(rows)
            out[rows], Q[rows], ok[rows] = self._advance(
                T[rows], sub, dt, counters, messages, start
            )
        return StepResult(out, Q, ok, counters, messages, checked=True)

    def _advance(
        self,
        T: np.ndarray,
        batch: NodeMajorBatch,
        dt: float,
        counters: dict,
        messages: list,
        offset: int,
    ):
        """Advance one chunk (T: (n, M)) by ``dt``; returns (T_new.T, Q_mean, ok).

        The first attempt (``h = dt`` for all) is predicted from its first stage
        (:meth:`_predict`): a particle whose predicted error norm exceeds
        :data:`PREDICT_LIMIT` does not finish it but starts with ``dt / k``, ``k`` the
        fewest equal substeps the prediction allows (counter ``predicted``), from the
        same first-stage work (:meth:`_rescaled`).
        """
        n = T.shape[0]
        w_full = self._buffers(n)
        Tt = w_full["Tt"]
        np.copyto(Tt, T.T)  # (M, n)
        table = self.heat.table
        y = self.heat.cp_law.integral(Tt, w_full["y"]) if table else None
        run = _Run(n, dt, Tt, y)
        # the first attempt, h = dt for all
        h = run.h
        with np.errstate(all="ignore"):
            z1, grad, node, q1 = self._stage1(Tt, batch, h, w_full, counters)
            late = self._predict(Tt, w_full) > PREDICT_LIMIT  # NaN: tried (and rejected)
            if late.any():
                z1 = self._shorten(late, dt, q1, grad, node, run, w_full, counters)
            T_new, dy, dz, err = self._stage2(Tt, y, batch, h, z1, grad, node, w_full, counters)
            norm = self._norm(err, w_full["iw"])
        valid = self.model.valid_rows(T_new.T) & np.isfinite(norm) & np.isfinite(dz)
        if not late.any() and valid.all() and (norm <= 1.0).all():
            counters["steps"] += n
            counters["iterations"] += 1
            return T_new.T, dz / dt, np.ones(n, bool)  # the common case: one step
        active = self._settle(
            run,
            run.rows,
            h.copy(),
            h.copy(),
            T_new,
            dy,
            dz,
            valid,
            norm,
            counters,
            messages,
            offset,
        )
        # the particles that need more steps, each with its own step size
        while active.size:
            w = self._buffers(active.size, "sub")
            Tb = np.take(Tt, active, axis=1, out=w["Tb"])
            yb = y[:, active] if table else None
            h_prev = run.h[active]
            hb = np.minimum(h_prev, dt - run.t[active])
            with np.errstate(all="ignore"):
                T_new, dy, dz, err = self._ros2(Tb, yb, batch.take(active), hb, w, counters)
                norm = self._norm(err, self._weights(Tb, w))
            valid = self.model.valid_rows(T_new.T) & np.isfinite(norm) & np.isfinite(dz)
            active = self._settle(
                run, active, hb, h_prev, T_new, dy, dz, valid, norm, counters, messages, offset
            )
        return Tt.T, run.z / dt, ~run.failed

    def _settle(
        self,
        run: _Run,
        idx: np.ndarray,
        hb: np.ndarray,
        h_prev: np.ndarray,
        T_new: np.ndarray,
        dy: np.ndarray,
        dz: np.ndarray,
        valid: np.ndarray,
        norm: np.ndarray,
        counters: dict,
        messages: list,
        offset: int,
    ) -> np.ndarray:
        """Accept or reject the steps ``hb`` of the rows ``idx``; the rows still going on.

        ``h_prev`` is the step size the rows had before ``hb`` was clipped to the end.
        """
        dt = run.dt
        accept = valid & (norm <= 1.0)
        every = accept.all()
        counters["steps"] += hb.size
        counters["iterations"] += 1
        counters["rejected"] += 0 if every else int(hb.size - np.count_nonzero(accept))
        with np.errstate(divide="ignore", invalid="ignore"):
            grow = np.maximum(norm, 1e-10)
            grow **= -EXPONENT
            grow *= SAFETY
            np.minimum(grow, GROW, out=grow)
            np.maximum(grow, SHRINK, out=grow)
        if not valid.all():
            grow[~valid] = 0.25
        h_next = np.multiply(hb, grow, out=grow)
        grown = accept & (hb < h_prev)  # clipped to the end: keep the longer step
        if grown.any():
            h_next[grown] = np.maximum(h_next[grown], h_prev[grown])
        at = slice(None) if idx is run.rows else idx  # every row: views, not gathers
        if every:
            run.Tt[:, at] = T_new
            if run.y is not None:
                run.y[:, at] += dy
            run.z[at] += dz
            run.t[at] += hb
        elif accept.any():
            acc = idx[accept]
            run.Tt[:, acc] = T_new[:, accept]
            if run.y is not None:
                run.y[:, acc] += dy[:, accept]
            run.z[acc] += dz[accept]
            run.t[acc] += hb[accept]
        run.h[at] = h_next
        steps = run.steps[at]
        steps += 1
        run.steps[at] = steps
        done = dt - run.t[at] <= 1e-12 * dt
        run.t[idx[done]] = dt
        stuck = ~done & ((h_next < MIN_STEP_FRACTION * dt) | (steps >= self.solver.max_steps))
        if stuck.any():
            for r in idx[stuck][:10]:
                messages.append(
                    Diagnostic(
                        int(r) + offset,
                        "ros2 found no acceptable step at "
                        f"t = {run.t[r]:.6g} s of {dt:.6g} s (step "
                        f"{run.h[r]:.3g} s after {int(run.steps[r])} "
                        "steps)",
                    )
                )
            run.failed[idx[stuck]] = True
            return idx[~done & ~stuck]
        return idx[~done]


class _Run:
    """Per-particle progress of one chunk through a coupling step (arrays of shape (n,))."""

    def __init__(self, n: int, dt: float, Tt: np.ndarray, y: np.ndarray | None) -> None:
        self.dt, self.Tt, self.y = dt, Tt, y
        self.rows = np.arange(n)
        self.z = np.zeros(n)  # surface heat so far, J
        self.t = np.zeros(n)  # time reached, s
        self.h = np.full(n, dt)  # next step size, s
        self.steps = np.zeros(n, np.int64)
        self.failed = np.zeros(n, bool)
