"""Porous particles: gas species in the pores, solids and liquids, reactions, and heat."""

from __future__ import annotations

import numpy as np
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.server import clock
from parscale.server.bindings.base import REACTION_ARRAYS, Getter, ModelBinding, take
from parscale.server.integrators import BatchIntegrator, StepContext, StepReport
from parscale.server.models.porous_spectral import porous_particle
from parscale.server.models.species import SPECIES_BOUNDARY_DEFAULTS
from parscale.server.models.state import StateArray
from parscale.server.remap import remap
from parscale.server.store import ParticleStore
from parscale.server.validation import check_bounds


class PorousBinding(ModelBinding):
    """The resolved porous-particle model (``[species]`` tables)."""

    name = "porous"
    ARRAYS = {
        "C": StateArray(
            ("M", "K"),
            0.0,
            "kmol/m^3",
            "the species state at every node: "
            "concentrations, gas per m^3 of pore gas; in scenes with a liquid, "
            "gas as amounts per m^3 of particle (eps_g c); solid and liquid per "
            "m^3 of particle",
            scenes="scenes with species",
        ),
        **REACTION_ARRAYS,
        "step_hint": StateArray(
            (),
            0.0,
            "s",
            "the integrator's next internal step (0: none yet)",
            scenes="scenes with species",
        ),
        "N_resize": StateArray(
            ("K",),
            0.0,
            "kmol",
            "moles added (+) or removed (-) by radius changes since the previous step",
            per_step=True,
            scenes="scenes with species",
        ),
    }

    def make_integrator(self, cls: type[BatchIntegrator]) -> BatchIntegrator:
        scene = self.scene
        surface = "flux" if scene.isothermal else scene.boundary.kind
        self.model = porous_particle(
            scene.grid,
            scene.chemistry,
            scene.material,
            surface,
            c_floor=100.0 * scene.solver.atol_concentration,
        )
        if scene.isothermal:
            self.missing_outputs = ("energy", "E_resize")
        return cls(self.model, scene.solver)

    def sizes(self) -> dict[str, int]:
        return {**super().sizes(), "K": self.model.n_species, "V": self.model.n_vars}

    def boundary_defaults(self) -> dict:
        defaults = super().boundary_defaults()
        if self.scene.chemistry.gas:
            chem = self.scene.chemistry
            defaults.update({f: chem.boundary_defaults(f) for f in SPECIES_BOUNDARY_DEFAULTS})
        return defaults

    def initial_arrays(self, ids: np.ndarray, c_initial) -> dict[str, np.ndarray]:
        """Initial concentrations (k, M, K) from ``c_initial`` or the scene's defaults."""
        model = self.model
        k, m, n_k = ids.size, self.scene.grid.nodes, model.n_species
        if c_initial is None:
            return {"C": np.broadcast_to(model.c0, (k, m, n_k))}
        C = np.asarray(c_initial, dtype=float)
        if C.shape == (k, n_k):
            C = C[:, None, :]
        elif C.shape != (k, m, n_k):
            names = ", ".join(model.chemistry.names)
            raise ParscaleError(
                ErrorCode.SHAPE_MISMATCH,
                f"expected shape ({k}, {n_k}) or "
                f"({k}, {m}, {n_k}) (species {names}), got {C.shape}",
                "c_initial",
            )
        check_bounds("c_initial", C, ids)
        C = np.broadcast_to(C, (k, m, n_k))
        if model.wet:  # gas given per m^3 of pore gas; the state holds amounts
            chem = model.chemistry
            filled = (C @ chem.molar_volumes > chem.pores.porosity).any(axis=1)
            if filled.any():
                raise ParscaleError(
                    ErrorCode.INVALID_VALUE,
                    f"expected liquid volumes within the pores (porosity {chem.pores.porosity:g})",
                    "c_initial",
                    ids[filled],
                )
            C = model.state_from_pore_gas(C)
        return {"C": C}

    def resize(self, store: ParticleStore, rows: np.ndarray, R_new: np.ndarray) -> None:
        model, grid = self.model, self.scene.grid
        R_old = store.radius[rows]
        T = store.T[rows]
        energy = np.zeros(rows.size)
        C_old = store.extra("C")[rows]
        C, dn = remap(C_old, R_old, R_new, grid)
        store.extra("C")[rows] = C
        store.extra("N_resize")[rows] += dn * model.amount_weight
        if model.stores_energy:  # remap the energy density, then T from it
            density, de = remap(model.energy_density(T, C_old)[:, :, None], R_old, R_new, grid)
            store.T[rows] = model.temperature_from_energy(density[:, :, 0], C, T)
            energy = de[:, 0]
        elif model.heat:
            T_new, dT = remap(T[:, :, None], R_old, R_new, grid)
            store.T[rows] = T_new[:, :, 0]
            energy = dT[:, 0] * self.scene.material.volumetric_heat_capacity
        store.extra("E_resize")[rows] += energy
        store.radius[rows] = R_new

    def advance(self, store, rows, sel, dt, defer, pending) -> StepReport:
        model = self.model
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
        ledger = {k: store.extra(k)[sel].copy() for k in self.integrator.ledger_arrays()}
        report = self.integrator.advance(
            Y.reshape(Y.shape[0], -1), radius, bc, dt, StepContext(T_fixed, hint, ledger)
        )
        for name, values in ledger.items():
            store.extra(name)[sel] = values
        ok = report.ok
        means = np.concatenate([report.Q_mean[:, None], report.extra], axis=1) + jump / dt
        done = sel if ok.all() else rows[ok]
        T_new = model.end_temperature(Y, start) if model.heat else None  # T, not u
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

    def concentrations(self, store: ParticleStore, rows, sel) -> np.ndarray:
        """Concentrations (k, M, K) as clients see them: >= 0, gas per m^3 of pore gas."""
        state = np.maximum(
            store.extra("C")[sel] if isinstance(sel, slice) else store.extra("C")[rows], 0.0
        )
        return self.model.pore_gas_concentration(state)

    def output_getters(self) -> dict[str, Getter]:
        model = self.model

        def extra(name):
            return lambda s, rows, sel: take(s.extra(name), rows, sel)

        return {
            "energy": lambda s, rows, sel: self.energy(s, sel if isinstance(sel, slice) else rows),
            "N_surface": extra("N_surface"),
            "Q_reaction": extra("Q_reaction"),
            "N_resize": extra("N_resize"),
            "conversion": lambda s, rows, sel: model.conversion(self.concentrations(s, rows, sel)),
            "c_mean": lambda s, rows, sel: model.mean_concentration(
                self.concentrations(s, rows, sel)
            ),
            "c_surface": lambda s, rows, sel: self.concentrations(s, rows, sel)[:, -1, :],
            "c_profile": self.concentrations,
        }

    def energy(self, store: ParticleStore, sel: slice | np.ndarray) -> np.ndarray:
        return self.model.energy(store.T[sel], store.radius[sel], store.extra("C")[sel])

    def summary(self) -> dict:
        scene, chem = self.scene, self.scene.chemistry
        return {
            "model": self.name,
            "species": list(chem.names),
            "liquid_species": list(scene.liquid_names),
            "reactions": [r.name for r in chem.network.reactions],
            "evaporation": [e.name for e in chem.evaporation.processes],
            "gas_species": list(scene.gas_names),
            "solid_species": list(scene.solid_names),
        }

    def describe(self) -> list[str]:
        chem = self.scene.chemistry
        reactions = ", ".join(r.name for r in chem.network.reactions) or "none"
        return [f"species: {', '.join(chem.names)}; reactions: {reactions}"]

    def check_restored(self, store: ParticleStore) -> None:
        model = self.model
        if not model.valid_rows(model.pack(store.T, store.extra("C"))).all():
            raise ParscaleError(
                ErrorCode.INVALID_VALUE,
                f"expected concentrations >= -{model.c_floor:g} kmol/m^3",
                "C",
            )
        if (store.extra("step_hint") < 0).any():
            raise ParscaleError(ErrorCode.INVALID_VALUE, "expected step sizes >= 0", "step_hint")
