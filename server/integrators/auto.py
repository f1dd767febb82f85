"""``auto``: the cheapest integrator that meets the scene, chosen per step and reported.

Linear scenes use the exact propagator unless a step needs so many propagator
classes (radius, h) that are not cached yet that building them would cost more
than integrating (h set per particle and changing every step, say); then ``ros2``
and batch CVODE as in nonlinear scenes (ros2 costs a fraction of CVODE there and is
closer to the exact solution: ``bench/bench_heat.py``).
Cached classes are reused in later steps, so a few new classes per step are always
worth building. Nonlinear scenes (radiation, temperature laws) use ``ros2``, which
with data changing every step costs a fraction of batch CVODE
(``bench/bench_nonlinear.py``). With ``solver.accuracy`` particles are also skipped
or lumped (see :meth:`HeatAuto._step`) wherever that is cheaper than resolving
them: always in nonlinear scenes, and in linear ones in the steps that cannot take the
exact path (the exact step of a cached class costs less than the look alone).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.server.integrators.base import (
    BatchIntegrator,
    StepContext,
    StepReport,
    StepResult,
)
from parscale.server.integrators.common import RowsOf, SubBatches, as_result, check_class_keys
from parscale.server.integrators.cvode import CvodeIntegrator
from parscale.server.integrators.exact import ExactIntegrator
from parscale.server.integrators.lumped import (
    LumpedConstants,
    LumpedIntegrator,
    drive_error,
    has_flows,
)
from parscale.server.integrators.ros2 import Ros2Integrator
from parscale.server.models.heat import Boundary, HeatConduction, no_heat_flow
from parscale.server.models.state import StateArray
from parscale.server.solver import SolverSpec
from parscale.server.validation import row_block

#: Building one propagator class costs about as much as this many particle-steps of CVODE.
CLASS_BUILD_COST = 64.0
#: New classes per step that are always built (they are cached for the next steps).
FREE_CLASSES = 16
#: ros2 internal steps per particle-step above which batch CVODE (higher order) is
#: cheaper: one ros2 step costs about a tenth of a cold CVODE particle-step
#: (``bench/bench_nonlinear.py`` measures both).
ROS2_MAX_STEPS = 8.0
#: After ros2 took more steps than that, CVODE runs this many steps before ros2 again.
ROS2_RETRY = 32
#: Coupling steps longer than this many diffusion times of the smallest particle go to CVODE.
ROS2_MAX_DIFFUSION_TIMES = 8.0
# The cost of a particle-step (bench/bench_skip.py, bench/bench_heat.py): the exact step of
# a cached class costs less than the look for particles to skip or lump, and both far
# less than ros2 or CVODE. So with an accuracy target a linear scene looks only when the
# exact path is not available (many new classes: h per particle changing every step),
# and a nonlinear one always.

#: What ``auto_choice`` (``HeatAuto._state``) holds at each index.
ROS2_STEPS, CVODE_STREAK, ROS2_WAIT, CHEAP_FRACTION, SINCE_LOOK = range(5)


#: Per-particle ledger of the accuracy target (see :meth:`HeatAuto._step`).
ACCURACY_LEDGER = {
    "accuracy_spent": StateArray(
        (),
        0.0,
        "K",
        "bound on what earlier skipped or lumped "
        "episodes left in the profile (auto with solver.accuracy)",
    ),
    "episode_error": StateArray(
        (),
        -1.0,
        "K",
        "largest per-step error bound of the current skipped or lumped episode (-1: resolved)",
    ),
}
ACCURACY_LEDGER = {
    k: replace(v, scenes="`auto` with `solver.accuracy` in heat scenes")
    for k, v in ACCURACY_LEDGER.items()
}


def node_spread(T: np.ndarray, rows: slice | np.ndarray) -> np.ndarray:
    """``max T - min T`` over the nodes of the rows ``rows`` of ``T`` (n, M), K.

    Many rows of a node-major state: reduced over the whole state, node by node, then
    taken (7x faster than reducing the gathered rows at N = 1e4 and half the rows).
    """
    size = rows.stop - rows.start if isinstance(rows, slice) else rows.size
    if size * 8 < T.shape[0]:
        nodes = T[rows]
        return nodes.max(axis=1) - nodes.min(axis=1)
    return (T.max(axis=1) - T.min(axis=1))[rows]


@dataclass
class _Plan:
    """One step's choice of skipped and lumped particles and the ledger it updates.

    ``error``: the per-step bound of each particle's cheap method, K; ``room``: what its
    accuracy leaves for the lumped step's time error, K (arrays of shape (n,)).
    """

    skip: np.ndarray
    lump: np.ndarray
    T_mean: np.ndarray
    constants: LumpedConstants
    spent: np.ndarray
    episode: np.ndarray
    entering: np.ndarray
    so_far: np.ndarray
    base: np.ndarray
    error: np.ndarray
    room: np.ndarray

    def settle(self) -> None:
        """Write the ledger for the particles finally skipped or lumped (in place)."""
        cheap = self.skip | self.lump
        leaving = ~cheap & ~self.entering
        spent = self.spent
        spent += np.where(self.entering & cheap, self.base - spent, 0.0)  # the spread, on entry
        spent += np.where(leaving, self.so_far, 0.0)
        spent *= np.where(cheap, 1.0, self.constants.decay)
        self.episode[...] = np.where(cheap, np.maximum(self.so_far, self.error), -1.0)


class HeatAuto(BatchIntegrator):
    """``auto`` in heat scenes: picks ``exact``, ``cvode`` or ``ros2`` (and ``lumped``).

    The report says which: its method when one did all the work, else ``auto`` with
    the particles per method.
    """

    name = "auto"
    models = frozenset({"heat"})

    def __init__(self, model: HeatConduction, solver: SolverSpec) -> None:
        super().__init__(model, solver)
        self.exact = ExactIntegrator(model, solver) if model.is_linear else None
        self.cvode = CvodeIntegrator(model, solver)
        self.ros2 = Ros2Integrator(model, solver)
        self.lumped = (
            LumpedIntegrator(model, solver)
            if solver.accuracy is not None
            and not model.dirichlet
            and model.conductivity_law is None
            and model.capacity_law is None
            else None
        )
        self._last_keys: np.ndarray | None = None
        self._labels: np.ndarray | None = None
        self._exact_only = False  # the last step took the exact path for every row
        self._no_exact = False  # the next _step's batch has no exact path (modal_step)
        #: ros2 steps per particle-step, CVODE steps since, steps to wait before a retry;
        #: the fraction skipped or lumped when last planned, steps since
        self._state = np.array([0.0, 0.0, ROS2_RETRY, 1.0, 0.0])

    def choose(
        self, radius: np.ndarray, bc: Boundary, dt: float, remember: bool = True
    ) -> BatchIntegrator | None:
        """The exact propagator if this batch of a linear scene takes it, else None.

        Many uncached classes have no exact path (their batch is split between ros2
        and CVODE by :meth:`_ros2_rows`, as in nonlinear scenes), unless they are the
        same classes as in the previous step (continuous radii with steady h, say):
        those recur, so building them once pays for itself in the following steps.
        ``remember=False`` (a sub-batch of a step whose whole batch was asked): the
        classes are not kept as the step's, so the next step still compares its classes
        with this one's.
        """
        if self.exact is None:
            raise ValueError("a nonlinear scene's batch is split by _ros2_rows, not chosen")
        keys, new = self.exact.classes_needed(radius, bc, dt)
        recurring = (
            self._last_keys is not None
            and np.array_equal(keys, self._last_keys)
            and keys.shape[0] <= self.exact.cache_size
        )
        if remember:
            self._last_keys = keys
        if new > max(FREE_CLASSES, radius.size / CLASS_BUILD_COST) and not recurring:
            return None
        return self.exact

    def _ros2_rows(self, radius: np.ndarray, dt: float) -> np.ndarray:
        """The particles ``ros2`` takes without an exact path (the rest: CVODE), (n,) bool.

        A step longer than :data:`ROS2_MAX_DIFFUSION_TIMES` diffusion times
        ``R^2 rho c / lambda`` of a particle goes to CVODE (its higher order crosses a
        whole transient in far fewer steps). Every particle does, after ros2 needed more
        than :data:`ROS2_MAX_STEPS` internal steps per particle, until ros2 is tried
        again after :data:`ROS2_RETRY` steps; each retry that is still too slow doubles
        that wait (up to 64 times).
        """
        steps, streak, wait = self._state[[ROS2_STEPS, CVODE_STREAK, ROS2_WAIT]]
        if steps > ROS2_MAX_STEPS and streak < wait:
            self._state[CVODE_STREAK] += 1
            return np.zeros(radius.size, bool)
        material = self.model.material
        tau = radius * radius * (material.volumetric_heat_capacity / material.conductivity)
        fast = dt <= ROS2_MAX_DIFFUSION_TIMES * tau
        if fast.any():
            if steps > ROS2_MAX_STEPS:  # a retry: wait longer if it is still slow
                self._state[ROS2_WAIT] = min(2.0 * wait, 64.0 * ROS2_RETRY)
            self._state[CVODE_STREAK] = 0.0
        return fast

    def _resolve(
        self, T: np.ndarray, radius: np.ndarray, bc: Boundary, dt: float, sub_batch: bool = False
    ) -> tuple[StepReport, np.ndarray | None]:
        """The resolved step of a batch without an exact path, and its row labels.

        ``ros2`` for the particles :meth:`_ros2_rows` gives it, CVODE for the others,
        each as its own sub-batch (a block of rows once the system has sorted them by the
        labels, 0 = ros2, 1 = CVODE); one report. ``sub_batch``: the resolved part of a
        step whose whole batch :meth:`choose` said no to, which in a linear scene may
        still take the exact path (asked without recording its classes as the step's).
        """
        n = T.shape[0]
        if n == 0:
            return self._run(self.cvode, T, radius, bc, dt), None
        if sub_batch and self.exact is not None and self.choose(radius, bc, dt, remember=False):
            return self._run(self.exact, T, radius, bc, dt), self.exact.row_labels()
        fast = self._ros2_rows(radius, dt)
        if fast.all() or not fast.any():
            method = self.ros2 if fast.all() else self.cvode
            return self._run(method, T, radius, bc, dt), None
        start = time.perf_counter()
        parts = SubBatches(n, own=self.name)
        for mask, method in ((fast, self.ros2), (~fast, self.cvode)):
            rows = row_block(np.flatnonzero(mask))
            self._count(
                method,
                parts.run(method, rows, T, radius, bc, dt, StepContext()),
                rows.stop - rows.start if isinstance(rows, slice) else rows.size,
            )
        return parts.report(start), (~fast).astype(np.int64)

    def export_memory(self) -> dict[str, np.ndarray]:
        """The exact part's cache, ``auto_last_keys`` (k, 2) and ``auto_choice`` (5,).

        ``auto_last_keys`` are the (radius, h) classes of the last step; with the cache
        they steer the next choice. ``auto_choice``: ros2's internal steps per
        particle-step when it last ran, the steps CVODE has run since it took too many,
        how many to wait before ros2 is tried again; then, as a record that steers
        nothing, the fraction of particles skipped or lumped when auto last looked, and
        the steps since. (The CVODE part saves nothing, but starts cold next.)
        """
        memory = self.exact.export_memory() if self.exact is not None else {}
        memory.update(self.cvode.export_memory())
        if self._last_keys is not None:
            memory["auto_last_keys"] = np.array(self._last_keys, dtype=float).reshape(-1, 2)
        memory["auto_choice"] = self._state.copy()
        return memory

    def import_memory(self, memory: dict[str, np.ndarray]) -> None:
        """Restore :meth:`export_memory`."""
        last = memory.get("auto_last_keys")
        if last is not None:
            last = check_class_keys("auto_last_keys", last, 2).copy()
        state = memory.get("auto_choice")
        if state is not None:
            state = np.asarray(state, dtype=float)
            if state.shape != (5,) or not np.isfinite(state).all() or (state < 0).any():
                raise ParscaleError(
                    ErrorCode.CONFIG,
                    "expected 5 finite values >= 0 (ros2 "
                    "steps per particle-step, CVODE steps since, steps to "
                    "wait; fraction skipped or lumped, steps since)",
                    "auto_choice",
                )
            self._state = state.copy()
        if self.exact is not None:
            self.exact.import_memory(memory)
        self._last_keys = last

    @property
    def tracks_accuracy(self) -> bool:
        """Whether this integrator keeps the per-particle :data:`ACCURACY_LEDGER`."""
        return self.lumped is not None

    def ledger_arrays(self) -> dict[str, StateArray]:
        """:data:`ACCURACY_LEDGER` with an accuracy target, else none."""
        return dict(ACCURACY_LEDGER) if self.tracks_accuracy else {}

    def accuracy_stats(self, ledger: dict[str, np.ndarray]) -> dict:
        """``stats``'s ``accuracy``: the target and the bounds of the particles' errors, K.

        Each particle's bound on the error its skipping and lumping has cost so far is
        what it spent plus its current episode's.
        """
        episode = ledger["episode_error"]
        bound = ledger["accuracy_spent"] + np.maximum(episode, 0.0)
        return {
            "target": float(self.solver.accuracy),
            "bound_max": float(bound.max()) if bound.size else 0.0,
            "bound_mean": float(bound.mean()) if bound.size else 0.0,
            "cheap": int(np.count_nonzero(episode >= 0.0)),
        }

    def _step(
        self, T: np.ndarray, radius: np.ndarray, bc: Boundary, dt: float, ctx: StepContext
    ) -> StepResult:
        """Advance with the chosen method(s); ``report.methods`` counts particles per method.

        With ``solver.accuracy`` set, in nonlinear scenes and in the steps of linear ones
        that cannot take the exact path (:meth:`choose`), particles are skipped
        (state unchanged, no heat flow: no imposed or contact flow, no source, every node
        near ``T_fluid``) or lumped where the error this costs, added to what earlier
        skipping or lumping left in the profile, stays within the accuracy; the rest take
        the resolved method. The ledger (:data:`ACCURACY_LEDGER`, K, shape (n,), in
        ``ctx.ledger``, updated in place):

        * ``accuracy_spent``: bound on what earlier cheap episodes left in the state.
          Entering an episode adds the node spread ``max T - min T`` the parabola may
          replace; leaving adds the episode's error; while resolved it decays with
          the particle's slowest (lumped) rate ``exp(-k dt)``, since the heat equation
          damps every deviation at least that fast.
        * ``episode_error``: the largest per-step bound of the current episode (-1:
          resolved), :func:`~parscale.server.integrators.lumped.drive_error` when lumped,
          ``2 max |T - T_fluid|`` when skipped (both runs stay within the hull of the
          nodes and the fluid temperatures).

        Without the ledger arrays every particle counts as entering afresh.
        """
        spent, episode = ctx.ledger.get("accuracy_spent"), ctx.ledger.get("episode_error")
        if self._no_exact:  # modal_step asked already (see there)
            self._no_exact, exact = False, None
        else:
            exact = self.choose(radius, bc, dt) if self.exact is not None else None
        if exact is None:
            self._exact_only = False
            return as_result(self._without_exact(T, radius, bc, dt, spent, episode), T)
        if self.lumped is not None:
            self._resolve_all(radius, bc, dt, spent, episode)
        report = self._run(exact, T, radius, bc, dt)
        self._labels, self._exact_only = exact.row_labels(), True
        return as_result(report, T)

    def _without_exact(self, T, radius, bc, dt, spent, episode) -> StepReport:
        """A batch without an exact path (:meth:`choose` said no, or a nonlinear scene).

        With an accuracy target a look for particles to skip or lump, else ros2 and CVODE.
        """
        if self.lumped is not None and T.shape[0]:
            return self._planned(T, radius, bc, dt, spent, episode)
        report, self._labels = self._resolve(T, radius, bc, dt)
        return report

    def _planned(self, T, radius, bc, dt, spent, episode) -> StepReport:
        """A step that looks for particles to skip or lump (see :meth:`advance`).

        Linear scenes look only when the batch has no exact path (:meth:`choose`).
        """
        plan = self._plan(T, radius, bc, dt, spent, episode)
        self._state[[CHEAP_FRACTION, SINCE_LOOK]] = (
            np.count_nonzero(plan.skip | plan.lump) / T.shape[0],
            0.0,
        )
        if plan.skip.any() or plan.lump.any():
            report = self._partition(plan, T, radius, bc, dt)
        else:
            report, self._labels = self._resolve(T, radius, bc, dt)
        plan.settle()
        return report

    def _resolve_all(self, radius, bc, dt, spent, episode) -> None:
        """The ledger of a step without a look: open episodes close, spent errors decay."""
        self._state[SINCE_LOOK] += 1
        if spent is None:
            return
        if episode.size and episode.max() >= 0.0:
            spent += np.maximum(episode, 0.0)
            episode[...] = -1.0
        spent *= self.lumped.constants(radius, bc["h_fluid"], dt).decay

    def _plan(self, T, radius, bc, dt, spent, episode) -> _Plan:
        """Which particles to skip and to lump this step, against the ledger."""
        n = T.shape[0]
        acc = self.solver.accuracy
        spent = np.zeros(n) if spent is None else spent
        episode = np.full(n, -1.0) if episode is None else episode
        T_mean = self.model.mean_temperature(T)
        constants = self.lumped.constants(radius, bc["h_fluid"], dt)
        entering = episode < 0.0
        so_far = np.maximum(episode, 0.0)
        lump_error = drive_error(radius, bc, T_mean, constants, self.lumped.emissive)
        # entering an episode spends the node spread max T - min T, which the parabola may
        # replace; it is looked at only where the episode could fit without it
        fits = (
            spent + np.maximum(so_far, np.minimum(lump_error, 2.0 * np.abs(T_mean - bc["T_fluid"])))
            <= acc
        )
        base = np.where(entering, np.inf, 0.0)
        rows = row_block(np.flatnonzero(entering & fits))
        if not isinstance(rows, slice) or rows.stop > rows.start:
            base[rows] = node_spread(T, rows)
        base += spent
        room = acc - base - np.maximum(so_far, lump_error)  # left for the time error
        skip_error = self.equilibrium_error(T, bc, T_mean, acc - base)
        skip = base + np.maximum(so_far, skip_error) <= acc
        lump = (room >= 0.0) & ~skip
        return _Plan(
            skip,
            lump,
            T_mean,
            constants,
            spent,
            episode,
            entering,
            so_far,
            base,
            np.where(skip, skip_error, lump_error),
            room,
        )

    def equilibrium_error(
        self, T: np.ndarray, bc: Boundary, T_mean: np.ndarray, within: np.ndarray | float
    ) -> np.ndarray:
        """Bound on the error of skipping a step, K, shape (n,), where it could fit ``within``.

        ``2 max |T - T_ambient|`` over the nodes and the ambient temperatures (``T_fluid``,
        and ``T_radiation`` in radiating scenes): both the held state and the resolved
        one stay within their hull. Only particles with no imposed or contact flow and
        no source qualify (inf for the others). A node deviates from an ambient
        temperature at least as much as the volume mean ``T_mean`` (K) does, so only
        particles whose mean is close enough have their nodes checked.
        """
        ambient = [bc["T_fluid"]] + ([bc["T_radiation"]] if self.lumped.emissive else [])
        deviation = np.abs(T_mean - ambient[0])
        for T_amb in ambient[1:]:
            deviation = np.maximum(deviation, np.abs(T_mean - T_amb))
        quiet = 2.0 * deviation <= within
        if has_flows(bc) and quiet.any():
            quiet &= no_heat_flow(bc) & (bc["q_source"] == 0.0)
        error = np.full(T.shape[0], np.inf)
        rows = np.flatnonzero(quiet)
        if rows.size:
            error[rows] = 2.0 * np.max(
                [np.abs(T[rows] - T_amb[rows, None]).max(axis=1) for T_amb in ambient], axis=0
            )
        return error

    def _run(self, method: BatchIntegrator, T, radius, bc, dt) -> StepReport:
        return self._count(method, method.advance(T, radius, bc, dt), T.shape[0])

    def _count(self, method: BatchIntegrator, report: StepReport, n: int) -> StepReport:
        """Take the counters of ``method``'s ``report`` of ``n`` particles; return it."""
        if method is self.ros2 and n:
            self._state[ROS2_STEPS] = report.counters.get("steps", 0) / n
            if self._state[ROS2_STEPS] <= ROS2_MAX_STEPS:
                self._state[ROS2_WAIT] = ROS2_RETRY
        for key, value in report.counters.items():
            self.totals[f"{method.name}.{key}"] = self.totals.get(f"{method.name}.{key}", 0) + value
        return report

    def modal_step(self, store, sel: slice | np.ndarray, dt: float, ctx: StepContext):
        """``ExactIntegrator.modal_step`` when :meth:`choose` picks the exact path, else None.

        Without an exact path the batch's step that follows (:meth:`advance` of its node
        temperatures) takes this choice instead of asking again. The ledger arrays are
        those of :meth:`_step`.
        """
        if self.exact is None:
            return None
        radius = store.radius[sel]
        bc = {name: store.boundary(name)[sel] for name in store.boundary_names}
        exact = self.choose(radius, bc, dt)
        if exact is None:
            self._no_exact = True
            return None
        report = exact.modal_step(store, sel, dt, ctx)
        if report is None:  # (it steps node temperatures after all: so does auto)
            return None
        if self.lumped is not None:
            ledger = ctx.ledger
            self._resolve_all(
                radius, bc, dt, ledger.get("accuracy_spent"), ledger.get("episode_error")
            )
        self._labels, self._exact_only = exact.row_labels(), True
        return self._count(exact, report, radius.size)

    def _partition(
        self, plan: _Plan, T: np.ndarray, radius: np.ndarray, bc: Boundary, dt: float
    ) -> StepReport:
        """Skipped, lumped and resolved particles, one report.

        Lumped particles need only their means: their profiles are written, not read.
        A planned lumped particle whose step is not physical, or whose time error (with
        radiation) exceeds the room left in its accuracy, goes to the resolved method
        instead. Where the lumped (with the skipped) and the resolved rows each form a
        block of the batch, as they do once the system has sorted its rows by
        :meth:`row_labels`, both are stepped through views; otherwise gathered.
        """
        start = time.perf_counter()
        skip, lump, T_mean = plan.skip, plan.lump, plan.T_mean
        n = T.shape[0]
        parts = SubBatches(n, own=self.name)  # skipped: no heat flow, state unchanged
        if skip.any():
            parts.methods["skipped"] = int(skip.sum())
        mean_new = T_mean.copy()
        known = True
        labels = np.zeros(n, np.int64)  # 0: lumped or skipped, 1 + class: resolved
        if lump.any():
            rows = row_block(np.flatnonzero(skip | lump if skip.any() else lump))
            if not isinstance(rows, slice):
                rows = np.flatnonzero(lump)
            mine = lump[rows]  # the lumped ones among these rows
            R = radius[rows]
            T1, flux_in, q_lump, time_error = self.lumped.step(
                T_mean[rows], R, RowsOf(bc, rows), plan.constants.take(rows), dt
            )
            amplitude = self.lumped.amplitude(flux_in, R)
            taken = mine & self.lumped.valid(T1, amplitude) & np.isfinite(q_lump)
            if time_error is not None:
                taken &= time_error <= plan.room[rows]
                plan.error[rows] += np.where(taken, time_error, 0.0)
            held = np.flatnonzero(~taken)  # skipped or handed on: keep their state
            if isinstance(rows, slice):
                held += rows.start
                kept = T[held]
                self.lumped.profile(T1, amplitude, out=T[rows])
                T[held] = kept
            else:
                T[rows[taken]] = self.lumped.profile(T1[taken], amplitude[taken])
            if not taken[mine].all():
                lump[np.arange(n)[rows][mine & ~taken]] = False
            parts.q[rows] = np.where(taken, q_lump, 0.0)
            mean_new[rows] = np.where(taken, T1, mean_new[rows])
            if taken.any():
                parts.methods["lumped"] = int(taken.sum())
        cheap = skip | lump
        rows = row_block(np.flatnonzero(~cheap))
        if not isinstance(rows, slice) or rows.stop > rows.start:
            sub_T = T[rows]
            report, sub_labels = self._resolve(
                sub_T, radius[rows], RowsOf(bc, rows), dt, sub_batch=True
            )
            if not isinstance(rows, slice):
                T[rows] = sub_T
            parts.add(rows, report)
            if "T_mean" in report.known:
                mean_new[rows] = report.known["T_mean"]
            else:
                known = False
            labels[rows] = 1 if sub_labels is None else 1 + sub_labels
        self._labels = labels
        return parts.report(start, {"T_mean": mean_new} if known else None)

    def rows_independent(self) -> bool:
        """Whether the last step took the exact path for every row (each stepped alone)."""
        return self._exact_only

    def row_labels(self) -> np.ndarray | None:
        """0 for rows lumped or skipped in the last step; 1 + the resolved method's label."""
        return self._labels
