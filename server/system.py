"""The particles a server holds and the operations on them, free of any transport.

:class:`ParticleSystem` ties a :class:`~parscale.server.scene.Scene`, the
:class:`~parscale.server.store.ParticleStore`, the heat model and the chosen
integrator together. Every operation validates all of its input before it
changes anything; errors name the field, the ids and what was expected.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import replace

import numpy as np
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.protocol.fields import BOUNDARY_FIELDS, OUTPUT_FIELDS
from parscale.server import clock, passes
from parscale.server.bindings import MODELS
from parscale.server.bindings.base import take
from parscale.server.integrators import LEDGER_NAMES
from parscale.server.records import AdvanceResult, SystemState
from parscale.server.scene import Scene
from parscale.server.store import ParticleStore, as_id_array
from parscale.server.validation import (
    FUSED_MIN,
    check_bounds,
    check_radius,
    checked_field,
    per_gas_species,
    per_particle,
    permuted_block,
    reset,
    row_block,
    times_fit,
)

DEFAULT_OUTPUTS = ("T_surface", "T_centre", "T_mean", "Q_surface")
#: Outputs that do not read the new state: with these and the ones the step computed on
#: the way (its ``known``), the rest of a step may wait until after the reply.
AFTER_REPLY_OUTPUTS = frozenset({"Q_surface", "time", "radius", "E_resize"})
#: What a deferred step can answer: those, and what the exact step computes first.
DEFERRABLE_OUTPUTS = AFTER_REPLY_OUTPUTS | {"T_surface", "T_centre", "T_mean"}
#: Blocks of at least this many rows are kept sorted by the integrator's row labels.
GROUP_MIN_ROWS = 256
#: ... when their groups are split into more than (2 per label + 1 per this many rows) runs:
#: rows that change group now and then (or two integrators' labels that differ in a few
#: rows) cost no sort.
GROUP_SORT_SLACK = 32


def compile_step_kernels() -> float:
    """Compile (or load from the numba cache) the one-pass checks of a step; seconds taken.

    The boundary and time checks, the id comparison, the per-step reset and the flux
    surface input compile when first called; this does it ahead (a server's start-up, an
    image's build), as :func:`parscale.server.integrators.modal_kernels.compile_kernels`.
    """
    from parscale.server.models.heat import _flux_input
    from parscale.server.store import _equal_ids, _mark_stepped
    from parscale.server.validation import _all_within

    start = time.perf_counter()
    values, ids = np.ones(2), np.arange(2)
    # a request's arrays arrive read-only (views of the message): numba compiles those apart
    frozen_values, frozen_ids = values.copy(), ids.copy()
    frozen_values.flags.writeable = frozen_ids.flags.writeable = False
    for v in (values, frozen_values):
        _all_within(v, 0.0, 2.0, True)
        _flux_input(values, 1.0, v, v, v, v, np.empty(2))
    times_fit(values, 1.0, clock.RESOLUTION, 1.0, 1e-3)
    reset(values.copy(), 1.0)
    for i in (ids, frozen_ids):
        _equal_ids(i, ids)
    _mark_stepped(np.zeros(2, bool), np.zeros(2), np.zeros(2), values, values)
    for src in (values, frozen_values):  # (the copies into the store; a strided one too)
        passes.copy(np.empty(2), src)
    passes.copy(np.empty(4)[::2], values)
    passes.add(values.copy(), 1.0)
    passes.compile_parallel()
    return time.perf_counter() - start


class ParticleSystem:
    """All particles of one scene.

    Parameters
    ----------
    scene : Scene
        Validated scene.
    integrator : str, optional
        Overrides ``scene.solver.integrator``.

    """

    def __init__(self, scene: Scene, integrator: str | None = None) -> None:
        self.scene = scene
        #: the scene's model family: its model, integrator, state arrays and outputs
        self.binding = MODELS[scene.model_name](scene, integrator or scene.solver.integrator)
        #: every per-particle array the store keeps beyond the state (see StateArray)
        self.arrays = self.binding.state_arrays()
        #: the integrator's per-particle ledger (names of ``arrays``)
        self.ledger = tuple(self.integrator.ledger_arrays())
        self.store = ParticleStore(
            scene.grid.nodes,
            self.binding.boundary_defaults(),
            extras={k: (a.shape, a.initial) for k, a in self.arrays.items()},
        )
        #: boundary fields this scene accepts (``T_reset`` always)
        self.boundary_fields = scene.boundary_fields
        #: outputs this scene can return
        self.output_names = tuple(n for n in OUTPUT_FIELDS if n not in self.binding.missing_outputs)
        self._getters = {**self._common_getters(), **self.binding.output_getters()}
        self.steps = 0
        self.particle_steps = 0
        self.method_counts: dict[str, int] = {}
        #: the rest of a deferred step (see :meth:`advance`), run by :meth:`finish_step`
        self._pending: list[Callable[[], None]] = []

    @property
    def model(self):
        """The physical model the integrator steps (None: an isothermal shrinking core)."""
        return self.binding.model

    @property
    def integrator(self):
        """The integrator of the scene's model family."""
        return self.binding.integrator

    @integrator.setter
    def integrator(self, integrator) -> None:
        self.binding.use(integrator)

    @property
    def n_gas(self) -> int:
        """Gas species of the scene (the columns of per-gas-species fields)."""
        return len(self.scene.gas_names)

    @property
    def n(self) -> int:
        """Number of particles held."""
        return self.store.n

    # -- membership ----------------------------------------------------------
    def add(self, ids, radius, T_initial, time=0.0, c_initial=None) -> None:
        """Add particles.

        Parameters
        ----------
        ids : array_like of int, shape (k,)
            New, unique global ids.
        radius : float or array_like, shape (k,)
            Radii in m, within ``RADIUS_RANGE`` (1e-9 .. 1e3 m).
        T_initial : float, array_like of shape (k,) or (k, M)
            Uniform initial temperature per particle, or a full profile, in K (> 0).
        time : float or array_like, shape (k,)
            Each particle's start time in s.
        c_initial : array_like of shape (k, K) or (k, M, K), optional
            Scenes with species: initial concentrations in kmol/m^3 (>= 0; gas per m^3
            of pore gas, solid and liquid per m^3 of particle), uniform or as profiles;
            default the scene's ``species.<name>.initial`` values.

        """
        self.finish_step()
        ids = as_id_array(ids)
        k = ids.size
        radius = per_particle("radius", radius, k, ids)
        check_radius(radius, ids)
        time = per_particle("time", time, k, ids)
        clock.check_start_times(time, ids)
        T = np.asarray(T_initial, dtype=float)
        m = self.scene.grid.nodes
        if T.ndim == 2:
            if T.shape != (k, m):
                raise ParscaleError(
                    ErrorCode.SHAPE_MISMATCH,
                    f"expected shape ({k}, {m}) for a profile, got {T.shape}",
                    "T_initial",
                )
            flat = T
        else:
            flat = per_particle("T_initial", T, k, ids)[:, None]
        check_bounds("T_initial", flat, ids)
        initial = self.binding.initial_arrays(ids, c_initial)
        rows = self.store.add(ids, radius, np.broadcast_to(flat, (k, m)), time)
        for name, values in initial.items():
            self.store.extra(name)[rows] = values

    def remove(self, ids) -> None:
        """Remove particles by id (all must exist)."""
        self.finish_step()
        self.store.remove(as_id_array(ids))

    # -- boundary data ---------------------------------------------------------
    def _validated_boundary(
        self, ids: np.ndarray, boundary: Mapping[str, object]
    ) -> dict[str, np.ndarray]:
        accepted = self.boundary_fields
        values = {}
        for name, value in boundary.items():
            if name not in accepted:
                raise ParscaleError(
                    ErrorCode.UNKNOWN_FIELD,
                    f"not a boundary field of this {self.scene.boundary.kind!r} "
                    f"scene; accepted: {', '.join(accepted)}",
                    name,
                )
            if BOUNDARY_FIELDS[name].shape == "n,G":
                values[name] = per_gas_species(name, value, ids, self.scene.gas_names)
                check_bounds(name, values[name], ids)
                continue
            arr = checked_field(name, value, ids)  # finite, the field table's bounds
            self.binding.check_boundary(name, arr, ids, self.store)
            values[name] = arr
        return values

    def set_boundary(self, ids, **boundary) -> None:
        """Set held boundary values of the given particles (``T_reset`` resets now)."""
        self.finish_step()
        ids = as_id_array(ids)
        rows = self.store.rows(ids)
        values = self._validated_boundary(ids, boundary)
        self._apply_boundary(rows, values)

    def _apply_boundary(self, rows: np.ndarray | slice, values: Mapping[str, np.ndarray]) -> None:
        """Write validated boundary values (in the order of ``rows``: indices or a block)."""
        for name, arr in values.items():
            if name == "T_reset":
                self.store.T_for_update(rows)[rows] = arr[:, None]
            elif name == "radius":  # (gathers: it reads old and new)
                self.binding.apply_radius(
                    self.store,
                    np.arange(rows.start, rows.stop) if isinstance(rows, slice) else rows,
                    arr,
                )
            elif isinstance(rows, slice):  # (a view: written in place)
                passes.copy(self.store.boundary(name)[rows], arr)
            else:
                self.store.boundary(name)[rows] = arr

    def check_time(
        self,
        ids: np.ndarray,
        rows: np.ndarray,
        t,
        sel: slice | np.ndarray | None = None,
        dt: float = 1.0,
    ) -> None:
        """Refuse a step of ``dt`` from ``t`` (None: not given) that does not fit the times.

        See :func:`parscale.server.clock.check_step`; ``sel``: the rows as a slice when
        they are one block (read as a view). One compiled pass when every particle fits
        (``t`` one number or None); the checks that raise otherwise.
        """
        own = self.store.time[rows if sel is None else sel]
        scalar = t is None or (
            isinstance(t, float | int) and not isinstance(t, bool) and math.isfinite(t)
        )
        if (
            scalar
            and own.size >= FUSED_MIN
            and times_fit(own, dt, clock.RESOLUTION, math.nan if t is None else t, clock.MATCH * dt)
        ):
            return
        clock.check_step(own, t, dt, ids)

    # -- stepping ----------------------------------------------------------------
    def advance(
        self,
        ids,
        dt: float,
        boundary: Mapping[str, object] | None = None,
        *,
        t=None,
        outputs: Iterable[str] = DEFAULT_OUTPUTS,
        defer: bool = False,
    ) -> AdvanceResult:
        """Advance the given particles by one coupling step ``dt``.

        Parameters
        ----------
        ids : array_like of int, shape (k,)
            Particles to step (unique, all held).
        dt : float
            Coupling step in s (> 0).
        boundary : mapping of str to float or ndarray of shape (k,), optional
            New boundary values (:data:`~parscale.protocol.fields.BOUNDARY_FIELDS`); fields
            not given keep their held values.
        t : float or ndarray of shape (k,), optional
            The time the caller believes the particles are at; a mismatch is refused.
        outputs : iterable of str
            Names from :data:`~parscale.protocol.fields.OUTPUT_FIELDS` to return.
        defer : bool
            Return as soon as the outputs are known and leave the rest of the step (the
            exact propagator's product for the new state, when it proved the step valid
            from its inputs' ranges) to :meth:`finish_step`, which every other method
            runs first: a server replies in between. Only :data:`DEFERRABLE_OUTPUTS`
            allow it. The results agree with an undeferred step's to round-off, and do
            not depend on when the step is finished.

        """
        self.finish_step()
        ids = as_id_array(ids)
        rows, sel = self.store.lookup(ids)
        dt = clock.checked_dt(dt)
        outputs = self._check_outputs(outputs)
        values = self._validated_boundary(ids, boundary or {})
        self.check_time(ids, rows, t, sel, dt)
        # everything is valid: from here on, state changes (sel: a slice for a contiguous
        # block of rows, read and written through views, no gathers)
        for name, array in self.arrays.items():  # changes since the previous step
            if array.per_step:
                held = self.store.extra(name)[sel]
                if isinstance(sel, slice) and held.flags.c_contiguous and held.size:
                    reset(held.reshape(-1), array.initial)  # (a view: in place)
                else:
                    self.store.extra(name)[sel] = array.initial
        self._apply_boundary(sel, values)
        request_ids, position = ids, None
        if not isinstance(sel, slice):  # the rows of a block in another order: step the block
            block = permuted_block(rows)  # through views, reorder only per-particle results
            if block is not None:
                sel, position = block, rows - block.start
                rows = np.arange(block.start, block.stop)
                ids = self.store.ids[sel].copy()
        report = self.binding.advance(
            self.store, rows, sel, dt, defer and set(outputs) <= DEFERRABLE_OUTPUTS, self._pending
        )
        ok = report.ok
        all_ok = bool(ok.all())
        self.steps += 1
        self.particle_steps += ok.size if all_ok else int(ok.sum())
        for method, count in report.methods.items():
            self.method_counts[method] = self.method_counts.get(method, 0) + count
        known = report.known if report.known and all_ok else None
        if self._pending and not (
            known is not None and set(outputs) <= AFTER_REPLY_OUTPUTS.union(known)
        ):
            self.finish_step()
        out = self._outputs(ids, outputs, rows=rows, sel=sel, known=known)
        if position is not None:  # back to the order of the request
            out = {name: np.ascontiguousarray(value[position]) for name, value in out.items()}
            report = replace(
                report,
                ok=ok[position],
                Q_mean=report.Q_mean[position],
                extra=None if report.extra is None else report.extra[position],
                known={k: v[position] for k, v in report.known.items()},
            )
            ok = report.ok
        if isinstance(sel, slice):

            def tidy(sel=sel, position=position):
                if position is None or not self._adopt_request_order(sel, position):
                    self._keep_groups_together(sel)

            if self._pending:
                self._pending.append(tidy)
            else:
                tidy()
        return AdvanceResult(
            request_ids,
            ok,
            out,
            report,
            request_ids[:0].copy() if all_ok else request_ids[~ok],
            bool(self._pending),
        )  # (only a deferred step leaves any)

    def finish_step(self) -> float:
        """Run the rest of a step :meth:`advance` deferred; returns its wall time in s (0: none)."""
        if not self._pending:
            return 0.0
        start = time.perf_counter()
        pending, self._pending = self._pending, []
        for part in pending:
            part()
        return time.perf_counter() - start

    def _adopt_request_order(self, block: slice, position: np.ndarray) -> bool:
        """Put the rows of ``block`` in the order of the request just stepped; whether done.

        A client that sends its particles in an order of its own (a DEM's atom order, which
        changes only when it sorts its atoms) then finds them in that order in its next
        steps, and each is stepped through views without a sorted look-up or gathers. Not
        done where the integrator groups rows (:meth:`_keep_groups_together` sorts them by
        :meth:`row_labels`: the two orders would undo each other every step), nor where a
        row's results could depend on its place in the batch (``rows_independent``: one
        CVODE over the batch, say), so that no reply changes, not even at round-off.
        """
        if not self.integrator.rows_independent():
            return False
        labels = self.integrator.row_labels()
        n = block.stop - block.start
        if labels is not None and labels.size == n and n and (labels != labels[0]).any():
            return False
        self.store.permute(block.start, position)
        return True

    def _keep_groups_together(self, block: slice) -> None:
        """Sort the rows of a stepped block by the integrator's :meth:`row_labels`.

        Rows integrated together then form blocks, stepped through views next time
        (the request's order does not matter: see :meth:`advance`). Only blocks of
        :data:`GROUP_MIN_ROWS` or more are sorted, and only when their groups are split
        into many runs, so rows that change group now and then cost no sort.
        """
        n = block.stop - block.start
        labels = self.integrator.row_labels() if n >= GROUP_MIN_ROWS else None
        if labels is None or labels.size != n:
            return
        runs = int(np.count_nonzero(labels[1:] != labels[:-1])) + 1
        if runs <= 2 * int(labels.max()) + 2 + n // GROUP_SORT_SLACK:
            return
        self.store.permute(block.start, np.argsort(labels, kind="stable"))

    def _check_outputs(self, names: Iterable[str]) -> tuple[str, ...]:
        names = tuple(names)
        for name in names:
            if name not in self.output_names:
                what = "not an output of this scene" if name in OUTPUT_FIELDS else "unknown output"
                raise ParscaleError(
                    ErrorCode.UNKNOWN_FIELD,
                    f"{what}; available: {', '.join(self.output_names)}",
                    name,
                )
        return names

    def outputs(
        self,
        ids,
        names: Iterable[str] = DEFAULT_OUTPUTS,
        *,
        rows: np.ndarray | None = None,
        sel: slice | np.ndarray | None = None,
        known: Mapping[str, np.ndarray] | None = None,
    ) -> dict[str, np.ndarray]:
        """Current per-particle outputs for ``ids`` (see ``OUTPUT_FIELDS``), in the order of ids.

        ``known`` holds outputs of the current state that the last step already computed
        (in the order of ``ids``); they are returned instead of being computed again.
        """
        self.finish_step()
        return self._outputs(ids, names, rows=rows, sel=sel, known=known)

    def _outputs(
        self,
        ids,
        names: Iterable[str],
        *,
        rows: np.ndarray | None = None,
        sel: slice | np.ndarray | None = None,
        known: Mapping[str, np.ndarray] | None = None,
    ) -> dict[str, np.ndarray]:
        """:meth:`outputs` without finishing a deferred step (its names must allow that)."""
        names = self._check_outputs(names)
        if rows is None:
            ids = as_id_array(ids)
            rows = self.store.rows(ids)
        if sel is None:  # a contiguous block: read the store through views
            sel = row_block(rows)
        known = known or {}
        return {
            name: np.ascontiguousarray(
                known[name] if name in known else self._getters[name](self.store, rows, sel)
            )
            for name in names
        }

    def _common_getters(self) -> dict:
        """Getters ``(store, rows, sel) -> array`` of the outputs every family has."""
        volume_average = self.scene.grid.volume_average
        return {
            "T_surface": lambda s, rows, sel: take(s.T[:, -1], rows, sel),
            "T_centre": lambda s, rows, sel: take(s.T[:, 0], rows, sel),
            "T_mean": lambda s, rows, sel: volume_average(s.T[sel]),
            "Q_surface": lambda s, rows, sel: take(s.Q_surface, rows, sel),
            "time": lambda s, rows, sel: take(s.time, rows, sel),
            "radius": lambda s, rows, sel: take(s.radius, rows, sel),
            "T_profile": lambda s, rows, sel: take(s.T, rows, sel),
            "E_resize": lambda s, rows, sel: take(s.extra("E_resize"), rows, sel),
        }

    def stats(self) -> dict:
        """Counts and integrator totals; with ``auto``'s accuracy ledger its error bounds.

        ``accuracy``: ``target`` (K), ``bound_max`` / ``bound_mean`` (K) of each particle's
        bound on the error its skipping and lumping has cost so far (spent plus the
        current episode), ``cheap`` (particles skipped or lumped in their last step).
        """
        self.finish_step()
        stats = {
            "particles": self.n,
            "steps": self.steps,
            "particle_steps": self.particle_steps,
            "integrator": self.integrator.name,
            "methods": dict(self.method_counts),
            "counters": dict(self.integrator.totals),
        }
        if self.ledger:
            stats["accuracy"] = self.integrator.accuracy_stats(
                {name: self.store.extra(name) for name in self.ledger}
            )
        return stats

    # -- checkpoint support --------------------------------------------------------
    def export_state(self) -> SystemState:
        """Copy of the whole state, in store row order (see :class:`SystemState`)."""
        self.finish_step()
        s = self.store
        s.leave_modal()  # a restored system starts from these nodes: so does this one
        return SystemState(
            ids=s.ids.copy(),
            radius=s.radius.copy(),
            time=s.time.copy(),
            T=s.T.copy(),
            Q_surface=s.Q_surface.copy(),
            boundary={name: s.boundary(name).copy() for name in s.boundary_names},
            integrator=self.integrator.name,
            integrator_state=self.integrator.export_memory(),
            counters={
                "steps": self.steps,
                "particle_steps": self.particle_steps,
                "methods": dict(self.method_counts),
                "integrator_totals": dict(self.integrator.totals),
            },
            extras={name: s.extra(name).copy() for name in s.extra_names},
        )

    @classmethod
    def from_state(
        cls, scene: Scene, state: SystemState, integrator: str | None = None
    ) -> ParticleSystem:
        """A new system holding ``state``, validated as strictly as ``add`` and ``set``.

        Rows keep their order, so a restored system steps bit for bit like the one
        that was saved. ``integrator`` overrides ``state.integrator``; the integrator's
        remembered classes are restored only when the name is unchanged.

        Raises
        ------
        ParscaleError
            Naming the field that is wrong (shape, NaN, T <= 0, duplicate id, ...).

        """
        system = cls(scene, integrator or state.integrator)
        names = system.store.boundary_names
        if set(state.boundary) != set(names):
            raise ParscaleError(
                ErrorCode.CONFIG,
                f"expected the boundary fields of a "
                f"{scene.boundary.kind!r} scene ({', '.join(names)}), got "
                f"{', '.join(state.boundary) or 'none'}",
                "boundary",
            )
        ids = as_id_array(state.ids)
        T = np.asarray(state.T, dtype=float)
        if T.ndim != 2:
            raise ParscaleError(
                ErrorCode.SHAPE_MISMATCH,
                f"expected shape ({ids.size}, {scene.grid.nodes}), got {T.shape}",
                "T",
            )
        extras = dict(state.extras)
        for name in LEDGER_NAMES:  # a ledger only where it is kept
            if name in system.ledger:
                array = system.arrays[name]
                extras.setdefault(name, np.full((ids.size, *array.shape), array.initial))
            else:
                extras.pop(name, None)
        if set(extras) != set(system.store.extra_names):
            raise ParscaleError(
                ErrorCode.CONFIG,
                "expected the state arrays "
                f"{', '.join(system.store.extra_names)} for this "
                f"scene, got {', '.join(extras) or 'none'}",
                "state",
            )
        system.add(ids, state.radius, T, state.time)  # C is the state itself: set below
        values = system._validated_boundary(ids, state.boundary)
        q = per_particle("Q_surface", state.Q_surface, ids.size, ids)
        rows = np.arange(ids.size)
        system._apply_boundary(rows, values)
        system.store.Q_surface[:] = q
        for name, (shape, _) in system.store.extra_specs.items():
            arr = np.asarray(extras[name], dtype=float)
            if arr.shape != (ids.size, *shape) or not np.isfinite(arr).all():
                raise ParscaleError(
                    ErrorCode.INVALID_VALUE,
                    f"expected finite values of shape {(ids.size, *shape)}, got {arr.shape}",
                    name,
                )
            system.store.extra(name)[:] = arr
        system.binding.check_restored(system.store)
        c = state.counters
        system.steps = int(c.get("steps", 0))
        system.particle_steps = int(c.get("particle_steps", 0))
        system.method_counts = {str(k): int(v) for k, v in c.get("methods", {}).items()}
        system.integrator.totals = {
            str(k): int(v) for k, v in c.get("integrator_totals", {}).items()
        }
        if system.integrator.name == state.integrator:
            system.integrator.import_memory(state.integrator_state)
        return system
