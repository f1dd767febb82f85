"""Heat conduction: node temperatures are the whole state (ParScale paper, Eq. 1)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from parscale.server import clock, passes
from parscale.server.bindings.base import Getter, ModelBinding, take
from parscale.server.integrators import BatchIntegrator, StepContext, StepReport
from parscale.server.models.heat import HeatConduction
from parscale.server.models.heat_spectral import heat_conduction
from parscale.server.remap import remap
from parscale.server.store import ParticleStore


class HeatSteps:
    """The heat step of a store's rows: the Dirichlet jump, the integrator, the buffer swap.

    Shared by the heat family and the shrinking core with a heat equation.
    """

    def __init__(self, model: HeatConduction, integrator: BatchIntegrator) -> None:
        self.model = model
        self.integrator = integrator

    def step(
        self,
        store: ParticleStore,
        rows: np.ndarray,
        sel: slice | np.ndarray,
        dt: float,
        ledger: tuple[str, ...],
        pending: list[Callable[[], None]],
        heat_source: np.ndarray | None = None,
        defer: bool = False,
    ) -> StepReport:
        """Step the rows; ``heat_source`` (W/m^3, per row) adds to ``q_source``.

        An integrator that keeps the store's state in modal coordinates (the exact
        propagator: :meth:`~parscale.server.integrators.BatchIntegrator.modal_step`)
        steps it there; the others step node temperatures (the rows leave a modal
        state first, the other rows keep theirs). An integrator may leave the rest of a
        step to the caller (its report's ``finish``, appended to ``pending``: the system
        runs it before anything reads the state); none does now, whatever ``defer``
        allows.
        """
        integrator = self.integrator
        view = isinstance(sel, slice)
        ctx = StepContext(ledger={k: store.extra(k)[sel] for k in ledger})  # views or copies
        report = (
            integrator.modal_step(store, sel, dt, ctx)
            if heat_source is None and rows.size and dt > 0.0
            else None
        )
        if report is None:
            report = self._node_step(store, sel, dt, ctx, heat_source)
        if report.finish is not None:  # the rest later (see the system's defer)
            pending.append(report.finish)
            report.finish = None  # queued once
        if not view:
            for name, values in ctx.ledger.items():
                store.extra(name)[rows] = values
        ok = report.ok
        all_ok = bool(ok.all())
        done = sel if all_ok else rows[ok]
        if all_ok and view:  # (one block: a compiled pass, on the pool's threads when long)
            passes.copy(store.Q_surface[sel], report.Q_mean)
        else:
            store.Q_surface[done] = report.Q_mean if all_ok else report.Q_mean[ok]
        clock.advance(store.time, done, dt)
        return report

    def _node_step(
        self,
        store: ParticleStore,
        sel: slice | np.ndarray,
        dt: float,
        ctx: StepContext,
        heat_source: np.ndarray | None,
    ) -> StepReport:
        """The step of node temperatures (the rows ``sel`` leave a modal state).

        ``Q_mean`` includes what a Dirichlet surface's jump to ``T_wall`` adds.
        """
        model, integrator = self.model, self.integrator
        T_all = store.T_for_update(sel)
        T = T_all[sel]
        radius = store.radius[sel]
        bc = {name: store.boundary(name)[sel] for name in store.boundary_names}
        if heat_source is not None:
            bc["q_source"] = bc["q_source"] + heat_source
        jump = 0.0
        if model.dirichlet:
            surface_start = T[:, -1].copy()
            jump = model.surface_energy_jump(radius, surface_start, bc["T_wall"])
            T[:, -1] = bc["T_wall"]
        report = integrator.advance(T, radius, bc, dt, ctx)  # successful rows
        ok = report.ok
        if model.dirichlet:
            if not ok.all():
                T[~ok, -1] = surface_start[~ok]
            report.Q_mean = np.where(ok, report.Q_mean + jump / dt, 0.0)
        if not isinstance(sel, slice):
            T_all[sel] = T
        return report

    def resize(self, store: ParticleStore, rows: np.ndarray, R_new: np.ndarray) -> None:
        """New radii, the profile remapped conservatively (T, or rho H(T) with a law)."""
        model, grid = self.model, self.model.grid
        T = store.T_for_update(rows)
        density, de = remap(model.to_cvode(T[rows])[:, :, None], store.radius[rows], R_new, grid)
        T[rows] = model.from_cvode(density[:, :, 0], T[rows])
        scale = 1.0 if model.capacity_law is not None else model.material.volumetric_heat_capacity
        store.extra("E_resize")[rows] += de[:, 0] * scale
        store.radius[rows] = R_new


class HeatBinding(ModelBinding):
    """Plain heat conduction in a sphere."""

    name = "heat"
    missing_outputs = (
        "N_surface",
        "Q_reaction",
        "conversion",
        "c_mean",
        "c_surface",
        "c_profile",
        "N_resize",
    )

    def make_integrator(self, cls: type[BatchIntegrator]) -> BatchIntegrator:
        scene = self.scene
        self.model = heat_conduction(scene.grid, scene.material, scene.boundary.kind)
        self.heat = HeatSteps(self.model, None)
        self.heat.integrator = cls(self.model, scene.solver)
        return self.heat.integrator

    def use(self, integrator: BatchIntegrator) -> None:
        self.integrator = self.heat.integrator = integrator

    def resize(self, store: ParticleStore, rows: np.ndarray, R_new: np.ndarray) -> None:
        self.heat.resize(store, rows, R_new)

    def advance(self, store, rows, sel, dt, defer, pending) -> StepReport:
        return self.heat.step(
            store, rows, sel, dt, tuple(self.integrator.ledger_arrays()), pending, defer=defer
        )

    def output_getters(self) -> dict[str, Getter]:
        return {
            "energy": lambda s, rows, sel: self.energy(s, sel if isinstance(sel, slice) else rows)
        }

    def energy(self, store: ParticleStore, sel: slice | np.ndarray) -> np.ndarray:
        return self.model.energy(store.T[sel], store.radius[sel])


__all__ = ["HeatBinding", "HeatSteps", "take"]
