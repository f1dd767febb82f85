"""Base class of the batched integrators: bookkeeping, corner cases, result checks.

A method file subclasses :class:`BatchIntegrator` and implements only
:meth:`BatchIntegrator._step`. The base handles empty batches and ``dt = 0``,
validates every result (finite, T > 0) before it can leave the server, keeps
failed particles at their start state, and times the call.

Numerical failure is data (the ``ok`` mask of :class:`StepReport`); only misuse
raises.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from parscale.server.models.heat import Boundary, HeatConduction
from parscale.server.scene import SolverSpec


@dataclass
class StepReport:
    """What one coupling step of a batch did.

    Attributes
    ----------
    method : str
        Integrator that did the work (``auto`` reports the one it chose).
    ok : ndarray of bool, shape (n,)
        Particles that advanced; the others kept their start state.
    Q_mean : ndarray, shape (n,)
        Mean heat flow into each particle over the step, W.
    methods : dict of str to int
        Particles advanced successfully per method.
    counters : dict of str to int
        Work counters (rhs evaluations, steps, classes built, ...).
    wall_time : float
        Seconds spent in the call.
    messages : list of str
        Diagnostics for failed particles.
    extra : ndarray, shape (n, k), or None
        Mean rates of the model's further quadratures over the step (reactive
        models: reaction heat in W, then the molar flow of each gas species into
        the particle in kmol/s); zero for failed particles.
    known : dict of str to ndarray, shape (n,)
        Outputs of the new state the method computed on the way (the exact
        propagator: ``T_mean``, equal to the state's volume average to round-off),
        so that they need not be computed again; valid for the rows in ``ok``.
    finish : callable or None
        The rest of the step, left to the caller (``advance_buffers(..., defer=True)``):
        it writes the new state; nothing may read the state or change the batch before
        it ran. ``ok``, ``Q_mean`` and ``known`` are final already. None: nothing left.

    """

    method: str
    ok: np.ndarray
    Q_mean: np.ndarray
    methods: dict[str, int]
    counters: dict[str, int] = field(default_factory=dict)
    wall_time: float = 0.0
    messages: list[str] = field(default_factory=list)
    extra: np.ndarray | None = None
    known: dict[str, np.ndarray] = field(default_factory=dict)
    finish: Callable[[], None] | None = None


@dataclass
class StepResult:
    """What :meth:`BatchIntegrator._step` returns (arrays over the batch).

    ``T`` (the state, whatever the model's layout) is either a new array, or the
    input array itself updated in place; in the latter case ``start`` must hold a
    copy of the start state, so that failed rows can be put back, unless the method
    put them back itself (``checked`` set, ``start`` None). A method that
    establishes the validity of its rows itself sets ``checked`` (``ok`` is then
    final; the base skips the model's whole-state check) and may return
    ``known`` outputs of the new state (see :class:`StepReport`).
    """

    T: np.ndarray
    Q_mean: np.ndarray
    ok: np.ndarray
    counters: dict[str, int] = field(default_factory=dict)
    messages: list[str] = field(default_factory=list)
    start: np.ndarray | None = None
    extra: np.ndarray | None = None
    checked: bool = False
    known: dict[str, np.ndarray] = field(default_factory=dict)


class BatchIntegrator(ABC):
    """Advances a batch of particles by one coupling step with boundary data held constant.

    Parameters
    ----------
    model : HeatConduction or PorousParticle
        The physics: it supplies ``valid_rows(state)`` and
        ``instant_rates(state, radius, bc, **context)``.
    solver : SolverSpec
        Tolerances and limits.

    """

    name: str = "base"

    def __init__(self, model: HeatConduction, solver: SolverSpec) -> None:
        self.model = model
        self.solver = solver
        self.totals: dict[str, int] = {}

    def advance(self, T: np.ndarray, radius: np.ndarray, bc: Boundary, dt: float,
                **context) -> StepReport:
        """Advance the state ``T`` (updated in place for particles that succeed) by ``dt``.

        Parameters
        ----------
        T : ndarray, shape (n, width)
            The state: node temperatures in K, shape (n, M), for heat models; the
            flattened node-interleaved state for reactive models.
        radius : ndarray, shape (n,)
            Radii in m.
        bc : mapping of str to ndarray, shape (n,)
            Boundary values of the scene's surface kind.
        dt : float
            Step in s (>= 0).
        **context
            Further per-particle inputs a model needs (reactive models: ``T_fixed``,
            the held temperatures of isothermal scenes, and ``step_hint``, a per-particle
            internal step size the integrator reads and updates).

        """
        if not np.isfinite(dt) or dt < 0:
            raise ValueError(f"dt must be finite and >= 0, got {dt}")
        start = time.perf_counter()
        n = T.shape[0]
        if n == 0 or dt == 0.0:
            q, extra = self.model.instant_rates(T, radius, bc, **context)
            return StepReport(self.name, np.ones(n, bool), q, {self.name: n} if n else {},
                              wall_time=time.perf_counter() - start, extra=extra)
        result = self._step(T, radius, bc, dt, **context)
        if result.checked and result.extra is None and result.ok.all() and \
                np.isfinite(result.Q_mean).all():          # the common case, in short
            if result.T is not T:
                T[...] = result.T
            return self.report_in_place(result, start)
        ok = result.ok if result.checked else result.ok & self.model.valid_rows(result.T)
        ok = ok & np.isfinite(result.Q_mean)
        extra = result.extra
        if extra is not None:
            ok &= np.isfinite(extra).all(axis=1)
        unphysical = np.flatnonzero(result.ok & ~ok)
        messages = list(result.messages) + [
            f"row {int(r)}: {self.name} returned a state that is not physical (non-finite, "
            "T <= 0 K or a negative concentration)" for r in unphysical[:10]]
        n_ok = int(ok.sum())
        if result.T is T:                 # updated in place: put failed rows back
            if n_ok < n and result.start is not None:
                T[~ok] = result.start[~ok]
            elif n_ok < n and not (result.checked and np.array_equal(ok, result.ok)):
                raise RuntimeError(f"{self.name} updated the state in place without a start "
                                   "copy, and rows it did not put back are not valid")
        elif n_ok == n:
            T[...] = result.T
        else:
            T[ok] = result.T[ok]
        q = np.where(ok, result.Q_mean, 0.0)
        if extra is not None:
            extra = np.where(ok[:, None], extra, 0.0)
        self._add_totals(result.counters)
        return StepReport(self.name, ok, q, {self.name: n_ok} if n_ok else {}, result.counters,
                          time.perf_counter() - start, messages, extra, result.known)

    def report_in_place(self, result: StepResult, start: float) -> StepReport:
        """The report of a ``checked`` result whose state is where it belongs.

        For methods that wrote every row's new state (failed rows: their start state)
        themselves; ``result.ok`` is final (it covers ``Q_mean``) and its messages say
        why rows failed; ``start`` is the call's ``perf_counter`` start time.
        """
        if not result.checked or result.extra is not None:
            raise ValueError("report_in_place needs a checked result without extra rates")
        ok = result.ok
        n, n_ok = ok.size, int(ok.sum())
        q = result.Q_mean.copy()
        if n_ok < n:
            q[~ok] = 0.0
        self._add_totals(result.counters)
        return StepReport(self.name, ok, q, {self.name: n_ok} if n_ok else {},
                          result.counters, time.perf_counter() - start,
                          list(result.messages), None, result.known)

    def _add_totals(self, counters: dict[str, int]) -> None:
        for key, value in counters.items():
            self.totals[key] = self.totals.get(key, 0) + int(value)

    def row_labels(self) -> np.ndarray | None:
        """Which rows of the last batch were integrated together, shape (n,) int, or None.

        Rows with equal labels share a method and its constants (a propagator class,
        say). The system keeps them adjacent in the store, so that each group is a
        block stepped through views instead of gathered. None: no preference.
        """
        return None

    def export_memory(self) -> dict[str, np.ndarray]:
        """What the integrator remembers between steps and bases its choices on.

        For checkpoints: an integrator given it by :meth:`import_memory` continues bit
        for bit. None by default.
        """
        return {}

    def import_memory(self, memory: dict[str, np.ndarray]) -> None:  # noqa: B027 - no memory
        """Restore :meth:`export_memory` (validated; raises CONFIG naming a bad entry)."""

    @abstractmethod
    def _step(self, T: np.ndarray, radius: np.ndarray, bc: Boundary, dt: float,
              **context) -> StepResult:
        """Return the state after ``dt``; must not modify ``T`` unless ``start`` is set."""
