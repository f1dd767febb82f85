"""Heat conduction: node temperatures are the whole state (ParScale paper, Eq. 1)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from parscale.server import clock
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

        A step of the whole store by an integrator that can (the exact propagator, for a
        store that fits its ``swaps``, or of any size when the step may be deferred)
        goes from the state into the store's second buffer, which then becomes the
        state; a deferred one leaves that to ``pending``.
        """
        model, integrator = self.model, self.integrator
        view = isinstance(sel, slice)
        T = store.T[sel]
        radius = store.radius[sel]
        bc = {name: store.boundary(name)[sel] for name in store.boundary_names}
        if heat_source is not None:
            bc["q_source"] = bc["q_source"] + heat_source
        jump = 0.0
        if model.dirichlet:
            surface_start = T[:, -1].copy()
            jump = model.surface_energy_jump(radius, surface_start, bc["T_wall"])
            T[:, -1] = bc["T_wall"]
        ctx = StepContext(ledger={k: store.extra(k)[sel] for k in ledger})  # views or copies
        if (
            view
            and sel.stop - sel.start == store.n
            and store.spare_nodes == integrator.spare_nodes > 0
            and (defer or integrator.swaps(store.n))
        ):
            report = integrator.advance_buffers(
                *store.state_buffers(), radius, bc, dt, defer=defer, ctx=ctx
            )
            if report.finish is None:
                store.swap_state()
                T = store.T
            else:  # the new state later (see the system's defer)
                pending += [report.finish, store.swap_state]
                report.finish = None  # queued once
        else:
            report = integrator.advance(T, radius, bc, dt, ctx)  # successful rows
        ok = report.ok
        all_ok = bool(ok.all())
        if not all_ok and model.dirichlet:
            T[~ok, -1] = surface_start[~ok]
        q_mean = report.Q_mean + jump / dt if model.dirichlet else report.Q_mean
        if not view:
            store.T[rows] = T
            for name, values in ctx.ledger.items():
                store.extra(name)[rows] = values
        done = sel if all_ok else rows[ok]
        store.Q_surface[done] = q_mean if all_ok else q_mean[ok]
        clock.advance(store.time, done, dt)
        return report

    def resize(self, store: ParticleStore, rows: np.ndarray, R_new: np.ndarray) -> None:
        """New radii, the profile remapped conservatively (T, or rho H(T) with a law)."""
        model, grid = self.model, self.model.grid
        density, de = remap(
            model.to_cvode(store.T[rows])[:, :, None], store.radius[rows], R_new, grid
        )
        store.T[rows] = model.from_cvode(density[:, :, 0], store.T[rows])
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

    @property
    def spare_nodes(self) -> int:
        return self.integrator.spare_nodes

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
