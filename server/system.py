"""The particles a server holds and the operations on them, free of any transport.

:class:`ParticleSystem` ties a :class:`~parscale.server.scene.Scene`, the
:class:`~parscale.server.store.ParticleStore`, the heat model and the chosen
integrator together. Every operation validates all of its input before it
changes anything; errors name the field, the ids and what was expected.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.protocol.fields import OUTPUT_FIELDS
from parscale.server import clock
from parscale.server.integrators import INTEGRATORS, StepReport
from parscale.server.integrators.auto import ACCURACY_STATE
from parscale.server.integrators.equilibrium import LEDGER_STATE, EquilibriumSkipIntegrator
from parscale.server.integrators.shrinking_core import ShrinkingCoreIntegrator
from parscale.server.models.heat import HeatConduction
from parscale.server.models.porous import PorousParticle
from parscale.server.models.shrinking_core import SHRINKING_CORE_BOUNDARY
from parscale.server.models.species import SPECIES_BOUNDARY_DEFAULTS
from parscale.server.remap import remap
from parscale.server.scene import Scene
from parscale.server.store import ParticleStore, as_id_array
from parscale.server.validation import (
    check_bounds,
    check_radius,
    per_gas_species,
    per_particle,
    permuted_block,
    row_block,
)

DEFAULT_OUTPUTS = ("T_surface", "T_centre", "T_mean", "Q_surface")
#: Outputs that do not read the new state: with these and the ones the step computed on
#: the way (its ``known``), the rest of a step may wait until after the reply.
AFTER_REPLY_OUTPUTS = frozenset({"Q_surface", "time", "radius", "E_resize"})
#: What a deferred step can answer: those, and what the exact step computes first.
DEFERRABLE_OUTPUTS = AFTER_REPLY_OUTPUTS | {"T_surface", "T_centre", "T_mean"}
#: Outputs of scenes with species only, and those that need a heat equation.
SPECIES_OUTPUTS = ("N_surface", "Q_reaction", "conversion", "c_mean", "c_surface", "c_profile",
                   "N_resize")
HEAT_ONLY_OUTPUTS = ("energy", "E_resize")
#: Outputs of the resolved species model that a shrinking core does not have.
PROFILE_SPECIES_OUTPUTS = ("c_mean", "c_surface", "c_profile", "N_resize")
#: Integrators that run scenes with species (``auto`` means ``rosenbrock`` there).
REACTIVE_INTEGRATORS = ("rosenbrock", "cvode")
#: Every per-particle ledger an integrator may keep (``ledger_specs``), for restores.
LEDGER_NAMES = (*ACCURACY_STATE, *LEDGER_STATE)
#: Blocks of at least this many rows are kept sorted by the integrator's row labels.
GROUP_MIN_ROWS = 256
#: ... when their groups are split into more than (2 per label + 1 per this many rows) runs:
#: rows that change group now and then (or two integrators' labels that differ in a few
#: rows) cost no sort.
GROUP_SORT_SLACK = 32


@dataclass
class AdvanceResult:
    """Outcome of :meth:`ParticleSystem.advance` for the ids given, in their order.

    Attributes
    ----------
    ids : ndarray of int64, shape (k,)
    ok : ndarray of bool, shape (k,)
        False where the integrator failed; those particles kept their start state and time.
    outputs : dict of str to ndarray
        Requested outputs (see :data:`parscale.protocol.fields.OUTPUT_FIELDS`).
    report : StepReport
        Integrator report (method, counters, wall time).
    failed_ids : ndarray of int64
        The ids not ok.
    deferred : bool
        The new state is not computed yet: :meth:`ParticleSystem.finish_step` (which
        every other method of the system runs first) computes it.

    """

    ids: np.ndarray
    ok: np.ndarray
    outputs: dict[str, np.ndarray]
    report: StepReport
    failed_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    deferred: bool = False


@dataclass
class SystemState:
    """Everything needed to continue a :class:`ParticleSystem` bit for bit (arrays in row order).

    Attributes
    ----------
    ids : ndarray of int64, shape (n,)
    radius : ndarray, shape (n,)
        m.
    time : ndarray, shape (n,)
        Each particle's own time, s.
    T : ndarray, shape (n, M)
        Node temperatures, K, centre first.
    Q_surface : ndarray, shape (n,)
        Mean heat flow into each particle over its last step, W.
    boundary : dict of str to ndarray, shape (n,)
        Held boundary values, one entry per boundary field of the scene.
    integrator : str
        Integrator name in use.
    integrator_state : dict of str to ndarray
        What the integrator remembers between steps and bases its choices on:
        ``exact_cache`` (c, 3) = (dt s, radius m, h W/(m^2 K)) of the cached propagator
        classes, least recently used first; ``auto_last_keys`` (k, 2) = (radius, h) of
        the classes ``auto`` saw in its last step. Missing when the integrator has none.
    counters : dict
        ``steps``, ``particle_steps``, ``methods`` (dict) and ``integrator_totals`` (dict).
    extras : dict of str to ndarray
        ``E_resize`` (n,) J; scenes with species add ``C`` (n, M, K) concentrations in
        kmol/m^3, ``Q_reaction`` (n,) W and ``N_surface`` (n, G) kmol/s over the last
        step, ``N_resize`` (n, K) kmol, and ``step_hint`` (n,) s, the integrator's next
        internal step per particle. Per-gas-species boundary fields have shape (n, G).

    """

    ids: np.ndarray
    radius: np.ndarray
    time: np.ndarray
    T: np.ndarray
    Q_surface: np.ndarray
    boundary: dict[str, np.ndarray]
    integrator: str
    integrator_state: dict[str, np.ndarray] = field(default_factory=dict)
    counters: dict[str, Any] = field(default_factory=dict)
    extras: dict[str, np.ndarray] = field(default_factory=dict)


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
        name = integrator or scene.solver.integrator
        #: the shrinking-core model and its exact step (None unless the scene has one)
        self.core = scene.core
        self.core_stepper = None if self.core is None else \
            ShrinkingCoreIntegrator(self.core, scene.solver)
        if self.core is not None and scene.isothermal and name in ("auto", "exact",
                                                                   "shrinking_core"):
            name = "shrinking_core"
        elif name not in INTEGRATORS:
            raise ParscaleError(ErrorCode.CONFIG, f"unknown integrator {name!r}; known: "
                                f"{', '.join(INTEGRATORS)}", "solver.integrator")
        defaults: dict[str, Any] = dict(scene.boundary.defaults)
        extras: dict[str, tuple[tuple[int, ...], float]] = {"E_resize": ((), 0.0)}
        self.reactive = scene.reactive
        self.n_gas = 0
        if self.reactive:
            chem = scene.chemistry
            surface = "flux" if scene.isothermal else scene.boundary.kind
            self.model = PorousParticle(scene.grid, chem, scene.material, surface,
                                        c_floor=100.0 * scene.solver.atol_concentration)
            # auto: rosenbrock, skipping the particles in equilibrium with an accuracy target
            if name == "auto" and scene.solver.accuracy_concentration is None:
                name = "rosenbrock"
            if name not in REACTIVE_INTEGRATORS and name != "auto":
                raise ParscaleError(ErrorCode.CONFIG, f"integrator {name!r} cannot run a scene "
                                    f"with species; use one of {', '.join(REACTIVE_INTEGRATORS)}"
                                    " or auto", "solver.integrator")
            self.n_gas = len(chem.gas)
            if self.n_gas:
                defaults.update({f: chem.boundary_defaults(f) for f in SPECIES_BOUNDARY_DEFAULTS})
            m, k = scene.grid.nodes, len(chem.species)
            extras.update({"C": ((m, k), 0.0), "Q_reaction": ((), 0.0),
                           "N_surface": ((self.n_gas,), 0.0), "step_hint": ((), 0.0),
                           "N_resize": ((k,), 0.0)})
        elif self.core is not None:
            self.n_gas = len(scene.gas_names)
            defaults.update({f: self.core.boundary_defaults(f) for f in SHRINKING_CORE_BOUNDARY})
            extras.update({"core_fraction": ((), 1.0), "Q_reaction": ((), 0.0),
                           "N_surface": ((self.n_gas,), 0.0)})
            self.model = None if scene.isothermal else \
                HeatConduction(scene.grid, scene.material, scene.boundary.kind)
        else:
            self.model = HeatConduction(scene.grid, scene.material, scene.boundary.kind)
        if name == "rosenbrock" and not self.reactive:
            raise ParscaleError(ErrorCode.CONFIG, "'rosenbrock' is for scenes with species",
                                "solver.integrator")
        if name == "shrinking_core" and self.model is not None:
            raise ParscaleError(ErrorCode.CONFIG, "'shrinking_core' is implied by an isothermal "
                                "shrinking-core scene; the heat equation needs a heat "
                                "integrator", "solver.integrator")
        self.integrator = self.core_stepper if name == "shrinking_core" else \
            EquilibriumSkipIntegrator(self.model, scene.solver) if self.reactive and \
            name == "auto" else INTEGRATORS[name](self.model, scene.solver)
        #: the per-particle ledger of ``auto``'s accuracy target (store arrays and their
        #: initial values), if it keeps one
        self.ledger_specs: dict[str, tuple[tuple[int, ...], float]] = dict(
            getattr(self.integrator, "ledger_specs", None) or {})
        self.ledger = tuple(self.ledger_specs)
        extras.update(self.ledger_specs)
        self.store = ParticleStore(scene.grid.nodes, defaults, extras=extras,
                                   spare_nodes=self._swap_columns())
        #: boundary fields this scene accepts (``T_reset`` always)
        self.boundary_fields = scene.boundary_fields
        excluded = (HEAT_ONLY_OUTPUTS if scene.isothermal else ()) + (
            () if self.reactive else PROFILE_SPECIES_OUTPUTS if self.core is not None
            else SPECIES_OUTPUTS)
        #: outputs this scene can return
        self.output_names = tuple(n for n in OUTPUT_FIELDS if n not in excluded)
        self.steps = 0
        self.particle_steps = 0
        self.method_counts: dict[str, int] = {}
        #: the rest of a deferred step (see :meth:`advance`), run by :meth:`finish_step`
        self._pending: list[Callable[[], None]] = []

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
                raise ParscaleError(ErrorCode.SHAPE_MISMATCH,
                                    f"expected shape ({k}, {m}) for a profile, got {T.shape}",
                                    "T_initial")
            flat = T
        else:
            flat = per_particle("T_initial", T, k, ids)[:, None]
        check_bounds("T_initial", flat, ids)
        C = self._initial_concentrations(ids, c_initial)
        rows = self.store.add(ids, radius, np.broadcast_to(flat, (k, m)), time)
        if C is not None:
            self.store.extra("C")[rows] = C

    def _initial_concentrations(self, ids: np.ndarray, c_initial) -> np.ndarray | None:
        """Validated initial concentrations (k, M, K), or None for scenes without species."""
        if not self.reactive:
            if c_initial is not None:
                raise ParscaleError(ErrorCode.UNKNOWN_FIELD, "this scene declares no species",
                                    "c_initial")
            return None
        k, m, n_k = ids.size, self.scene.grid.nodes, self.model.n_species
        if c_initial is None:
            return np.broadcast_to(self.model.c0, (k, m, n_k))
        C = np.asarray(c_initial, dtype=float)
        if C.shape == (k, n_k):
            C = C[:, None, :]
        elif C.shape != (k, m, n_k):
            names = ", ".join(self.model.chemistry.names)
            raise ParscaleError(ErrorCode.SHAPE_MISMATCH, f"expected shape ({k}, {n_k}) or "
                                f"({k}, {m}, {n_k}) (species {names}), got {C.shape}",
                                "c_initial")
        check_bounds("c_initial", C, ids)
        C = np.broadcast_to(C, (k, m, n_k))
        if self.model.wet:    # gas given per m^3 of pore gas; the state holds amounts
            chem = self.model.chemistry
            filled = (C @ chem.molar_volumes > chem.pores.porosity).any(axis=1)
            if filled.any():
                raise ParscaleError(ErrorCode.INVALID_VALUE, "expected liquid volumes within "
                                    f"the pores (porosity {chem.pores.porosity:g})",
                                    "c_initial", ids[filled])
            C = self.model.state_from_pore_gas(C)
        return C

    def remove(self, ids) -> None:
        """Remove particles by id (all must exist)."""
        self.finish_step()
        self.store.remove(as_id_array(ids))

    # -- boundary data ---------------------------------------------------------
    def _validated_boundary(self, ids: np.ndarray,
                            boundary: Mapping[str, object]) -> dict[str, np.ndarray]:
        accepted = self.boundary_fields
        values = {}
        for name, value in boundary.items():
            if name not in accepted:
                raise ParscaleError(ErrorCode.UNKNOWN_FIELD,
                                    f"not a boundary field of this {self.scene.boundary.kind!r} "
                                    f"scene; accepted: {', '.join(accepted)}", name)
            if name in SPECIES_BOUNDARY_DEFAULTS:
                values[name] = per_gas_species(name, value, ids, self.scene.gas_names)
                check_bounds(name, values[name], ids)
                continue
            arr = per_particle(name, value, ids.size, ids)
            check_bounds(name, arr, ids)          # the field table's physical bounds
            if name == "radius" and self.core is not None:
                self._check_core_radius(arr, ids)
            values[name] = arr
        return values

    def _check_core_radius(self, radius: np.ndarray, ids: np.ndarray) -> None:
        """A shrinking-core particle's radius is the server's: only its own may be sent."""
        bad = radius != self.store.radius[self.store.rows(ids)]
        if bad.any():
            what = "its radius follows its burning core" if self.core.shrinking else \
                "its core fraction is relative to its radius"
            raise ParscaleError(ErrorCode.INVALID_VALUE, f"a shrinking-core particle keeps "
                                f"the server's radius ({what}): expected the current radius "
                                "(the radius output)", "radius", ids[bad])

    def set_boundary(self, ids, **boundary) -> None:
        """Set held boundary values of the given particles (``T_reset`` resets now)."""
        self.finish_step()
        ids = as_id_array(ids)
        rows = self.store.rows(ids)
        values = self._validated_boundary(ids, boundary)
        self._apply_boundary(rows, values)

    def _apply_boundary(self, rows: np.ndarray | slice,
                        values: Mapping[str, np.ndarray]) -> None:
        """Write validated boundary values (in the order of ``rows``: indices or a block)."""
        for name, arr in values.items():
            if name == "T_reset":
                self.store.T[rows] = arr[:, None]
            elif name == "radius":
                if self.core is None:         # a core's radius was checked to be unchanged
                    self._resize(np.arange(rows.start, rows.stop) if isinstance(rows, slice)
                                 else rows, arr)     # (gathers: it reads old and new)
            else:
                self.store.boundary(name)[rows] = arr

    def _resize(self, rows: np.ndarray, R_new: np.ndarray) -> None:
        """Set new radii, remapping profiles conservatively (see :mod:`parscale.server.remap`).

        The energy (J) and moles (kmol) that enter (+) or leave (-) with the change are
        added to ``E_resize`` and ``N_resize``.
        """
        store, grid = self.store, self.scene.grid
        R_old = store.radius[rows]
        T = store.T[rows]
        energy = np.zeros(rows.size)
        if self.reactive:
            C_old = store.extra("C")[rows]
            C, dn = remap(C_old, R_old, R_new, grid)
            store.extra("C")[rows] = C
            store.extra("N_resize")[rows] += dn * self.model.amount_weight
            if self.model.stores_energy:     # remap the energy density, then T from it
                density, de = remap(self.model.energy_density(T, C_old)[:, :, None], R_old,
                                    R_new, grid)
                store.T[rows] = self.model.temperature_from_energy(density[:, :, 0], C, T)
                energy = de[:, 0]
            elif self.model.heat:
                T_new, dT = remap(T[:, :, None], R_old, R_new, grid)
                store.T[rows] = T_new[:, :, 0]
                energy = dT[:, 0] * self.scene.material.volumetric_heat_capacity
        else:
            model = self.model            # T, or rho H(T) with a heat-capacity law
            density, de = remap(model.to_cvode(T)[:, :, None], R_old, R_new, grid)
            store.T[rows] = model.from_cvode(density[:, :, 0], T)
            scale = 1.0 if model.capacity_law is not None else \
                self.scene.material.volumetric_heat_capacity
            energy = de[:, 0] * scale
        store.extra("E_resize")[rows] += energy
        store.radius[rows] = R_new

    def check_time(self, ids: np.ndarray, rows: np.ndarray, t,
                   sel: slice | np.ndarray | None = None, dt: float = 1.0) -> None:
        """Refuse a step of ``dt`` from ``t`` (None: not given) that does not fit the times.

        See :func:`parscale.server.clock.check_step`; ``sel``: the rows as a slice when
        they are one block (read as a view).
        """
        clock.check_step(self.store.time[rows if sel is None else sel], t, dt, ids)

    # -- stepping ----------------------------------------------------------------
    def advance(self, ids, dt: float, boundary: Mapping[str, object] | None = None, *,
                t=None, outputs: Iterable[str] = DEFAULT_OUTPUTS,
                defer: bool = False) -> AdvanceResult:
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
        self.store.extra("E_resize")[sel] = 0.0     # changes since the previous step
        if self.reactive:
            self.store.extra("N_resize")[sel] = 0.0
        self._apply_boundary(sel, values)
        request_ids, position = ids, None
        if not isinstance(sel, slice):    # the rows of a block in another order: step the block
            block = permuted_block(rows)  # through views, reorder only per-particle results
            if block is not None:
                sel, position = block, rows - block.start
                rows = np.arange(block.start, block.stop)
                ids = self.store.ids[sel].copy()
        if self.reactive:
            report = self._advance_reactive(rows, sel, dt)
        elif self.core is not None:
            report = self._advance_core(rows, sel, dt)
        else:
            report = self._advance_heat(rows, sel, dt,
                                        defer=defer and set(outputs) <= DEFERRABLE_OUTPUTS)
        ok = report.ok
        all_ok = bool(ok.all())
        self.steps += 1
        self.particle_steps += ok.size if all_ok else int(ok.sum())
        for method, count in report.methods.items():
            self.method_counts[method] = self.method_counts.get(method, 0) + count
        known = report.known if report.known and all_ok else None
        if self._pending and not (known is not None and
                                  set(outputs) <= AFTER_REPLY_OUTPUTS.union(known)):
            self.finish_step()
        out = self._outputs(ids, outputs, rows=rows, sel=sel, known=known)
        if position is not None:          # back to the order of the request
            out = {name: np.ascontiguousarray(value[position]) for name, value in out.items()}
            report = replace(report, ok=ok[position], Q_mean=report.Q_mean[position],
                             extra=None if report.extra is None else report.extra[position],
                             known={k: v[position] for k, v in report.known.items()})
            ok = report.ok
        if isinstance(sel, slice):
            if self._pending:
                self._pending.append(lambda: self._keep_groups_together(sel))
            else:
                self._keep_groups_together(sel)
        return AdvanceResult(request_ids, ok, out, report,
                             request_ids[:0].copy() if all_ok else request_ids[~ok],
                             bool(self._pending))     # (only a deferred step leaves any)

    def finish_step(self) -> float:
        """Run the rest of a step :meth:`advance` deferred; returns its wall time in s (0: none)."""
        if not self._pending:
            return 0.0
        start = time.perf_counter()
        pending, self._pending = self._pending, []
        for part in pending:
            part()
        return time.perf_counter() - start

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

    def _swap_columns(self) -> int:
        """Spare state columns the store keeps for the integrator's buffer-to-buffer steps."""
        return getattr(self.integrator, "spare_nodes", 0) if not self.reactive and \
            self.core is None else 0

    def _advance_heat(self, rows: np.ndarray, sel: slice | np.ndarray, dt: float,
                      heat_source: np.ndarray | None = None, defer: bool = False) -> StepReport:
        """Heat scenes; ``heat_source`` (W/m^3, per row) adds to ``q_source`` for the step.

        ``defer``: the integrator may leave the new state to :meth:`finish_step`.

        A step of the whole store by an integrator that can (the exact propagator, for a
        store that fits its :meth:`~ExactIntegrator.swaps`, or of any size when the step
        may be deferred) goes from the state into the store's second buffer, which then
        becomes the state.
        """
        store = self.store
        view = isinstance(sel, slice)
        T = store.T[sel]
        radius = store.radius[sel]
        bc = {name: store.boundary(name)[sel] for name in store.boundary_names}
        if heat_source is not None:
            bc["q_source"] = bc["q_source"] + heat_source
        jump = 0.0
        if self.model.dirichlet:
            surface_start = T[:, -1].copy()
            jump = self.model.surface_energy_jump(radius, surface_start, bc["T_wall"])
            T[:, -1] = bc["T_wall"]
        ledger = {k: store.extra(k)[sel] for k in self.ledger}   # updated in place
        swaps = getattr(self.integrator, "swaps", None)
        if view and sel.stop - sel.start == store.n and swaps is not None and \
                store.spare_nodes == self.integrator.spare_nodes > 0 and \
                (defer or swaps(store.n)):
            report = self.integrator.advance_buffers(*store.state_buffers(), radius, bc, dt,
                                                     defer=defer, **ledger)
            if report.finish is None:
                store.swap_state()
                T = store.T
            else:                         # the new state later (see advance's defer)
                self._pending += [report.finish, store.swap_state]
                report.finish = None      # queued once
        else:
            report = self.integrator.advance(T, radius, bc, dt, **ledger)   # successful rows
        ok = report.ok
        all_ok = bool(ok.all())
        if not all_ok and self.model.dirichlet:
            T[~ok, -1] = surface_start[~ok]
        q_mean = report.Q_mean + jump / dt if self.model.dirichlet else report.Q_mean
        if not view:
            store.T[rows] = T
            for name, values in ledger.items():
                store.extra(name)[rows] = values
        done = sel if all_ok else rows[ok]
        store.Q_surface[done] = q_mean if all_ok else q_mean[ok]
        clock.advance(store.time, done, dt)
        return report

    def _advance_reactive(self, rows: np.ndarray, sel: slice | np.ndarray,
                          dt: float) -> StepReport:
        store, model = self.store, self.model
        T = store.T[sel]
        radius = store.radius[sel]
        bc = {name: store.boundary(name)[sel] for name in store.boundary_names}
        Y = model.pack(T, store.extra("C")[sel])
        T_fixed = None if model.heat else T
        jump = 0.0
        if model.any_held:
            jump = model.impose_held(Y, radius, bc)
        start = model.start_temperature(Y, T_fixed) if model.stores_energy else None
        hint = store.extra("step_hint")[sel].copy()
        ledger = {k: store.extra(k)[sel].copy() for k in self.ledger}    # updated in place
        report = self.integrator.advance(Y.reshape(Y.shape[0], -1), radius, bc, dt,
                                         T_fixed=T_fixed, step_hint=hint, **ledger)
        for name, values in ledger.items():
            store.extra(name)[sel] = values
        ok = report.ok
        means = np.concatenate([report.Q_mean[:, None], report.extra], axis=1) + jump / dt
        done = sel if ok.all() else rows[ok]
        T_new = model.end_temperature(Y, start) if model.heat else None   # T, not u
        if not ok.all():
            Y, means, hint = Y[ok], means[ok], hint[ok]
            T_new = None if T_new is None else T_new[ok]
        if model.heat:
            store.T[done] = T_new
        store.extra("C")[done] = Y[..., model.species]
        store.Q_surface[done] = means[:, 0]
        store.extra("Q_reaction")[done] = means[:, 1]
        store.extra("N_surface")[done] = means[:, 2:]
        store.extra("step_hint")[done] = hint
        clock.advance(store.time, done, dt)
        return report

    # -- outputs -----------------------------------------------------------------
    def _advance_core(self, rows: np.ndarray, sel: slice | np.ndarray,
                      dt: float) -> StepReport:
        """Shrinking-core scenes: the exact core step, then heat with the reaction heat.

        The core is stepped at the particle's mean temperature at the start of the
        step; its mean reaction heat over the step is a uniform source of the heat
        step, so the energy balance closes exactly (the temperature dependence of the
        surface rate lags by one step). A shrinking particle then takes its new
        radius, the heat profile remapped (what the burnt shell held leaves as
        ``E_resize``). A particle whose heat step fails keeps its start state, core
        included.
        """
        store = self.store
        radius = store.radius[sel]
        bc = {name: store.boundary(name)[sel] for name in SHRINKING_CORE_BOUNDARY}
        fraction = store.extra("core_fraction")[sel][:, None].copy()
        T_particle = self.scene.grid.volume_average(store.T[sel])
        core_report = self.core_stepper.advance(fraction, radius, bc, dt,
                                                T_particle=T_particle)
        ok = core_report.ok
        Q_reaction = core_report.extra[:, 0]
        if self.model is None:                       # isothermal: temperatures are held
            done = rows[ok]
            clock.advance(store.time, done, dt)
            report = core_report
        else:
            source = Q_reaction / self.model.volume(radius)
            core_ok_rows = np.flatnonzero(ok)
            all_core_ok = core_ok_rows.size == rows.size
            heat = self._advance_heat(rows if all_core_ok else rows[core_ok_rows],
                                      sel if all_core_ok else row_block(rows[core_ok_rows]), dt,
                                      source if all_core_ok else source[core_ok_rows])
            ok = np.zeros(rows.size, bool)
            ok[core_ok_rows] = heat.ok
            done = rows[ok]
            methods = {**heat.methods, self.core_stepper.name: int(ok.sum())}
            q_mean = np.zeros(rows.size)
            q_mean[core_ok_rows] = heat.Q_mean
            report = StepReport(heat.method, ok, q_mean, methods,
                                {**core_report.counters, **heat.counters},
                                core_report.wall_time + heat.wall_time,
                                core_report.messages + heat.messages,
                                known=heat.known if all_core_ok and not self.core.shrinking else {})
        u_old = store.extra("core_fraction")[done]
        store.extra("core_fraction")[done] = fraction[ok, 0]
        store.extra("Q_reaction")[done] = Q_reaction[ok]
        store.extra("N_surface")[done] = core_report.extra[ok, 1:]
        if self.core.shrinking:          # the particle shrinks with its core
            R_new = self.core.radius_after(u_old, fraction[ok, 0], radius[ok])
            if self.model is None:
                store.radius[done] = R_new
            else:                         # the heat of the burnt shell leaves: E_resize
                self._resize(done, R_new)
        return report

    def _check_outputs(self, names: Iterable[str]) -> tuple[str, ...]:
        names = tuple(names)
        for name in names:
            if name not in self.output_names:
                what = "not an output of this scene" if name in OUTPUT_FIELDS else \
                    "unknown output"
                raise ParscaleError(ErrorCode.UNKNOWN_FIELD,
                                    f"{what}; available: {', '.join(self.output_names)}", name)
        return names

    def outputs(self, ids, names: Iterable[str] = DEFAULT_OUTPUTS, *,
                rows: np.ndarray | None = None, sel: slice | np.ndarray | None = None,
                known: Mapping[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        """Current per-particle outputs for ``ids`` (see ``OUTPUT_FIELDS``), in the order of ids.

        ``known`` holds outputs of the current state that the last step already computed
        (in the order of ``ids``); they are returned instead of being computed again.
        """
        self.finish_step()
        return self._outputs(ids, names, rows=rows, sel=sel, known=known)

    def _outputs(self, ids, names: Iterable[str], *, rows: np.ndarray | None = None,
                 sel: slice | np.ndarray | None = None,
                 known: Mapping[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        """:meth:`outputs` without finishing a deferred step (its names must allow that)."""
        names = self._check_outputs(names)
        if rows is None:
            ids = as_id_array(ids)
            rows = self.store.rows(ids)
        s = self.store
        if sel is None:
            sel = row_block(rows)
        view = isinstance(sel, slice)
        # a contiguous block: read the store through views (copies only what leaves)
        take = (lambda a: a[sel].copy()) if view else (lambda a: a[rows])
        T = s.T[sel] if view else None

        def profile() -> np.ndarray:
            return T if T is not None else s.T[rows]

        def conc() -> np.ndarray:       # no negative concentration leaves the server
            state = np.maximum(s.extra("C")[sel] if view else s.extra("C")[rows], 0.0)
            return self.model.pore_gas_concentration(state)   # gas per m^3 of pore gas

        getters = {
            "T_surface": lambda: take(s.T[:, -1]),
            "T_centre": lambda: take(s.T[:, 0]),
            "T_mean": lambda: self.scene.grid.volume_average(profile()),
            "Q_surface": lambda: take(s.Q_surface),
            "energy": lambda: self.model.energy(profile(), s.radius[sel], *(
                (s.extra("C")[sel],) if self.reactive else ())),
            "time": lambda: take(s.time),
            "radius": lambda: take(s.radius),
            "T_profile": lambda: take(s.T),
            "N_surface": lambda: take(s.extra("N_surface")),
            "Q_reaction": lambda: take(s.extra("Q_reaction")),
            "conversion": lambda: self.core.conversion(take(s.extra("core_fraction")))
            if self.core is not None else self.model.conversion(conc()),
            "c_mean": lambda: self.model.mean_concentration(conc()),
            "c_surface": lambda: conc()[:, -1, :],
            "c_profile": conc,
            "E_resize": lambda: take(s.extra("E_resize")),
            "N_resize": lambda: take(s.extra("N_resize")),
        }
        known = known or {}
        return {name: np.ascontiguousarray(known[name] if name in known else getters[name]())
                for name in names}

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
                {name: self.store.extra(name) for name in self.ledger})
        return stats

    # -- checkpoint support --------------------------------------------------------
    def export_state(self) -> SystemState:
        """Copy of the whole state, in store row order (see :class:`SystemState`)."""
        self.finish_step()
        s = self.store
        return SystemState(
            ids=s.ids.copy(), radius=s.radius.copy(), time=s.time.copy(), T=s.T.copy(),
            Q_surface=s.Q_surface.copy(),
            boundary={name: s.boundary(name).copy() for name in s.boundary_names},
            integrator=self.integrator.name,
            integrator_state=self.integrator.export_memory(),
            counters={"steps": self.steps, "particle_steps": self.particle_steps,
                      "methods": dict(self.method_counts),
                      "integrator_totals": dict(self.integrator.totals)},
            extras={name: s.extra(name).copy() for name in s.extra_names})

    @classmethod
    def from_state(cls, scene: Scene, state: SystemState,
                   integrator: str | None = None) -> ParticleSystem:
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
            raise ParscaleError(ErrorCode.CONFIG, f"expected the boundary fields of a "
                                f"{scene.boundary.kind!r} scene ({', '.join(names)}), got "
                                f"{', '.join(state.boundary) or 'none'}", "boundary")
        ids = as_id_array(state.ids)
        T = np.asarray(state.T, dtype=float)
        if T.ndim != 2:
            raise ParscaleError(ErrorCode.SHAPE_MISMATCH,
                                f"expected shape ({ids.size}, {scene.grid.nodes}), got {T.shape}",
                                "T")
        extras = dict(state.extras)
        for name in LEDGER_NAMES:                        # a ledger only where it is kept
            if name in system.ledger:
                shape, initial = system.ledger_specs[name]
                extras.setdefault(name, np.full((ids.size, *shape), initial))
            else:
                extras.pop(name, None)
        if set(extras) != set(system.store.extra_names):
            raise ParscaleError(ErrorCode.CONFIG, "expected the state arrays "
                                f"{', '.join(system.store.extra_names)} for this "
                                f"scene, got {', '.join(extras) or 'none'}", "state")
        system.add(ids, state.radius, T, state.time)  # C is the state itself: set below
        values = system._validated_boundary(ids, state.boundary)
        q = per_particle("Q_surface", state.Q_surface, ids.size, ids)
        rows = np.arange(ids.size)
        system._apply_boundary(rows, values)
        system.store.Q_surface[:] = q
        for name, (shape, _) in system.store.extra_specs.items():
            arr = np.asarray(extras[name], dtype=float)
            if arr.shape != (ids.size, *shape) or not np.isfinite(arr).all():
                raise ParscaleError(ErrorCode.INVALID_VALUE, f"expected finite values of "
                                    f"shape {(ids.size, *shape)}, got {arr.shape}", name)
            system.store.extra(name)[:] = arr
        if system.reactive and not system.model.valid_rows(
                system.model.pack(system.store.T, system.store.extra("C"))).all():
            raise ParscaleError(ErrorCode.INVALID_VALUE, "expected concentrations >= "
                                f"-{system.model.c_floor:g} kmol/m^3", "C")
        if system.core is not None and not system.core.valid_rows(
                system.store.extra("core_fraction")).all():
            raise ParscaleError(ErrorCode.INVALID_VALUE, "expected core fractions in [0, 1] "
                                "(a shrinking particle: in (0, 1])", "core_fraction")
        if system.reactive and (system.store.extra("step_hint") < 0).any():
            raise ParscaleError(ErrorCode.INVALID_VALUE, "expected step sizes >= 0",
                                "step_hint")
        c = state.counters
        system.steps = int(c.get("steps", 0))
        system.particle_steps = int(c.get("particle_steps", 0))
        system.method_counts = {str(k): int(v) for k, v in c.get("methods", {}).items()}
        system.integrator.totals = {str(k): int(v)
                                    for k, v in c.get("integrator_totals", {}).items()}
        if system.integrator.name == state.integrator:
            system.integrator.import_memory(state.integrator_state)
        return system

