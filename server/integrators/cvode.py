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

Warm continuation: when a batch starts exactly where the previous step of the
same CVODE instance ended (the same state, bit for bit, and the same radii), the
integrator continues from its own history with the new boundary data instead of
re-initialising: BDF keeps its order and step size, so a coupling step costs one
or two internal steps instead of the dozen a restart at order one needs. The jump
in the right-hand side at the coupling time is handled by CVODE's error test like
any other rapid change (a step across it fails the test and is retried smaller).
Anything that changes the state from outside (a reset, a resize, a different set
of particles, a failed row put back, a checkpoint) makes the next step a cold
start. While the right-hand side stays the same from step to step (unchanged data),
CVODE is not stopped at the coupling times: it steps past them with its own step
size and interpolates back (its dense output, accurate to the tolerance), and a step
whose data then change starts cold. If the batch fails, it is retried cold, then
bisected so that only the particles that really fail are reported and the others
still advance.

Species scenes: a row CVODE cannot step to a physical state is stepped again by
``rosenbrock`` (:meth:`CvodeIntegrator.advance`). A liquid or a reactant that runs out at a
node makes BDF overshoot below zero by up to its error tolerance, far more than the
``-c_floor`` a state may reach; CVODE's remedy, inequality constraints, cannot be passed
through scikit-sundae (1.2 leaves its constraint vector uninitialised). Without the retry
such a particle was refused at every step and never advanced. Rosenbrock rejects every
step that leaves the physical range and retries it smaller; the report (its ``method``
still ``cvode``) counts the retried rows (``fallback``, also those the retry fails too) and
gives the particles rosenbrock advanced under its name in ``methods``.
"""

from __future__ import annotations

import numpy as np
from parscale.server.integrators.base import BatchIntegrator, Diagnostic, StepContext, StepResult
from parscale.server.integrators.common import SubBatches
from parscale.server.integrators.rosenbrock import RosenbrockIntegrator
from parscale.server.models.heat import Boundary
from sksundae.cvode import CVODE

#: A change of boundary data whose effect over a step is below this fraction of the
#: tolerance lets CVODE continue from its history (see :meth:`CvodeIntegrator._jump_is_small`).
JUMP_FRACTION = 0.1
#: A cold start that may step past the coupling time takes its first internal step toward
#: this many coupling steps ahead (see :meth:`CvodeIntegrator._overshoots`).
FIRST_STEP_REACH = 1e3
#: Warm steps after which CVODE's clock is restarted (its t + dt keeps dt to ~1e-10).
CLOCK_STEPS = 2**20


class CvodeIntegrator(BatchIntegrator):
    """Batch CVODE-BDF with the band solver, warm across steps where that is safe."""

    name = "cvode"
    models = frozenset({"heat", "porous"})

    def __init__(self, model, solver) -> None:
        super().__init__(model, solver)
        self._contexts: dict[int, _SolverContext] = {}
        #: species scenes: steps the rows CVODE could not (see the module docstring)
        self.fallback = RosenbrockIntegrator(model, solver) if model.n_species else None

    def _step(
        self, T: np.ndarray, radius: np.ndarray, bc: Boundary, dt: float, ctx: StepContext
    ) -> StepResult:
        result = self._cvode(T, radius, bc, dt, ctx.model_inputs())
        if self.fallback is None:
            return result
        ok = (
            result.ok
            & self.model.valid_rows(result.T)
            & np.isfinite(result.Q_mean)
            & np.isfinite(result.extra).all(axis=1)
        )
        if ok.all():
            result.checked = True
            return result
        return self._retry(result, ok, T, radius, bc, dt, ctx)

    def _retry(
        self,
        result: StepResult,
        ok: np.ndarray,
        T: np.ndarray,
        radius: np.ndarray,
        bc: Boundary,
        dt: float,
        ctx: StepContext,
    ) -> StepResult:
        """The rows not ``ok`` in CVODE's ``result`` stepped again by the fallback.

        They start again from ``T``; a ``step_hint`` in ``ctx`` is updated for them. The
        result keeps CVODE's name, with the fallback's particles under its own in
        ``methods``, its counters prefixed by its name, and CVODE's diagnostics only for
        the rows the fallback could not step either.
        """
        rows = np.flatnonzero(~ok)
        state = np.array(result.T)  # (CVODE's output is its history: not written)
        state[rows] = T[rows]
        parts = SubBatches(T.shape[0], result.extra.shape[1])
        parts.ok[:] = ok
        parts.q[:] = np.where(ok, result.Q_mean, 0.0)
        parts.extra[:] = np.where(ok[:, None], result.extra, 0.0)
        if ok.any():
            parts.methods[self.name] = int(ok.sum())
        name = self.fallback.name
        retry = parts.run(self.fallback, rows, state, radius, bc, dt, ctx, f"{name} retry: ")
        still = set(rows[~retry.ok].tolist())
        unphysical = [
            Diagnostic(
                int(r),
                f"{self.name} returned a state that is not "
                "physical (non-finite, T <= 0 K or a negative "
                "concentration)",
            )
            for r in np.flatnonzero(result.ok & ~ok)[:10]
        ]
        parts.messages = [
            m for m in [*result.messages, *unphysical] if m.row is None or m.row in still
        ] + parts.messages
        return parts.result(state, {**result.counters, "fallback": int(rows.size)})

    def _cvode(
        self, T: np.ndarray, radius: np.ndarray, bc: Boundary, dt: float, context: dict
    ) -> StepResult:
        """CVODE on the batch: the whole of it, else bisected to find the failing rows."""
        counters = {"rhs": 0, "jac": 0, "solves": 0, "warm": 0, "bisections": 0}
        n = T.shape[0]
        # copies: the prepared constants keep them, and the store's arrays change next step
        extra = {k: v.copy() for k, v in context.items() if v is not None}
        success, state, q, msg = self._solve_batch(
            T, radius, {k: v.copy() for k, v in bc.items()}, dt, extra, counters
        )
        if success:  # the common case: the whole batch, no gathers
            q = q / dt
            return StepResult(
                state,
                q[:, 0],
                np.ones(n, bool),
                counters,
                extra=q[:, 1:] if q.shape[1] > 1 else None,
            )
        T_new = T.copy()
        quad = np.zeros((n, self.model.n_quad))
        ok = np.zeros(n, bool)
        messages: list[Diagnostic] = []
        self._isolate(
            np.arange(n), msg, T, radius, bc, dt, context, T_new, quad, ok, counters, messages
        )
        return StepResult(
            T_new,
            quad[:, 0],
            ok,
            counters,
            messages,
            extra=quad[:, 1:] if quad.shape[1] > 1 else None,
        )

    def _solve(self, rows, T, radius, bc, dt, context, T_new, quad, ok, counters, messages) -> None:
        # failure isolation: bisect a failing batch (a per-particle loop only on failure)
        sub = {k: v[rows] for k, v in context.items() if v is not None}
        success, state, q, msg = self._solve_batch(
            T[rows], radius[rows], {k: v[rows] for k, v in bc.items()}, dt, sub, counters
        )
        if success:
            T_new[rows] = state
            quad[rows] = q / dt
            ok[rows] = True
        else:
            self._isolate(
                rows, msg, T, radius, bc, dt, context, T_new, quad, ok, counters, messages
            )

    def _isolate(
        self, rows, msg, T, radius, bc, dt, context, T_new, quad, ok, counters, messages
    ) -> None:
        """After ``rows`` failed together: report a single particle, else solve each half."""
        if rows.size == 1:
            messages.append(Diagnostic(int(rows[0]), f"CVODE failed: {msg}"))
            return
        counters["bisections"] += 1
        half = rows.size // 2
        for part in (rows[:half], rows[half:]):
            self._solve(part, T, radius, bc, dt, context, T_new, quad, ok, counters, messages)

    def _solve_batch(
        self, T, radius, bc, dt, extra, counters
    ) -> tuple[bool, np.ndarray | None, np.ndarray | None, str]:
        """One CVODE solve of a batch: (success, new state, quadratures, message).

        The new state and quadratures are views of CVODE's output (a fresh array per
        call), which the context keeps as its history: callers copy them, never write.
        """
        n, m = T.shape
        width = m + self.model.n_quad
        context = self._context(n, width)
        inputs = {**bc, **{k: v for k, v in extra.items() if k != "step_hint"}}
        steady = self._same_right_hand_side(context, inputs)
        continues = context.continues(T, radius)
        # the same data on the same particles: the last step's constants still hold (with a
        # heat-capacity law the kept batch also keeps its last Newton guess for T(rho H),
        # which changes the result only within the Newton tolerance)
        batch = context.batch = (
            context.previous
            if steady and continues
            else self.model.cvode_prepare(T, radius, bc, **extra)
        )
        warm = (
            continues
            and context.t <= CLOCK_STEPS * dt
            and (
                steady if context.overshot else steady or self._jump_is_small(context, dt, counters)
            )
        )
        try:
            for attempt in ("warm", "cold") if warm else ("cold",):
                if attempt == "cold":
                    y0 = np.zeros((n, width))
                    y0[:, :m] = self.model.to_cvode(T)
                    context.solver.init_step(0.0, y0.ravel())
                    context.t, context.quad = 0.0, np.zeros((n, width - m))
                    context.counts = (0, 0)
                t_end = context.t + dt
                # steady data, or a fresh start (nothing known of the data before): CVODE
                # may step past t_end and interpolate back to it, so that its steps do not
                # depend on dt (see ``_overshoots``)
                tstop = None if self._overshoots(attempt, steady, context) else t_end
                try:
                    if tstop is None and attempt == "cold":
                        # one internal step toward a far time first: CVODE's initial step
                        # size then follows the problem, not dt (bounded by a tenth of the
                        # distance to the time asked for)
                        context.solver.step(t_end + FIRST_STEP_REACH * dt, method="onestep")
                    res = context.solver.step(t_end, tstop=tstop)
                except Exception as exc:  # sundials errors surface as RuntimeError etc.
                    res, msg = None, f"{type(exc).__name__}: {exc}"
                if res is not None:  # CVODE counts since its last initialisation
                    counts = (int(getattr(res, "nfev", 0) or 0), int(getattr(res, "njev", 0) or 0))
                    counters["rhs"] += counts[0] - context.counts[0]
                    counters["jac"] += counts[1] - context.counts[1]
                    counters["solves"] += 1
                    context.counts = counts
                    msg = str(res.message)
                    if res.success:
                        break
                context.forget()
            else:
                return False, None, None, msg
        finally:
            context.batch = None
        counters["warm"] += attempt == "warm"
        y = np.asarray(res.y).reshape(n, width)
        state = self.model.from_cvode(y[:, :m], T)
        quad = y[:, m:] - context.quad
        context.remember(t_end, y, state, radius, inputs, batch)
        context.overshot = tstop is None
        return True, state, quad, ""

    @staticmethod
    def _overshoots(attempt: str, steady: bool, context: _SolverContext) -> bool:
        """Whether a solve may step past the coupling time and interpolate back to it.

        With steady data (warm or cold), and on a fresh start (no record of earlier
        data: the first step, or after a reset, a resize, a checkpoint). A solve stopped
        exactly at ``t + dt`` clips its last internal step there, so its step sequence,
        and with it the error of everything continued warm from it, depends on ``dt``;
        stepping past it, the internal steps are those of one integration whatever the
        coupling step (tests/test_dt_sweep.py). Past ``t + dt`` the right-hand side
        is this step's; a next step with other data starts cold from the interpolated
        state, so the cost is a cold start instead of a warm one after a fresh start.
        """
        return steady or (attempt == "cold" and not context.inputs)

    def _same_right_hand_side(self, context: _SolverContext, inputs: dict) -> bool:
        """Whether this step's right-hand side is the last one's.

        The same data, and a model whose per-step constants follow the data alone
        (``model.constants_follow_state`` false).
        """
        return (
            not self.model.constants_follow_state
            and bool(context.inputs)
            and all(np.array_equal(v, context.inputs.get(k)) for k, v in inputs.items())
        )

    def _jump_is_small(self, context: _SolverContext, dt: float, counters: dict) -> bool:
        """Whether the new boundary data change the right-hand side by less than the tolerance.

        Continuing BDF across a jump in ``f`` is only as accurate as CVODE's error
        estimate of the first step after it, which underestimates large jumps; so the
        history is kept only if ``|f_new - f_old| dt <= JUMP_FRACTION (rtol |y| + atol)``
        for every state value at the start (checked with two right-hand sides): the
        jump's effect over a whole step is then a small part of the tolerance.
        """
        y = context.y[:, : self.model.width]
        f_old, f_new = np.empty_like(y), np.empty_like(y)
        q = np.empty((y.shape[0], self.model.n_quad))
        self.model.cvode_rhs(y, context.previous, f_old, q)
        self.model.cvode_rhs(y, context.batch, f_new, q)
        counters["rhs"] += 2
        weight = self.solver.rtol * np.abs(y) + context.atol
        return bool(np.all(np.abs(f_new - f_old) * dt <= JUMP_FRACTION * weight))

    def export_memory(self) -> dict[str, np.ndarray]:
        """Nothing is saved, but the next step starts cold (as a restored run does)."""
        for context in self._contexts.values():
            context.forget()
        return {}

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
            atol[:, self.model.width :] = 1e30  # the quadratures do not steer the step size
            lband, uband = self.model.cvode_band
            context.atol = atol[:, : self.model.width]
            context.solver = CVODE(
                context.rhs,
                method="BDF",
                linsolver="band",
                lband=lband,
                uband=uband,
                rtol=tol.rtol,
                atol=atol.ravel(),
                max_num_steps=tol.max_steps,
            )
        self._contexts[n] = context
        while len(self._contexts) > 4:
            self._contexts.pop(next(iter(self._contexts)))
        return context


class _SolverContext:
    """One CVODE instance, the batch its right-hand side currently reads, and where it ended.

    ``t`` (s, CVODE's own clock) and ``quad`` (its quadratures there) are where the
    last successful solve ended; ``state`` and ``radius`` what it returned, so
    that a batch starting from exactly that can be continued.
    """

    def __init__(self, model, n: int, width: int) -> None:
        self.model = model
        self.n, self.width = n, width
        self.batch = None
        self.solver: CVODE | None = None
        self.atol: np.ndarray | None = None  # (n, model width)
        self.t = 0.0
        self.counts = (0, 0)  # CVODE's rhs and Jacobian counts at ``t``
        self.quad: np.ndarray | None = None
        self.y: np.ndarray | None = None  # CVODE's state at ``t``
        self.state: np.ndarray | None = None
        self.radius: np.ndarray | None = None
        self.inputs: dict[str, np.ndarray] = {}  # boundary data of the last solve
        self.previous = None  # and its prepared batch
        self.overshot = False  # CVODE's own time may lie past ``t`` (steady data)

    def continues(self, state: np.ndarray, radius: np.ndarray) -> bool:
        """Whether a batch starting at ``state`` with ``radius`` is where this one ended."""
        return (
            self.state is not None
            and np.array_equal(self.state, state)
            and np.array_equal(self.radius, radius)
        )

    def remember(
        self,
        t: float,
        y: np.ndarray,
        state: np.ndarray,
        radius: np.ndarray,
        inputs: dict[str, np.ndarray],
        batch,
    ) -> None:
        """Record where a successful solve ended (CVODE's ``y``, the model state, its data).

        ``y`` and ``state`` (a view of ``y`` or computed from it) are CVODE's fresh output,
        kept as they are; ``radius`` and the inputs are copied (they view the store).
        """
        width = self.model.width
        self.t, self.y, self.quad = t, y, y[:, width:]
        self.state, self.radius = state, radius.copy()
        self.inputs = {k: np.array(v, copy=True) for k, v in inputs.items()}
        self.previous = batch

    def forget(self) -> None:
        """Make the next solve a cold start."""
        self.state = self.radius = self.y = self.previous = None
        self.inputs = {}
        self.overshot = False

    def rhs(self, t: float, y: np.ndarray, yp: np.ndarray) -> None:
        m = self.model.width
        Y = y.reshape(self.n, self.width)
        out = yp.reshape(self.n, self.width)
        self.model.cvode_rhs(Y[:, :m], self.batch, out[:, :m], out[:, m:])
