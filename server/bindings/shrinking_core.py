"""Shrinking-core particles: an unreacted core, exact in time, with an optional heat equation."""

from __future__ import annotations

import numpy as np
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.server import clock
from parscale.server.bindings.base import REACTION_ARRAYS, Getter, ModelBinding, take
from parscale.server.bindings.heat import HeatSteps
from parscale.server.integrators import (
    BatchIntegrator,
    ShrinkingCoreIntegrator,
    StepContext,
    StepReport,
)
from parscale.server.models.heat_spectral import heat_conduction
from parscale.server.models.shrinking_core import SHRINKING_CORE_BOUNDARY
from parscale.server.models.state import StateArray
from parscale.server.store import ParticleStore
from parscale.server.validation import row_block


class ShrinkingCoreBinding(ModelBinding):
    """The shrinking-core model; with ``[material]`` a heat equation takes its reaction heat.

    The integrator of the scene steps the heat equation (isothermal scenes: the core's
    own exact step, ``shrinking_core``); the core always takes its exact step first.
    """

    name = "shrinking_core"
    ARRAYS = {
        "core_fraction": StateArray(
            (),
            1.0,
            "1",
            "core radius / particle radius, 1 = "
            "unreacted (a shrinking particle: radius / initial "
            "radius, > 0)",
            scenes="shrinking-core scenes",
        ),
        **REACTION_ARRAYS,
    }

    def make_integrator(self, cls: type[BatchIntegrator]) -> BatchIntegrator:
        scene = self.scene
        self.core = scene.core
        self.core_stepper = ShrinkingCoreIntegrator(self.core, scene.solver)
        self.missing_outputs = ("c_mean", "c_surface", "c_profile", "N_resize") + (
            ("energy", "E_resize") if scene.isothermal else ()
        )
        if scene.isothermal:
            self.heat = None
            return self.core_stepper
        self.model = heat_conduction(scene.grid, scene.material, scene.boundary.kind)
        self.heat = HeatSteps(self.model, cls(self.model, scene.solver))
        return self.heat.integrator

    def use(self, integrator: BatchIntegrator) -> None:
        self.integrator = integrator
        if self.heat is not None:
            self.heat.integrator = integrator
        else:
            self.core_stepper = integrator

    def boundary_defaults(self) -> dict:
        return {
            **super().boundary_defaults(),
            **{f: self.core.boundary_defaults(f) for f in SHRINKING_CORE_BOUNDARY},
        }

    def check_boundary(self, name, values, ids, store) -> None:
        """A shrinking-core particle's radius is the server's: only its own may be sent."""
        if name != "radius":
            return
        bad = values != store.radius[store.rows(ids)]
        if bad.any():
            what = (
                "its radius follows its burning core"
                if self.core.shrinking
                else "its core fraction is relative to its radius"
            )
            raise ParscaleError(
                ErrorCode.INVALID_VALUE,
                f"a shrinking-core particle keeps "
                f"the server's radius ({what}): expected the current radius "
                "(the radius output)",
                "radius",
                ids[bad],
            )

    def resize(self, store: ParticleStore, rows: np.ndarray, R_new: np.ndarray) -> None:
        if self.heat is None:
            store.radius[rows] = R_new
        else:  # the heat of the burnt shell leaves: E_resize
            self.heat.resize(store, rows, R_new)

    def apply_radius(self, store: ParticleStore, rows, R_new) -> None:
        """A radius a client sent: checked to be unchanged (:meth:`check_boundary`)."""

    def advance(self, store, rows, sel, dt, defer, pending) -> StepReport:
        """The exact core step, then heat with the reaction heat.

        The core is stepped at the particle's mean temperature at the start of the
        step; its mean reaction heat over the step is a uniform source of the heat
        step, so the energy balance closes exactly (the temperature dependence of the
        surface rate lags by one step). A shrinking particle then takes its new
        radius, the heat profile remapped (what the burnt shell held leaves as
        ``E_resize``). A particle whose heat step fails keeps its start state, core
        included.
        """
        radius = store.radius[sel]
        bc = {name: store.boundary(name)[sel] for name in SHRINKING_CORE_BOUNDARY}
        fraction = store.extra("core_fraction")[sel][:, None].copy()
        T_particle = self.scene.grid.volume_average(store.T[sel])
        core_report = self.core_stepper.advance(
            fraction, radius, bc, dt, StepContext(T_particle=T_particle)
        )
        ok = core_report.ok
        Q_reaction = core_report.extra[:, 0]
        if self.heat is None:  # isothermal: temperatures are held
            done = rows[ok]
            clock.advance(store.time, done, dt)
            report = core_report
        else:
            source = Q_reaction / self.heat.model.volume(radius)
            core_ok_rows = np.flatnonzero(ok)
            all_core_ok = core_ok_rows.size == rows.size
            ledger = tuple(self.integrator.ledger_arrays())
            heat = self.heat.step(
                store,
                rows if all_core_ok else rows[core_ok_rows],
                sel if all_core_ok else row_block(rows[core_ok_rows]),
                dt,
                ledger,
                pending,
                source if all_core_ok else source[core_ok_rows],
            )
            ok = np.zeros(rows.size, bool)
            ok[core_ok_rows] = heat.ok
            done = rows[ok]
            methods = {**heat.methods, self.core_stepper.name: int(ok.sum())}
            q_mean = np.zeros(rows.size)
            q_mean[core_ok_rows] = heat.Q_mean
            report = StepReport(
                heat.method,
                ok,
                q_mean,
                methods,
                {**core_report.counters, **heat.counters},
                core_report.wall_time + heat.wall_time,
                core_report.messages + [m.moved(core_ok_rows) for m in heat.messages],
                known=heat.known if all_core_ok and not self.core.shrinking else {},
            )
        u_old = store.extra("core_fraction")[done]
        store.extra("core_fraction")[done] = fraction[ok, 0]
        store.extra("Q_reaction")[done] = Q_reaction[ok]
        store.extra("N_surface")[done] = core_report.extra[ok, 1:]
        if self.core.shrinking:  # the particle shrinks with its core
            self.resize(store, done, self.core.radius_after(u_old, fraction[ok, 0], radius[ok]))
        return report

    def output_getters(self) -> dict[str, Getter]:
        def extra(name):
            return lambda s, rows, sel: take(s.extra(name), rows, sel)

        return {
            "energy": lambda s, rows, sel: self.energy(s, sel),
            "N_surface": extra("N_surface"),
            "Q_reaction": extra("Q_reaction"),
            "conversion": lambda s, rows, sel: self.core.conversion(
                take(s.extra("core_fraction"), rows, sel)
            ),
        }

    def energy(self, store: ParticleStore, sel: slice | np.ndarray) -> np.ndarray:
        return self.heat.model.energy(store.T[sel], store.radius[sel])

    def summary(self) -> dict:
        scene = self.scene
        return {
            "model": self.name,
            "species": [*scene.gas_names, *scene.solid_names],
            "size": "shrinking" if self.core.shrinking else "unchanging",
            "gas_species": list(scene.gas_names),
            "solid_species": list(scene.solid_names),
        }

    def describe(self) -> list[str]:
        core = self.core
        if core.shrinking:
            return [
                f"shrinking particle: {core.gas} + {core.b:g} {core.solid} (film, surface "
                "reaction; no ash layer)"
            ]
        return [
            f"shrinking core: {core.gas} + {core.b:g} {core.solid} (film, ash layer "
            f"D_e = {core.D_e:g} m^2/s, surface reaction)"
        ]

    def check_restored(self, store: ParticleStore) -> None:
        if not self.core.valid_rows(store.extra("core_fraction")).all():
            raise ParscaleError(
                ErrorCode.INVALID_VALUE,
                "expected core fractions in [0, 1] (a shrinking particle: in (0, 1])",
                "core_fraction",
            )
