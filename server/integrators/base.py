"""Base class of the batched integrators: bookkeeping, corner cases, result checks.

A method file subclasses :class:`BatchIntegrator`, declares on the class what it
serves (``name``, ``models``, ``refuses``) and what it can do (``ledger_arrays``,
``modal_step``), and implements only :meth:`BatchIntegrator._step`.
The base's :meth:`~BatchIntegrator.advance`, which no method overrides, handles empty
batches and ``dt = 0``, validates every result (finite, T > 0) before it can leave the
server, keeps failed particles at their start state, and times the call. Composite
methods (``auto``, the equilibrium skip, cvode's fallback) step sub-batches through
:class:`~parscale.server.integrators.common.SubBatches` inside their ``_step``.

Numerical failure is data (the ``ok`` mask of :class:`StepReport`); only misuse
raises.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar, final

import numpy as np
from parscale.server.models.heat import Boundary
from parscale.server.models.state import StateArray
from parscale.server.solver import SolverSpec

if TYPE_CHECKING:
    from parscale.server.scene import Scene


class Diagnostic(str):
    """Why a particle (``row`` of the batch) or a whole batch (``row`` None) failed.

    A string (``"row 3: ..."``, as clients and logs see it) that carries its row and
    text as data, so a composite renumbers a sub-batch's rows without parsing.
    """

    row: int | None
    text: str

    def __new__(cls, row: int | None, text: str) -> Diagnostic:  # noqa: D102
        self = super().__new__(cls, text if row is None else f"row {row}: {text}")
        self.row, self.text = row, text
        return self

    def __reduce__(self):  # noqa: D105
        return (Diagnostic, (self.row, self.text))

    def moved(self, rows: np.ndarray | slice) -> Diagnostic:
        """The diagnostic with its row numbered in the batch whose ``rows`` it stepped."""
        if self.row is None:
            return self
        row = self.row + (rows.start or 0) if isinstance(rows, slice) else int(rows[self.row])
        return Diagnostic(row, self.text)

    def prefixed(self, prefix: str) -> Diagnostic:
        """The same diagnostic, its text behind ``prefix``."""
        return Diagnostic(self.row, prefix + self.text)


@dataclass
class StepContext:
    """Per-particle inputs of a step beyond the state, radius and boundary data.

    Attributes
    ----------
    T_fixed : ndarray, shape (n, M), or None
        Held temperatures, K: scenes with species and no heat equation.
    step_hint : ndarray, shape (n,), or None
        Each particle's next internal step, s (0: none yet); read and updated in place.
    ledger : dict of str to ndarray
        The integrator's per-particle ledger (:meth:`BatchIntegrator.ledger_arrays`),
        updated in place; missing arrays start fresh.
    T_particle : ndarray, shape (n,), or None
        The particle's mean temperature, K: the shrinking-core step's surface rate.

    """

    T_fixed: np.ndarray | None = None
    step_hint: np.ndarray | None = None
    ledger: dict[str, np.ndarray] = field(default_factory=dict)
    T_particle: np.ndarray | None = None

    def model_inputs(self) -> dict[str, np.ndarray]:
        """What the model's ``prepare``-like hooks take besides the data.

        ``T_fixed`` (scenes with species) and ``T_particle`` (the shrinking core), if set.
        """
        inputs = {} if self.T_fixed is None else {"T_fixed": self.T_fixed}
        if self.T_particle is not None:
            inputs["T_particle"] = self.T_particle
        return inputs

    def take(self, rows: slice | np.ndarray) -> StepContext:
        """The context of some rows (gathered: indices; views: a slice)."""

        def sub(a):
            return None if a is None else a[rows]

        return StepContext(
            sub(self.T_fixed),
            sub(self.step_hint),
            {k: v[rows] for k, v in self.ledger.items()},
            sub(self.T_particle),
        )

    def put(self, rows: slice | np.ndarray, sub: StepContext) -> None:
        """Write what a step of ``take(rows)`` updated back (step hints and the ledger)."""
        if isinstance(rows, slice):
            return  # views: written in place already
        if self.step_hint is not None:
            self.step_hint[rows] = sub.step_hint
        for name, values in self.ledger.items():
            values[rows] = sub.ledger[name]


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
    messages : list of Diagnostic
        Diagnostics for failed particles, each naming its row.
    extra : ndarray, shape (n, k), or None
        Mean rates of the model's further quadratures over the step (reactive
        models: reaction heat in W, then the molar flow of each gas species into
        the particle in kmol/s); zero for failed particles.
    known : dict of str to ndarray, shape (n,)
        Outputs of the new state the method computed on the way (the exact
        propagator: ``T_mean``, equal to the state's volume average to round-off),
        so that they need not be computed again; valid for the rows in ``ok``.
    finish : callable or None
        The rest of the step, left to the caller (a method that defers it): it writes
        the new state; nothing may read the state or change the batch before it ran.
        ``ok``, ``Q_mean`` and ``known`` are final already. None: nothing left.

    """

    method: str
    ok: np.ndarray
    Q_mean: np.ndarray
    methods: dict[str, int]
    counters: dict[str, int] = field(default_factory=dict)
    wall_time: float = 0.0
    messages: list[Diagnostic] = field(default_factory=list)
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

    Composites (methods that step sub-batches by other methods) also say which
    ``methods`` advanced how many particles, may name the ``method`` that did the work
    (when one did all of it), and set ``counted`` when they added their counters to
    the totals themselves (under their sub-methods' names).
    """

    T: np.ndarray
    Q_mean: np.ndarray
    ok: np.ndarray
    counters: dict[str, int] = field(default_factory=dict)
    messages: list[Diagnostic] = field(default_factory=list)
    start: np.ndarray | None = None
    extra: np.ndarray | None = None
    checked: bool = False
    known: dict[str, np.ndarray] = field(default_factory=dict)
    methods: dict[str, int] | None = None
    method: str | None = None
    counted: bool = False


class BatchIntegrator(ABC):
    """Advances a batch of particles by one coupling step with boundary data held constant.

    Parameters
    ----------
    model : HeatConduction, PorousParticle or ShrinkingCore
        The physics: it supplies ``valid_rows(state)`` and
        ``instant_rates(state, radius, bc, **inputs)``.
    solver : SolverSpec
        Tolerances and limits.

    Class attributes declare what a method serves and can do; the registry
    (:mod:`parscale.server.integrators`) and the system read them, never probe.

    """

    #: name in ``solver.integrator``, reports and checkpoints
    name: ClassVar[str] = "base"
    #: model families it steps (``heat``, ``porous``, ``shrinking_core``)
    models: ClassVar[frozenset[str]] = frozenset()
    #: whether a user may choose it by name (False: a scene implies it)
    selectable: ClassVar[bool] = True

    def __init__(self, model, solver: SolverSpec) -> None:
        self.model = model
        self.solver = solver
        self.totals: dict[str, int] = {}

    # -- what the method serves and keeps -------------------------------------------
    @classmethod
    def refuses(cls, scene: Scene) -> str | None:
        """Why this method cannot run ``scene`` (what to use instead), or None.

        Only called for scenes of a model family in :attr:`models`.
        """
        return None

    def ledger_arrays(self) -> dict[str, StateArray]:
        """The per-particle ledger the store keeps for this method (in the step context)."""
        return {}

    def accuracy_stats(self, ledger: dict[str, np.ndarray]) -> dict:
        """``stats``'s ``accuracy`` from the ledger (:meth:`ledger_arrays`); {} without one."""
        return {}

    def modal_step(
        self, store, sel: slice | np.ndarray, dt: float, ctx: StepContext
    ) -> StepReport | None:
        """Step the rows ``sel`` of ``store`` in its modal state, or None: not this method.

        Methods that keep the particle store's state in modal coordinates (the exact
        propagator, and ``auto`` when it takes the exact path) step it here; the others
        step node temperatures (:meth:`advance`). Called for ``dt > 0`` and rows.
        """
        return None

    # -- the step ---------------------------------------------------------------------
    @final
    def advance(
        self,
        state: np.ndarray,
        radius: np.ndarray,
        bc: Boundary,
        dt: float,
        ctx: StepContext | None = None,
    ) -> StepReport:
        """Advance ``state`` (updated in place for particles that succeed) by ``dt``.

        Parameters
        ----------
        state : ndarray, shape (n, width)
            Node temperatures in K, shape (n, M), for heat models; the flattened
            node-interleaved state for reactive models; core fractions (n, 1).
        radius : ndarray, shape (n,)
            Radii in m.
        bc : mapping of str to ndarray, shape (n,)
            Boundary values of the scene's surface kind.
        dt : float
            Step in s (>= 0).
        ctx : StepContext, optional
            Further per-particle inputs (held temperatures, step hints, the ledger).

        """
        if not np.isfinite(dt) or dt < 0:
            raise ValueError(f"dt must be finite and >= 0, got {dt}")
        ctx = StepContext() if ctx is None else ctx
        start = time.perf_counter()
        n = state.shape[0]
        if n == 0 or dt == 0.0:
            q, extra = self.model.instant_rates(state, radius, bc, **ctx.model_inputs())
            return StepReport(
                self.name,
                np.ones(n, bool),
                q,
                {self.name: n} if n else {},
                wall_time=time.perf_counter() - start,
                extra=extra,
            )
        result = self._step(state, radius, bc, dt, ctx)
        if (
            result.checked
            and result.extra is None
            and result.ok.all()
            and np.isfinite(result.Q_mean).all()
        ):  # the common case, in short
            if result.T is not state:
                state[...] = result.T
            return self.report_in_place(result, start)
        ok = result.ok if result.checked else result.ok & self.model.valid_rows(result.T)
        ok = ok & np.isfinite(result.Q_mean)
        extra = result.extra
        if extra is not None:
            ok &= np.isfinite(extra).all(axis=1)
        unphysical = np.flatnonzero(result.ok & ~ok)
        messages = list(result.messages) + [
            Diagnostic(
                int(r),
                f"{self.name} returned a state that is not physical "
                "(non-finite, T <= 0 K or a negative concentration)",
            )
            for r in unphysical[:10]
        ]
        n_ok = int(ok.sum())
        if result.T is state:  # updated in place: put failed rows back
            if n_ok < n and result.start is not None:
                state[~ok] = result.start[~ok]
            elif n_ok < n and not (result.checked and np.array_equal(ok, result.ok)):
                raise RuntimeError(
                    f"{self.name} updated the state in place without a start "
                    "copy, and rows it did not put back are not valid"
                )
        elif n_ok == n:
            state[...] = result.T
        else:
            state[ok] = result.T[ok]
        q = np.where(ok, result.Q_mean, 0.0)
        if extra is not None:
            extra = np.where(ok[:, None], extra, 0.0)
        return self._report(result, ok, q, messages, extra, start)

    def report_in_place(self, result: StepResult, start: float) -> StepReport:
        """The report of a ``checked`` result whose state is where it belongs.

        For methods that wrote every row's new state (failed rows: their start state)
        themselves; ``result.ok`` is final (it covers ``Q_mean``) and its messages say
        why rows failed; ``start`` is the call's ``perf_counter`` start time.
        """
        if not result.checked or result.extra is not None:
            raise ValueError("report_in_place needs a checked result without extra rates")
        ok = result.ok
        all_ok = bool(ok.all())
        q = result.Q_mean
        if not all_ok:  # (a copy: the result's own array is left as it was)
            q = q.copy()
            q[~ok] = 0.0
        return self._report(result, ok, q, list(result.messages), None, start, all_ok)

    def _report(
        self,
        result: StepResult,
        ok: np.ndarray,
        q: np.ndarray,
        messages: list[Diagnostic],
        extra: np.ndarray | None,
        start: float,
        all_ok: bool | None = None,
    ) -> StepReport:
        n_ok = ok.size if all_ok else int(ok.sum())  # (all_ok: known to the caller)
        if n_ok < ok.size:  # every failed row is named by a diagnostic
            named = {m.row for m in messages}
            messages = messages + [
                Diagnostic(
                    int(r),
                    f"{self.name} could not step the particle to a physical "
                    "state; start state kept",
                )
                for r in np.flatnonzero(~ok)[:10]
                if int(r) not in named
            ]
        if result.methods is None:
            methods = {self.name: n_ok} if n_ok else {}
        elif n_ok == int(result.ok.sum()):
            methods = result.methods
        else:  # rows the base refused after all: not advanced
            methods = dict(result.methods)
            lost = int(result.ok.sum()) - n_ok
            for key in sorted(methods, key=methods.get, reverse=True):
                cut = min(lost, methods[key])
                methods[key] -= cut
                lost -= cut
            methods = {k: v for k, v in methods.items() if v}
        if not result.counted:
            self._add_totals(result.counters)
        return StepReport(
            result.method or self.name,
            ok,
            q,
            methods,
            result.counters,
            time.perf_counter() - start,
            messages,
            extra,
            result.known,
        )

    def _add_totals(self, counters: dict[str, int]) -> None:
        for key, value in counters.items():
            self.totals[key] = self.totals.get(key, 0) + int(value)

    def rows_independent(self) -> bool:
        """Whether each row of the last batch was stepped from its own data alone.

        True: a row's results do not depend on the others' or on its place in the batch
        (bit for bit), so the system may reorder rows freely. False (the default): they
        may, at round-off (one CVODE over the batch, say).
        """
        return False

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
    def _step(
        self, state: np.ndarray, radius: np.ndarray, bc: Boundary, dt: float, ctx: StepContext
    ) -> StepResult:
        """Return the state after ``dt``; must not modify ``state`` unless ``start`` is set."""
